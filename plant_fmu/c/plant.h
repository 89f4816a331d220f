/* The plant instance shared by the FMI 3 and FMI 2 layers.
 *
 * The physics lives in the generated physics_gen.c (from plant_fmu/physics.py); sizes, value
 * references, parameter offsets and start values in the generated config.h. This file and plant.c
 * hold only what an FMU needs around the physics: variables, state checks, argument checks, the
 * fixed-step integrator with substeps and the seeded Euler-Maruyama noise.
 */
#ifndef NANOWIRE_PLANT_H
#define NANOWIRE_PLANT_H

#include <stddef.h>
#include <stdint.h>

#include "config.h"

/* Same numbers as fmi2Status and fmi3Status for OK .. Fatal. */
typedef enum { PLANT_OK = 0, PLANT_WARNING = 1, PLANT_DISCARD = 2, PLANT_ERROR = 3, PLANT_FATAL = 4 } PlantStatus;

typedef enum { PLANT_INSTANTIATED, PLANT_INITIALIZATION, PLANT_STEPPING, PLANT_TERMINATED } PlantMode;

typedef void (*PlantLogger)(void *env, PlantStatus status, const char *category, const char *message);

typedef struct {
    char name[128];
    void *env;
    PlantLogger logger;
    int logging_on;
    PlantMode mode;

    double time;
    double u[N_ELECTRODES];
    double ac_scale;
    double X[N_STATES];      /* x[n], y[n], theta[n] */
    double Ex[N_WIRES], Ey[N_WIRES];
    int fields_stale;        /* u changed since Ex, Ey were computed */
    double P[N_PARAMS];      /* physics parameters in the layout of plant_fmu/model.py */
    double x0[N_WIRES], y0[N_WIRES], theta0[N_WIRES];
    double u_bound;
    int noise;
    uint64_t seed;
    int32_t substeps;
    int32_t electrostatics;  /* 1: the conductors solved together; 0: isolated disks superposed */
    double C[N_COUPLING];    /* coupling: every conductor's mode amplitudes per volt, from P at init */

    uint64_t rng[4];
    int has_spare;
    double spare;
    double noise_st[N_WIRES], noise_sr[N_WIRES];

    /* CasADi work memory, allocated once */
    const double **arg;
    double **res;
    long long *iw;
    double *w;
} Plant;

Plant *plant_new(const char *name, void *env, PlantLogger logger, int logging_on);
void plant_free(Plant *p);
void plant_set_defaults(Plant *p);
void plant_log(Plant *p, PlantStatus status, const char *category, const char *fmt, ...);

PlantStatus plant_enter_initialization(Plant *p, double start_time);
PlantStatus plant_exit_initialization(Plant *p);
PlantStatus plant_do_step(Plant *p, double current_time, double step);
PlantStatus plant_terminate(Plant *p);
PlantStatus plant_reset(Plant *p);

/* Variables by variable id (the FMI 3 value reference); first/count select array elements. */
size_t plant_var_length(unsigned var);
PlantStatus plant_check_float64(Plant *p, unsigned var, size_t first, size_t count, const double *values);
PlantStatus plant_set_float64(Plant *p, unsigned var, size_t first, size_t count, const double *values);
PlantStatus plant_get_float64(Plant *p, unsigned var, size_t first, size_t count, double *values);
PlantStatus plant_set_integer(Plant *p, unsigned var, int64_t value);
PlantStatus plant_get_integer(Plant *p, unsigned var, int64_t *value);
PlantStatus plant_set_boolean(Plant *p, unsigned var, int value);
PlantStatus plant_get_boolean(Plant *p, unsigned var, int *value);

/* Directional derivative of outputs (x, y, theta: 0; Ex, Ey) with respect to the inputs (u;
 * ac_scale: 0), for lists of variables with element ranges; seed and sensitivity in that order. */
PlantStatus plant_directional_derivative(Plant *p, size_t n_unknown, const unsigned *uvar, const size_t *ufirst,
                                         const size_t *ucount, size_t n_known, const unsigned *kvar,
                                         const size_t *kfirst, const size_t *kcount, const double *seed,
                                         double *sensitivity);

/* FMU state: a snapshot (a Plant without identity or work memory), restored into an instance;
 * serialised with a header that ties it to this build. */
Plant *plant_state_copy(const Plant *p, Plant *into);
void plant_state_restore(Plant *dst, const Plant *state);
size_t plant_serialized_size(void);
PlantStatus plant_serialize(Plant *log_to, const Plant *state, unsigned char *buffer, size_t size);
PlantStatus plant_deserialize(Plant *log_to, const unsigned char *buffer, size_t size, Plant **state);

#endif
