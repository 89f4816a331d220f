/* FMI 3.0 Co-Simulation interface of the plant: argument and state checks, then plant.c. */
#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"
#include "plant.h"

typedef struct {
    Plant *plant;
    fmi3InstanceEnvironment env;
    fmi3LogMessageCallback log;
} Fmi3Instance;

static void forward_log(void *env, PlantStatus status, const char *category, const char *message) {
    Fmi3Instance *inst = (Fmi3Instance *)env;
    if (inst->log) inst->log(inst->env, (fmi3Status)status, category, message);
}

#define PLANT(instance) (((Fmi3Instance *)(instance))->plant)
#define CHECK_INSTANCE(instance) \
    do { if (!(instance)) return fmi3Error; } while (0)

static fmi3Status unsupported(fmi3Instance instance, const char *fn) {
    if (instance) plant_log(PLANT(instance), PLANT_ERROR, "logStatusError", "%s is not supported by this FMU", fn);
    return fmi3Error;
}

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    (void)nCategories; (void)categories;
    CHECK_INSTANCE(instance);
    PLANT(instance)->logging_on = loggingOn;
    return fmi3OK;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)instanceName; (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn;
    if (logMessage) logMessage(instanceEnvironment, fmi3Error, "logStatusError", "this FMU supports Co-Simulation only");
    return NULL;
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                         fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
    (void)resourcePath; (void)visible; (void)eventModeUsed; (void)earlyReturnAllowed;
    (void)requiredIntermediateVariables; (void)nRequiredIntermediateVariables; (void)intermediateUpdate;
    if (!instantiationToken || strcmp(instantiationToken, INSTANTIATION_TOKEN) != 0) {
        if (logMessage)
            logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                       "instantiation token does not match this binary: rebuild the FMU");
        return NULL;
    }
    Fmi3Instance *inst = (Fmi3Instance *)calloc(1, sizeof(Fmi3Instance));
    if (!inst) return NULL;
    inst->env = instanceEnvironment;
    inst->log = logMessage;
    inst->plant = plant_new(instanceName, inst, forward_log, loggingOn);
    if (!inst->plant) {
        free(inst);
        return NULL;
    }
    return inst;
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                               fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage, fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instanceName; (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn;
    (void)clockUpdate; (void)lockPreemption; (void)unlockPreemption;
    if (logMessage) logMessage(instanceEnvironment, fmi3Error, "logStatusError", "this FMU supports Co-Simulation only");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance) {
    if (!instance) return;
    plant_free(PLANT(instance));
    free(instance);
}

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined, fmi3Float64 tolerance,
                                       fmi3Float64 startTime, fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    CHECK_INSTANCE(instance);
    return (fmi3Status)plant_enter_initialization(PLANT(instance), startTime);
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    CHECK_INSTANCE(instance);
    return (fmi3Status)plant_exit_initialization(PLANT(instance));
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) { return unsupported(instance, "fmi3EnterEventMode"); }

fmi3Status fmi3Terminate(fmi3Instance instance) {
    CHECK_INSTANCE(instance);
    return (fmi3Status)plant_terminate(PLANT(instance));
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    CHECK_INSTANCE(instance);
    return (fmi3Status)plant_reset(PLANT(instance));
}

/* ---- Float64: arrays by value reference, all-or-nothing on set ---- */

static fmi3Status values_count_error(Plant *p, size_t need, size_t given) {
    plant_log(p, PLANT_ERROR, "logStatusError", "%zu values expected for the value references given, %zu passed",
              need, given);
    return fmi3Error;
}

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, fmi3Float64 values[], size_t nValues) {
    CHECK_INSTANCE(instance);
    Plant *p = PLANT(instance);
    size_t pos = 0;
    for (size_t i = 0; i < nValueReferences; i++) {
        size_t len = plant_var_length(valueReferences[i]);
        if (len == 0) {
            plant_log(p, PLANT_ERROR, "logStatusError", "unknown Float64 value reference %u", valueReferences[i]);
            return fmi3Error;
        }
        if (pos + len > nValues) return values_count_error(p, pos + len, nValues);
        if (plant_get_float64(p, valueReferences[i], 0, len, values + pos) != PLANT_OK) return fmi3Error;
        pos += len;
    }
    return fmi3OK;
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                          size_t nValueReferences, const fmi3Float64 values[], size_t nValues) {
    CHECK_INSTANCE(instance);
    Plant *p = PLANT(instance);
    size_t pos = 0;
    for (size_t i = 0; i < nValueReferences; i++) {
        size_t len = plant_var_length(valueReferences[i]);
        if (len == 0) {
            plant_log(p, PLANT_ERROR, "logStatusError", "unknown Float64 value reference %u", valueReferences[i]);
            return fmi3Error;
        }
        if (pos + len > nValues) return values_count_error(p, pos + len, nValues);
        if (plant_check_float64(p, valueReferences[i], 0, len, values + pos) != PLANT_OK) return fmi3Error;
        pos += len;
    }
    if (pos != nValues) return values_count_error(p, pos, nValues);
    fmi3Status status = fmi3OK;
    pos = 0;
    for (size_t i = 0; i < nValueReferences; i++) {
        size_t len = plant_var_length(valueReferences[i]);
        if (plant_set_float64(p, valueReferences[i], 0, len, values + pos) == PLANT_WARNING) status = fmi3Warning;
        pos += len;
    }
    return status;
}

/* ---- integers and Booleans: seed (UInt64), substeps and electrostatics (Int32), noise (Boolean) ---- */

fmi3Status fmi3GetInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        fmi3Int32 values[], size_t nValues) {
    CHECK_INSTANCE(instance);
    if (nValues != nValueReferences) return values_count_error(PLANT(instance), nValueReferences, nValues);
    for (size_t i = 0; i < nValueReferences; i++) {
        int64_t v;
        if ((valueReferences[i] != VR_SUBSTEPS && valueReferences[i] != VR_ELECTROSTATICS) || plant_get_integer(PLANT(instance), valueReferences[i], &v) != PLANT_OK)
            return unsupported(instance, "fmi3GetInt32 on this value reference");
        values[i] = (fmi3Int32)v;
    }
    return fmi3OK;
}

fmi3Status fmi3SetInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        const fmi3Int32 values[], size_t nValues) {
    CHECK_INSTANCE(instance);
    if (nValues != nValueReferences) return values_count_error(PLANT(instance), nValueReferences, nValues);
    for (size_t i = 0; i < nValueReferences; i++) {
        if (valueReferences[i] != VR_SUBSTEPS && valueReferences[i] != VR_ELECTROSTATICS)
            return unsupported(instance, "fmi3SetInt32 on this value reference");
        if (plant_set_integer(PLANT(instance), valueReferences[i], values[i]) != PLANT_OK) return fmi3Error;
    }
    return fmi3OK;
}

fmi3Status fmi3GetUInt64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         fmi3UInt64 values[], size_t nValues) {
    CHECK_INSTANCE(instance);
    if (nValues != nValueReferences) return values_count_error(PLANT(instance), nValueReferences, nValues);
    for (size_t i = 0; i < nValueReferences; i++) {
        if (valueReferences[i] != VR_SEED) return unsupported(instance, "fmi3GetUInt64 on this value reference");
        values[i] = PLANT(instance)->seed;
    }
    return fmi3OK;
}

fmi3Status fmi3SetUInt64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         const fmi3UInt64 values[], size_t nValues) {
    CHECK_INSTANCE(instance);
    if (nValues != nValueReferences) return values_count_error(PLANT(instance), nValueReferences, nValues);
    for (size_t i = 0; i < nValueReferences; i++) {
        if (valueReferences[i] != VR_SEED) return unsupported(instance, "fmi3SetUInt64 on this value reference");
        if (plant_set_integer(PLANT(instance), VR_SEED, (int64_t)values[i]) != PLANT_OK) return fmi3Error;
    }
    return fmi3OK;
}

fmi3Status fmi3GetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          fmi3Boolean values[], size_t nValues) {
    CHECK_INSTANCE(instance);
    if (nValues != nValueReferences) return values_count_error(PLANT(instance), nValueReferences, nValues);
    for (size_t i = 0; i < nValueReferences; i++) {
        int v;
        if (plant_get_boolean(PLANT(instance), valueReferences[i], &v) != PLANT_OK) return fmi3Error;
        values[i] = v ? fmi3True : fmi3False;
    }
    return fmi3OK;
}

fmi3Status fmi3SetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          const fmi3Boolean values[], size_t nValues) {
    CHECK_INSTANCE(instance);
    if (nValues != nValueReferences) return values_count_error(PLANT(instance), nValueReferences, nValues);
    for (size_t i = 0; i < nValueReferences; i++)
        if (plant_set_boolean(PLANT(instance), valueReferences[i], values[i]) != PLANT_OK) return fmi3Error;
    return fmi3OK;
}

/* Types this FMU has no variables of. */
#define NO_VARIABLES(fn, T)                                                                                        \
    fmi3Status fn(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,  \
                  T values[], size_t nValues) {                                                                 \
        (void)valueReferences; (void)values; (void)nValues;                                                      \
        if (nValueReferences == 0) return fmi3OK;                                                               \
        return unsupported(instance, #fn " (no variables of this type)");                                        \
    }

NO_VARIABLES(fmi3GetFloat32, fmi3Float32)
NO_VARIABLES(fmi3GetInt8, fmi3Int8)
NO_VARIABLES(fmi3GetUInt8, fmi3UInt8)
NO_VARIABLES(fmi3GetInt16, fmi3Int16)
NO_VARIABLES(fmi3GetUInt16, fmi3UInt16)
NO_VARIABLES(fmi3GetUInt32, fmi3UInt32)
NO_VARIABLES(fmi3GetInt64, fmi3Int64)
NO_VARIABLES(fmi3GetString, fmi3String)
NO_VARIABLES(fmi3SetFloat32, const fmi3Float32)
NO_VARIABLES(fmi3SetInt8, const fmi3Int8)
NO_VARIABLES(fmi3SetUInt8, const fmi3UInt8)
NO_VARIABLES(fmi3SetInt16, const fmi3Int16)
NO_VARIABLES(fmi3SetUInt16, const fmi3UInt16)
NO_VARIABLES(fmi3SetUInt32, const fmi3UInt32)
NO_VARIABLES(fmi3SetInt64, const fmi3Int64)
NO_VARIABLES(fmi3SetString, const fmi3String)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         size_t valueSizes[], fmi3Binary values[], size_t nValues) {
    (void)valueReferences; (void)valueSizes; (void)values; (void)nValues;
    if (nValueReferences == 0) return fmi3OK;
    return unsupported(instance, "fmi3GetBinary");
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         const size_t valueSizes[], const fmi3Binary values[], size_t nValues) {
    (void)valueReferences; (void)valueSizes; (void)values; (void)nValues;
    if (nValueReferences == 0) return fmi3OK;
    return unsupported(instance, "fmi3SetBinary");
}

fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        fmi3Clock values[]) {
    (void)valueReferences; (void)values;
    if (nValueReferences == 0) return fmi3OK;
    return unsupported(instance, "fmi3GetClock");
}

fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        const fmi3Clock values[]) {
    (void)valueReferences; (void)values;
    if (nValueReferences == 0) return fmi3OK;
    return unsupported(instance, "fmi3SetClock");
}

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference valueReference,
                                               size_t *nDependencies) {
    (void)valueReference; (void)nDependencies;
    return unsupported(instance, "fmi3GetNumberOfVariableDependencies");
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[], fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[], fmi3DependencyKind dependencyKinds[],
                                       size_t nDependencies) {
    (void)dependent; (void)elementIndicesOfDependent; (void)independents; (void)elementIndicesOfIndependents;
    (void)dependencyKinds; (void)nDependencies;
    return unsupported(instance, "fmi3GetVariableDependencies");
}

/* ---- FMU state: the plant holds no pointers but its work memory, so a copy is a snapshot ---- */

fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    CHECK_INSTANCE(instance);
    if (!FMUState) return unsupported(instance, "fmi3GetFMUState with a NULL pointer");
    Plant *copy = plant_state_copy(PLANT(instance), (Plant *)*FMUState);
    if (!copy) return fmi3Error;
    *FMUState = copy;
    return fmi3OK;
}

fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
    CHECK_INSTANCE(instance);
    if (!FMUState) return unsupported(instance, "fmi3SetFMUState with a NULL state");
    plant_state_restore(PLANT(instance), (const Plant *)FMUState);
    return fmi3OK;
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    (void)instance;
    if (FMUState && *FMUState) {
        free(*FMUState);
        *FMUState = NULL;
    }
    return fmi3OK;
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size) {
    CHECK_INSTANCE(instance);
    (void)FMUState;
    if (!size) return fmi3Error;
    *size = plant_serialized_size();
    return fmi3OK;
}

fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState, fmi3Byte serializedState[], size_t size) {
    CHECK_INSTANCE(instance);
    return (fmi3Status)plant_serialize(PLANT(instance), (const Plant *)FMUState, serializedState, size);
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[], size_t size,
                                   fmi3FMUState *FMUState) {
    CHECK_INSTANCE(instance);
    if (!FMUState) return fmi3Error;
    return (fmi3Status)plant_deserialize(PLANT(instance), serializedState, size, (Plant **)FMUState);
}

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                        const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                        size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    CHECK_INSTANCE(instance);
    enum { MAX_VARS = 64 };
    unsigned uvar[MAX_VARS], kvar[MAX_VARS];
    size_t ufirst[MAX_VARS] = {0}, kfirst[MAX_VARS] = {0}, ucount[MAX_VARS], kcount[MAX_VARS];
    size_t nu_total = 0, nk_total = 0;
    if (nUnknowns > MAX_VARS || nKnowns > MAX_VARS)
        return unsupported(instance, "fmi3GetDirectionalDerivative with more than 64 variables at once");
    for (size_t i = 0; i < nUnknowns; i++) {
        uvar[i] = unknowns[i];
        ucount[i] = plant_var_length(unknowns[i]);
        nu_total += ucount[i];
    }
    for (size_t i = 0; i < nKnowns; i++) {
        kvar[i] = knowns[i];
        kcount[i] = plant_var_length(knowns[i]);
        nk_total += kcount[i];
    }
    if (nSeed != nk_total || nSensitivity != nu_total) {
        plant_log(PLANT(instance), PLANT_ERROR, "logStatusError",
                  "fmi3GetDirectionalDerivative: %zu seed and %zu sensitivity values given, the variables have %zu and %zu",
                  nSeed, nSensitivity, nk_total, nu_total);
        return fmi3Error;
    }
    return (fmi3Status)plant_directional_derivative(PLANT(instance), nUnknowns, uvar, ufirst, ucount, nKnowns, kvar,
                                                    kfirst, kcount, seed, sensitivity);
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                    const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                    size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed; (void)sensitivity;
    (void)nSensitivity;
    return unsupported(instance, "fmi3GetAdjointDerivative");
}

fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) { return unsupported(instance, "fmi3EnterConfigurationMode"); }
fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) { return unsupported(instance, "fmi3ExitConfigurationMode"); }

fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, fmi3Float64 intervals[], fmi3IntervalQualifier qualifiers[]) {
    (void)valueReferences; (void)nValueReferences; (void)intervals; (void)qualifiers;
    return unsupported(instance, "fmi3GetIntervalDecimal");
}

fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[],
                                   fmi3IntervalQualifier qualifiers[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions; (void)qualifiers;
    return unsupported(instance, "fmi3GetIntervalFraction");
}

fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, fmi3Float64 shifts[]) {
    (void)valueReferences; (void)nValueReferences; (void)shifts;
    return unsupported(instance, "fmi3GetShiftDecimal");
}

fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    return unsupported(instance, "fmi3GetShiftFraction");
}

fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, const fmi3Float64 intervals[]) {
    (void)valueReferences; (void)nValueReferences; (void)intervals;
    return unsupported(instance, "fmi3SetIntervalDecimal");
}

fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, const fmi3UInt64 counters[],
                                   const fmi3UInt64 resolutions[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    return unsupported(instance, "fmi3SetIntervalFraction");
}

fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, const fmi3Float64 shifts[]) {
    (void)valueReferences; (void)nValueReferences; (void)shifts;
    return unsupported(instance, "fmi3SetShiftDecimal");
}

fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    return unsupported(instance, "fmi3SetShiftFraction");
}

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) { return unsupported(instance, "fmi3EvaluateDiscreteStates"); }

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation, fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged, fmi3Boolean *nextEventTimeDefined,
                                    fmi3Float64 *nextEventTime) {
    (void)discreteStatesNeedUpdate; (void)terminateSimulation; (void)nominalsOfContinuousStatesChanged;
    (void)valuesOfContinuousStatesChanged; (void)nextEventTimeDefined; (void)nextEventTime;
    return unsupported(instance, "fmi3UpdateDiscreteStates");
}

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) { return unsupported(instance, "fmi3EnterContinuousTimeMode"); }

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint; (void)enterEventMode; (void)terminateSimulation;
    return unsupported(instance, "fmi3CompletedIntegratorStep");
}

fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) {
    (void)time;
    return unsupported(instance, "fmi3SetTime");
}

fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    (void)continuousStates; (void)nContinuousStates;
    return unsupported(instance, "fmi3SetContinuousStates");
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[],
                                             size_t nContinuousStates) {
    (void)derivatives; (void)nContinuousStates;
    return unsupported(instance, "fmi3GetContinuousStateDerivatives");
}

fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[], size_t nEventIndicators) {
    (void)eventIndicators; (void)nEventIndicators;
    return unsupported(instance, "fmi3GetEventIndicators");
}

fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[], size_t nContinuousStates) {
    (void)continuousStates; (void)nContinuousStates;
    return unsupported(instance, "fmi3GetContinuousStates");
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[], size_t nContinuousStates) {
    (void)nominals; (void)nContinuousStates;
    return unsupported(instance, "fmi3GetNominalsOfContinuousStates");
}

fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *nEventIndicators) {
    CHECK_INSTANCE(instance);
    *nEventIndicators = 0;
    return fmi3OK;
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *nContinuousStates) {
    CHECK_INSTANCE(instance);
    *nContinuousStates = 0;
    return fmi3OK;
}

fmi3Status fmi3EnterStepMode(fmi3Instance instance) { return unsupported(instance, "fmi3EnterStepMode"); }

fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                    size_t nValueReferences, const fmi3Int32 orders[], fmi3Float64 values[],
                                    size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)orders; (void)values; (void)nValues;
    return unsupported(instance, "fmi3GetOutputDerivatives");
}

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint, fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint, fmi3Boolean *eventHandlingNeeded,
                      fmi3Boolean *terminateSimulation, fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    (void)noSetFMUStatePriorToCurrentPoint;
    CHECK_INSTANCE(instance);
    Plant *p = PLANT(instance);
    if (eventHandlingNeeded) *eventHandlingNeeded = fmi3False;
    if (terminateSimulation) *terminateSimulation = fmi3False;
    if (earlyReturn) *earlyReturn = fmi3False;
    fmi3Status status = (fmi3Status)plant_do_step(p, currentCommunicationPoint, communicationStepSize);
    if (lastSuccessfulTime) *lastSuccessfulTime = p->time;
    return status;
}

fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime) {
    (void)clockReference; (void)activationTime;
    return unsupported(instance, "fmi3ActivateModelPartition");
}
