/* FMI 2.0 Co-Simulation interface of the plant. Arrays become scalar variables u[1], x[1], ...
 * whose value reference is 1000 * (FMI 3 value reference) + element index (0-based). */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "plant.h"

#define VR_STRIDE 1000u

typedef struct {
    Plant *plant;
    fmi2CallbackFunctions cb;
    char name[128];
} Fmi2Instance;

static void forward_log(void *env, PlantStatus status, const char *category, const char *message) {
    Fmi2Instance *inst = (Fmi2Instance *)env;
    if (inst->cb.logger) inst->cb.logger(inst->cb.componentEnvironment, inst->name, (fmi2Status)status, category, "%s", message);
}

#define PLANT(c) (((Fmi2Instance *)(c))->plant)
#define CHECK_INSTANCE(c) \
    do { if (!(c)) return fmi2Error; } while (0)

static fmi2Status unsupported(fmi2Component c, const char *fn) {
    if (c) plant_log(PLANT(c), PLANT_ERROR, "logStatusError", "%s is not supported by this FMU", fn);
    return fmi2Error;
}

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories, const fmi2String categories[]) {
    (void)nCategories; (void)categories;
    CHECK_INSTANCE(c);
    PLANT(c)->logging_on = loggingOn;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    (void)fmuResourceLocation; (void)visible;
    if (!functions) return NULL;
    if (fmuType != fmi2CoSimulation) {
        if (functions->logger)
            functions->logger(functions->componentEnvironment, instanceName, fmi2Error, "logStatusError",
                              "this FMU supports Co-Simulation only");
        return NULL;
    }
    if (!fmuGUID || strcmp(fmuGUID, INSTANTIATION_TOKEN) != 0) {
        if (functions->logger)
            functions->logger(functions->componentEnvironment, instanceName, fmi2Error, "logStatusError",
                              "GUID does not match this binary: rebuild the FMU");
        return NULL;
    }
    Fmi2Instance *inst = (Fmi2Instance *)calloc(1, sizeof(Fmi2Instance));
    if (!inst) return NULL;
    inst->cb = *functions;
    strncpy(inst->name, instanceName ? instanceName : "plant", sizeof inst->name - 1);
    inst->plant = plant_new(instanceName, inst, forward_log, loggingOn);
    if (!inst->plant) {
        free(inst);
        return NULL;
    }
    return inst;
}

void fmi2FreeInstance(fmi2Component c) {
    if (!c) return;
    plant_free(PLANT(c));
    free(c);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    CHECK_INSTANCE(c);
    if (PLANT(c)->mode != PLANT_INSTANTIATED) {
        plant_log(PLANT(c), PLANT_ERROR, "logStatusError",
                  "fmi2SetupExperiment is allowed only after fmi2Instantiate (or fmi2Reset), before initialization");
        return fmi2Error;
    }
    if (!isfinite(startTime)) {
        plant_log(PLANT(c), PLANT_ERROR, "logStatusError", "startTime must be finite, got %g", startTime);
        return fmi2Error;
    }
    PLANT(c)->time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    CHECK_INSTANCE(c);
    return (fmi2Status)plant_enter_initialization(PLANT(c), PLANT(c)->time);
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    CHECK_INSTANCE(c);
    return (fmi2Status)plant_exit_initialization(PLANT(c));
}

fmi2Status fmi2Terminate(fmi2Component c) {
    CHECK_INSTANCE(c);
    return (fmi2Status)plant_terminate(PLANT(c));
}

fmi2Status fmi2Reset(fmi2Component c) {
    CHECK_INSTANCE(c);
    return (fmi2Status)plant_reset(PLANT(c));
}

static int decode(fmi2Component c, fmi2ValueReference vr, unsigned *var, size_t *index) {
    *var = vr / VR_STRIDE;
    *index = vr % VR_STRIDE;
    size_t len = plant_var_length(*var);
    if (len == 0 || *index >= len) {
        plant_log(PLANT(c), PLANT_ERROR, "logStatusError", "unknown value reference %u", vr);
        return 0;
    }
    return 1;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    CHECK_INSTANCE(c);
    for (size_t i = 0; i < nvr; i++) {
        unsigned var;
        size_t idx;
        if (!decode(c, vr[i], &var, &idx)) return fmi2Error;
        if (plant_get_float64(PLANT(c), var, idx, 1, &value[i]) != PLANT_OK) return fmi2Error;
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    CHECK_INSTANCE(c);
    /* all or nothing: check every value before storing any */
    for (size_t i = 0; i < nvr; i++) {
        unsigned var;
        size_t idx;
        if (!decode(c, vr[i], &var, &idx)) return fmi2Error;
        if (plant_check_float64(PLANT(c), var, idx, 1, &value[i]) != PLANT_OK) return fmi2Error;
    }
    fmi2Status status = fmi2OK;
    for (size_t i = 0; i < nvr; i++) {
        unsigned var = vr[i] / VR_STRIDE;
        size_t idx = vr[i] % VR_STRIDE;
        if (plant_set_float64(PLANT(c), var, idx, 1, &value[i]) == PLANT_WARNING) status = fmi2Warning;
    }
    return status;
}

/* Integer and Boolean variables are scalars: their value reference is 1000 * id exactly. */
static int decode_scalar(fmi2Component c, fmi2ValueReference vr, unsigned *var) {
    size_t index;
    return decode(c, vr, var, &index);
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    CHECK_INSTANCE(c);
    for (size_t i = 0; i < nvr; i++) {
        int64_t v;
        unsigned var;
        if (!decode_scalar(c, vr[i], &var)) return fmi2Error;
        if (plant_get_integer(PLANT(c), var, &v) != PLANT_OK) return fmi2Error;
        value[i] = (fmi2Integer)v;
    }
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    CHECK_INSTANCE(c);
    for (size_t i = 0; i < nvr; i++) {
        unsigned var;
        if (!decode_scalar(c, vr[i], &var)) return fmi2Error;
        if (var == VR_SEED && value[i] < 0) {
            plant_log(PLANT(c), PLANT_ERROR, "logStatusError", "seed must be >= 0, got %d", value[i]);
            return fmi2Error;
        }
        if (plant_set_integer(PLANT(c), var, value[i]) != PLANT_OK) return fmi2Error;
    }
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    CHECK_INSTANCE(c);
    for (size_t i = 0; i < nvr; i++) {
        int v;
        unsigned var;
        if (!decode_scalar(c, vr[i], &var)) return fmi2Error;
        if (plant_get_boolean(PLANT(c), var, &v) != PLANT_OK) return fmi2Error;
        value[i] = v ? fmi2True : fmi2False;
    }
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    CHECK_INSTANCE(c);
    for (size_t i = 0; i < nvr; i++) {
        unsigned var;
        if (!decode_scalar(c, vr[i], &var)) return fmi2Error;
        if (plant_set_boolean(PLANT(c), var, value[i]) != PLANT_OK) return fmi2Error;
    }
    return fmi2OK;
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    (void)vr; (void)value;
    if (nvr == 0) return fmi2OK;
    return unsupported(c, "fmi2GetString (no String variables)");
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    (void)vr; (void)value;
    if (nvr == 0) return fmi2OK;
    return unsupported(c, "fmi2SetString (no String variables)");
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    CHECK_INSTANCE(c);
    if (!FMUstate) return unsupported(c, "fmi2GetFMUstate with a NULL pointer");
    Plant *copy = plant_state_copy(PLANT(c), (Plant *)*FMUstate);
    if (!copy) return fmi2Error;
    *FMUstate = copy;
    return fmi2OK;
}
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    CHECK_INSTANCE(c);
    if (!FMUstate) return unsupported(c, "fmi2SetFMUstate with a NULL state");
    plant_state_restore(PLANT(c), (const Plant *)FMUstate);
    return fmi2OK;
}
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    (void)c;
    if (FMUstate && *FMUstate) {
        free(*FMUstate);
        *FMUstate = NULL;
    }
    return fmi2OK;
}
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    CHECK_INSTANCE(c);
    (void)FMUstate;
    if (!size) return fmi2Error;
    *size = plant_serialized_size();
    return fmi2OK;
}
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
    CHECK_INSTANCE(c);
    return (fmi2Status)plant_serialize(PLANT(c), (const Plant *)FMUstate, (unsigned char *)serializedState, size);
}
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    CHECK_INSTANCE(c);
    if (!FMUstate) return fmi2Error;
    return (fmi2Status)plant_deserialize(PLANT(c), (const unsigned char *)serializedState, size, (Plant **)FMUstate);
}
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown, const fmi2Real dvKnown[],
                                        fmi2Real dvUnknown[]) {
    CHECK_INSTANCE(c);
    enum { MAX_VARS = 4096 };
    static const size_t one = 1;
    if (nUnknown > MAX_VARS || nKnown > MAX_VARS)
        return unsupported(c, "fmi2GetDirectionalDerivative with more than 4096 variables at once");
    unsigned *uvar = (unsigned *)malloc((nUnknown + nKnown + 1) * sizeof(unsigned));
    size_t *idx = (size_t *)malloc((nUnknown + nKnown + 1) * 2 * sizeof(size_t));
    if (!uvar || !idx) {
        free(uvar);
        free(idx);
        return fmi2Error;
    }
    unsigned *kvar = uvar + nUnknown;
    size_t *ufirst = idx, *kfirst = idx + nUnknown, *counts = idx + nUnknown + nKnown;
    fmi2Status status = fmi2OK;
    for (size_t i = 0; i < nUnknown && status == fmi2OK; i++)
        if (!decode(c, vUnknown_ref[i], &uvar[i], &ufirst[i])) status = fmi2Error;
    for (size_t i = 0; i < nKnown && status == fmi2OK; i++)
        if (!decode(c, vKnown_ref[i], &kvar[i], &kfirst[i])) status = fmi2Error;
    for (size_t i = 0; i < nUnknown + nKnown; i++) counts[i] = one;
    if (status == fmi2OK)
        status = (fmi2Status)plant_directional_derivative(PLANT(c), nUnknown, uvar, ufirst, counts, nKnown, kvar, kfirst,
                                                          counts, dvKnown, dvUnknown);
    free(uvar);
    free(idx);
    return status;
}

/* Model Exchange functions: not part of this Co-Simulation FMU. */
fmi2Status fmi2EnterEventMode(fmi2Component c) { return unsupported(c, "fmi2EnterEventMode"); }
fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *fmi2eventInfo) {
    (void)fmi2eventInfo;
    return unsupported(c, "fmi2NewDiscreteStates");
}
fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) { return unsupported(c, "fmi2EnterContinuousTimeMode"); }
fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint; (void)enterEventMode; (void)terminateSimulation;
    return unsupported(c, "fmi2CompletedIntegratorStep");
}
fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    (void)time;
    return unsupported(c, "fmi2SetTime");
}
fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    (void)x; (void)nx;
    return unsupported(c, "fmi2SetContinuousStates");
}
fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    (void)derivatives; (void)nx;
    return unsupported(c, "fmi2GetDerivatives");
}
fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    (void)eventIndicators; (void)ni;
    return unsupported(c, "fmi2GetEventIndicators");
}
fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    (void)x; (void)nx;
    return unsupported(c, "fmi2GetContinuousStates");
}
fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    (void)x_nominal; (void)nx;
    return unsupported(c, "fmi2GetNominalsOfContinuousStates");
}

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    return unsupported(c, "fmi2SetRealInputDerivatives");
}
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    return unsupported(c, "fmi2GetRealOutputDerivatives");
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    (void)noSetFMUStatePriorToCurrentPoint;
    CHECK_INSTANCE(c);
    return (fmi2Status)plant_do_step(PLANT(c), currentCommunicationPoint, communicationStepSize);
}

fmi2Status fmi2CancelStep(fmi2Component c) { return unsupported(c, "fmi2CancelStep"); }

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)s; (void)value;
    return unsupported(c, "fmi2GetStatus");
}
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    CHECK_INSTANCE(c);
    if (s != fmi2LastSuccessfulTime) {
        plant_log(PLANT(c), PLANT_ERROR, "logStatusError",
                  "fmi2GetRealStatus: only fmi2LastSuccessfulTime is available (asked for kind %d)", (int)s);
        return fmi2Discard;
    }
    *value = PLANT(c)->time;
    return fmi2OK;
}
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)s; (void)value;
    return unsupported(c, "fmi2GetIntegerStatus");
}
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    (void)s; (void)value;
    return unsupported(c, "fmi2GetBooleanStatus");
}
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)s; (void)value;
    return unsupported(c, "fmi2GetStringStatus");
}
