/* StageServo: thin FMI 2.0 Co-Simulation wrapper around model.c.
 *
 * Holds the FMI state machine, maps value references (config.h) to model data,
 * and reports through the environment's logger.  No physics here.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "model.h"

typedef enum { PHASE_INSTANTIATED, PHASE_INIT, PHASE_STEP, PHASE_TERMINATED, PHASE_ERROR } Phase;

typedef struct {
    Model model;
    double time;          /* current communication point, s */
    double t_start;
    Phase phase;
    double out[N_REAL_OUTPUTS];
    int sat[N_AXES];
} Snapshot;

typedef struct {
    Snapshot st;
    const fmi2CallbackFunctions *cb;
    char *name;
    int logging_on;
} Instance;

/* ------------------------------------------------------------ logging */

static void log_msg(Instance *in, fmi2Status status, const char *category, const char *fmt, ...)
{
    if (!in || !in->cb || !in->cb->logger) return;
    if (status == fmi2OK && !in->logging_on) return;
    char buf[512];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    /* The message is a printf format for the environment: double any '%' so that the
       text arrives verbatim both through a formatting logger and through one (such as
       a ctypes callback) that cannot read variadic arguments. */
    char esc[2 * sizeof buf];
    size_t o = 0;
    for (const char *p = buf; *p && o + 2 < sizeof esc; p++) {
        if (*p == '%') esc[o++] = '%';
        esc[o++] = *p;
    }
    esc[o] = '\0';
    in->cb->logger(in->cb->componentEnvironment, in->name, status, category, esc);
}

static fmi2Status fail(Instance *in, const char *fn, const char *fmt, ...)
{
    char buf[448];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    log_msg(in, fmi2Error, "logStatusError", "%s: %s", fn, buf);
    return fmi2Error;
}

static int in_phase(Instance *in, const char *fn, unsigned mask)
{
    if (!in) return 0;
    if (mask & (1u << in->st.phase)) return 1;
    fail(in, fn, "not allowed in the current state (%d)", (int)in->st.phase);
    return 0;
}

#define M_INST (1u << PHASE_INSTANTIATED)
#define M_INIT (1u << PHASE_INIT)
#define M_STEP (1u << PHASE_STEP)
#define M_TERM (1u << PHASE_TERMINATED)
#define M_ERR (1u << PHASE_ERROR)
#define M_ANY (M_INST | M_INIT | M_STEP | M_TERM | M_ERR)

static void refresh_outputs(Instance *in)
{
    model_outputs(&in->st.model, in->st.out, in->st.sat);
}

static void set_defaults(Instance *in)
{
    memset(&in->st, 0, sizeof in->st);
    model_default_params(&in->st.model.par);
    in->st.phase = PHASE_INSTANTIATED;
}

/* ------------------------------------------------------------ life cycle */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn)
{
    (void)fmuResourceLocation;
    (void)visible;
    if (!functions || !functions->logger) return NULL;
    Instance tmp = { .cb = functions, .name = (char *)(instanceName ? instanceName : "StageServo") };
    if (fmuType != fmi2CoSimulation) {
        fail(&tmp, "fmi2Instantiate", "StageServo supports Co-Simulation only");
        return NULL;
    }
    if (!fmuGUID || strcmp(fmuGUID, MODEL_GUID) != 0) {
        fail(&tmp, "fmi2Instantiate", "GUID %s does not match %s", fmuGUID ? fmuGUID : "(null)", MODEL_GUID);
        return NULL;
    }
    Instance *in = (Instance *)calloc(1, sizeof *in);
    if (!in) return NULL;
    const char *nm = instanceName ? instanceName : "StageServo";
    in->name = (char *)malloc(strlen(nm) + 1);
    if (!in->name) { free(in); return NULL; }
    strcpy(in->name, nm);
    in->cb = functions;
    in->logging_on = loggingOn ? 1 : 0;
    set_defaults(in);
    log_msg(in, fmi2OK, "logEvents", "fmi2Instantiate: %s", nm);
    return in;
}

void fmi2FreeInstance(fmi2Component c)
{
    Instance *in = (Instance *)c;
    if (!in) return;
    free(in->name);
    free(in);
}

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories, const fmi2String categories[])
{
    Instance *in = (Instance *)c;
    if (!in) return fmi2Error;
    static const char *const known[] = { "logStatusError", "logStatusWarning", "logEvents" };
    for (size_t k = 0; k < nCategories; k++) {
        int ok = 0;
        for (size_t j = 0; j < sizeof known / sizeof known[0]; j++)
            if (categories[k] && strcmp(categories[k], known[j]) == 0) ok = 1;
        if (!ok) return fail(in, "fmi2SetDebugLogging", "unknown log category %s", categories[k] ? categories[k] : "(null)");
    }
    in->logging_on = loggingOn ? 1 : 0;
    return fmi2OK;
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    Instance *in = (Instance *)c;
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    if (!in_phase(in, "fmi2SetupExperiment", M_INST)) return fmi2Error;
    if (!isfinite(startTime)) return fail(in, "fmi2SetupExperiment", "startTime must be finite");
    in->st.t_start = startTime;
    in->st.time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    Instance *in = (Instance *)c;
    if (!in_phase(in, "fmi2EnterInitializationMode", M_INST)) return fmi2Error;
    in->st.phase = PHASE_INIT;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    Instance *in = (Instance *)c;
    if (!in_phase(in, "fmi2ExitInitializationMode", M_INIT)) return fmi2Error;
    char msg[256];
    if (model_validate(&in->st.model.par, msg, sizeof msg)) {
        in->st.phase = PHASE_ERROR;
        return fail(in, "fmi2ExitInitializationMode", "%s", msg);
    }
    model_init(&in->st.model);
    refresh_outputs(in);
    in->st.phase = PHASE_STEP;
    log_msg(in, fmi2OK, "logEvents", "initialized: PID at %g Hz, %d sub-steps",
            in->st.model.par.g[GP_PID_RATE_HZ], in->st.model.par.substeps);
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c)
{
    Instance *in = (Instance *)c;
    if (!in_phase(in, "fmi2Terminate", M_STEP | M_INIT)) return fmi2Error;
    in->st.phase = PHASE_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c)
{
    Instance *in = (Instance *)c;
    if (!in) return fmi2Error;
    set_defaults(in);
    log_msg(in, fmi2OK, "logEvents", "fmi2Reset");
    return fmi2OK;
}

/* ------------------------------------------------------------ variable access */

typedef enum { K_NONE, K_V_CMD, K_X_TARGET, K_OUT, K_GLOBAL, K_AXIS } RealKind;

static RealKind real_kind(fmi2ValueReference vr, int *idx, int *axis)
{
    if (vr >= VR_V_CMD && vr < VR_V_CMD + N_AXES) { *axis = (int)(vr - VR_V_CMD); return K_V_CMD; }
    if (vr >= VR_X_TARGET && vr < VR_X_TARGET + N_AXES) { *axis = (int)(vr - VR_X_TARGET); return K_X_TARGET; }
    if (vr >= VR_X_TRUE && vr < VR_X_TRUE + N_REAL_OUTPUTS) { *idx = (int)(vr - VR_X_TRUE); return K_OUT; }
    if (vr >= VR_GLOBAL_PARAMS && vr < VR_GLOBAL_PARAMS + N_GLOBAL_PARAMS) { *idx = (int)(vr - VR_GLOBAL_PARAMS); return K_GLOBAL; }
    if (vr >= VR_AXIS_PARAMS && vr < VR_AXIS_PARAMS_END) {
        const int k = (int)(vr - VR_AXIS_PARAMS);
        *idx = k / N_AXES;
        *axis = k % N_AXES;
        return model_axis_param_name(*axis, *idx) ? K_AXIS : K_NONE;
    }
    return K_NONE;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[])
{
    Instance *in = (Instance *)c;
    if (!in_phase(in, "fmi2GetReal", M_INST | M_INIT | M_STEP | M_TERM | M_ERR)) return fmi2Error;
    Model *m = &in->st.model;
    /* fast path: the contiguous output block in order */
    if (nvr == N_REAL_OUTPUTS && vr[0] == VR_X_TRUE && vr[nvr - 1] == VR_X_TRUE + N_REAL_OUTPUTS - 1) {
        memcpy(value, in->st.out, sizeof in->st.out);
        return fmi2OK;
    }
    for (size_t k = 0; k < nvr; k++) {
        int idx = 0, axis = 0;
        switch (real_kind(vr[k], &idx, &axis)) {
        case K_V_CMD: value[k] = m->v_cmd[axis]; break;
        case K_X_TARGET: value[k] = m->x_target[axis]; break;
        case K_OUT: value[k] = in->st.out[idx]; break;
        case K_GLOBAL: value[k] = m->par.g[idx]; break;
        case K_AXIS: value[k] = m->par.axis[axis].p[idx]; break;
        default: return fail(in, "fmi2GetReal", "unknown Real value reference %u", vr[k]);
        }
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[])
{
    Instance *in = (Instance *)c;
    if (!in_phase(in, "fmi2SetReal", M_INST | M_INIT | M_STEP)) return fmi2Error;
    Model *m = &in->st.model;
    const int params_ok = in->st.phase == PHASE_INSTANTIATED || in->st.phase == PHASE_INIT;
    for (size_t k = 0; k < nvr; k++) {
        int idx = 0, axis = 0;
        const RealKind kind = real_kind(vr[k], &idx, &axis);
        if (kind == K_V_CMD || kind == K_X_TARGET) {
            if (!isfinite(value[k]))
                return fail(in, "fmi2SetReal", "%s.%s = %g is invalid: allowed a finite number",
                            model_axis_names[axis], kind == K_V_CMD ? "v_cmd" : "x_target", value[k]);
            (kind == K_V_CMD ? m->v_cmd : m->x_target)[axis] = value[k];
        } else if (kind == K_GLOBAL || kind == K_AXIS) {
            const char *name = kind == K_GLOBAL ? model_global_param_name(idx) : model_axis_param_name(axis, idx);
            if (!params_ok)
                return fail(in, "fmi2SetReal", "parameter %s is fixed: set it before initialization ends", name);
            if (kind == K_GLOBAL) m->par.g[idx] = value[k];
            else m->par.axis[axis].p[idx] = value[k];
        } else if (kind == K_OUT) {
            return fail(in, "fmi2SetReal", "value reference %u is an output and cannot be set", vr[k]);
        } else {
            return fail(in, "fmi2SetReal", "unknown Real value reference %u", vr[k]);
        }
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[])
{
    Instance *in = (Instance *)c;
    if (!in_phase(in, "fmi2GetInteger", M_ANY)) return fmi2Error;
    for (size_t k = 0; k < nvr; k++) {
        if (vr[k] >= VR_MODE && vr[k] < VR_MODE + N_AXES) value[k] = in->st.model.mode[vr[k] - VR_MODE];
        else if (vr[k] == VR_TICKS) value[k] = (fmi2Integer)in->st.model.k_ctrl;
        else if (vr[k] == VR_SUBSTEPS) value[k] = in->st.model.par.substeps;
        else return fail(in, "fmi2GetInteger", "unknown Integer value reference %u", vr[k]);
    }
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[])
{
    Instance *in = (Instance *)c;
    if (!in_phase(in, "fmi2SetInteger", M_INST | M_INIT | M_STEP)) return fmi2Error;
    for (size_t k = 0; k < nvr; k++) {
        if (vr[k] >= VR_MODE && vr[k] < VR_MODE + N_AXES) {
            const int a = (int)(vr[k] - VR_MODE);
            if (value[k] != 0 && value[k] != 1)
                return fail(in, "fmi2SetInteger", "%s.mode = %d is invalid: allowed 0 (velocity) or 1 (position)",
                            model_axis_names[a], (int)value[k]);
            in->st.model.mode[a] = value[k];
        } else if (vr[k] == VR_SUBSTEPS) {
            if (in->st.phase == PHASE_STEP)
                return fail(in, "fmi2SetInteger", "parameter substeps is fixed: set it before initialization ends");
            in->st.model.par.substeps = value[k];
        } else if (vr[k] == VR_TICKS) {
            return fail(in, "fmi2SetInteger", "ticks is an output and cannot be set");
        } else {
            return fail(in, "fmi2SetInteger", "unknown Integer value reference %u", vr[k]);
        }
    }
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[])
{
    Instance *in = (Instance *)c;
    if (!in_phase(in, "fmi2GetBoolean", M_ANY)) return fmi2Error;
    for (size_t k = 0; k < nvr; k++) {
        if (vr[k] >= VR_SATURATED && vr[k] < VR_SATURATED + N_AXES) value[k] = in->st.sat[vr[k] - VR_SATURATED] ? fmi2True : fmi2False;
        else return fail(in, "fmi2GetBoolean", "unknown Boolean value reference %u", vr[k]);
    }
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[])
{
    Instance *in = (Instance *)c;
    (void)value;
    if (!in) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    return fail(in, "fmi2SetBoolean", "value reference %u cannot be set (the Boolean variables are outputs)", vr[0]);
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[])
{
    Instance *in = (Instance *)c;
    (void)value;
    if (!in) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    return fail(in, "fmi2GetString", "unknown String value reference %u (the model has no String variables)", vr[0]);
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[])
{
    Instance *in = (Instance *)c;
    (void)value;
    if (!in) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    return fail(in, "fmi2SetString", "unknown String value reference %u (the model has no String variables)", vr[0]);
}

/* ------------------------------------------------------------ FMU state */

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    Instance *in = (Instance *)c;
    if (!in || !FMUstate) return fmi2Error;
    Snapshot *snap = (Snapshot *)(*FMUstate ? *FMUstate : malloc(sizeof(Snapshot)));
    if (!snap) return fail(in, "fmi2GetFMUstate", "out of memory");
    *snap = in->st;
    *FMUstate = snap;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate)
{
    Instance *in = (Instance *)c;
    if (!in || !FMUstate) return fmi2Error;
    in->st = *(const Snapshot *)FMUstate;
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    (void)c;
    if (FMUstate && *FMUstate) { free(*FMUstate); *FMUstate = NULL; }
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size)
{
    (void)c; (void)FMUstate;
    *size = sizeof(Snapshot);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size)
{
    Instance *in = (Instance *)c;
    if (!FMUstate || size < sizeof(Snapshot)) return fail(in, "fmi2SerializeFMUstate", "buffer of %zu bytes is too small", size);
    memcpy(serializedState, FMUstate, sizeof(Snapshot));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size, fmi2FMUstate *FMUstate)
{
    Instance *in = (Instance *)c;
    if (size != sizeof(Snapshot)) return fail(in, "fmi2DeSerializeFMUstate", "%zu bytes is not a StageServo state", size);
    Snapshot *snap = (Snapshot *)(*FMUstate ? *FMUstate : malloc(sizeof(Snapshot)));
    if (!snap) return fail(in, "fmi2DeSerializeFMUstate", "out of memory");
    memcpy(snap, serializedState, sizeof(Snapshot));
    *FMUstate = snap;
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[])
{
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    return fail((Instance *)c, "fmi2GetDirectionalDerivative", "not provided (providesDirectionalDerivative is false)");
}

/* ------------------------------------------------------------ co-simulation */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[])
{
    (void)vr; (void)nvr; (void)order; (void)value;
    return fail((Instance *)c, "fmi2SetRealInputDerivatives", "not supported (canInterpolateInputs is false)");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[])
{
    (void)vr; (void)nvr; (void)order; (void)value;
    return fail((Instance *)c, "fmi2GetRealOutputDerivatives", "not supported (maxOutputDerivativeOrder is 0)");
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    Instance *in = (Instance *)c;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!in_phase(in, "fmi2DoStep", M_STEP)) return fmi2Error;
    const double tol = 1e-9 * (1.0 + fabs(in->st.time));
    if (fabs(currentCommunicationPoint - in->st.time) > tol)
        return fail(in, "fmi2DoStep", "currentCommunicationPoint = %.17g but the FMU is at t = %.17g",
                    currentCommunicationPoint, in->st.time);
    if (!(communicationStepSize >= 0.0) || !isfinite(communicationStepSize))
        return fail(in, "fmi2DoStep", "communicationStepSize = %g is invalid: allowed >= 0", communicationStepSize);
    const double t_end = currentCommunicationPoint + communicationStepSize;
    model_advance(&in->st.model, t_end - in->st.t_start);
    refresh_outputs(in);
    in->st.time = t_end;
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c)
{
    return fail((Instance *)c, "fmi2CancelStep", "not supported: fmi2DoStep never returns fmi2Pending");
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value)
{
    (void)c; (void)s; (void)value;
    return fmi2Discard;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value)
{
    Instance *in = (Instance *)c;
    if (!in) return fmi2Error;
    if (s == fmi2LastSuccessfulTime) { *value = in->st.time; return fmi2OK; }
    return fmi2Discard;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value)
{
    (void)c; (void)s; (void)value;
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value)
{
    Instance *in = (Instance *)c;
    if (!in) return fmi2Error;
    if (s == fmi2Terminated) { *value = fmi2False; return fmi2OK; }
    return fmi2Discard;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value)
{
    (void)c; (void)s; (void)value;
    return fmi2Discard;
}
