/* ManipulatorXYZ: identity, value references and counts shared by the physics,
 * the variable access layer and the model descriptions.
 *
 * The value references are those of modelDescription.xml (FMI 2.0) and
 * modelDescription3.xml (FMI 3.0).  Real inputs and Real outputs are contiguous,
 * so that one set / one get per communication step moves all of them.  The
 * parameters of axis a (0 = x, 1 = y, 2 = z) of kind p (MxParam) have the value
 * reference MX_VR_PARAMS + 10 p + a.
 */
#ifndef MANIPULATOR_CONFIG_H
#define MANIPULATOR_CONFIG_H

#define MX_MODEL_IDENTIFIER "ManipulatorXYZ"
#define MX_GUID "{3505b95c-5547-58e1-b5ee-761cdafd4310}"

/* 0: any communication step (see examples/piezo_stage/piezo_config.h for a fixed-step build). */
#define MX_FIXED_COMM_STEP 0.0

enum { MX_AXIS_X = 0, MX_AXIS_Y = 1, MX_AXIS_Z = 2, MX_N_AXES = 3 };

typedef enum {
    MX_VR_TIME = 0,          /* FMI 3 independent variable, s */
    MX_VR_SETPOINT = 1,      /* Real inputs setpoint_x, _y, _z: 1, 2, 3 (mm) */
    MX_VR_POSITION = 11,     /* Real outputs position_x, _y, _z: 11, 12, 13 (mm, drift included) */
    MX_VR_ENCODER = 14,      /* Real outputs encoder_x, _y, _z: 14, 15, 16 (mm, no drift) */
    MX_VR_DRIFT = 17,        /* Real outputs drift_x, _y, _z: 17, 18, 19 (mm) */
    MX_VR_TICKS = 21,        /* Integer output: internal steps executed since initialization */
    MX_VR_AT_LIMIT = 31,     /* Boolean outputs at_limit_x, _y, _z: 31, 32, 33 */
    MX_VR_PARAMS = 101       /* Real parameters: 101 .. 163 */
} MxValueReference;

/* The kinds of per-axis parameter, in value reference order. */
typedef enum {
    MX_OMEGA_N_HZ = 0,           /* Hz, fixed */
    MX_ZETA = 1,                 /* 1, fixed */
    MX_SLEW_MM_S = 2,            /* mm/s, tunable */
    MX_TRAVEL_MM = 3,            /* mm, fixed */
    MX_ENCODER_RESOLUTION_NM = 4,/* nm, fixed */
    MX_DRIFT_UM = 5,             /* um, fixed */
    MX_DRIFT_TAU_S = 6,          /* s, fixed */
    MX_N_PARAMS = 7
} MxParam;

#define MX_N_REAL_OUTPUTS 9

#endif /* MANIPULATOR_CONFIG_H */
