/* FMI 3.0 Co-Simulation wrapper around a model of the API in fmu_api.h.
 *
 * Same model API as the FMI 2.0 wrapper (fmi2_cosim.c); FMI 3 differences:
 * Float64/Int32/Boolean accessors with an nValues argument, the start time
 * comes with fmi3EnterInitializationMode, fmi3DoStep reports
 * eventHandlingNeeded / terminateSimulation / earlyReturn / lastSuccessfulTime,
 * the log callback takes a plain (non-format) message, and every function of
 * fmi3Functions.h must be exported (the ones a model without event mode does
 * not support return fmi3Error).
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"
#include "fmu_api.h"

typedef enum { ST_INSTANTIATED, ST_INIT, ST_STEP, ST_TERMINATED, ST_ERROR } State;

typedef struct {
    FmuModel model;
    double time;      /* current communication point, s */
    State state;
} Snapshot;

typedef struct {
    Snapshot s;
    fmi3LogMessageCallback log;
    fmi3InstanceEnvironment env;
    int logging_on;
} Instance;

/* ------------------------------------------------------------------ logging */

static void emit(Instance *in, fmi3Status status, const char *category, const char *fmt, ...)
{
    if (!in || !in->log || (status == fmi3OK && !in->logging_on)) return;
    char buf[400];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    in->log(in->env, status, category, buf);
}

static fmi3Status error(fmi3Instance instance, const char *fn, const char *what)
{
    emit((Instance *)instance, fmi3Error, "logStatusError", "%s: %s", fn, what);
    return fmi3Error;
}

static int allowed(Instance *in, const char *fn, unsigned mask)
{
    if (!in) return 0;
    if (mask & (1u << in->s.state)) return 1;
    static const char *const names[] = { "instantiated", "initialization mode", "step mode", "terminated", "error" };
    char msg[96];
    snprintf(msg, sizeof msg, "not allowed in state '%s'", names[in->s.state]);
    error(in, fn, msg);
    return 0;
}

#define S_INST (1u << ST_INSTANTIATED)
#define S_INIT (1u << ST_INIT)
#define S_STEP (1u << ST_STEP)
#define S_TERM (1u << ST_TERMINATED)
#define S_ERR (1u << ST_ERROR)
#define S_ANY (S_INST | S_INIT | S_STEP | S_TERM | S_ERR)

static void reset_to_defaults(Instance *in)
{
    memset(&in->s, 0, sizeof in->s);
    fmu_defaults(&in->s.model);
    in->s.state = ST_INSTANTIATED;
}

static fmi3Status refresh_initial_state(Instance *in, const char *fn)
{
    if (in->s.state != ST_INIT) return fmi3OK;
    char msg[256];
    if (fmu_validate(&in->s.model, msg, sizeof msg)) return error(in, fn, msg);
    fmu_init(&in->s.model);
    return fmi3OK;
}

static int scalar_args(Instance *in, const char *fn, size_t nvr, size_t nValues)
{
    if (nvr == nValues) return 1;
    char msg[128];
    snprintf(msg, sizeof msg, "nValues = %zu but %zu value references (all variables are scalars)", nValues, nvr);
    error(in, fn, msg);
    return 0;
}

/* ------------------------------------------------------------------ life cycle */

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories, const fmi3String categories[])
{
    Instance *in = (Instance *)instance;
    (void)nCategories; (void)categories;
    if (!in) return fmi3Error;
    in->logging_on = loggingOn ? 1 : 0;
    return fmi3OK;
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath,
                                         fmi3Boolean visible, fmi3Boolean loggingOn, fmi3Boolean eventModeUsed,
                                         fmi3Boolean earlyReturnAllowed, const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables, fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage, fmi3IntermediateUpdateCallback intermediateUpdate)
{
    (void)instanceName; (void)resourcePath; (void)visible; (void)eventModeUsed; (void)earlyReturnAllowed;
    (void)requiredIntermediateVariables; (void)nRequiredIntermediateVariables; (void)intermediateUpdate;
    Instance tmp = { .log = logMessage, .env = instanceEnvironment };
    if (!instantiationToken || strcmp(instantiationToken, FMU_GUID) != 0) {
        error(&tmp, "fmi3InstantiateCoSimulation", "instantiationToken does not match " FMU_GUID);
        return NULL;
    }
    Instance *in = (Instance *)calloc(1, sizeof *in);
    if (!in) return NULL;
    in->log = logMessage;
    in->env = instanceEnvironment;
    in->logging_on = loggingOn ? 1 : 0;
    reset_to_defaults(in);
    return in;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath,
                                          fmi3Boolean visible, fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage)
{
    (void)instanceName; (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn;
    Instance tmp = { .log = logMessage, .env = instanceEnvironment };
    error(&tmp, "fmi3InstantiateModelExchange", FMU_MODEL_IDENTIFIER " implements Co-Simulation only");
    return NULL;
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath,
                                               fmi3Boolean visible, fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage, fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption, fmi3UnlockPreemptionCallback unlockPreemption)
{
    (void)instanceName; (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn;
    (void)clockUpdate; (void)lockPreemption; (void)unlockPreemption;
    Instance tmp = { .log = logMessage, .env = instanceEnvironment };
    error(&tmp, "fmi3InstantiateScheduledExecution", FMU_MODEL_IDENTIFIER " implements Co-Simulation only");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance)
{
    free(instance);
}

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined, fmi3Float64 tolerance,
                                       fmi3Float64 startTime, fmi3Boolean stopTimeDefined, fmi3Float64 stopTime)
{
    Instance *in = (Instance *)instance;
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    if (!allowed(in, "fmi3EnterInitializationMode", S_INST)) return fmi3Error;
    if (!isfinite(startTime)) return error(in, "fmi3EnterInitializationMode", "startTime must be finite");
    in->s.time = startTime;
    in->s.state = ST_INIT;
    return fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance)
{
    Instance *in = (Instance *)instance;
    if (!allowed(in, "fmi3ExitInitializationMode", S_INIT)) return fmi3Error;
    if (refresh_initial_state(in, "fmi3ExitInitializationMode") != fmi3OK) {
        in->s.state = ST_ERROR;
        return fmi3Error;
    }
    in->s.state = ST_STEP; /* no event mode: straight to step mode */
    return fmi3OK;
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance)
{
    return error(instance, "fmi3EnterEventMode", "not supported (hasEventMode is false)");
}

fmi3Status fmi3Terminate(fmi3Instance instance)
{
    Instance *in = (Instance *)instance;
    if (!allowed(in, "fmi3Terminate", S_INIT | S_STEP)) return fmi3Error;
    in->s.state = ST_TERMINATED;
    return fmi3OK;
}

fmi3Status fmi3Reset(fmi3Instance instance)
{
    Instance *in = (Instance *)instance;
    if (!in) return fmi3Error;
    reset_to_defaults(in);
    return fmi3OK;
}

/* ------------------------------------------------------------------ variables */

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          fmi3Float64 values[], size_t nValues)
{
    Instance *in = (Instance *)instance;
    if (!allowed(in, "fmi3GetFloat64", S_ANY) || !scalar_args(in, "fmi3GetFloat64", nValueReferences, nValues))
        return fmi3Error;
    if (refresh_initial_state(in, "fmi3GetFloat64") != fmi3OK) return fmi3Error;
    char msg[256];
    for (size_t k = 0; k < nValueReferences; k++)
        if (fmu_get_float(&in->s.model, valueReferences[k], in->s.time, &values[k], msg, sizeof msg) != FMU_OK)
            return error(in, "fmi3GetFloat64", msg);
    return fmi3OK;
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          const fmi3Float64 values[], size_t nValues)
{
    Instance *in = (Instance *)instance;
    if (!allowed(in, "fmi3SetFloat64", S_INST | S_INIT | S_STEP) || !scalar_args(in, "fmi3SetFloat64", nValueReferences, nValues))
        return fmi3Error;
    const int configuring = in->s.state != ST_STEP;
    char msg[256];
    for (size_t k = 0; k < nValueReferences; k++)
        if (fmu_set_float(&in->s.model, valueReferences[k], values[k], configuring, msg, sizeof msg) != FMU_OK)
            return error(in, "fmi3SetFloat64", msg);
    return fmi3OK;
}

fmi3Status fmi3GetInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        fmi3Int32 values[], size_t nValues)
{
    Instance *in = (Instance *)instance;
    if (!allowed(in, "fmi3GetInt32", S_ANY) || !scalar_args(in, "fmi3GetInt32", nValueReferences, nValues)) return fmi3Error;
    char msg[256];
    for (size_t k = 0; k < nValueReferences; k++)
        if (fmu_get_int(&in->s.model, valueReferences[k], &values[k], msg, sizeof msg) != FMU_OK)
            return error(in, "fmi3GetInt32", msg);
    return fmi3OK;
}

fmi3Status fmi3GetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          fmi3Boolean values[], size_t nValues)
{
    Instance *in = (Instance *)instance;
    if (!allowed(in, "fmi3GetBoolean", S_ANY) || !scalar_args(in, "fmi3GetBoolean", nValueReferences, nValues)) return fmi3Error;
    char msg[256];
    for (size_t k = 0; k < nValueReferences; k++) {
        int v = 0;
        if (fmu_get_bool(&in->s.model, valueReferences[k], &v, msg, sizeof msg) != FMU_OK) return error(in, "fmi3GetBoolean", msg);
        values[k] = v ? true : false;
    }
    return fmi3OK;
}

/* Accessors for types the model has no variables of: fine for zero value references. */
#define NO_VARIABLES_GET(fn, T)                                                                        \
    fmi3Status fn(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, T values[], size_t nValues) \
    {                                                                                                  \
        (void)vr; (void)values; (void)nValues;                                                         \
        return nvr == 0 ? fmi3OK : error(instance, #fn, "the model has no variables of this type");    \
    }
#define NO_VARIABLES_SET(fn, T)                                                                        \
    fmi3Status fn(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, const T values[], size_t nValues) \
    {                                                                                                  \
        (void)vr; (void)values; (void)nValues;                                                         \
        return nvr == 0 ? fmi3OK : error(instance, #fn, "the model has no settable variables of this type"); \
    }

NO_VARIABLES_GET(fmi3GetFloat32, fmi3Float32)
NO_VARIABLES_GET(fmi3GetInt8, fmi3Int8)
NO_VARIABLES_GET(fmi3GetUInt8, fmi3UInt8)
NO_VARIABLES_GET(fmi3GetInt16, fmi3Int16)
NO_VARIABLES_GET(fmi3GetUInt16, fmi3UInt16)
NO_VARIABLES_GET(fmi3GetUInt32, fmi3UInt32)
NO_VARIABLES_GET(fmi3GetInt64, fmi3Int64)
NO_VARIABLES_GET(fmi3GetUInt64, fmi3UInt64)
NO_VARIABLES_GET(fmi3GetString, fmi3String)
NO_VARIABLES_SET(fmi3SetFloat32, fmi3Float32)
NO_VARIABLES_SET(fmi3SetInt8, fmi3Int8)
NO_VARIABLES_SET(fmi3SetUInt8, fmi3UInt8)
NO_VARIABLES_SET(fmi3SetInt16, fmi3Int16)
NO_VARIABLES_SET(fmi3SetUInt16, fmi3UInt16)
NO_VARIABLES_SET(fmi3SetInt32, fmi3Int32)
NO_VARIABLES_SET(fmi3SetUInt32, fmi3UInt32)
NO_VARIABLES_SET(fmi3SetInt64, fmi3Int64)
NO_VARIABLES_SET(fmi3SetUInt64, fmi3UInt64)
NO_VARIABLES_SET(fmi3SetBoolean, fmi3Boolean)
NO_VARIABLES_SET(fmi3SetString, fmi3String)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, size_t valueSizes[],
                         fmi3Binary values[], size_t nValues)
{
    (void)vr; (void)valueSizes; (void)values; (void)nValues;
    return nvr == 0 ? fmi3OK : error(instance, "fmi3GetBinary", "the model has no Binary variables");
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, const size_t valueSizes[],
                         const fmi3Binary values[], size_t nValues)
{
    (void)vr; (void)valueSizes; (void)values; (void)nValues;
    return nvr == 0 ? fmi3OK : error(instance, "fmi3SetBinary", "the model has no Binary variables");
}

fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, fmi3Clock values[])
{
    (void)vr; (void)values;
    return nvr == 0 ? fmi3OK : error(instance, "fmi3GetClock", "the model has no clocks");
}

fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, const fmi3Clock values[])
{
    (void)vr; (void)values;
    return nvr == 0 ? fmi3OK : error(instance, "fmi3SetClock", "the model has no clocks");
}

/* ------------------------------------------------------------------ FMU state */

fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *state)
{
    Instance *in = (Instance *)instance;
    if (!in || !state) return fmi3Error;
    Snapshot *snap = *state ? (Snapshot *)*state : (Snapshot *)malloc(sizeof(Snapshot));
    if (!snap) return error(in, "fmi3GetFMUState", "out of memory");
    *snap = in->s;
    *state = snap;
    return fmi3OK;
}

fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState state)
{
    Instance *in = (Instance *)instance;
    if (!in || !state) return fmi3Error;
    in->s = *(const Snapshot *)state;
    return fmi3OK;
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *state)
{
    (void)instance;
    if (state && *state) { free(*state); *state = NULL; }
    return fmi3OK;
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState state, size_t *size)
{
    (void)instance; (void)state;
    *size = sizeof(Snapshot);
    return fmi3OK;
}

fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState state, fmi3Byte bytes[], size_t size)
{
    if (!state || size < sizeof(Snapshot)) return error(instance, "fmi3SerializeFMUState", "buffer too small");
    memcpy(bytes, state, sizeof(Snapshot));
    return fmi3OK;
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte bytes[], size_t size, fmi3FMUState *state)
{
    if (size != sizeof(Snapshot)) return error(instance, "fmi3DeserializeFMUState", "not a " FMU_MODEL_IDENTIFIER " state");
    Snapshot *snap = *state ? (Snapshot *)*state : (Snapshot *)malloc(sizeof(Snapshot));
    if (!snap) return error(instance, "fmi3DeserializeFMUState", "out of memory");
    memcpy(snap, bytes, sizeof(Snapshot));
    *state = snap;
    return fmi3OK;
}

/* ------------------------------------------------------------------ co-simulation */

fmi3Status fmi3EnterStepMode(fmi3Instance instance)
{
    return error(instance, "fmi3EnterStepMode", "not supported (hasEventMode is false)");
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                    const fmi3Int32 orders[], fmi3Float64 values[], size_t nValues)
{
    (void)vr; (void)nvr; (void)orders; (void)values; (void)nValues;
    return error(instance, "fmi3GetOutputDerivatives", "not supported (maxOutputDerivativeOrder is 0)");
}

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint, fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint, fmi3Boolean *eventHandlingNeeded,
                      fmi3Boolean *terminateSimulation, fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime)
{
    Instance *in = (Instance *)instance;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!allowed(in, "fmi3DoStep", S_STEP)) return fmi3Error;
    char msg[200];
    const double t = in->s.time;
    if (fabs(currentCommunicationPoint - t) > 1e-9 * (1.0 + fabs(t))) {
        snprintf(msg, sizeof msg, "currentCommunicationPoint = %.17g but the FMU is at t = %.17g", currentCommunicationPoint, t);
        return error(in, "fmi3DoStep", msg);
    }
    if (!(communicationStepSize >= 0.0) || !isfinite(communicationStepSize)) {
        snprintf(msg, sizeof msg, "communicationStepSize = %g is invalid: allowed a finite number >= 0", communicationStepSize);
        return error(in, "fmi3DoStep", msg);
    }
    if (FMU_FIXED_COMM_STEP > 0.0 && fabs(communicationStepSize - FMU_FIXED_COMM_STEP) > 1e-12 * FMU_FIXED_COMM_STEP) {
        snprintf(msg, sizeof msg, "communicationStepSize = %.17g is invalid: this FMU steps only by %.17g s",
                 communicationStepSize, (double)FMU_FIXED_COMM_STEP);
        return error(in, "fmi3DoStep", msg);
    }
    fmu_advance(&in->s.model, communicationStepSize);
    in->s.time = currentCommunicationPoint + communicationStepSize;
    if (eventHandlingNeeded) *eventHandlingNeeded = false;
    if (terminateSimulation) *terminateSimulation = false;
    if (earlyReturn) *earlyReturn = false;
    if (lastSuccessfulTime) *lastSuccessfulTime = in->s.time;
    return fmi3OK;
}

/* ------------------------------------------------------------------ not supported */

#define NOT_SUPPORTED(fn, what) return error(instance, fn, "not supported (" what ")")

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference valueReference, size_t *nDependencies)
{
    (void)valueReference; (void)nDependencies;
    NOT_SUPPORTED("fmi3GetNumberOfVariableDependencies", "providesPerElementDependencies is false");
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent, size_t elementIndicesOfDependent[],
                                       fmi3ValueReference independents[], size_t elementIndicesOfIndependents[],
                                       fmi3DependencyKind dependencyKinds[], size_t nDependencies)
{
    (void)dependent; (void)elementIndicesOfDependent; (void)independents; (void)elementIndicesOfIndependents;
    (void)dependencyKinds; (void)nDependencies;
    NOT_SUPPORTED("fmi3GetVariableDependencies", "providesPerElementDependencies is false");
}

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                        const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                        size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity)
{
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed; (void)sensitivity; (void)nSensitivity;
    NOT_SUPPORTED("fmi3GetDirectionalDerivative", "providesDirectionalDerivatives is false");
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                    const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                    size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity)
{
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed; (void)sensitivity; (void)nSensitivity;
    NOT_SUPPORTED("fmi3GetAdjointDerivative", "providesAdjointDerivatives is false");
}

fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) { NOT_SUPPORTED("fmi3EnterConfigurationMode", "no structural parameters"); }
fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) { NOT_SUPPORTED("fmi3ExitConfigurationMode", "no structural parameters"); }

fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                  fmi3Float64 intervals[], fmi3IntervalQualifier qualifiers[])
{
    (void)vr; (void)nvr; (void)intervals; (void)qualifiers;
    NOT_SUPPORTED("fmi3GetIntervalDecimal", "no clocks");
}

fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                   fmi3UInt64 counters[], fmi3UInt64 resolutions[], fmi3IntervalQualifier qualifiers[])
{
    (void)vr; (void)nvr; (void)counters; (void)resolutions; (void)qualifiers;
    NOT_SUPPORTED("fmi3GetIntervalFraction", "no clocks");
}

fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, fmi3Float64 shifts[])
{
    (void)vr; (void)nvr; (void)shifts;
    NOT_SUPPORTED("fmi3GetShiftDecimal", "no clocks");
}

fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                fmi3UInt64 counters[], fmi3UInt64 resolutions[])
{
    (void)vr; (void)nvr; (void)counters; (void)resolutions;
    NOT_SUPPORTED("fmi3GetShiftFraction", "no clocks");
}

fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, const fmi3Float64 intervals[])
{
    (void)vr; (void)nvr; (void)intervals;
    NOT_SUPPORTED("fmi3SetIntervalDecimal", "no clocks");
}

fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                   const fmi3UInt64 counters[], const fmi3UInt64 resolutions[])
{
    (void)vr; (void)nvr; (void)counters; (void)resolutions;
    NOT_SUPPORTED("fmi3SetIntervalFraction", "no clocks");
}

fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, const fmi3Float64 shifts[])
{
    (void)vr; (void)nvr; (void)shifts;
    NOT_SUPPORTED("fmi3SetShiftDecimal", "no clocks");
}

fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                                const fmi3UInt64 counters[], const fmi3UInt64 resolutions[])
{
    (void)vr; (void)nvr; (void)counters; (void)resolutions;
    NOT_SUPPORTED("fmi3SetShiftFraction", "no clocks");
}

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) { NOT_SUPPORTED("fmi3EvaluateDiscreteStates", "no event mode"); }

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate, fmi3Boolean *terminateSimulation,
                                    fmi3Boolean *nominalsOfContinuousStatesChanged, fmi3Boolean *valuesOfContinuousStatesChanged,
                                    fmi3Boolean *nextEventTimeDefined, fmi3Float64 *nextEventTime)
{
    (void)discreteStatesNeedUpdate; (void)terminateSimulation; (void)nominalsOfContinuousStatesChanged;
    (void)valuesOfContinuousStatesChanged; (void)nextEventTimeDefined; (void)nextEventTime;
    NOT_SUPPORTED("fmi3UpdateDiscreteStates", "no event mode");
}

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) { NOT_SUPPORTED("fmi3EnterContinuousTimeMode", "Co-Simulation only"); }

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation)
{
    (void)noSetFMUStatePriorToCurrentPoint; (void)enterEventMode; (void)terminateSimulation;
    NOT_SUPPORTED("fmi3CompletedIntegratorStep", "Co-Simulation only");
}

fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time)
{
    (void)time;
    NOT_SUPPORTED("fmi3SetTime", "Co-Simulation only");
}

fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[], size_t nContinuousStates)
{
    (void)continuousStates; (void)nContinuousStates;
    NOT_SUPPORTED("fmi3SetContinuousStates", "Co-Simulation only");
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[], size_t nContinuousStates)
{
    (void)derivatives; (void)nContinuousStates;
    NOT_SUPPORTED("fmi3GetContinuousStateDerivatives", "Co-Simulation only");
}

fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[], size_t nEventIndicators)
{
    (void)eventIndicators; (void)nEventIndicators;
    NOT_SUPPORTED("fmi3GetEventIndicators", "Co-Simulation only");
}

fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[], size_t nContinuousStates)
{
    (void)continuousStates; (void)nContinuousStates;
    NOT_SUPPORTED("fmi3GetContinuousStates", "Co-Simulation only");
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[], size_t nContinuousStates)
{
    (void)nominals; (void)nContinuousStates;
    NOT_SUPPORTED("fmi3GetNominalsOfContinuousStates", "Co-Simulation only");
}

fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *nEventIndicators)
{
    (void)nEventIndicators;
    NOT_SUPPORTED("fmi3GetNumberOfEventIndicators", "Co-Simulation only");
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *nContinuousStates)
{
    (void)nContinuousStates;
    NOT_SUPPORTED("fmi3GetNumberOfContinuousStates", "Co-Simulation only");
}

fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference, fmi3Float64 activationTime)
{
    (void)clockReference; (void)activationTime;
    NOT_SUPPORTED("fmi3ActivateModelPartition", "Scheduled Execution not supported");
}
