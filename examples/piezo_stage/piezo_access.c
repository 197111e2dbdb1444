/* PiezoXY variable access by value reference (see piezo_access.h). */
#include <math.h>
#include <stdio.h>

#include "piezo_access.h"

void fmu_defaults(FmuModel *m)
{
    piezo_default_params(&m->par);
}

int fmu_validate(const FmuModel *m, char *msg, size_t n)
{
    return piezo_validate(&m->par, "", msg, n);
}

void fmu_init(FmuModel *m)
{
    piezo_init(m);
}

void fmu_advance(FmuModel *m, double h)
{
    piezo_advance(m, h);
}

const char *pz_variable_name(unsigned vr)
{
    switch (vr) {
    case VR_TIME: return "time";
    case VR_SETPOINT_X: return "setpoint_x";
    case VR_SETPOINT_Y: return "setpoint_y";
    case VR_POSITION_X: return "position_x";
    case VR_POSITION_Y: return "position_y";
    case VR_ENCODER_X: return "encoder_x";
    case VR_ENCODER_Y: return "encoder_y";
    case VR_TICKS: return "ticks";
    case VR_AT_LIMIT_X: return "at_limit_x";
    case VR_AT_LIMIT_Y: return "at_limit_y";
    case VR_OMEGA_N_HZ: return "omega_n_hz";
    case VR_ZETA: return "zeta";
    case VR_SLEW_MM_S: return "slew_mm_s";
    case VR_TRAVEL_MM: return "travel_mm";
    case VR_ENCODER_RESOLUTION_NM: return "encoder_resolution_nm";
    case VR_OMEGA_N_RAD_S: return "omega_n_rad_s";
    default: return NULL;
    }
}

static FmuResult unknown(unsigned vr, const char *type, char *msg, size_t n)
{
    const char *name = pz_variable_name(vr);
    if (name)
        snprintf(msg, n, "value reference %u (%s) is not a %s variable", vr, name, type);
    else
        snprintf(msg, n, "unknown value reference %u", vr);
    return FMU_ERROR;
}

/* Address of a fixed or tunable Real parameter, or NULL. */
static double *param_slot(PiezoParams *p, unsigned vr)
{
    switch (vr) {
    case VR_OMEGA_N_HZ: return &p->omega_n_hz;
    case VR_ZETA: return &p->zeta;
    case VR_SLEW_MM_S: return &p->slew_mm_s;
    case VR_TRAVEL_MM: return &p->travel_mm;
    case VR_ENCODER_RESOLUTION_NM: return &p->encoder_resolution_nm;
    default: return NULL;
    }
}

FmuResult fmu_get_float(const PiezoModel *m, unsigned vr, double time, double *value, char *msg, size_t n)
{
    switch (vr) {
    case VR_TIME: *value = time; return FMU_OK;
    case VR_SETPOINT_X: case VR_SETPOINT_Y: *value = m->setpoint[vr - VR_SETPOINT_X]; return FMU_OK;
    case VR_POSITION_X: case VR_POSITION_Y: *value = piezo_position(m, (int)(vr - VR_POSITION_X)); return FMU_OK;
    case VR_ENCODER_X: case VR_ENCODER_Y: *value = piezo_encoder(m, (int)(vr - VR_ENCODER_X)); return FMU_OK;
    case VR_OMEGA_N_RAD_S: *value = piezo_omega_n_rad_s(&m->par); return FMU_OK;
    default: break;
    }
    double *slot = param_slot((PiezoParams *)&m->par, vr);
    if (!slot) return unknown(vr, "Real/Float64", msg, n);
    *value = *slot;
    return FMU_OK;
}

FmuResult fmu_set_float(PiezoModel *m, unsigned vr, double value, int configuring, char *msg, size_t n)
{
    if (vr == VR_SETPOINT_X || vr == VR_SETPOINT_Y) {
        if (!isfinite(value)) {
            snprintf(msg, n, "%s = %g is invalid: allowed a finite number (mm)", pz_variable_name(vr), value);
            return FMU_ERROR;
        }
        m->setpoint[vr - VR_SETPOINT_X] = value;
        return FMU_OK;
    }
    double *slot = param_slot(&m->par, vr);
    if (slot) {
        if (vr == VR_SLEW_MM_S) { /* tunable: also checked when set during the run */
            if (!(value > 0.0)) {
                snprintf(msg, n, "slew_mm_s = %g is invalid: allowed > 0 (mm/s; inf = no limit)", value);
                return FMU_ERROR;
            }
        } else if (!configuring) {
            snprintf(msg, n, "parameter %s is fixed: set it before initialization ends", pz_variable_name(vr));
            return FMU_ERROR;
        }
        *slot = value;
        return FMU_OK;
    }
    if (pz_variable_name(vr)) {
        snprintf(msg, n, "%s (value reference %u) cannot be set: it is an output, a calculated parameter or the time",
                 pz_variable_name(vr), vr);
        return FMU_ERROR;
    }
    return unknown(vr, "Real/Float64", msg, n);
}

FmuResult fmu_get_int(const PiezoModel *m, unsigned vr, int32_t *value, char *msg, size_t n)
{
    if (vr != VR_TICKS) return unknown(vr, "Integer/Int32", msg, n);
    *value = (int32_t)(m->ticks & 0x7fffffff);
    return FMU_OK;
}

FmuResult fmu_get_bool(const PiezoModel *m, unsigned vr, int *value, char *msg, size_t n)
{
    if (vr != VR_AT_LIMIT_X && vr != VR_AT_LIMIT_Y) return unknown(vr, "Boolean", msg, n);
    *value = piezo_at_limit(m, (int)(vr - VR_AT_LIMIT_X));
    return FMU_OK;
}
