/* ManipulatorXYZ variable access by value reference: the fmu_api.h functions of
 * the FMI 2.0 and FMI 3.0 wrappers.  Values are in the units of
 * modelDescription.xml (mm, mm/s, Hz, nm, um, s). */
#include <math.h>
#include <stdio.h>

#include "fmu_api.h"

static const char *const PARAM_NAME[MX_N_PARAMS] = {
    "omega_n_hz", "zeta", "slew_mm_s", "travel_mm", "encoder_resolution_nm", "drift_um", "drift_tau_s"
};
static const char AXIS_LETTER[MX_N_AXES] = { 'x', 'y', 'z' };

void fmu_defaults(FmuModel *m)
{
    manipulator_default_params(m);
}

int fmu_validate(const FmuModel *m, char *msg, size_t n)
{
    return manipulator_validate(m, msg, n);
}

void fmu_init(FmuModel *m)
{
    manipulator_init(m);
}

void fmu_advance(FmuModel *m, double h)
{
    manipulator_advance(m, h);
}

/* The axis of a value reference in the block of three starting at base, or -1. */
static int axis_in(unsigned vr, unsigned base)
{
    return vr >= base && vr < base + MX_N_AXES ? (int)(vr - base) : -1;
}

/* Address of the parameter with value reference vr, or NULL; its kind in *kind. */
static double *param_slot(ManipulatorModel *m, unsigned vr, int *kind)
{
    if (vr < MX_VR_PARAMS) return NULL;
    const unsigned p = (vr - MX_VR_PARAMS) / 10, a = (vr - MX_VR_PARAMS) % 10;
    if (p >= MX_N_PARAMS || a >= MX_N_AXES) return NULL;
    *kind = (int)p;
    PiezoParams *par = &m->ax[a].par;
    switch ((MxParam)p) {
    case MX_OMEGA_N_HZ: return &par->omega_n_hz;
    case MX_ZETA: return &par->zeta;
    case MX_SLEW_MM_S: return &par->slew_mm_s;
    case MX_TRAVEL_MM: return &par->travel_mm;
    case MX_ENCODER_RESOLUTION_NM: return &par->encoder_resolution_nm;
    case MX_DRIFT_UM: return &m->drift_um[a];
    case MX_DRIFT_TAU_S: return &m->drift_tau_s[a];
    default: return NULL;
    }
}

static FmuResult not_float(unsigned vr, char *msg, size_t n)
{
    snprintf(msg, n, "value reference %u is not a Real/Float64 variable of " MX_MODEL_IDENTIFIER, vr);
    return FMU_ERROR;
}

FmuResult fmu_get_float(const FmuModel *m, unsigned vr, double time, double *value, char *msg, size_t n)
{
    int a, kind;
    if (vr == MX_VR_TIME) { *value = time; return FMU_OK; }
    if ((a = axis_in(vr, MX_VR_SETPOINT)) >= 0) { *value = m->ax[a].setpoint[0]; return FMU_OK; }
    if ((a = axis_in(vr, MX_VR_POSITION)) >= 0) { *value = manipulator_position(m, a); return FMU_OK; }
    if ((a = axis_in(vr, MX_VR_ENCODER)) >= 0) { *value = manipulator_encoder(m, a); return FMU_OK; }
    if ((a = axis_in(vr, MX_VR_DRIFT)) >= 0) { *value = manipulator_drift(m, a); return FMU_OK; }
    const double *slot = param_slot((ManipulatorModel *)m, vr, &kind);
    if (!slot) return not_float(vr, msg, n);
    *value = *slot;
    return FMU_OK;
}

FmuResult fmu_set_float(FmuModel *m, unsigned vr, double value, int configuring, char *msg, size_t n)
{
    int a, kind;
    if ((a = axis_in(vr, MX_VR_SETPOINT)) >= 0) {
        if (!isfinite(value)) {
            snprintf(msg, n, "setpoint_%c = %g is invalid: allowed a finite number (mm)", AXIS_LETTER[a], value);
            return FMU_ERROR;
        }
        m->ax[a].setpoint[0] = value;
        return FMU_OK;
    }
    double *slot = param_slot(m, vr, &kind);
    if (!slot) {
        if (vr == MX_VR_TIME || axis_in(vr, MX_VR_POSITION) >= 0 || axis_in(vr, MX_VR_ENCODER) >= 0
            || axis_in(vr, MX_VR_DRIFT) >= 0) {
            snprintf(msg, n, "value reference %u cannot be set: it is an output or the time", vr);
            return FMU_ERROR;
        }
        return not_float(vr, msg, n);
    }
    const char axis = AXIS_LETTER[(vr - MX_VR_PARAMS) % 10];
    if (kind == MX_SLEW_MM_S) { /* tunable: also checked when set during the run */
        if (!(value > 0.0)) {
            snprintf(msg, n, "slew_mm_s_%c = %g is invalid: allowed > 0 (mm/s; inf = no limit)", axis, value);
            return FMU_ERROR;
        }
    } else if (!configuring) {
        snprintf(msg, n, "parameter %s_%c is fixed: set it before initialization ends", PARAM_NAME[kind], axis);
        return FMU_ERROR;
    }
    *slot = value;
    return FMU_OK;
}

FmuResult fmu_get_int(const FmuModel *m, unsigned vr, int32_t *value, char *msg, size_t n)
{
    if (vr != MX_VR_TICKS) {
        snprintf(msg, n, "value reference %u is not an Integer/Int32 variable of " MX_MODEL_IDENTIFIER, vr);
        return FMU_ERROR;
    }
    *value = (int32_t)(m->ax[0].ticks & 0x7fffffff);
    return FMU_OK;
}

FmuResult fmu_get_bool(const FmuModel *m, unsigned vr, int *value, char *msg, size_t n)
{
    const int a = axis_in(vr, MX_VR_AT_LIMIT);
    if (a < 0) {
        snprintf(msg, n, "value reference %u is not a Boolean variable of " MX_MODEL_IDENTIFIER, vr);
        return FMU_ERROR;
    }
    *value = manipulator_at_limit(m, a);
    return FMU_OK;
}
