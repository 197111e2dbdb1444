/* ManipulatorXYZ physics in plain C99 (no FMI types).
 *
 * An XYZ piezo positioner carrying a micro-gripper.  Each axis a (x, y, z) is the
 * closed-loop piezo axis of examples/piezo_stage (piezo_model.h) with its own
 * parameter set, plus a thermal drift of the gripper's mechanics that the axis's
 * own sensor does not see:
 *
 *   u_c = clamp(u, -travel_a, +travel_a)        set-point clamped to the travel, mm
 *   r'  = slew_a sign(u_c - r) while r != u_c   slew-limited set-point, mm
 *   x'' = wn_a^2 (r - x) - 2 zeta_a wn_a x'     wn_a = 2 pi omega_n_hz_a
 *   |x| <= travel_a                             inelastic hard stops
 *   drift_a(t) = d_a (1 - exp(-t / tau_a))      d_a = drift_um_a, tau_a = drift_tau_s_a, t since initialization
 *   position_a = x + drift_a                    what the camera sees, mm
 *   encoder_a  = q_a floor(x / q_a + 1/2)       q_a = encoder_resolution_nm_a (0: unquantized), no drift
 *
 * Units: mm, s, mm/s, Hz, nm, um as the parameter names say.  Propagation is the
 * piezo model's exact one between communication points.
 */
#ifndef MANIPULATOR_MODEL_H
#define MANIPULATOR_MODEL_H

#include <stddef.h>
#include "manipulator_config.h"
#include "piezo_model.h"

typedef struct {
    PiezoModel ax[MX_N_AXES];       /* one single-axis piezo per axis; ax[a].par holds the axis's parameters */
    double drift_um[MX_N_AXES];     /* d_a, um (any sign; 0 = no drift) */
    double drift_tau_s[MX_N_AXES];  /* tau_a, s (> 0) */
    double t;                       /* time since initialization, s */
} ManipulatorModel;

/* Defaults: X/Y 40 Hz, zeta 0.8, 5 mm/s, +-0.15 mm, 2 nm, drift 1.5 / -1.0 um with tau 10 s;
   Z 25 Hz, zeta 0.9, 2 mm/s, +-0.1 mm, 2 nm, drift 0.4 um with tau 10 s. */
void manipulator_default_params(ManipulatorModel *m);

/* Check every axis's parameters; on the first bad one write "parameter <name>_<axis> = value is
   invalid: allowed ..." into msg and return nonzero. */
int manipulator_validate(const ManipulatorModel *m, char *msg, size_t n);

/* Derive constants and start at rest on the (clamped) set-points, drift 0. */
void manipulator_init(ManipulatorModel *m);

/* Advance by h >= 0 seconds. */
void manipulator_advance(ManipulatorModel *m, double h);

/* Outputs of axis a, mm. */
double manipulator_drift(const ManipulatorModel *m, int a);
double manipulator_position(const ManipulatorModel *m, int a);
double manipulator_encoder(const ManipulatorModel *m, int a);
int manipulator_at_limit(const ManipulatorModel *m, int a);

#endif /* MANIPULATOR_MODEL_H */
