/* FMI 2.0 Co-Simulation wrapper around a model of the API in fmu_api.h.
 *
 * Only the FMI state machine, argument checks and logging live here; the model
 * (its physics and its variable access by value reference) is the folder's own:
 * fmu_model.h names its type and identity.  PiezoXY (examples/piezo_stage) and
 * ManipulatorXYZ (examples/manipulator_xyz) are both built with this file.  A
 * fixed-step model (FMU_FIXED_COMM_STEP > 0) rejects any other step size, as an
 * FMU with canHandleVariableCommunicationStepSize="false" may.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "fmu_api.h"

typedef enum { ST_INSTANTIATED, ST_INIT, ST_STEP, ST_TERMINATED, ST_ERROR } State;

/* Everything an FMU state snapshot must hold. */
typedef struct {
    FmuModel model;
    double time;      /* current communication point, s */
    State state;
} Snapshot;

typedef struct {
    Snapshot s;
    fmi2CallbackLogger logger;
    fmi2ComponentEnvironment env;
    char *name;
    int logging_on;
} Component;

/* ------------------------------------------------------------------ logging */

/* Send a message to the environment; '%' is doubled because the logger treats the
   message as a printf format.  fmi2OK messages only when logging is on. */
static void emit(Component *c, fmi2Status status, const char *category, const char *fmt, ...)
{
    if (!c || !c->logger || (status == fmi2OK && !c->logging_on)) return;
    char raw[400], esc[800];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(raw, sizeof raw, fmt, ap);
    va_end(ap);
    size_t o = 0;
    for (const char *p = raw; *p && o + 2 < sizeof esc; p++) {
        if (*p == '%') esc[o++] = '%';
        esc[o++] = *p;
    }
    esc[o] = '\0';
    c->logger(c->env, c->name, status, category, esc);
}

static fmi2Status error(Component *c, const char *fn, const char *what)
{
    emit(c, fmi2Error, "logStatusError", "%s: %s", fn, what);
    return fmi2Error;
}

/* Is the call allowed in the current state?  mask: bit per State. */
static int allowed(Component *c, const char *fn, unsigned mask)
{
    if (!c) return 0;
    if (mask & (1u << c->s.state)) return 1;
    static const char *const names[] = { "instantiated", "initialization mode", "step mode", "terminated", "error" };
    char msg[96];
    snprintf(msg, sizeof msg, "not allowed in state '%s'", names[c->s.state]);
    error(c, fn, msg);
    return 0;
}

#define S_INST (1u << ST_INSTANTIATED)
#define S_INIT (1u << ST_INIT)
#define S_STEP (1u << ST_STEP)
#define S_TERM (1u << ST_TERMINATED)
#define S_ERR (1u << ST_ERROR)
#define S_ANY (S_INST | S_INIT | S_STEP | S_TERM | S_ERR)

static void reset_to_defaults(Component *c)
{
    memset(&c->s, 0, sizeof c->s);
    fmu_defaults(&c->s.model);
    c->s.state = ST_INSTANTIATED;
}

/* In initialization mode the outputs are those of the initial state. */
static fmi2Status refresh_initial_state(Component *c, const char *fn)
{
    if (c->s.state != ST_INIT) return fmi2OK;
    char msg[256];
    if (fmu_validate(&c->s.model, msg, sizeof msg)) return error(c, fn, msg);
    fmu_init(&c->s.model);
    return fmi2OK;
}

/* ------------------------------------------------------------------ life cycle */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn)
{
    (void)fmuResourceLocation;
    (void)visible;
    if (!functions || !functions->logger) return NULL;
    const char *nm = instanceName ? instanceName : FMU_MODEL_IDENTIFIER;
    Component tmp = { .logger = functions->logger, .env = functions->componentEnvironment, .name = (char *)nm };
    if (fmuType != fmi2CoSimulation) {
        error(&tmp, "fmi2Instantiate", FMU_MODEL_IDENTIFIER " implements Co-Simulation only");
        return NULL;
    }
    if (!fmuGUID || strcmp(fmuGUID, FMU_GUID) != 0) {
        error(&tmp, "fmi2Instantiate", "GUID does not match " FMU_GUID);
        return NULL;
    }
    Component *c = (Component *)calloc(1, sizeof *c);
    if (!c) return NULL;
    c->name = (char *)malloc(strlen(nm) + 1);
    if (!c->name) { free(c); return NULL; }
    strcpy(c->name, nm);
    c->logger = functions->logger;
    c->env = functions->componentEnvironment;
    c->logging_on = loggingOn ? 1 : 0;
    reset_to_defaults(c);
    return c;
}

void fmi2FreeInstance(fmi2Component comp)
{
    Component *c = (Component *)comp;
    if (!c) return;
    free(c->name);
    free(c);
}

fmi2Status fmi2SetDebugLogging(fmi2Component comp, fmi2Boolean loggingOn, size_t nCategories, const fmi2String categories[])
{
    Component *c = (Component *)comp;
    if (!c) return fmi2Error;
    (void)nCategories;
    (void)categories;
    c->logging_on = loggingOn ? 1 : 0;
    return fmi2OK;
}

fmi2Status fmi2SetupExperiment(fmi2Component comp, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    Component *c = (Component *)comp;
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    if (!allowed(c, "fmi2SetupExperiment", S_INST)) return fmi2Error;
    if (!isfinite(startTime)) return error(c, "fmi2SetupExperiment", "startTime must be finite");
    c->s.time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component comp)
{
    Component *c = (Component *)comp;
    if (!allowed(c, "fmi2EnterInitializationMode", S_INST)) return fmi2Error;
    c->s.state = ST_INIT;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component comp)
{
    Component *c = (Component *)comp;
    if (!allowed(c, "fmi2ExitInitializationMode", S_INIT)) return fmi2Error;
    if (refresh_initial_state(c, "fmi2ExitInitializationMode") != fmi2OK) {
        c->s.state = ST_ERROR;
        return fmi2Error;
    }
    c->s.state = ST_STEP;
    emit(c, fmi2OK, "logEvents", "initialized at t = %g s", c->s.time);
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component comp)
{
    Component *c = (Component *)comp;
    if (!allowed(c, "fmi2Terminate", S_INIT | S_STEP)) return fmi2Error;
    c->s.state = ST_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component comp)
{
    Component *c = (Component *)comp;
    if (!c) return fmi2Error;
    reset_to_defaults(c);
    return fmi2OK;
}

/* ------------------------------------------------------------------ variables */

fmi2Status fmi2GetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[])
{
    Component *c = (Component *)comp;
    if (!allowed(c, "fmi2GetReal", S_ANY)) return fmi2Error;
    if (refresh_initial_state(c, "fmi2GetReal") != fmi2OK) return fmi2Error;
    char msg[256];
    for (size_t k = 0; k < nvr; k++)
        if (fmu_get_float(&c->s.model, vr[k], c->s.time, &value[k], msg, sizeof msg) != FMU_OK)
            return error(c, "fmi2GetReal", msg);
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[])
{
    Component *c = (Component *)comp;
    if (!allowed(c, "fmi2SetReal", S_INST | S_INIT | S_STEP)) return fmi2Error;
    const int configuring = c->s.state != ST_STEP;
    char msg[256];
    for (size_t k = 0; k < nvr; k++)
        if (fmu_set_float(&c->s.model, vr[k], value[k], configuring, msg, sizeof msg) != FMU_OK)
            return error(c, "fmi2SetReal", msg);
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[])
{
    Component *c = (Component *)comp;
    if (!allowed(c, "fmi2GetInteger", S_ANY)) return fmi2Error;
    char msg[256];
    for (size_t k = 0; k < nvr; k++) {
        int32_t v = 0;
        if (fmu_get_int(&c->s.model, vr[k], &v, msg, sizeof msg) != FMU_OK) return error(c, "fmi2GetInteger", msg);
        value[k] = (fmi2Integer)v;
    }
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[])
{
    Component *c = (Component *)comp;
    if (!allowed(c, "fmi2GetBoolean", S_ANY)) return fmi2Error;
    char msg[256];
    for (size_t k = 0; k < nvr; k++) {
        int v = 0;
        if (fmu_get_bool(&c->s.model, vr[k], &v, msg, sizeof msg) != FMU_OK) return error(c, "fmi2GetBoolean", msg);
        value[k] = v ? fmi2True : fmi2False;
    }
    return fmi2OK;
}

fmi2Status fmi2GetString(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, fmi2String value[])
{
    (void)vr; (void)value;
    return nvr == 0 ? fmi2OK : error((Component *)comp, "fmi2GetString", "the model has no String variables");
}

static fmi2Status read_only(fmi2Component comp, const char *fn, size_t nvr)
{
    return nvr == 0 ? fmi2OK : error((Component *)comp, fn, "the model has no settable variables of this type");
}

fmi2Status fmi2SetInteger(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[])
{
    (void)vr; (void)value;
    return read_only(comp, "fmi2SetInteger", nvr);
}

fmi2Status fmi2SetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[])
{
    (void)vr; (void)value;
    return read_only(comp, "fmi2SetBoolean", nvr);
}

fmi2Status fmi2SetString(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[])
{
    (void)vr; (void)value;
    return read_only(comp, "fmi2SetString", nvr);
}

/* ------------------------------------------------------------------ FMU state */

fmi2Status fmi2GetFMUstate(fmi2Component comp, fmi2FMUstate *state)
{
    Component *c = (Component *)comp;
    if (!c || !state) return fmi2Error;
    Snapshot *snap = *state ? (Snapshot *)*state : (Snapshot *)malloc(sizeof(Snapshot));
    if (!snap) return error(c, "fmi2GetFMUstate", "out of memory");
    *snap = c->s;
    *state = snap;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component comp, fmi2FMUstate state)
{
    Component *c = (Component *)comp;
    if (!c || !state) return fmi2Error;
    c->s = *(const Snapshot *)state;
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component comp, fmi2FMUstate *state)
{
    (void)comp;
    if (state && *state) { free(*state); *state = NULL; }
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component comp, fmi2FMUstate state, size_t *size)
{
    (void)comp; (void)state;
    *size = sizeof(Snapshot);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component comp, fmi2FMUstate state, fmi2Byte bytes[], size_t size)
{
    if (!state || size < sizeof(Snapshot)) return error((Component *)comp, "fmi2SerializeFMUstate", "buffer too small");
    memcpy(bytes, state, sizeof(Snapshot));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component comp, const fmi2Byte bytes[], size_t size, fmi2FMUstate *state)
{
    if (size != sizeof(Snapshot)) return error((Component *)comp, "fmi2DeSerializeFMUstate", "not a " FMU_MODEL_IDENTIFIER " state");
    Snapshot *snap = *state ? (Snapshot *)*state : (Snapshot *)malloc(sizeof(Snapshot));
    if (!snap) return error((Component *)comp, "fmi2DeSerializeFMUstate", "out of memory");
    memcpy(snap, bytes, sizeof(Snapshot));
    *state = snap;
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component comp, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[])
{
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    return error((Component *)comp, "fmi2GetDirectionalDerivative", "not provided");
}

/* ------------------------------------------------------------------ co-simulation */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[])
{
    (void)vr; (void)nvr; (void)order; (void)value;
    return error((Component *)comp, "fmi2SetRealInputDerivatives", "not supported (canInterpolateInputs is false)");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[])
{
    (void)vr; (void)nvr; (void)order; (void)value;
    return error((Component *)comp, "fmi2GetRealOutputDerivatives", "not supported (maxOutputDerivativeOrder is 0)");
}

fmi2Status fmi2DoStep(fmi2Component comp, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    Component *c = (Component *)comp;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!allowed(c, "fmi2DoStep", S_STEP)) return fmi2Error;
    char msg[200];
    const double t = c->s.time;
    if (fabs(currentCommunicationPoint - t) > 1e-9 * (1.0 + fabs(t))) {
        snprintf(msg, sizeof msg, "currentCommunicationPoint = %.17g but the FMU is at t = %.17g", currentCommunicationPoint, t);
        return error(c, "fmi2DoStep", msg);
    }
    if (!(communicationStepSize >= 0.0) || !isfinite(communicationStepSize)) {
        snprintf(msg, sizeof msg, "communicationStepSize = %g is invalid: allowed a finite number >= 0", communicationStepSize);
        return error(c, "fmi2DoStep", msg);
    }
    if (FMU_FIXED_COMM_STEP > 0.0 && fabs(communicationStepSize - FMU_FIXED_COMM_STEP) > 1e-12 * FMU_FIXED_COMM_STEP) {
        snprintf(msg, sizeof msg, "communicationStepSize = %.17g is invalid: this FMU steps only by %.17g s "
                 "(canHandleVariableCommunicationStepSize is false)", communicationStepSize, (double)FMU_FIXED_COMM_STEP);
        return error(c, "fmi2DoStep", msg);
    }
    fmu_advance(&c->s.model, communicationStepSize);
    c->s.time = currentCommunicationPoint + communicationStepSize;
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component comp)
{
    return error((Component *)comp, "fmi2CancelStep", "not supported: fmi2DoStep never returns fmi2Pending");
}

fmi2Status fmi2GetStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Status *value)
{
    (void)comp; (void)s; (void)value;
    return fmi2Discard;
}

fmi2Status fmi2GetRealStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Real *value)
{
    Component *c = (Component *)comp;
    if (!c) return fmi2Error;
    if (s == fmi2LastSuccessfulTime) { *value = c->s.time; return fmi2OK; }
    return fmi2Discard;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Integer *value)
{
    (void)comp; (void)s; (void)value;
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Boolean *value)
{
    Component *c = (Component *)comp;
    if (!c) return fmi2Error;
    if (s == fmi2Terminated) { *value = fmi2False; return fmi2OK; }
    return fmi2Discard;
}

fmi2Status fmi2GetStringStatus(fmi2Component comp, const fmi2StatusKind s, fmi2String *value)
{
    (void)comp; (void)s; (void)value;
    return fmi2Discard;
}
