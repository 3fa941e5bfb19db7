/* The battery as an FMI 2.0 co-simulation slave: each call is translated to battery_model.c;
 * the functions of model exchange, and the ones this FMU has no use for, are present (as the
 * standard asks) and answer fmi2Error, naming themselves. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "battery_model.h"

typedef struct {
    battery_state state;
    char *name;
    fmi2CallbackFunctions functions;
    double start_time_s;
} instance;

static void log_error(void *env, const char *message) {
    instance *c = env;
    c->functions.logger(c->functions.componentEnvironment, c->name, fmi2Error,
                        "logStatusError", "%s", message);
}

static fmi2Status status(int code) { return code == 0 ? fmi2OK : fmi2Error; }

#define LOG(c) (&(battery_log){log_error, (c)})

static fmi2Status refuse(fmi2Component c, const char *message) {
    log_error(c, message);
    return fmi2Error;
}

static fmi2Status unsupported(fmi2Component c, const char *function) {
    char message[160];
    snprintf(message, sizeof message, "%s: not supported by the battery FMU", function);
    return refuse(c, message);
}
#define UNSUPPORTED(c) unsupported((c), __func__)

/* -- common functions ----------------------------------------------------------------- */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    (void)c, (void)loggingOn, (void)nCategories, (void)categories;
    return fmi2OK;   /* it logs errors only, always */
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn) {
    (void)fmuResourceLocation, (void)visible, (void)loggingOn;
    if (!functions || !functions->logger || !instanceName) return NULL;
    const char *why = NULL;
    if (fmuType != fmi2CoSimulation) why = "battery: an FMU for co-simulation only";
    else if (!fmuGUID || strcmp(fmuGUID, BATTERY_TOKEN) != 0)
        why = "battery: the GUID is not this binary's (" BATTERY_TOKEN ")";
    instance *c = why ? NULL : calloc(1, sizeof *c);
    char *name = c ? malloc(strlen(instanceName) + 1) : NULL;
    if (!name) {
        functions->logger(functions->componentEnvironment, instanceName, fmi2Error,
                          "logStatusError", "%s", why ? why : "battery: out of memory");
        free(c);
        return NULL;
    }
    strcpy(name, instanceName);
    c->name = name;
    c->functions = *functions;
    battery_instantiate(&c->state);
    return c;
}

void fmi2FreeInstance(fmi2Component c) {
    instance *i = c;
    if (!i) return;
    free(i->name);
    free(i);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined,
                               fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    (void)toleranceDefined, (void)tolerance, (void)stopTimeDefined, (void)stopTime;
    ((instance *)c)->start_time_s = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    instance *i = c;
    if (battery_enter_initialization(&i->state, i->start_time_s) != 0)
        return refuse(c, "fmi2EnterInitializationMode: only once, after fmi2Instantiate");
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    return status(battery_exit_initialization(&((instance *)c)->state, LOG(c)));
}

fmi2Status fmi2Terminate(fmi2Component c) {
    ((instance *)c)->state.phase = BATTERY_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    instance *i = c;
    battery_instantiate(&i->state);
    i->start_time_s = 0.0;
    return fmi2OK;
}

/* -- values: all Real --------------------------------------------------------------------- */

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       fmi2Real value[]) {
    return status(battery_get(&((instance *)c)->state, vr, nvr, value, LOG(c)));
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[]) {
    return status(battery_set(&((instance *)c)->state, vr, nvr, value, LOG(c)));
}

#define NO_VARIABLES_OF(TYPE, CTYPE, CONST)                                                  \
    fmi2Status fmi2##TYPE(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,        \
                          CONST CTYPE value[]) {                                            \
        (void)vr, (void)value;                                                               \
        return nvr == 0 ? fmi2OK : refuse(c, "fmi2" #TYPE ": the battery has Reals only"); \
    }
NO_VARIABLES_OF(GetInteger, fmi2Integer, )
NO_VARIABLES_OF(GetBoolean, fmi2Boolean, )
NO_VARIABLES_OF(GetString, fmi2String, )
NO_VARIABLES_OF(SetInteger, fmi2Integer, const)
NO_VARIABLES_OF(SetBoolean, fmi2Boolean, const)
NO_VARIABLES_OF(SetString, fmi2String, const)

/* -- FMU states ----------------------------------------------------------------------- */

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    if (!*FMUstate && !(*FMUstate = malloc(sizeof(battery_state))))
        return refuse(c, "fmi2GetFMUstate: out of memory");
    memcpy(*FMUstate, &((instance *)c)->state, sizeof(battery_state));
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    if (!FMUstate) return refuse(c, "fmi2SetFMUstate: no state given");
    memcpy(&((instance *)c)->state, FMUstate, sizeof(battery_state));
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    (void)c;
    free(*FMUstate);
    *FMUstate = NULL;
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    (void)c, (void)FMUstate;
    *size = battery_serialized_size();
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate,
                                 fmi2Byte serializedState[], size_t size) {
    if (!FMUstate || size < battery_serialized_size())
        return refuse(c, "fmi2SerializeFMUstate: no state, or a buffer too small");
    battery_serialize(FMUstate, (unsigned char *)serializedState);
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[],
                                   size_t size, fmi2FMUstate *FMUstate) {
    battery_state read;
    if (battery_deserialize(&read, (const unsigned char *)serializedState, size, LOG(c)) != 0)
        return fmi2Error;
    if (!*FMUstate && !(*FMUstate = malloc(sizeof(battery_state))))
        return refuse(c, "fmi2DeSerializeFMUstate: out of memory");
    memcpy(*FMUstate, &read, sizeof read);
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                        size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                        size_t nKnown, const fmi2Real dvKnown[],
                                        fmi2Real dvUnknown[]) {
    (void)vUnknown_ref, (void)nUnknown, (void)vKnown_ref, (void)nKnown, (void)dvKnown,
        (void)dvUnknown;
    return UNSUPPORTED(c);
}

/* -- model exchange: not this FMU's ---------------------------------------------------- */

fmi2Status fmi2EnterEventMode(fmi2Component c) { return UNSUPPORTED(c); }
fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *eventInfo) {
    (void)eventInfo;
    return UNSUPPORTED(c);
}
fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) { return UNSUPPORTED(c); }
fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode,
                                       fmi2Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint, (void)enterEventMode, (void)terminateSimulation;
    return UNSUPPORTED(c);
}
fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    (void)time;
    return UNSUPPORTED(c);
}
fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    (void)x, (void)nx;
    return UNSUPPORTED(c);
}
fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    (void)derivatives, (void)nx;
    return UNSUPPORTED(c);
}
fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    (void)eventIndicators, (void)ni;
    return UNSUPPORTED(c);
}
fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    (void)x, (void)nx;
    return UNSUPPORTED(c);
}
fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    (void)x_nominal, (void)nx;
    return UNSUPPORTED(c);
}

/* -- co-simulation -------------------------------------------------------------------- */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                       size_t nvr, const fmi2Integer order[],
                                       const fmi2Real value[]) {
    (void)vr, (void)nvr, (void)order, (void)value;
    return UNSUPPORTED(c);
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                        size_t nvr, const fmi2Integer order[],
                                        fmi2Real value[]) {
    (void)vr, (void)nvr, (void)order, (void)value;
    return UNSUPPORTED(c);
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentCommunicationPoint) {
    (void)noSetFMUStatePriorToCurrentCommunicationPoint;
    return status(battery_do_step(&((instance *)c)->state, currentCommunicationPoint,
                                  communicationStepSize, LOG(c)));
}

fmi2Status fmi2CancelStep(fmi2Component c) { return UNSUPPORTED(c); }

/* doStep never answers fmi2Pending, so there is no asynchronous status to ask for */
fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)c, (void)s, (void)value;
    return fmi2Discard;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    if (s != fmi2LastSuccessfulTime) return fmi2Discard;
    *value = ((instance *)c)->state.v[BATTERY_TIME];
    return fmi2OK;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)c, (void)s, (void)value;
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    (void)c, (void)s, (void)value;
    return fmi2Discard;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)c, (void)s, (void)value;
    return fmi2Discard;
}
