/* Plant instance: variables, checks, fixed-step RK4 with substeps, seeded Euler-Maruyama noise. */
#include "plant.h"

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "physics_gen.h"

static const double DEF_ZETA_PAR[N_WIRES] = DEFAULT_ZETA_PAR;
static const double DEF_ZETA_PERP[N_WIRES] = DEFAULT_ZETA_PERP;
static const double DEF_EPSILON[N_WIRES] = DEFAULT_EPSILON;
static const double DEF_KAPPA[N_WIRES] = DEFAULT_KAPPA;
static const double DEF_LENGTH[N_WIRES] = DEFAULT_LENGTH;
static const double DEF_DIAMETER[N_WIRES] = DEFAULT_DIAMETER;
static const double DEF_X0[N_WIRES] = DEFAULT_X0;
static const double DEF_Y0[N_WIRES] = DEFAULT_Y0;
static const double DEF_THETA0[N_WIRES] = DEFAULT_THETA0;

void plant_log(Plant *p, PlantStatus status, const char *category, const char *fmt, ...) {
    char buf[512];
    va_list ap;
    if (!p->logger) return;
    /* Warnings and errors always carry their reason; chatter only when asked for. */
    if (status == PLANT_OK && !p->logging_on) return;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    p->logger(p->env, status, category, buf);
}

/* ---- seeded normal generator: xoshiro256** seeded by splitmix64, Box-Muller pairs ---- */

static uint64_t splitmix64(uint64_t *s) {
    uint64_t z = (*s += 0x9e3779b97f4a7c15ULL);
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
    return z ^ (z >> 31);
}

static uint64_t rotl(uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }

static uint64_t xoshiro_next(uint64_t s[4]) {
    uint64_t result = rotl(s[1] * 5, 7) * 9;
    uint64_t t = s[1] << 17;
    s[2] ^= s[0];
    s[3] ^= s[1];
    s[1] ^= s[2];
    s[0] ^= s[3];
    s[2] ^= t;
    s[3] = rotl(s[3], 45);
    return result;
}

static void rng_seed(Plant *p) {
    uint64_t s = p->seed;
    for (int i = 0; i < 4; i++) p->rng[i] = splitmix64(&s);
    p->has_spare = 0;
}

static double uniform_open(Plant *p) { /* in (0, 1) */
    return ((double)(xoshiro_next(p->rng) >> 11) + 0.5) * (1.0 / 9007199254740992.0);
}

static double normal(Plant *p) {
    if (p->has_spare) {
        p->has_spare = 0;
        return p->spare;
    }
    double r = sqrt(-2.0 * log(uniform_open(p)));
    double phi = 6.283185307179586 * uniform_open(p);
    p->spare = r * sin(phi);
    p->has_spare = 1;
    return r * cos(phi);
}

/* ---- life cycle ---- */

static size_t max_sz(size_t a, long long b) { return a > (size_t)b ? a : (size_t)b; }

Plant *plant_new(const char *name, void *env, PlantLogger logger, int logging_on) {
    Plant *p = (Plant *)calloc(1, sizeof(Plant));
    if (!p) return NULL;
    snprintf(p->name, sizeof p->name, "%s", name ? name : "plant");
    p->env = env;
    p->logger = logger;
    p->logging_on = logging_on;

    size_t n_arg = 0, n_res = 0, n_iw = 0, n_w = 0;
    long long a, r, i, w;
    plant_rk4_work(&a, &r, &i, &w);
    n_arg = max_sz(n_arg, a); n_res = max_sz(n_res, r); n_iw = max_sz(n_iw, i); n_w = max_sz(n_w, w);
    plant_fields_work(&a, &r, &i, &w);
    n_arg = max_sz(n_arg, a); n_res = max_sz(n_res, r); n_iw = max_sz(n_iw, i); n_w = max_sz(n_w, w);
    plant_fields_jvp_work(&a, &r, &i, &w);
    n_arg = max_sz(n_arg, a); n_res = max_sz(n_res, r); n_iw = max_sz(n_iw, i); n_w = max_sz(n_w, w);
    plant_noise_work(&a, &r, &i, &w);
    n_arg = max_sz(n_arg, a); n_res = max_sz(n_res, r); n_iw = max_sz(n_iw, i); n_w = max_sz(n_w, w);
    plant_stiffness_work(&a, &r, &i, &w);
    n_arg = max_sz(n_arg, a); n_res = max_sz(n_res, r); n_iw = max_sz(n_iw, i); n_w = max_sz(n_w, w);
    plant_coupling_work(&a, &r, &i, &w);
    n_arg = max_sz(n_arg, a); n_res = max_sz(n_res, r); n_iw = max_sz(n_iw, i); n_w = max_sz(n_w, w);
    p->arg = (const double **)calloc(n_arg + 1, sizeof(double *));
    p->res = (double **)calloc(n_res + 1, sizeof(double *));
    p->iw = (long long *)calloc(n_iw + 1, sizeof(long long));
    p->w = (double *)calloc(n_w + 1, sizeof(double));
    if (!p->arg || !p->res || !p->iw || !p->w) {
        plant_free(p);
        return NULL;
    }
    plant_set_defaults(p);
    return p;
}

void plant_free(Plant *p) {
    if (!p) return;
    free((void *)p->arg);
    free(p->res);
    free(p->iw);
    free(p->w);
    free(p);
}

void plant_set_defaults(Plant *p) {
    p->mode = PLANT_INSTANTIATED;
    p->time = 0.0;
    memset(p->u, 0, sizeof p->u);
    p->ac_scale = 1.0;
    memcpy(p->P + OFF_ZETA_PAR, DEF_ZETA_PAR, sizeof DEF_ZETA_PAR);
    memcpy(p->P + OFF_ZETA_PERP, DEF_ZETA_PERP, sizeof DEF_ZETA_PERP);
    memcpy(p->P + OFF_EPSILON, DEF_EPSILON, sizeof DEF_EPSILON);
    memcpy(p->P + OFF_KAPPA, DEF_KAPPA, sizeof DEF_KAPPA);
    memcpy(p->P + OFF_LENGTH, DEF_LENGTH, sizeof DEF_LENGTH);
    memcpy(p->P + OFF_DIAMETER, DEF_DIAMETER, sizeof DEF_DIAMETER);
    p->P[OFF_VISCOSITY] = DEFAULT_VISCOSITY;
    p->P[OFF_RELATIVE_PERMITTIVITY] = DEFAULT_RELATIVE_PERMITTIVITY;
    p->P[OFF_TEMPERATURE] = DEFAULT_TEMPERATURE;
    p->P[OFF_HEIGHT] = DEFAULT_HEIGHT;
    p->P[OFF_PITCH] = DEFAULT_PITCH;
    p->P[OFF_ELECTRODE_RADIUS] = DEFAULT_ELECTRODE_RADIUS;
    p->P[OFF_OMEGA_AC] = DEFAULT_OMEGA_AC;
    p->P[OFF_AC_ELECTRODE_RADIUS] = DEFAULT_AC_ELECTRODE_RADIUS;
    p->P[OFF_AC_ELECTRODE_GAP] = DEFAULT_AC_ELECTRODE_GAP;
    p->P[OFF_COVER_HEIGHT] = DEFAULT_COVER_HEIGHT;
    memcpy(p->x0, DEF_X0, sizeof DEF_X0);
    memcpy(p->y0, DEF_Y0, sizeof DEF_Y0);
    memcpy(p->theta0, DEF_THETA0, sizeof DEF_THETA0);
    p->u_bound = DEFAULT_U_BOUND;
    p->noise = DEFAULT_NOISE;
    p->seed = DEFAULT_SEED;
    p->substeps = DEFAULT_SUBSTEPS;
    p->electrostatics = DEFAULT_ELECTROSTATICS;
    memset(p->C, 0, sizeof p->C);
    for (int i = 0; i < N_WIRES; i++) {
        p->X[i] = p->x0[i];
        p->X[N_WIRES + i] = p->y0[i];
        p->X[2 * N_WIRES + i] = p->theta0[i];
    }
    memset(p->Ex, 0, sizeof p->Ex);
    memset(p->Ey, 0, sizeof p->Ey);
}

/* RK4 must resolve the fastest heading relaxation, kappa (eps/mu) |E|^2 at strong fields: the
 * substeps of a step are the parameter's, or as many as keep h * rate <= STIFF_H_RATE, whichever
 * is more (so weak fields cost nothing extra). The rate is taken at the step's start; the rule
 * and its constants are plant_fmu.model.substeps_for's (config.h). */

static int stiff_substeps(Plant *p, double step) {
    double rate = 0.0, s_ac = p->ac_scale;
    p->arg[0] = p->X;
    p->arg[1] = p->u;
    p->arg[2] = &s_ac;
    p->arg[3] = p->P;
    p->arg[4] = p->C;
    p->res[0] = &rate;
    plant_stiffness(p->arg, p->res, p->iw, p->w, 0);
    double need = ceil(step * rate / STIFF_H_RATE);
    if (!(need > p->substeps)) return p->substeps;  /* also for a NaN rate */
    if (need > MAX_SUBSTEPS) {
        plant_log(p, PLANT_WARNING, "logStatusWarning",
                  "the headings relax at %g 1/s: %g substeps would resolve it, %d are taken", rate, need,
                  MAX_SUBSTEPS);
        return MAX_SUBSTEPS;
    }
    return (int)need;
}

static void compute_fields(Plant *p) {
    p->arg[0] = p->X;
    p->arg[1] = p->u;
    p->arg[2] = p->P;
    p->arg[3] = p->C;
    p->res[0] = p->Ex;
    p->res[1] = p->Ey;
    plant_fields(p->arg, p->res, p->iw, p->w, 0);
    p->fields_stale = 0;
}

PlantStatus plant_enter_initialization(Plant *p, double start_time) {
    if (p->mode != PLANT_INSTANTIATED) {
        plant_log(p, PLANT_ERROR, "logStatusError", "enterInitializationMode is only allowed after instantiation or reset");
        return PLANT_ERROR;
    }
    if (!isfinite(start_time)) {
        plant_log(p, PLANT_ERROR, "logStatusError", "start time must be finite, got %g", start_time);
        return PLANT_ERROR;
    }
    p->time = start_time;
    p->mode = PLANT_INITIALIZATION;
    return PLANT_OK;
}

/* Parameters that no physical device has: reject with the reason and how to fix it. */
static PlantStatus check_parameters(Plant *p) {
    struct { const char *name; double value; } positive[] = {
        {"viscosity", p->P[OFF_VISCOSITY]},
        {"relative_permittivity", p->P[OFF_RELATIVE_PERMITTIVITY]},
        {"temperature", p->P[OFF_TEMPERATURE]},
        {"height", p->P[OFF_HEIGHT]},
        {"pitch", p->P[OFF_PITCH]},
        {"electrode_radius", p->P[OFF_ELECTRODE_RADIUS]},
        {"ac_electrode_radius", p->P[OFF_AC_ELECTRODE_RADIUS]},
        {"ac_electrode_gap", p->P[OFF_AC_ELECTRODE_GAP]},
        {"cover_height", p->P[OFF_COVER_HEIGHT]},
        {"u_bound", p->u_bound},
    };
    for (size_t k = 0; k < sizeof positive / sizeof positive[0]; k++) {
        if (!(positive[k].value > 0.0) || !isfinite(positive[k].value)) {
            plant_log(p, PLANT_ERROR, "logStatusError", "parameter %s must be finite and > 0, got %g",
                      positive[k].name, positive[k].value);
            return PLANT_ERROR;
        }
    }
    if (!(2.0 * p->P[OFF_ELECTRODE_RADIUS] < p->P[OFF_PITCH])) {
        plant_log(p, PLANT_ERROR, "logStatusError",
                  "electrode_radius %g m must be less than half the pitch %g m (electrodes would overlap)",
                  p->P[OFF_ELECTRODE_RADIUS], p->P[OFF_PITCH]);
        return PLANT_ERROR;
    }
    if (p->electrostatics == 1 && !CAN_SOLVE) {
        plant_log(p, PLANT_ERROR, "logStatusError",
                  "this FMU's %d conductors are more than its electrostatics solve handles: set electrostatics = 0 "
                  "(isolated disks superposed)", N_DISKS);
        return PLANT_ERROR;
    }
    if (HAS_COVER && !(p->P[OFF_COVER_HEIGHT] > p->P[OFF_HEIGHT])) {
        plant_log(p, PLANT_ERROR, "logStatusError",
                  "cover_height %g m must be above the wires' height %g m (the wires move under the cover)",
                  p->P[OFF_COVER_HEIGHT], p->P[OFF_HEIGHT]);
        return PLANT_ERROR;
    }
    if (!isfinite(p->P[OFF_OMEGA_AC])) {
        plant_log(p, PLANT_ERROR, "logStatusError", "parameter omega_ac must be finite");
        return PLANT_ERROR;
    }
    if (p->substeps < 1 || p->substeps > 100000) {
        plant_log(p, PLANT_ERROR, "logStatusError", "parameter substeps must be in 1..100000, got %d", (int)p->substeps);
        return PLANT_ERROR;
    }
    for (int i = 0; i < N_WIRES; i++) {
        double len = p->P[OFF_LENGTH + i], dia = p->P[OFF_DIAMETER + i];
        if (!(dia > 0.0) || !(len > dia) || !isfinite(len)) {
            plant_log(p, PLANT_ERROR, "logStatusError",
                      "wire %d: need length > diameter > 0, got length %g m, diameter %g m", i + 1, len, dia);
            return PLANT_ERROR;
        }
        if (!(p->P[OFF_KAPPA + i] >= 0.0) || !isfinite(p->P[OFF_KAPPA + i])) {
            plant_log(p, PLANT_ERROR, "logStatusError", "wire %d: kappa must be finite and >= 0, got %g", i + 1,
                      p->P[OFF_KAPPA + i]);
            return PLANT_ERROR;
        }
        double fin[] = {p->P[OFF_ZETA_PAR + i], p->P[OFF_ZETA_PERP + i], p->P[OFF_EPSILON + i], p->x0[i], p->y0[i], p->theta0[i]};
        for (size_t k = 0; k < sizeof fin / sizeof fin[0]; k++) {
            if (!isfinite(fin[k])) {
                plant_log(p, PLANT_ERROR, "logStatusError", "wire %d: parameters must be finite", i + 1);
                return PLANT_ERROR;
            }
        }
    }
    return PLANT_OK;
}

PlantStatus plant_exit_initialization(Plant *p) {
    if (p->mode != PLANT_INITIALIZATION) {
        plant_log(p, PLANT_ERROR, "logStatusError", "exitInitializationMode is only allowed in initialization mode");
        return PLANT_ERROR;
    }
    /* On a bad parameter the instance stays in initialization mode, so the caller can fix it. */
    if (check_parameters(p) != PLANT_OK) return PLANT_ERROR;
    for (int i = 0; i < N_WIRES; i++) {
        p->X[i] = p->x0[i];
        p->X[N_WIRES + i] = p->y0[i];
        p->X[2 * N_WIRES + i] = p->theta0[i];
    }
    p->arg[0] = p->P;
    p->res[0] = p->noise_st;
    p->res[1] = p->noise_sr;
    plant_noise(p->arg, p->res, p->iw, p->w, 0);
    /* the coupling depends only on the geometry: solved once here, for every step after */
    double model = (double)p->electrostatics;
    p->arg[0] = p->P;
    p->arg[1] = &model;
    p->res[0] = p->C;
    plant_coupling(p->arg, p->res, p->iw, p->w, 0);
    for (int k = 0; k < N_COUPLING; k++) {
        if (!isfinite(p->C[k])) {
            plant_log(p, PLANT_ERROR, "logStatusError",
                      "the electrostatics of this geometry could not be solved (pitch %g m, radius %g m)",
                      p->P[OFF_PITCH], p->P[OFF_ELECTRODE_RADIUS]);
            return PLANT_ERROR;
        }
    }
    rng_seed(p);
    compute_fields(p);
    p->mode = PLANT_STEPPING;
    return PLANT_OK;
}

PlantStatus plant_do_step(Plant *p, double current_time, double step) {
    double x[N_STATES], xn[N_STATES];
    if (p->mode != PLANT_STEPPING) {
        plant_log(p, PLANT_ERROR, "logStatusError", "doStep is only allowed after exitInitializationMode");
        return PLANT_ERROR;
    }
    if (!(step > 0.0) || !isfinite(step)) {
        plant_log(p, PLANT_ERROR, "logStatusError", "communication step size must be finite and > 0, got %g", step);
        return PLANT_ERROR;
    }
    if (fabs(current_time - p->time) > 1e-9 * (1.0 + fabs(p->time))) {
        plant_log(p, PLANT_ERROR, "logStatusError", "currentCommunicationPoint %.17g differs from the FMU time %.17g",
                  current_time, p->time);
        return PLANT_ERROR;
    }
    double s_ac = p->ac_scale;
    int substeps = stiff_substeps(p, step);
    double h = step / substeps, sqrt_h = sqrt(h);
    memcpy(x, p->X, sizeof x);
    for (int k = 0; k < substeps; k++) {
        p->arg[0] = x;
        p->arg[1] = p->u;
        p->arg[2] = &s_ac;
        p->arg[3] = p->P;
        p->arg[4] = &h;
        p->arg[5] = p->C;
        p->res[0] = xn;
        plant_rk4(p->arg, p->res, p->iw, p->w, 0);
        if (p->noise) {
            for (int i = 0; i < N_WIRES; i++) {
                xn[i] += p->noise_st[i] * sqrt_h * normal(p);
                xn[N_WIRES + i] += p->noise_st[i] * sqrt_h * normal(p);
                xn[2 * N_WIRES + i] += p->noise_sr[i] * sqrt_h * normal(p);
            }
        }
        memcpy(x, xn, sizeof x);
    }
    for (int i = 0; i < N_STATES; i++) {
        if (!isfinite(x[i])) {
            plant_log(p, PLANT_ERROR, "logStatusError",
                      "state %d became non-finite during the step from t = %g s; the step was not applied", i, p->time);
            return PLANT_ERROR;
        }
    }
    memcpy(p->X, x, sizeof x);
    p->time += step;
    compute_fields(p);
    return PLANT_OK;
}

PlantStatus plant_terminate(Plant *p) {
    if (p->mode != PLANT_STEPPING && p->mode != PLANT_INITIALIZATION) {
        plant_log(p, PLANT_ERROR, "logStatusError", "terminate is only allowed after initialization");
        return PLANT_ERROR;
    }
    p->mode = PLANT_TERMINATED;
    return PLANT_OK;
}

PlantStatus plant_reset(Plant *p) {
    plant_set_defaults(p);
    return PLANT_OK;
}

/* ---- variables ---- */

typedef enum { KIND_INPUT, KIND_OUTPUT, KIND_PARAMETER, KIND_TIME } VarKind;

static double *float64_slot(Plant *p, unsigned var, size_t *len, VarKind *kind) {
    switch (var) {
    case VR_TIME: *len = 1; *kind = KIND_TIME; return &p->time;
    case VR_U: *len = N_ELECTRODES; *kind = KIND_INPUT; return p->u;
    case VR_AC_SCALE: *len = 1; *kind = KIND_INPUT; return &p->ac_scale;
    case VR_X: *len = N_WIRES; *kind = KIND_OUTPUT; return p->X;
    case VR_Y: *len = N_WIRES; *kind = KIND_OUTPUT; return p->X + N_WIRES;
    case VR_THETA: *len = N_WIRES; *kind = KIND_OUTPUT; return p->X + 2 * N_WIRES;
    case VR_EX: *len = N_WIRES; *kind = KIND_OUTPUT; return p->Ex;
    case VR_EY: *len = N_WIRES; *kind = KIND_OUTPUT; return p->Ey;
    case VR_ZETA_PAR: *len = N_WIRES; *kind = KIND_PARAMETER; return p->P + OFF_ZETA_PAR;
    case VR_ZETA_PERP: *len = N_WIRES; *kind = KIND_PARAMETER; return p->P + OFF_ZETA_PERP;
    case VR_EPSILON: *len = N_WIRES; *kind = KIND_PARAMETER; return p->P + OFF_EPSILON;
    case VR_KAPPA: *len = N_WIRES; *kind = KIND_PARAMETER; return p->P + OFF_KAPPA;
    case VR_LENGTH: *len = N_WIRES; *kind = KIND_PARAMETER; return p->P + OFF_LENGTH;
    case VR_DIAMETER: *len = N_WIRES; *kind = KIND_PARAMETER; return p->P + OFF_DIAMETER;
    case VR_X0: *len = N_WIRES; *kind = KIND_PARAMETER; return p->x0;
    case VR_Y0: *len = N_WIRES; *kind = KIND_PARAMETER; return p->y0;
    case VR_THETA0: *len = N_WIRES; *kind = KIND_PARAMETER; return p->theta0;
    case VR_VISCOSITY: *len = 1; *kind = KIND_PARAMETER; return p->P + OFF_VISCOSITY;
    case VR_RELATIVE_PERMITTIVITY: *len = 1; *kind = KIND_PARAMETER; return p->P + OFF_RELATIVE_PERMITTIVITY;
    case VR_TEMPERATURE: *len = 1; *kind = KIND_PARAMETER; return p->P + OFF_TEMPERATURE;
    case VR_HEIGHT: *len = 1; *kind = KIND_PARAMETER; return p->P + OFF_HEIGHT;
    case VR_PITCH: *len = 1; *kind = KIND_PARAMETER; return p->P + OFF_PITCH;
    case VR_ELECTRODE_RADIUS: *len = 1; *kind = KIND_PARAMETER; return p->P + OFF_ELECTRODE_RADIUS;
    case VR_OMEGA_AC: *len = 1; *kind = KIND_PARAMETER; return p->P + OFF_OMEGA_AC;
    case VR_AC_ELECTRODE_RADIUS: *len = 1; *kind = KIND_PARAMETER; return p->P + OFF_AC_ELECTRODE_RADIUS;
    case VR_AC_ELECTRODE_GAP: *len = 1; *kind = KIND_PARAMETER; return p->P + OFF_AC_ELECTRODE_GAP;
    case VR_COVER_HEIGHT: *len = 1; *kind = KIND_PARAMETER; return p->P + OFF_COVER_HEIGHT;
    case VR_U_BOUND: *len = 1; *kind = KIND_PARAMETER; return &p->u_bound;
    default: *len = 0; return NULL;
    }
}

size_t plant_var_length(unsigned var) {
    static Plant probe; /* only addresses are taken */
    size_t len = 0;
    VarKind kind;
    if (float64_slot(&probe, var, &len, &kind)) return len;
    if (var == VR_NOISE || var == VR_SEED || var == VR_SUBSTEPS || var == VR_ELECTROSTATICS) return 1;
    return 0;
}

static PlantStatus check_settable(Plant *p, unsigned var, VarKind kind) {
    if (p->mode == PLANT_TERMINATED) {
        plant_log(p, PLANT_ERROR, "logStatusError", "variable %u cannot be set after terminate", var);
        return PLANT_ERROR;
    }
    if (kind == KIND_OUTPUT || kind == KIND_TIME) {
        plant_log(p, PLANT_ERROR, "logStatusError", "variable %u is an output and cannot be set", var);
        return PLANT_ERROR;
    }
    if (kind == KIND_PARAMETER && p->mode == PLANT_STEPPING && !IS_TUNABLE(var)) {
        plant_log(p, PLANT_ERROR, "logStatusError",
                  "parameter %u is fixed: set it before exitInitializationMode (or reset the instance)", var);
        return PLANT_ERROR;
    }
    return PLANT_OK;
}

PlantStatus plant_check_float64(Plant *p, unsigned var, size_t first, size_t count, const double *values) {
    size_t len;
    VarKind kind;
    if (!float64_slot(p, var, &len, &kind)) {
        plant_log(p, PLANT_ERROR, "logStatusError", "unknown Float64 value reference %u", var);
        return PLANT_ERROR;
    }
    if (first + count > len) {
        plant_log(p, PLANT_ERROR, "logStatusError", "variable %u has %zu elements, %zu given", var, len, first + count);
        return PLANT_ERROR;
    }
    if (check_settable(p, var, kind) != PLANT_OK) return PLANT_ERROR;
    for (size_t k = 0; k < count; k++) {
        if (!isfinite(values[k])) {
            plant_log(p, PLANT_ERROR, "logStatusError",
                      "rejected non-finite value %g for variable %u element %zu; nothing was set", values[k], var,
                      first + k + 1);
            return PLANT_ERROR;
        }
    }
    /* in initialization mode exitInitializationMode checks kappa with the other parameters */
    if (var == VR_KAPPA && p->mode == PLANT_STEPPING) {
        for (size_t k = 0; k < count; k++) {
            if (!(values[k] >= 0.0)) {
                plant_log(p, PLANT_ERROR, "logStatusError", "wire %zu: kappa must be >= 0, got %g; nothing was set",
                          first + k + 1, values[k]);
                return PLANT_ERROR;
            }
        }
    }
    if (var == VR_U_BOUND && !(values[0] > 0.0)) {
        plant_log(p, PLANT_ERROR, "logStatusError", "u_bound must be > 0, got %g; nothing was set", values[0]);
        return PLANT_ERROR;
    }
    if (var == VR_AC_SCALE && values[0] < 0.0) {
        plant_log(p, PLANT_ERROR, "logStatusError", "ac_scale must be >= 0, got %g; nothing was set", values[0]);
        return PLANT_ERROR;
    }
    return PLANT_OK;
}

/* Voltages u[first .. first + count) beyond +-u_bound are saturated, each with a warning. */
static PlantStatus saturate_voltages(Plant *p, size_t first, size_t count) {
    PlantStatus status = PLANT_OK;
    for (size_t k = first; k < first + count; k++) {
        if (fabs(p->u[k]) > p->u_bound) {
            double sat = p->u[k] > 0 ? p->u_bound : -p->u_bound;
            plant_log(p, PLANT_WARNING, "logStatusWarning",
                      "voltage %g V on electrode %zu exceeds the amplifier bound %g V; saturated to %g V", p->u[k],
                      k + 1, p->u_bound, sat);
            p->u[k] = sat;
            status = PLANT_WARNING;
        }
    }
    return status;
}

PlantStatus plant_set_float64(Plant *p, unsigned var, size_t first, size_t count, const double *values) {
    size_t len;
    VarKind kind;
    double *slot = float64_slot(p, var, &len, &kind);
    memcpy(slot + first, values, count * sizeof(double));
    if (var == VR_U) {
        p->fields_stale = 1;
        return saturate_voltages(p, first, count);
    }
    if (var == VR_U_BOUND) return saturate_voltages(p, 0, N_ELECTRODES); /* voltages set before it, too */
    return PLANT_OK;
}

PlantStatus plant_get_float64(Plant *p, unsigned var, size_t first, size_t count, double *values) {
    size_t len;
    VarKind kind;
    /* Ex, Ey feed through from u: after a new u, before the next step, they are the new u's */
    if ((var == VR_EX || var == VR_EY) && p->fields_stale && p->mode != PLANT_INSTANTIATED) compute_fields(p);
    double *slot = float64_slot(p, var, &len, &kind);
    if (!slot) {
        plant_log(p, PLANT_ERROR, "logStatusError", "unknown Float64 value reference %u", var);
        return PLANT_ERROR;
    }
    if (first + count > len) {
        plant_log(p, PLANT_ERROR, "logStatusError", "variable %u has %zu elements, %zu asked", var, len, first + count);
        return PLANT_ERROR;
    }
    memcpy(values, slot + first, count * sizeof(double));
    return PLANT_OK;
}

PlantStatus plant_set_integer(Plant *p, unsigned var, int64_t value) {
    if (var != VR_SEED && var != VR_SUBSTEPS && var != VR_ELECTROSTATICS) {
        plant_log(p, PLANT_ERROR, "logStatusError", "unknown integer value reference %u", var);
        return PLANT_ERROR;
    }
    if (check_settable(p, var, KIND_PARAMETER) != PLANT_OK) return PLANT_ERROR;
    if (var == VR_SEED) {
        p->seed = (uint64_t)value;
    } else if (var == VR_ELECTROSTATICS) {
        if (value != 0 && value != 1) {
            plant_log(p, PLANT_ERROR, "logStatusError",
                      "electrostatics must be 1 (the conductors solved together) or 0 (isolated disks superposed), got %lld",
                      (long long)value);
            return PLANT_ERROR;
        }
        p->electrostatics = (int32_t)value;
    } else {
        if (value < 1 || value > 100000) {
            plant_log(p, PLANT_ERROR, "logStatusError", "substeps must be in 1..100000, got %lld", (long long)value);
            return PLANT_ERROR;
        }
        p->substeps = (int32_t)value;
    }
    return PLANT_OK;
}

PlantStatus plant_get_integer(Plant *p, unsigned var, int64_t *value) {
    if (var == VR_SEED) *value = (int64_t)p->seed;
    else if (var == VR_SUBSTEPS) *value = p->substeps;
    else if (var == VR_ELECTROSTATICS) *value = p->electrostatics;
    else {
        plant_log(p, PLANT_ERROR, "logStatusError", "unknown integer value reference %u", var);
        return PLANT_ERROR;
    }
    return PLANT_OK;
}

PlantStatus plant_set_boolean(Plant *p, unsigned var, int value) {
    if (var != VR_NOISE) {
        plant_log(p, PLANT_ERROR, "logStatusError", "unknown Boolean value reference %u", var);
        return PLANT_ERROR;
    }
    if (check_settable(p, var, KIND_PARAMETER) != PLANT_OK) return PLANT_ERROR;
    p->noise = value ? 1 : 0;
    return PLANT_OK;
}

PlantStatus plant_get_boolean(Plant *p, unsigned var, int *value) {
    if (var != VR_NOISE) {
        plant_log(p, PLANT_ERROR, "logStatusError", "unknown Boolean value reference %u", var);
        return PLANT_ERROR;
    }
    *value = p->noise;
    return PLANT_OK;
}

/* ---- FMU state: snapshots and their serialised form ------------------------------------------ */

/* A snapshot is a Plant whose identity and work memory are not used: the plant holds no other
 * pointers, so a copy is the whole state (time, states, inputs, parameters, mode, RNG). */
Plant *plant_state_copy(const Plant *p, Plant *into) {
    Plant *copy = into ? into : (Plant *)malloc(sizeof(Plant));
    if (!copy) return NULL;
    memcpy(copy, p, sizeof(Plant));
    copy->env = NULL;
    copy->logger = NULL;
    copy->arg = NULL;
    copy->res = NULL;
    copy->iw = NULL;
    copy->w = NULL;
    return copy;
}

void plant_state_restore(Plant *dst, const Plant *state) {
    Plant keep = *dst; /* this instance's identity and work memory stay */
    memcpy(dst, state, sizeof(Plant));
    memcpy(dst->name, keep.name, sizeof keep.name);
    dst->env = keep.env;
    dst->logger = keep.logger;
    dst->logging_on = keep.logging_on;
    dst->arg = keep.arg;
    dst->res = keep.res;
    dst->iw = keep.iw;
    dst->w = keep.w;
}

/* Serialised: magic, format version, this build's instantiation token (a state fits only the
 * binary it came from: same structure, same layout), then the snapshot's bytes. */
#define STATE_MAGIC "NWPLANT"
#define STATE_VERSION 1u
#define STATE_TOKEN_BYTES 64

typedef struct {
    char magic[8];
    uint32_t version;
    uint32_t plant_bytes;
    char token[STATE_TOKEN_BYTES];
} StateHeader;

size_t plant_serialized_size(void) { return sizeof(StateHeader) + sizeof(Plant); }

PlantStatus plant_serialize(Plant *log_to, const Plant *state, unsigned char *buffer, size_t size) {
    if (!state || !buffer || size < plant_serialized_size()) {
        plant_log(log_to, PLANT_ERROR, "logStatusError", "serialise: a state and a buffer of %zu bytes are needed",
                  plant_serialized_size());
        return PLANT_ERROR;
    }
    StateHeader h;
    memset(&h, 0, sizeof h);
    memcpy(h.magic, STATE_MAGIC, sizeof STATE_MAGIC);
    h.version = STATE_VERSION;
    h.plant_bytes = (uint32_t)sizeof(Plant);
    snprintf(h.token, sizeof h.token, "%s", INSTANTIATION_TOKEN);
    Plant clean;
    plant_state_copy(state, &clean); /* no pointers in the bytes */
    memcpy(buffer, &h, sizeof h);
    memcpy(buffer + sizeof h, &clean, sizeof clean);
    return PLANT_OK;
}

PlantStatus plant_deserialize(Plant *log_to, const unsigned char *buffer, size_t size, Plant **state) {
    StateHeader h;
    if (!buffer || !state || size != plant_serialized_size()) {
        plant_log(log_to, PLANT_ERROR, "logStatusError",
                  "deserialise: expected %zu bytes of a serialised plant state, got %zu", plant_serialized_size(), size);
        return PLANT_ERROR;
    }
    memcpy(&h, buffer, sizeof h);
    h.token[STATE_TOKEN_BYTES - 1] = '\0';
    if (memcmp(h.magic, STATE_MAGIC, sizeof STATE_MAGIC) != 0 || h.version != STATE_VERSION ||
        h.plant_bytes != sizeof(Plant)) {
        plant_log(log_to, PLANT_ERROR, "logStatusError", "deserialise: not a serialised state of this plant FMU");
        return PLANT_ERROR;
    }
    if (strcmp(h.token, INSTANTIATION_TOKEN) != 0) {
        plant_log(log_to, PLANT_ERROR, "logStatusError",
                  "deserialise: the state comes from another build (%s), this is %s", h.token, INSTANTIATION_TOKEN);
        return PLANT_ERROR;
    }
    /* Checked as a whole before anything is kept: a refused buffer changes no state. */
    Plant *tmp = (Plant *)malloc(sizeof(Plant));
    if (!tmp) return PLANT_ERROR;
    memcpy(tmp, buffer + sizeof h, sizeof(Plant));
    memcpy(tmp->name, log_to->name, sizeof tmp->name);
    tmp->env = log_to->env;
    tmp->logger = log_to->logger;
    tmp->logging_on = log_to->logging_on;
    PlantStatus status = PLANT_OK;
    if (tmp->mode < PLANT_INSTANTIATED || tmp->mode > PLANT_TERMINATED) {
        plant_log(log_to, PLANT_ERROR, "logStatusError", "deserialise: the state's mode %d is not valid", (int)tmp->mode);
        status = PLANT_ERROR;
    } else if (check_parameters(tmp) != PLANT_OK) { /* logged, through this instance */
        status = PLANT_ERROR;
    } else {
        int finite = isfinite(tmp->time) && isfinite(tmp->ac_scale) && tmp->ac_scale >= 0.0;
        for (size_t k = 0; k < N_STATES; k++) finite = finite && isfinite(tmp->X[k]);
        for (size_t k = 0; k < N_ELECTRODES; k++)
            finite = finite && isfinite(tmp->u[k]) && fabs(tmp->u[k]) <= tmp->u_bound;
        if (!finite) {
            plant_log(log_to, PLANT_ERROR, "logStatusError",
                      "deserialise: the state's time, poses or inputs are not finite or beyond the voltage bound");
            status = PLANT_ERROR;
        }
    }
    Plant *s = status == PLANT_OK ? plant_state_copy(tmp, *state) : NULL;
    free(tmp);
    if (!s) return PLANT_ERROR;
    *state = s;
    return PLANT_OK;
}

/* ---- directional derivatives ------------------------------------------------------------------ */

PlantStatus plant_directional_derivative(Plant *p, size_t n_unknown, const unsigned *uvar, const size_t *ufirst,
                                         const size_t *ucount, size_t n_known, const unsigned *kvar,
                                         const size_t *kfirst, const size_t *kcount, const double *seed,
                                         double *sensitivity) {
    double dU[N_ELECTRODES] = {0};
    double dEx[N_WIRES], dEy[N_WIRES];
    size_t s = 0;
    for (size_t i = 0; i < n_known; i++) {
        if (kvar[i] != VR_U && kvar[i] != VR_AC_SCALE) {
            plant_log(p, PLANT_ERROR, "logStatusError",
                      "directional derivatives are with respect to the inputs u and ac_scale, not variable %u", kvar[i]);
            return PLANT_ERROR;
        }
        for (size_t c = 0; c < kcount[i]; c++, s++)
            if (kvar[i] == VR_U) dU[kfirst[i] + c] += seed[s]; /* ac_scale: no output depends on it at once */
    }
    p->arg[0] = p->X;
    p->arg[1] = p->u;
    p->arg[2] = p->P;
    p->arg[3] = dU;
    p->arg[4] = p->C;
    p->res[0] = dEx;
    p->res[1] = dEy;
    plant_fields_jvp(p->arg, p->res, p->iw, p->w, 0);
    s = 0;
    for (size_t i = 0; i < n_unknown; i++) {
        const double *src = uvar[i] == VR_EX ? dEx : uvar[i] == VR_EY ? dEy : NULL;
        if (!src && uvar[i] != VR_X && uvar[i] != VR_Y && uvar[i] != VR_THETA) {
            plant_log(p, PLANT_ERROR, "logStatusError",
                      "directional derivatives are of the outputs x, y, theta, Ex and Ey, not variable %u", uvar[i]);
            return PLANT_ERROR;
        }
        for (size_t c = 0; c < ucount[i]; c++, s++)
            sensitivity[s] = src ? src[ufirst[i] + c] : 0.0; /* states do not move within an instant */
    }
    return PLANT_OK;
}
