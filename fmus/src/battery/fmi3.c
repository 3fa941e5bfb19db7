/* The battery as an FMI 3.0 co-simulation FMU: each call is translated to battery_model.c.
 * FMI 3.0 asks for every function of the API; the ones this FMU has no use for (model
 * exchange, scheduled execution, event mode, clocks, types other than Float64) answer
 * fmi3Error, naming themselves. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"
#include "battery_model.h"

typedef struct {
    battery_state state;
    fmi3InstanceEnvironment environment;
    fmi3LogMessageCallback log_message;
} instance;

static void log_error(void *env, const char *message) {
    instance *c = env;
    if (c->log_message) c->log_message(c->environment, fmi3Error, "logStatusError", message);
}

static fmi3Status status(int code) { return code == 0 ? fmi3OK : fmi3Error; }

#define LOG(c) (&(battery_log){log_error, (c)})

static fmi3Status refuse(fmi3Instance c, const char *message) {
    log_error(c, message);
    return fmi3Error;
}

static fmi3Status unsupported(fmi3Instance c, const char *function) {
    char message[160];
    snprintf(message, sizeof message, "%s: not supported by the battery FMU", function);
    return refuse(c, message);
}
#define UNSUPPORTED(c) unsupported((c), __func__)

/* -- common functions ----------------------------------------------------------------- */

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance c, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    (void)c, (void)loggingOn, (void)nCategories, (void)categories;
    return fmi3OK;   /* it logs errors only, always */
}

fmi3Instance fmi3InstantiateCoSimulation(
    fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath,
    fmi3Boolean visible, fmi3Boolean loggingOn, fmi3Boolean eventModeUsed,
    fmi3Boolean earlyReturnAllowed, const fmi3ValueReference requiredIntermediateVariables[],
    size_t nRequiredIntermediateVariables, fmi3InstanceEnvironment instanceEnvironment,
    fmi3LogMessageCallback logMessage, fmi3IntermediateUpdateCallback intermediateUpdate) {
    (void)instanceName, (void)resourcePath, (void)visible, (void)loggingOn,
        (void)earlyReturnAllowed, (void)requiredIntermediateVariables,
        (void)nRequiredIntermediateVariables, (void)intermediateUpdate;
    const char *why = NULL;
    if (!instantiationToken || strcmp(instantiationToken, BATTERY_TOKEN) != 0)
        why = "battery: the instantiation token is not this binary's (" BATTERY_TOKEN ")";
    else if (eventModeUsed)
        why = "battery: no event mode (the model description has hasEventMode false)";
    instance *c = why ? NULL : calloc(1, sizeof *c);
    if (!c) {
        if (logMessage)
            logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                       why ? why : "battery: out of memory");
        return NULL;
    }
    c->environment = instanceEnvironment;
    c->log_message = logMessage;
    battery_instantiate(&c->state);
    return c;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName,
                                          fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible,
                                          fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)instanceName, (void)instantiationToken, (void)resourcePath, (void)visible,
        (void)loggingOn;
    if (logMessage)
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "battery: an FMU for co-simulation only");
    return NULL;
}

fmi3Instance fmi3InstantiateScheduledExecution(
    fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath,
    fmi3Boolean visible, fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment,
    fmi3LogMessageCallback logMessage, fmi3ClockUpdateCallback clockUpdate,
    fmi3LockPreemptionCallback lockPreemption, fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instanceName, (void)instantiationToken, (void)resourcePath, (void)visible,
        (void)loggingOn, (void)clockUpdate, (void)lockPreemption, (void)unlockPreemption;
    if (logMessage)
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "battery: an FMU for co-simulation only");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance c) { free(c); }

fmi3Status fmi3EnterInitializationMode(fmi3Instance c, fmi3Boolean toleranceDefined,
                                       fmi3Float64 tolerance, fmi3Float64 startTime,
                                       fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    (void)toleranceDefined, (void)tolerance, (void)stopTimeDefined, (void)stopTime;
    if (battery_enter_initialization(&((instance *)c)->state, startTime) != 0)
        return refuse(c, "fmi3EnterInitializationMode: only once, after instantiation");
    return fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance c) {
    return status(battery_exit_initialization(&((instance *)c)->state, LOG(c)));
}

fmi3Status fmi3EnterEventMode(fmi3Instance c) { return UNSUPPORTED(c); }

fmi3Status fmi3Terminate(fmi3Instance c) {
    ((instance *)c)->state.phase = BATTERY_TERMINATED;
    return fmi3OK;
}

fmi3Status fmi3Reset(fmi3Instance c) {
    battery_instantiate(&((instance *)c)->state);
    return fmi3OK;
}

/* -- values: all Float64 scalars ---------------------------------------------------------- */

fmi3Status fmi3GetFloat64(fmi3Instance c, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, fmi3Float64 values[], size_t nValues) {
    if (nValues != nValueReferences)
        return refuse(c, "fmi3GetFloat64: the battery's variables are scalars (nValues must "
                         "equal nValueReferences)");
    return status(battery_get(&((instance *)c)->state, valueReferences, nValueReferences,
                              values, LOG(c)));
}

fmi3Status fmi3SetFloat64(fmi3Instance c, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, const fmi3Float64 values[], size_t nValues) {
    if (nValues != nValueReferences)
        return refuse(c, "fmi3SetFloat64: the battery's variables are scalars (nValues must "
                         "equal nValueReferences)");
    return status(battery_set(&((instance *)c)->state, valueReferences, nValueReferences,
                              values, LOG(c)));
}

/* the types the battery has no variables of: asking for none is fine */
#define NO_VARIABLES_OF(TYPE, CTYPE, CONST)                                                   \
    fmi3Status fmi3##TYPE(fmi3Instance c, const fmi3ValueReference valueReferences[],        \
                          size_t nValueReferences, CONST CTYPE values[], size_t nValues) {    \
        (void)valueReferences, (void)values, (void)nValues;                                   \
        return nValueReferences == 0                                                          \
                   ? fmi3OK                                                                   \
                   : refuse(c, "fmi3" #TYPE ": the battery has Float64 variables only");      \
    }
NO_VARIABLES_OF(GetFloat32, fmi3Float32, )
NO_VARIABLES_OF(GetInt8, fmi3Int8, )
NO_VARIABLES_OF(GetUInt8, fmi3UInt8, )
NO_VARIABLES_OF(GetInt16, fmi3Int16, )
NO_VARIABLES_OF(GetUInt16, fmi3UInt16, )
NO_VARIABLES_OF(GetInt32, fmi3Int32, )
NO_VARIABLES_OF(GetUInt32, fmi3UInt32, )
NO_VARIABLES_OF(GetInt64, fmi3Int64, )
NO_VARIABLES_OF(GetUInt64, fmi3UInt64, )
NO_VARIABLES_OF(GetBoolean, fmi3Boolean, )
NO_VARIABLES_OF(GetString, fmi3String, )
NO_VARIABLES_OF(SetFloat32, fmi3Float32, const)
NO_VARIABLES_OF(SetInt8, fmi3Int8, const)
NO_VARIABLES_OF(SetUInt8, fmi3UInt8, const)
NO_VARIABLES_OF(SetInt16, fmi3Int16, const)
NO_VARIABLES_OF(SetUInt16, fmi3UInt16, const)
NO_VARIABLES_OF(SetInt32, fmi3Int32, const)
NO_VARIABLES_OF(SetUInt32, fmi3UInt32, const)
NO_VARIABLES_OF(SetInt64, fmi3Int64, const)
NO_VARIABLES_OF(SetUInt64, fmi3UInt64, const)
NO_VARIABLES_OF(SetBoolean, fmi3Boolean, const)
NO_VARIABLES_OF(SetString, fmi3String, const)

fmi3Status fmi3GetBinary(fmi3Instance c, const fmi3ValueReference valueReferences[],
                         size_t nValueReferences, size_t valueSizes[], fmi3Binary values[],
                         size_t nValues) {
    (void)valueReferences, (void)valueSizes, (void)values, (void)nValues;
    return nValueReferences == 0 ? fmi3OK : UNSUPPORTED(c);
}

fmi3Status fmi3SetBinary(fmi3Instance c, const fmi3ValueReference valueReferences[],
                         size_t nValueReferences, const size_t valueSizes[],
                         const fmi3Binary values[], size_t nValues) {
    (void)valueReferences, (void)valueSizes, (void)values, (void)nValues;
    return nValueReferences == 0 ? fmi3OK : UNSUPPORTED(c);
}

fmi3Status fmi3GetClock(fmi3Instance c, const fmi3ValueReference valueReferences[],
                        size_t nValueReferences, fmi3Clock values[]) {
    (void)valueReferences, (void)values;
    return nValueReferences == 0 ? fmi3OK : UNSUPPORTED(c);
}

fmi3Status fmi3SetClock(fmi3Instance c, const fmi3ValueReference valueReferences[],
                        size_t nValueReferences, const fmi3Clock values[]) {
    (void)valueReferences, (void)values;
    return nValueReferences == 0 ? fmi3OK : UNSUPPORTED(c);
}

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance c, fmi3ValueReference valueReference,
                                               size_t *nDependencies) {
    (void)valueReference, (void)nDependencies;
    return UNSUPPORTED(c);
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance c, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[],
                                       fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[],
                                       fmi3DependencyKind dependencyKinds[],
                                       size_t nDependencies) {
    (void)dependent, (void)elementIndicesOfDependent, (void)independents,
        (void)elementIndicesOfIndependents, (void)dependencyKinds, (void)nDependencies;
    return UNSUPPORTED(c);
}

/* -- FMU states ----------------------------------------------------------------------- */

fmi3Status fmi3GetFMUState(fmi3Instance c, fmi3FMUState *FMUState) {
    if (!*FMUState && !(*FMUState = malloc(sizeof(battery_state))))
        return refuse(c, "fmi3GetFMUState: out of memory");
    memcpy(*FMUState, &((instance *)c)->state, sizeof(battery_state));
    return fmi3OK;
}

fmi3Status fmi3SetFMUState(fmi3Instance c, fmi3FMUState FMUState) {
    if (!FMUState) return refuse(c, "fmi3SetFMUState: no state given");
    memcpy(&((instance *)c)->state, FMUState, sizeof(battery_state));
    return fmi3OK;
}

fmi3Status fmi3FreeFMUState(fmi3Instance c, fmi3FMUState *FMUState) {
    (void)c;
    free(*FMUState);
    *FMUState = NULL;
    return fmi3OK;
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance c, fmi3FMUState FMUState, size_t *size) {
    (void)c, (void)FMUState;
    *size = battery_serialized_size();
    return fmi3OK;
}

fmi3Status fmi3SerializeFMUState(fmi3Instance c, fmi3FMUState FMUState,
                                 fmi3Byte serializedState[], size_t size) {
    if (!FMUState || size < battery_serialized_size())
        return refuse(c, "fmi3SerializeFMUState: no state, or a buffer too small");
    battery_serialize(FMUState, serializedState);
    return fmi3OK;
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance c, const fmi3Byte serializedState[],
                                   size_t size, fmi3FMUState *FMUState) {
    battery_state read;
    if (battery_deserialize(&read, serializedState, size, LOG(c)) != 0) return fmi3Error;
    if (!*FMUState && !(*FMUState = malloc(sizeof(battery_state))))
        return refuse(c, "fmi3DeserializeFMUState: out of memory");
    memcpy(*FMUState, &read, sizeof read);
    return fmi3OK;
}

/* -- derivatives, configuration, clocks, discrete states: not this FMU's ------------------ */

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance c, const fmi3ValueReference unknowns[],
                                        size_t nUnknowns, const fmi3ValueReference knowns[],
                                        size_t nKnowns, const fmi3Float64 seed[], size_t nSeed,
                                        fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns, (void)nUnknowns, (void)knowns, (void)nKnowns, (void)seed, (void)nSeed,
        (void)sensitivity, (void)nSensitivity;
    return UNSUPPORTED(c);
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance c, const fmi3ValueReference unknowns[],
                                    size_t nUnknowns, const fmi3ValueReference knowns[],
                                    size_t nKnowns, const fmi3Float64 seed[], size_t nSeed,
                                    fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns, (void)nUnknowns, (void)knowns, (void)nKnowns, (void)seed, (void)nSeed,
        (void)sensitivity, (void)nSensitivity;
    return UNSUPPORTED(c);
}

fmi3Status fmi3EnterConfigurationMode(fmi3Instance c) { return UNSUPPORTED(c); }
fmi3Status fmi3ExitConfigurationMode(fmi3Instance c) { return UNSUPPORTED(c); }

fmi3Status fmi3GetIntervalDecimal(fmi3Instance c, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, fmi3Float64 intervals[],
                                  fmi3IntervalQualifier qualifiers[]) {
    (void)valueReferences, (void)nValueReferences, (void)intervals, (void)qualifiers;
    return UNSUPPORTED(c);
}

fmi3Status fmi3GetIntervalFraction(fmi3Instance c, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, fmi3UInt64 counters[],
                                   fmi3UInt64 resolutions[], fmi3IntervalQualifier qualifiers[]) {
    (void)valueReferences, (void)nValueReferences, (void)counters, (void)resolutions,
        (void)qualifiers;
    return UNSUPPORTED(c);
}

fmi3Status fmi3GetShiftDecimal(fmi3Instance c, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, fmi3Float64 shifts[]) {
    (void)valueReferences, (void)nValueReferences, (void)shifts;
    return UNSUPPORTED(c);
}

fmi3Status fmi3GetShiftFraction(fmi3Instance c, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, fmi3UInt64 counters[],
                                fmi3UInt64 resolutions[]) {
    (void)valueReferences, (void)nValueReferences, (void)counters, (void)resolutions;
    return UNSUPPORTED(c);
}

fmi3Status fmi3SetIntervalDecimal(fmi3Instance c, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, const fmi3Float64 intervals[]) {
    (void)valueReferences, (void)nValueReferences, (void)intervals;
    return UNSUPPORTED(c);
}

fmi3Status fmi3SetIntervalFraction(fmi3Instance c, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, const fmi3UInt64 counters[],
                                   const fmi3UInt64 resolutions[]) {
    (void)valueReferences, (void)nValueReferences, (void)counters, (void)resolutions;
    return UNSUPPORTED(c);
}

fmi3Status fmi3SetShiftDecimal(fmi3Instance c, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, const fmi3Float64 shifts[]) {
    (void)valueReferences, (void)nValueReferences, (void)shifts;
    return UNSUPPORTED(c);
}

fmi3Status fmi3SetShiftFraction(fmi3Instance c, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, const fmi3UInt64 counters[],
                                const fmi3UInt64 resolutions[]) {
    (void)valueReferences, (void)nValueReferences, (void)counters, (void)resolutions;
    return UNSUPPORTED(c);
}

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance c) { return UNSUPPORTED(c); }

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance c, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation,
                                    fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged,
                                    fmi3Boolean *nextEventTimeDefined,
                                    fmi3Float64 *nextEventTime) {
    (void)discreteStatesNeedUpdate, (void)terminateSimulation,
        (void)nominalsOfContinuousStatesChanged, (void)valuesOfContinuousStatesChanged,
        (void)nextEventTimeDefined, (void)nextEventTime;
    return UNSUPPORTED(c);
}

/* -- model exchange: not this FMU's ---------------------------------------------------- */

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance c) { return UNSUPPORTED(c); }

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance c, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode,
                                       fmi3Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint, (void)enterEventMode, (void)terminateSimulation;
    return UNSUPPORTED(c);
}

fmi3Status fmi3SetTime(fmi3Instance c, fmi3Float64 time) {
    (void)time;
    return UNSUPPORTED(c);
}

fmi3Status fmi3SetContinuousStates(fmi3Instance c, const fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    (void)continuousStates, (void)nContinuousStates;
    return UNSUPPORTED(c);
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance c, fmi3Float64 derivatives[],
                                             size_t nContinuousStates) {
    (void)derivatives, (void)nContinuousStates;
    return UNSUPPORTED(c);
}

fmi3Status fmi3GetEventIndicators(fmi3Instance c, fmi3Float64 eventIndicators[],
                                  size_t nEventIndicators) {
    (void)eventIndicators, (void)nEventIndicators;
    return UNSUPPORTED(c);
}

fmi3Status fmi3GetContinuousStates(fmi3Instance c, fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    (void)continuousStates, (void)nContinuousStates;
    return UNSUPPORTED(c);
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance c, fmi3Float64 nominals[],
                                             size_t nContinuousStates) {
    (void)nominals, (void)nContinuousStates;
    return UNSUPPORTED(c);
}

/* it has no event indicators and no continuous states: zero of each is the answer */
fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance c, size_t *nEventIndicators) {
    (void)c;
    *nEventIndicators = 0;
    return fmi3OK;
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance c, size_t *nContinuousStates) {
    (void)c;
    *nContinuousStates = 0;
    return fmi3OK;
}

/* -- co-simulation -------------------------------------------------------------------- */

fmi3Status fmi3EnterStepMode(fmi3Instance c) { return UNSUPPORTED(c); }

fmi3Status fmi3GetOutputDerivatives(fmi3Instance c, const fmi3ValueReference valueReferences[],
                                    size_t nValueReferences, const fmi3Int32 orders[],
                                    fmi3Float64 values[], size_t nValues) {
    (void)valueReferences, (void)nValueReferences, (void)orders, (void)values, (void)nValues;
    return UNSUPPORTED(c);
}

fmi3Status fmi3DoStep(fmi3Instance c, fmi3Float64 currentCommunicationPoint,
                      fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                      fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation,
                      fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    (void)noSetFMUStatePriorToCurrentPoint;
    instance *i = c;
    int code = battery_do_step(&i->state, currentCommunicationPoint, communicationStepSize,
                               LOG(c));
    *eventHandlingNeeded = fmi3False;
    *terminateSimulation = fmi3False;
    *earlyReturn = fmi3False;
    *lastSuccessfulTime = code == 0 ? i->state.v[BATTERY_TIME] : currentCommunicationPoint;
    return status(code);
}

/* -- scheduled execution: not this FMU's ------------------------------------------------ */

fmi3Status fmi3ActivateModelPartition(fmi3Instance c, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime) {
    (void)clockReference, (void)activationTime;
    return UNSUPPORTED(c);
}
