/* PiezoXY: identity, value references and counts shared by the physics, the
 * variable access layer and the FMI 2.0 / FMI 3.0 wrappers.
 *
 * The value references are those of modelDescription.xml (FMI 2.0) and
 * modelDescription3.xml (FMI 3.0); the project's tests check that the three agree.
 * Real inputs and Real outputs are contiguous, so that one set / one get per
 * communication step moves all of them.
 */
#ifndef PIEZO_CONFIG_H
#define PIEZO_CONFIG_H

/* The model identifier and the GUID (FMI 2) / instantiationToken (FMI 3) of both model descriptions. */
#define PZ_MODEL_IDENTIFIER "PiezoXY"
#define PZ_GUID "{91d2ee34-f6ab-5e9b-a194-970374f553f0}"

/* 0: any communication step.  A fixed-step build sets this to the model
 * description's DefaultExperiment stepSize (s) together with
 * canHandleVariableCommunicationStepSize="false"; fmiDoStep then rejects any other step. */
#define PZ_FIXED_COMM_STEP 0.0

enum { PZ_AXIS_X = 0, PZ_AXIS_Y = 1, PZ_N_AXES = 2 };

typedef enum {
    VR_TIME = 0,                    /* FMI 3 independent variable, s */
    /* Real inputs (contiguous), mm */
    VR_SETPOINT_X = 1,
    VR_SETPOINT_Y = 2,
    /* Real outputs (contiguous), mm */
    VR_POSITION_X = 11,
    VR_POSITION_Y = 12,
    VR_ENCODER_X = 13,
    VR_ENCODER_Y = 14,
    /* Integer output: internal steps executed since initialization */
    VR_TICKS = 21,
    /* Boolean outputs: set-point clamped to the travel or axis at its hard stop */
    VR_AT_LIMIT_X = 31,
    VR_AT_LIMIT_Y = 32,
    /* Real parameters */
    VR_OMEGA_N_HZ = 101,            /* Hz, fixed */
    VR_ZETA = 102,                  /* 1, fixed */
    VR_SLEW_MM_S = 103,             /* mm/s, tunable */
    VR_TRAVEL_MM = 104,             /* mm, fixed */
    VR_ENCODER_RESOLUTION_NM = 105, /* nm, fixed */
    /* Real calculated parameter */
    VR_OMEGA_N_RAD_S = 111          /* rad/s = 2 pi omega_n_hz */
} PiezoValueReference;

#define PZ_N_REAL_OUTPUTS 4

/* Internal integration step of the physics, s (10 kHz). */
#define PZ_INTERNAL_STEP 1e-4

#endif /* PIEZO_CONFIG_H */
