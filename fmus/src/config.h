/* StageServo: the one place for model identity, counts and value references.
 *
 * Layout of the value references (all unique across types):
 *   per-axis blocks are field-major, VR = block base + field * N_AXES + axis,
 *   with axis order X, Y, Z, THETA (0..3) everywhere, so that all Real inputs
 *   (v_cmd[4], x_target[4]) and all Real outputs (x_true[4], x_enc[4], v[4],
 *   following_error[4], current[4]) are contiguous: one setReal and one getReal
 *   per vision frame.
 *
 * fmus/gen_model_description.py parses the numbers in this file to write
 * modelDescription.xml, and tests/test_fmu_sources.py checks the two agree.
 */
#ifndef STAGESERVO_CONFIG_H
#define STAGESERVO_CONFIG_H

#define MODEL_IDENTIFIER StageServo
#define MODEL_NAME "StageServo"
#define MODEL_GUID "{5d3b8f42-9c1e-4a57-b0d2-7e61c4a9f230}"

enum { AXIS_X = 0, AXIS_Y = 1, AXIS_Z = 2, AXIS_THETA = 3, N_AXES = 4, N_LINEAR_AXES = 3 };

/* Per-axis Real parameter fields (slot order of the per-axis parameter block). */
typedef enum {
    AP_R,              /* winding resistance, Ohm */
    AP_L,              /* winding inductance, H */
    AP_KT,             /* torque constant = back-EMF constant, N m/A (V s/rad) */
    AP_J_ROTOR,        /* rotor inertia, kg m^2 */
    AP_B_MOTOR,        /* motor viscous damping, N m s/rad */
    AP_I_MAX,          /* amplifier current limit, A */
    AP_V_SUPPLY,       /* amplifier supply voltage (output voltage limit), V */
    AP_F_CURRENT_LOOP, /* amplifier current-loop bandwidth, Hz */
    AP_TRANSMISSION,   /* linear: lead-screw pitch, m; theta: gear ratio, 1 */
    AP_LOAD,           /* linear: moving mass, kg; theta: chuck inertia, kg m^2 */
    AP_COULOMB,        /* slide Coulomb friction, N (theta: N m at the chuck) */
    AP_VISCOUS,        /* slide viscous friction, N s/m (theta: N m s/rad) */
    AP_COUNTS,         /* linear: encoder counts per mm; theta: counts per motor rev */
    AP_V_MAX,          /* set-point velocity limit, m/s (rad/s) */
    AP_A_MAX,          /* set-point acceleration limit, m/s^2 (rad/s^2) */
    AP_KP,             /* proportional gain, A/m (A/rad) */
    AP_KI,             /* integral gain, A/(m s) */
    AP_KD,             /* derivative gain on the measured velocity, A s/m */
    AP_KVFF,           /* velocity feed-forward, A s/m */
    AP_KAFF,           /* acceleration feed-forward, A s^2/m */
    AP_L_THERMAL,      /* screw length from fixed bearing to nut at x = 0, m (linear only) */
    N_AXIS_PARAMS
} AxisParamField;

/* Global Real parameter fields. */
typedef enum {
    GP_PID_RATE_HZ,    /* servo (PID) rate, Hz */
    GP_ALPHA,          /* screw thermal expansion coefficient, 1/K */
    GP_DT_AMP,         /* steady-state screw temperature rise, K */
    GP_TAU_THERMAL,    /* thermal time constant, s */
    GP_GRAVITY,        /* gravitational acceleration acting on Z (Z up), m/s^2 */
    N_GLOBAL_PARAMS
} GlobalParamField;

typedef enum {
    /* Real inputs (contiguous) */
    VR_V_CMD = 1,                 /* + axis: velocity command, m/s (rad/s), used in mode 0 */
    VR_X_TARGET = 5,              /* + axis: position target, m (rad), used in mode 1 */
    N_REAL_INPUTS = 8,
    /* Integer inputs */
    VR_MODE = 11,                 /* + axis: 0 = velocity (jog), 1 = position (trapezoid) */
    /* Real outputs (contiguous) */
    VR_X_TRUE = 101,              /* + axis: true position incl. thermal growth */
    VR_X_ENC = 105,               /* + axis: encoder position (count * count size) */
    VR_VELOCITY = 109,            /* + axis: load velocity */
    VR_FOLLOWING_ERROR = 113,     /* + axis: set-point minus encoder position */
    VR_CURRENT = 117,             /* + axis: motor current, A */
    N_REAL_OUTPUTS = 20,
    /* Integer output */
    VR_TICKS = 121,               /* PID ticks executed since initialization */
    /* Boolean outputs */
    VR_SATURATED = 131,           /* + axis: amplifier current or voltage limit active */
    /* Global parameters */
    VR_GLOBAL_PARAMS = 201,       /* + GlobalParamField (Real) */
    VR_SUBSTEPS = 221,            /* Integer: plant sub-steps per PID tick */
    /* Per-axis Real parameters: VR_AXIS_PARAMS + field * N_AXES + axis */
    VR_AXIS_PARAMS = 301
} ValueReference;

#define VR_AXIS_PARAM(field, axis) ((unsigned)VR_AXIS_PARAMS + (unsigned)(field) * N_AXES + (unsigned)(axis))
#define VR_AXIS_PARAMS_END (VR_AXIS_PARAMS + N_AXIS_PARAMS * N_AXES)

#endif /* STAGESERVO_CONFIG_H */
