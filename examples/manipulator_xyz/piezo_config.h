/* The piezo axis model (piezo_model.c of examples/piezo_stage) as ManipulatorXYZ
 * uses it: one single-axis PiezoModel per manipulator axis, so that each axis has
 * its own parameter set. */
#ifndef PIEZO_CONFIG_H
#define PIEZO_CONFIG_H

enum { PZ_N_AXES = 1 };

/* Internal integration step of the physics, s (10 kHz). */
#define PZ_INTERNAL_STEP 1e-4

#endif /* PIEZO_CONFIG_H */
