/*
 * The plant FMU in C: the perturbed cart pole of eq. (29), fixed-step RK4 between
 * communication points (co-simulation) or its right-hand side for the host's own
 * integrator (model exchange). One source, four interfaces: FMI 2.0 CS and ME and
 * FMI 3.0 CS and ME; the binary exports the fmi2* and the fmi3* functions alike and
 * each FMU's modelDescription says which it is.
 *
 * It mirrors plant/model.py and plant/simulator.py operation by operation (the same
 * sums in the same order, compiled with -ffp-contract=off -fno-fast-math), so a step
 * gives the Python reference's doubles bit for bit where both call the same sin and cos
 * (tests/fmus/test_native_plant.py holds them equal).
 *
 * Every variable (value reference, name, type, causality, variability, start, range)
 * and the named scenarios come from plant/interface.py and plant/scenarios.py: build.py
 * generates cartpole_plant_model.h and passes it with -include.
 *
 * Every call is checked against the state mask (CP_CALLS below, the one table of which
 * call is allowed in which phase) and refused with an Error status and a logged message
 * naming the call, the phase and the phases it is allowed in.
 */
#include <math.h>
#include <stdarg.h>
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#ifdef _WIN32
#define EXPORT __declspec(dllexport)
#else
#define EXPORT __attribute__((visibility("default")))
#endif

#ifndef CP_N_VARS
#error "build.py passes the generated cartpole_plant_model.h with -include"
#endif

/* ---- FMI 2.0 types (shared with the shim) and FMI 3.0 types (fmi3PlatformTypes.h) ---- */
#include "../shim/fmi2_types.h"

typedef void *fmi3Instance;
typedef void *fmi3InstanceEnvironment;
typedef void *fmi3FMUState;
typedef uint32_t fmi3ValueReference;
typedef float fmi3Float32;
typedef double fmi3Float64;
typedef int8_t fmi3Int8;
typedef uint8_t fmi3UInt8;
typedef int16_t fmi3Int16;
typedef uint16_t fmi3UInt16;
typedef int32_t fmi3Int32;
typedef uint32_t fmi3UInt32;
typedef int64_t fmi3Int64;
typedef uint64_t fmi3UInt64;
typedef bool fmi3Boolean;
typedef const char *fmi3String;
typedef uint8_t fmi3Byte;
typedef const fmi3Byte *fmi3Binary;
typedef bool fmi3Clock;
typedef enum { fmi3OK, fmi3Warning, fmi3Discard, fmi3Error, fmi3Fatal } fmi3Status;
typedef int fmi3IntervalQualifier;
typedef int fmi3DependencyKind;
typedef void (*fmi3LogMessageCallback)(fmi3InstanceEnvironment, fmi3Status, fmi3String,
                                       fmi3String);
typedef void (*fmi3IntermediateUpdateCallback)(fmi3InstanceEnvironment, fmi3Float64, fmi3Boolean,
                                               fmi3Boolean, fmi3Boolean, fmi3Boolean,
                                               fmi3Boolean *, fmi3Float64 *);
typedef void (*fmi3ClockUpdateCallback)(fmi3InstanceEnvironment);
typedef void (*fmi3LockPreemptionCallback)(void);
typedef void (*fmi3UnlockPreemptionCallback)(void);

/* Statuses in order, the same numbers in FMI 2 and 3 (OK 0 ... Fatal 4). */
#define OK 0
#define WARNING 1
#define DISCARD 2
#define ERROR 3

/* ---- the state mask ------------------------------------------------------------------
 * The phases of an instance (FMI 2.0 sections 3.2.3 and 4.2.4, FMI 3.0 section 3.2, as
 * the Reference FMUs' masks); STEP is co-simulation only, EVENT and CONT model exchange
 * only, so a call of the other interface is refused by the same check. */
enum {
    INSTANTIATED = 1 << 0,   /* after fmi*Instantiate and fmi*Reset */
    INIT = 1 << 1,           /* initialization mode */
    STEP = 1 << 2,           /* co-simulation step mode */
    EVENT = 1 << 3,          /* model exchange event mode */
    CONT = 1 << 4,           /* model exchange continuous-time mode */
    TERMINATED = 1 << 5,
};
#define ANY (INSTANTIATED | INIT | STEP | EVENT | CONT | TERMINATED)
#define RUNNING (STEP | EVENT | CONT)
#define READABLE (INIT | RUNNING | TERMINATED)
#define SETTABLE (INSTANTIATED | INIT | RUNNING)
static const char *const PHASE_NAMES[] = {"instantiated", "initialization mode", "step mode",
                                          "event mode", "continuous-time mode", "terminated"};

/* CP_CALLS: every call and the phases it is allowed in (the state mask, one table). A set
 * is further limited per variable: a parameter only before fmi*ExitInitializationMode, an
 * output never. */
#define CP_CALLS(X)                                                   \
    X(fmi2SetupExperiment, INSTANTIATED)                              \
    X(fmi2EnterInitializationMode, INSTANTIATED)                      \
    X(fmi2ExitInitializationMode, INIT)                               \
    X(fmi2Terminate, RUNNING)                                         \
    X(fmi2Reset, ANY)                                                 \
    X(fmi2SetDebugLogging, ANY)                                       \
    X(fmi2GetReal, READABLE)                                          \
    X(fmi2GetInteger, READABLE)                                       \
    X(fmi2GetBoolean, READABLE)                                       \
    X(fmi2GetString, READABLE)                                        \
    X(fmi2SetReal, SETTABLE)                                          \
    X(fmi2SetInteger, SETTABLE)                                       \
    X(fmi2SetBoolean, SETTABLE)                                       \
    X(fmi2SetString, SETTABLE)                                        \
    X(fmi2GetFMUstate, READABLE)                                      \
    X(fmi2SetFMUstate, READABLE)                                      \
    X(fmi2FreeFMUstate, ANY)                                          \
    X(fmi2SerializedFMUstateSize, ANY)                                \
    X(fmi2SerializeFMUstate, ANY)                                     \
    X(fmi2DeSerializeFMUstate, ANY)                                   \
    X(fmi2GetDirectionalDerivative, 0)                                \
    X(fmi2DoStep, STEP)                                               \
    X(fmi2CancelStep, 0)                                              \
    X(fmi2GetStatus, STEP)                                            \
    X(fmi2GetRealStatus, STEP)                                        \
    X(fmi2GetIntegerStatus, STEP)                                     \
    X(fmi2GetBooleanStatus, STEP)                                     \
    X(fmi2GetStringStatus, STEP)                                      \
    X(fmi2SetRealInputDerivatives, 0)                                 \
    X(fmi2GetRealOutputDerivatives, 0)                                \
    X(fmi2EnterEventMode, EVENT | CONT)                               \
    X(fmi2NewDiscreteStates, EVENT)                                   \
    X(fmi2EnterContinuousTimeMode, EVENT)                             \
    X(fmi2CompletedIntegratorStep, CONT)                              \
    X(fmi2SetTime, EVENT | CONT)                                      \
    X(fmi2SetContinuousStates, CONT)                                  \
    X(fmi2GetDerivatives, INIT | EVENT | CONT | TERMINATED)           \
    X(fmi2GetEventIndicators, INIT | EVENT | CONT | TERMINATED)       \
    X(fmi2GetContinuousStates, INIT | EVENT | CONT | TERMINATED)      \
    X(fmi2GetNominalsOfContinuousStates, INSTANTIATED | INIT | EVENT | CONT | TERMINATED) \
    X(cartpole_doStepIO, STEP)                                        \
    X(fmi3EnterInitializationMode, INSTANTIATED)                      \
    X(fmi3ExitInitializationMode, INIT)                               \
    X(fmi3EnterEventMode, STEP | CONT)                                \
    X(fmi3Terminate, RUNNING)                                         \
    X(fmi3Reset, ANY)                                                 \
    X(fmi3SetDebugLogging, ANY)                                       \
    X(fmi3GetFloat64, READABLE)                                       \
    X(fmi3GetInt32, READABLE)                                         \
    X(fmi3GetOther, READABLE)                                         \
    X(fmi3SetFloat64, SETTABLE)                                       \
    X(fmi3SetInt32, SETTABLE)                                         \
    X(fmi3SetOther, SETTABLE)                                         \
    X(fmi3GetNumberOfVariableDependencies, 0)                         \
    X(fmi3GetVariableDependencies, 0)                                 \
    X(fmi3GetFMUState, READABLE)                                      \
    X(fmi3SetFMUState, READABLE)                                      \
    X(fmi3FreeFMUState, ANY)                                          \
    X(fmi3SerializedFMUStateSize, ANY)                                \
    X(fmi3SerializeFMUState, ANY)                                     \
    X(fmi3DeserializeFMUState, ANY)                                   \
    X(fmi3GetDirectionalDerivative, 0)                                \
    X(fmi3GetAdjointDerivative, 0)                                    \
    X(fmi3EnterConfigurationMode, 0)                                  \
    X(fmi3ExitConfigurationMode, 0)                                   \
    X(fmi3Clocks, 0)                                                  \
    X(fmi3EvaluateDiscreteStates, EVENT | STEP)                       \
    X(fmi3UpdateDiscreteStates, EVENT)                                \
    X(fmi3EnterContinuousTimeMode, EVENT)                             \
    X(fmi3CompletedIntegratorStep, CONT)                              \
    X(fmi3SetTime, EVENT | CONT)                                      \
    X(fmi3SetContinuousStates, CONT)                                  \
    X(fmi3GetContinuousStateDerivatives, INIT | EVENT | CONT | TERMINATED) \
    X(fmi3GetEventIndicators, INIT | EVENT | CONT | TERMINATED)       \
    X(fmi3GetContinuousStates, INIT | EVENT | CONT | TERMINATED)      \
    X(fmi3GetNominalsOfContinuousStates, ANY)                         \
    X(fmi3GetNumberOfEventIndicators, ANY)                            \
    X(fmi3GetNumberOfContinuousStates, ANY)                           \
    X(fmi3EnterStepMode, EVENT)                                       \
    X(fmi3GetOutputDerivatives, 0)                                    \
    X(fmi3DoStep, STEP)                                               \
    X(fmi3ActivateModelPartition, 0)

#define CALL_ID(name, mask) CALL_##name,
enum { CP_CALLS(CALL_ID) N_CALLS };
#define CALL_MASK(name, mask) mask,
static const int CALL_MASKS[N_CALLS] = {CP_CALLS(CALL_MASK)};
#define CALL_NAME(name, mask) #name,
static const char *const CALL_NAMES[N_CALLS] = {CP_CALLS(CALL_NAME)};

/* ---- the instance ---------------------------------------------------------------------- */
#define MAGIC 0x43504c4eu            /* "CPLN": an instance of this FMU */
#define STATE_MAGIC 0x43505354u      /* "CPST": a state this FMU handed out */
#define STATE_FORMAT 1u

/* Everything an FMU state holds: plain values, no pointers. */
typedef struct {
    double real[CP_N_VARS];          /* by value reference: Real variables */
    int32_t integer[CP_N_VARS];      /* by value reference: Integer variables */
    uint8_t set_by_host[CP_N_VARS];  /* a parameter the host set (the parameter rule) */
    double time;                     /* model exchange: fmi*SetTime; co-simulation: the end
                                        of the last step */
    int32_t phase;
    int32_t failed;                  /* a parameter refused at initialization */
    char failure[600];               /* its message, repeated by every later step */
} Data;

typedef struct State {
    uint32_t magic;
    struct State *next;
    Data data;
} State;

typedef struct {
    uint32_t magic;
    int fmi;                         /* 2 or 3 */
    bool model_exchange;
    bool logging_on;
    char name[256];
    fmi2CallbackFunctions cb2;
    fmi3LogMessageCallback log3;
    fmi3InstanceEnvironment env3;
    State *states;                   /* the states this instance handed out and not freed */
    Data d;
} Instance;

static void logf_(Instance *m, int status, const char *fmt, ...) {
    char msg[1200];
    va_list ap;
    if (!m || (status < WARNING && !m->logging_on)) return;
    va_start(ap, fmt);
    vsnprintf(msg, sizeof msg, fmt, ap);
    va_end(ap);
    const char *category = status >= ERROR ? "logStatusError"
                           : status >= WARNING ? "logStatusWarning" : "logEvents";
    if (m->fmi == 2 && m->cb2.logger)
        m->cb2.logger(m->cb2.componentEnvironment, m->name, (fmi2Status)status, category, msg);
    else if (m->fmi == 3 && m->log3)
        m->log3(m->env3, (fmi3Status)status, category, msg);
}

static const char *phase_name(int phase) {
    for (int i = 0; i < 6; i++)
        if (phase == 1 << i) return PHASE_NAMES[i];
    return "unknown";
}

/* The check of every call: a live instance of this FMU in a phase the call is allowed in. */
static Instance *checked(void *c, int call) {
    Instance *m = (Instance *)c;
    if (!m || m->magic != MAGIC) return NULL;        /* not ours: nobody to log to */
    if (CALL_MASKS[call] & m->d.phase) return m;
    char allowed[200] = "";
    for (int i = 0; i < 6; i++)
        if (CALL_MASKS[call] & (1 << i)) {
            if (allowed[0]) strcat(allowed, ", ");
            strcat(allowed, PHASE_NAMES[i]);
        }
    if (!CALL_MASKS[call])
        logf_(m, ERROR, "%s is not supported by this FMU (its modelDescription does not "
              "declare the capability)", CALL_NAMES[call]);
    else
        logf_(m, ERROR, "%s is not allowed in %s (%s): it is allowed in %s", CALL_NAMES[call],
              phase_name(m->d.phase), m->model_exchange ? "model exchange" : "co-simulation",
              allowed);
    return NULL;
}

#define CHECK(c, call, bad) Instance *m = checked((c), CALL_##call); if (!m) return (bad)
#define NOT_NULL(p, n, call) \
    if ((n) > 0 && !(p)) { logf_(m, ERROR, "%s: %s is NULL with n = %zu", #call, #p, \
                                 (size_t)(n)); return ERROR; }

static void set_starts(Data *d) {
    memset(d, 0, sizeof *d);
    for (int vr = 0; vr < CP_N_VARS; vr++) {
        if (CP_VARIABLES[vr].type == CP_INTEGER) d->integer[vr] = (int32_t)CP_VARIABLES[vr].start;
        else d->real[vr] = CP_VARIABLES[vr].start;
    }
    d->phase = INSTANTIATED;
}

static Instance *instantiate(int fmi, bool me, const char *name,
                             bool logging_on) {
    Instance *m = calloc(1, sizeof *m);
    if (!m) return NULL;
    m->magic = MAGIC;
    m->fmi = fmi;
    m->model_exchange = me;
    m->logging_on = logging_on;
    snprintf(m->name, sizeof m->name, "%s", name ? name : "");
    set_starts(&m->d);
    return m;
}

static bool token_ok(Instance *m, const char *token) {
    if (token && strcmp(token, CP_GUID) == 0) return true;
    logf_(m, ERROR, "the GUID/instantiation token %s is not this FMU's (%s): the "
          "modelDescription and the binary are of different builds", token ? token : "NULL",
          CP_GUID);
    return false;
}

static void free_instance(Instance *m) {
    for (State *s = m->states, *n; s; s = n) {
        n = s->next;
        s->magic = 0;
        free(s);
    }
    m->magic = 0;
    free(m);
}

/* ---- the model: plant/model.py and plant/simulator.py, operation by operation ---------- */
#define FOUR_THIRDS (4.0 / 3.0)

/* accelerations(): the pole's and the cart's of eq. (29) with the perturbations. */
static void accelerations(const double *r, double t, double x1, double x2, double x3,
                          double u, double *a, double *c) {
    /* drift_and_gain() */
    double s = sin(x1);
    double co = cos(x1);
    double m_p = r[CP_VR_m_p];
    double m_t = m_p + r[CP_VR_m_c];
    double L = r[CP_VR_L], g = r[CP_VR_g];
    double den = FOUR_THIRDS * m_t - m_p * co * co;
    double x2s = x2 * x2;
    double f01 = (m_t * g * s - m_p * L * s * co * x2s) / (L * den);
    double b1 = co / (L * den);
    double f02 = (-FOUR_THIRDS * m_p * L * x2s * s + m_p * g * s * co) / den;
    double b2 = FOUR_THIRDS / den;
    /* the perturbations; cart_force = 1 (the FMU never runs the diagnostic without it) */
    double w = sin(r[CP_VR_d_freq] * t + r[CP_VR_d_phase]);
    *a = f01 + b1 * u + r[CP_VR_df1_amp] * sin(x1) + r[CP_VR_d1_amp] * w;
    *c = f02 + 1.0 * b2 * u + r[CP_VR_df2_amp] * sin(x3) + r[CP_VR_d2_amp] * w;
}

/* rk4_step() */
static void rk4_step(const double *r, double u, double t, double *x, double h) {
    double x1 = x[0], x2 = x[1], x3 = x[2], x4 = x[3];
    double a1, c1, a2, c2, a3, c3, a4, c4;
    double hh = 0.5 * h;
    accelerations(r, t, x1, x2, x3, u, &a1, &c1);
    double v2 = x2 + hh * a1, w2 = x4 + hh * c1;
    accelerations(r, t + hh, x1 + hh * x2, v2, x3 + hh * x4, u, &a2, &c2);
    double v3 = x2 + hh * a2, w3 = x4 + hh * c2;
    accelerations(r, t + hh, x1 + hh * v2, v3, x3 + hh * w2, u, &a3, &c3);
    double v4 = x2 + h * a3, w4 = x4 + h * c3;
    accelerations(r, t + h, x1 + h * v3, v4, x3 + h * w3, u, &a4, &c4);
    double h6 = h / 6.0;
    x[0] = x1 + h6 * (x2 + 2.0 * v2 + 2.0 * v3 + v4);
    x[1] = x2 + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4);
    x[2] = x3 + h6 * (x4 + 2.0 * w2 + 2.0 * w3 + w4);
    x[3] = x4 + h6 * (c1 + 2.0 * c2 + 2.0 * c3 + c4);
}

/* CartPole.advance(): `substeps` RK4 steps of dt/substeps from t0, u held. */
static void advance(Data *d, double u, double dt, double t0) {
    double x[4];
    int n = d->integer[CP_VR_substeps];
    double h = dt / n;
    for (int k = 0; k < 4; k++) x[k] = d->real[CP_STATE_VR[k]];
    for (int i = 0; i < n; i++) rk4_step(d->real, u, t0 + i * h, x, h);
    d->time = t0 + dt;
    for (int k = 0; k < 4; k++) d->real[CP_STATE_VR[k]] = x[k];
}

/* rhs(): dx/dt at the instance's time, state and input (model exchange). */
static void derivatives(const Data *d, double *dx) {
    const double *r = d->real;
    double x1 = r[CP_STATE_VR[0]], x2 = r[CP_STATE_VR[1]], x3 = r[CP_STATE_VR[2]];
    double x4 = r[CP_STATE_VR[3]];
    double a, c;
    accelerations(r, d->time, x1, x2, x3, r[CP_VR_u], &a, &c);
    dx[0] = x2;
    dx[1] = a;
    dx[2] = x4;
    dx[3] = c;
}

/* ---- initialization: the parameter rule of plant.CartPoleParams and
 * plant.scenario_from_parameters, in their order and words ---------------------------- */
static bool refuse(Instance *m, const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(m->d.failure, sizeof m->d.failure, fmt, ap);
    va_end(ap);
    m->d.failed = 1;
    logf_(m, ERROR, "%s", m->d.failure);
    return false;
}

static bool initialize(Instance *m) {
    Data *d = &m->d;
    d->failed = 0;
    d->failure[0] = 0;
    for (int k = 0; k < CP_N_PHYSICAL; k++) {
        int vr = CP_PHYSICAL_VR[k];
        const CpVariable *v = &CP_VARIABLES[vr];
        double x = d->real[vr];
        if (!isfinite(x))
            return refuse(m, "parameter %s=%.17g is not allowed: it must be a finite number",
                          v->name, x);
        if (!(v->min <= x && x <= v->max))
            return refuse(m, "parameter %s=%.17g is not allowed: %s", v->name, x, v->allowed);
    }
    int code = d->integer[CP_VR_scenario];
    if (code < 0 || code >= CP_N_SCENARIOS)
        return refuse(m, "parameter scenario=%d is not allowed: %s", code,
                      CP_VARIABLES[CP_VR_scenario].allowed);
    for (int k = 0; k < CP_N_SCENARIO_PARAMS; k++) {
        int vr = CP_SCENARIO_VR[k];
        if (!isfinite(d->real[vr]))
            return refuse(m, "parameter %s=%.17g is not allowed: it must be a finite number",
                          CP_VARIABLES[vr].name, d->real[vr]);
    }
    if (code != CP_CUSTOM) {
        for (int k = 0; k < CP_N_SCENARIO_PARAMS; k++) {
            int vr = CP_SCENARIO_VR[k];
            double fixed = CP_SCENARIO_VALUES[code][k];
            if (d->set_by_host[vr] && d->real[vr] != fixed)
                return refuse(m, "parameter %s=%.17g is not used: scenario='%s' fixes "
                              "%s=%.17g; set scenario=%d (custom) to run your own initial state "
                              "and perturbations", CP_VARIABLES[vr].name, d->real[vr],
                              CP_SCENARIO_NAMES[code], CP_VARIABLES[vr].name, fixed, CP_CUSTOM);
        }
        /* every parameter reads back what runs: the scenario's values */
        for (int k = 0; k < CP_N_SCENARIO_PARAMS; k++)
            d->real[CP_SCENARIO_VR[k]] = CP_SCENARIO_VALUES[code][k];
    }
    int n = d->integer[CP_VR_substeps];
    if (n < 1 || n > CP_MAX_SUBSTEPS)
        return refuse(m, "parameter substeps=%d is not allowed: it must be an integer from 1 "
                      "to %d", n, CP_MAX_SUBSTEPS);
    for (int k = 0; k < 4; k++) d->real[CP_STATE_VR[k]] = d->real[CP_INITIAL_VR[k]];
    d->time = 0.0;
    logf_(m, OK, "plant m_p=%.17g m_c=%.17g L=%.17g g=%.17g, scenario %s, %d RK4 steps per "
          "communication step", d->real[CP_VR_m_p], d->real[CP_VR_m_c], d->real[CP_VR_L],
          d->real[CP_VR_g], CP_SCENARIO_NAMES[code], n);
    return true;
}

/* ---- get and set by value reference ---------------------------------------------------- */
static const char *const TYPE_NAMES[] = {"Real", "Integer"};
static const char *const TYPE_NAMES3[] = {"Float64", "Int32"};

/* Why `vr` cannot be read (set) as `type` by `call`, or NULL if it can. */
static bool vr_ok(Instance *m, const char *call, unsigned vr, int type, bool set) {
    const char *tn = m->fmi == 2 ? TYPE_NAMES[type] : TYPE_NAMES3[type];
    bool extra_real = vr >= CP_VR_DER0 && vr < CP_VR_DER0 + 4;       /* der(theta) ... */
    if (m->fmi == 3 && vr == CP_VR_TIME) extra_real = true;
    if (vr >= CP_N_VARS && !extra_real) {
        logf_(m, ERROR, "%s: value reference %u is unknown: this FMU's are 0 to %d%s", call,
              vr, CP_VR_DER0 + 3, m->fmi == 3 ? " and the time's" : "");
        return false;
    }
    int vtype = extra_real ? CP_REAL : CP_VARIABLES[vr].type;
    const char *name = extra_real ? (vr == CP_VR_TIME ? "time" : CP_DER_NAMES[vr - CP_VR_DER0])
                                  : CP_VARIABLES[vr].name;
    if (vtype != type) {
        const char *other = m->fmi == 2 ? TYPE_NAMES[vtype] : TYPE_NAMES3[vtype];
        logf_(m, ERROR, "%s: %s (value reference %u) is a%s %s variable: use fmi%d%s%s", call,
              name, vr, vtype == CP_INTEGER ? "n" : "", other, m->fmi, set ? "Set" : "Get",
              other);
        return false;
    }
    (void)tn;
    if (!set) return true;
    if (extra_real || CP_VARIABLES[vr].causality == CP_OUTPUT) {
        logf_(m, ERROR, "%s: %s (value reference %u) is %s: a host may set only inputs and "
              "parameters (FMI %d.0)%s", call, name, vr,
              extra_real ? "calculated" : "an output", m->fmi,
              m->model_exchange && !extra_real ? "; a continuous state is set with "
                                                 "SetContinuousStates" : "");
        return false;
    }
    if (CP_VARIABLES[vr].causality == CP_PARAMETER && !(m->d.phase & (INSTANTIATED | INIT))) {
        logf_(m, ERROR, "%s: %s (value reference %u) is a fixed parameter: a host may set it "
              "only before fmi%dExitInitializationMode; this instance is in %s, fmi%dReset "
              "to choose another", call, name, vr, m->fmi, phase_name(m->d.phase), m->fmi);
        return false;
    }
    return true;
}

static double get_real(Instance *m, unsigned vr) {
    if (vr == CP_VR_TIME) return m->d.time;
    if (vr >= CP_VR_DER0) {
        double dx[4];
        derivatives(&m->d, dx);
        return dx[vr - CP_VR_DER0];
    }
    return m->d.real[vr];
}

static int get_reals(Instance *m, const char *call, const unsigned *vr, size_t n, double *v) {
    for (size_t i = 0; i < n; i++)
        if (!vr_ok(m, call, vr[i], CP_REAL, false)) return ERROR;
    for (size_t i = 0; i < n; i++) v[i] = get_real(m, vr[i]);
    return OK;
}

static int set_reals(Instance *m, const char *call, const unsigned *vr, size_t n,
                     const double *v) {
    for (size_t i = 0; i < n; i++)
        if (!vr_ok(m, call, vr[i], CP_REAL, true)) return ERROR;
    for (size_t i = 0; i < n; i++) {
        m->d.real[vr[i]] = v[i];
        m->d.set_by_host[vr[i]] = 1;
    }
    return OK;
}

static int get_ints(Instance *m, const char *call, const unsigned *vr, size_t n, int32_t *v) {
    for (size_t i = 0; i < n; i++)
        if (!vr_ok(m, call, vr[i], CP_INTEGER, false)) return ERROR;
    for (size_t i = 0; i < n; i++) v[i] = m->d.integer[vr[i]];
    return OK;
}

static int set_ints(Instance *m, const char *call, const unsigned *vr, size_t n,
                    const int32_t *v) {
    for (size_t i = 0; i < n; i++)
        if (!vr_ok(m, call, vr[i], CP_INTEGER, true)) return ERROR;
    for (size_t i = 0; i < n; i++) {
        m->d.integer[vr[i]] = v[i];
        m->d.set_by_host[vr[i]] = 1;
    }
    return OK;
}

/* No variable of another type: any value reference given is refused. */
static int no_such_type(Instance *m, const char *call, const unsigned *vr, size_t n) {
    if (n == 0) return OK;
    if (vr[0] >= CP_N_VARS && vr[0] != CP_VR_TIME && !(vr[0] >= CP_VR_DER0 && vr[0] < CP_VR_DER0 + 4))
        logf_(m, ERROR, "%s: value reference %u is unknown: this FMU's are 0 to %d", call,
              vr[0], CP_VR_DER0 + 3);
    else
        logf_(m, ERROR, "%s: value reference %u is not of this type: this FMU has only "
              "Real (Float64) and Integer (Int32) variables", call, vr[0]);
    return ERROR;
}

/* ---- stepping (co-simulation) ---------------------------------------------------------- */
static int do_step(Instance *m, const char *call, double t, double h) {
    if (m->d.failed) {
        logf_(m, ERROR, "%s(t=%.17g): refused: %s; fmi%dReset and initialize again", call, t,
              m->d.failure, m->fmi);
        return ERROR;
    }
    if (!(isfinite(t) && isfinite(h) && h > 0)) {
        logf_(m, ERROR, "doStep(t=%.17g, h=%.17g) is not allowed: t and h must be finite "
              "numbers, h > 0", t, h);
        return ERROR;
    }
    double u = m->d.real[CP_VR_u];
    if (!isfinite(u)) {
        logf_(m, DISCARD, "t=%.9g s: input u=%.17g is not allowed: the force must be a finite "
              "number; the state is left as it was", t, u);
        return DISCARD;
    }
    advance(&m->d, u, h, t);
    return OK;
}

/* ---- FMU states ------------------------------------------------------------------------ */
static State **find_state(Instance *m, void *p) {
    for (State **s = &m->states; *s; s = &(*s)->next)
        if (*s == p) return s;
    return NULL;
}

static int get_state(Instance *m, const char *call, void **out) {
    NOT_NULL(out, 1, call);
    State *s = *out ? (State *)*out : NULL;
    if (s && !find_state(m, s)) {
        logf_(m, ERROR, "%s: state %p was not handed out by this instance (or is freed): "
              "give NULL for a new state", call, (void *)s);
        return ERROR;
    }
    if (!s) {
        s = calloc(1, sizeof *s);
        if (!s) { logf_(m, ERROR, "%s: out of memory", call); return ERROR; }
        s->magic = STATE_MAGIC;
        s->next = m->states;
        m->states = s;
    }
    s->data = m->d;
    *out = s;
    return OK;
}

static int set_state(Instance *m, const char *call, void *p) {
    if (!p || !find_state(m, p)) {
        logf_(m, ERROR, "%s: state %p was not handed out by this instance (or is freed)",
              call, p);
        return ERROR;
    }
    m->d = ((State *)p)->data;
    return OK;
}

static int free_state(Instance *m, const char *call, void **p) {
    if (!p || !*p) return OK;            /* freeing NULL is ignored, as the standard says */
    State **link = find_state(m, *p);
    if (!link) {
        logf_(m, ERROR, "%s: state %p was not handed out by this instance (or is freed)",
              call, *p);
        return ERROR;
    }
    State *s = *link;
    *link = s->next;
    s->magic = 0;
    free(s);
    *p = NULL;
    return OK;
}

/* The serialized state: magic, format, size of Data, then Data. */
#define SERIAL_SIZE (3 * sizeof(uint32_t) + sizeof(Data))

static int serialize(Instance *m, const char *call, void *p, uint8_t *buf, size_t size) {
    if (!p || !find_state(m, p)) {
        logf_(m, ERROR, "%s: state %p was not handed out by this instance (or is freed)",
              call, p);
        return ERROR;
    }
    if (!buf || size < SERIAL_SIZE) {
        logf_(m, ERROR, "%s: the buffer (%p, %zu bytes) is smaller than the state's %zu bytes",
              call, (void *)buf, size, (size_t)SERIAL_SIZE);
        return ERROR;
    }
    uint32_t head[3] = {STATE_MAGIC, STATE_FORMAT, (uint32_t)sizeof(Data)};
    memcpy(buf, head, sizeof head);
    memcpy(buf + sizeof head, &((State *)p)->data, sizeof(Data));
    return OK;
}

static int deserialize(Instance *m, const char *call, const uint8_t *buf, size_t size,
                       void **out) {
    NOT_NULL(out, 1, call);
    uint32_t head[3];
    Data d;
    if (!buf || size != SERIAL_SIZE) {
        logf_(m, ERROR, "%s: %zu bytes at %p are not a state of this FMU (%zu bytes)", call,
              size, (const void *)buf, (size_t)SERIAL_SIZE);
        return ERROR;
    }
    memcpy(head, buf, sizeof head);
    memcpy(&d, buf + sizeof head, sizeof d);
    if (head[0] != STATE_MAGIC || head[1] != STATE_FORMAT || head[2] != sizeof(Data)) {
        logf_(m, ERROR, "%s: the bytes are not a state of this FMU (magic, format or size)",
              call);
        return ERROR;
    }
    int phase_ok = 0;
    for (int i = 0; i < 6; i++) phase_ok |= d.phase == 1 << i;
    if (!phase_ok || (d.phase & (STEP | EVENT | CONT) &&
                      !(d.phase & (m->model_exchange ? EVENT | CONT : STEP)))) {
        logf_(m, ERROR, "%s: the state's phase %d is not one of this instance's", call,
              d.phase);
        return ERROR;
    }
    for (int vr = 0; vr < CP_N_VARS; vr++)
        if (CP_VARIABLES[vr].type == CP_REAL && !isfinite(d.real[vr]) && vr != CP_VR_u) {
            logf_(m, ERROR, "%s: the state's %s=%.17g is not a finite number", call,
                  CP_VARIABLES[vr].name, d.real[vr]);
            return ERROR;
        }
    if (!isfinite(d.time)) {
        logf_(m, ERROR, "%s: the state's time %.17g is not a finite number", call, d.time);
        return ERROR;
    }
    d.failure[sizeof d.failure - 1] = 0;
    *out = NULL;
    if (get_state(m, call, out) != OK) return ERROR;
    ((State *)*out)->data = d;
    return OK;
}

/* ---- model exchange ------------------------------------------------------------------- */
static int set_states(Instance *m, const char *call, const double *x, size_t n) {
    NOT_NULL(x, n, call);
    if (n != 4) {
        logf_(m, ERROR, "%s: n = %zu: this FMU has 4 continuous states (theta, omega, x, v)",
              call, n);
        return ERROR;
    }
    for (size_t k = 0; k < 4; k++)
        if (!isfinite(x[k])) {
            logf_(m, ERROR, "%s: state %s=%.17g is not allowed: it must be a finite number",
                  call, CP_VARIABLES[CP_STATE_VR[k]].name, x[k]);
            return ERROR;
        }
    for (size_t k = 0; k < 4; k++) m->d.real[CP_STATE_VR[k]] = x[k];
    return OK;
}

static int get_states(Instance *m, const char *call, double *x, size_t n, int what) {
    NOT_NULL(x, n, call);
    if (n != 4) {
        logf_(m, ERROR, "%s: n = %zu: this FMU has 4 continuous states (theta, omega, x, v)",
              call, n);
        return ERROR;
    }
    if (what == 1) {                 /* derivatives */
        if (m->d.failed) {
            logf_(m, ERROR, "%s: refused: %s", call, m->d.failure);
            return ERROR;
        }
        if (!isfinite(m->d.real[CP_VR_u])) {
            logf_(m, ERROR, "%s: input u=%.17g is not allowed: the force must be a finite "
                  "number", call, m->d.real[CP_VR_u]);
            return ERROR;
        }
        derivatives(&m->d, x);
    } else if (what == 2) {          /* nominals */
        for (int k = 0; k < 4; k++) x[k] = 1.0;
    } else {
        for (int k = 0; k < 4; k++) x[k] = m->d.real[CP_STATE_VR[k]];
    }
    return OK;
}

static int set_time(Instance *m, const char *call, double t) {
    if (!isfinite(t)) {
        logf_(m, ERROR, "%s(%.17g) is not allowed: the time must be a finite number", call, t);
        return ERROR;
    }
    m->d.time = t;
    return OK;
}

/* After initialization a co-simulation instance steps, a model-exchange one is in event
 * mode; a refused parameter leaves it there too, every later step or derivative refused. */
static int exit_init(Instance *m) {
    bool ok = initialize(m);
    m->d.phase = m->model_exchange ? EVENT : STEP;
    return ok ? OK : ERROR;
}

static int debug_logging(Instance *m, const char *call, bool on, size_t n, const char *const *cats) {
    NOT_NULL(cats, n, call);
    for (size_t i = 0; i < n; i++) {
        const char *c = cats[i];
        if (!c || (strcmp(c, "logEvents") && strcmp(c, "logStatusWarning")
                   && strcmp(c, "logStatusError"))) {
            logf_(m, ERROR, "%s: category %s is unknown: this FMU's are logEvents, "
                  "logStatusWarning, logStatusError", call, c ? c : "NULL");
            return ERROR;
        }
    }
    m->logging_on = on;
    return OK;
}

static void reset(Instance *m) { set_starts(&m->d); }

/* ===== FMI 2.0 ============================================================================ */
EXPORT const char *fmi2GetTypesPlatform(void) { return "default"; }
EXPORT const char *fmi2GetVersion(void) { return "2.0"; }

EXPORT fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid,
                                     fmi2String resources, const fmi2CallbackFunctions *f,
                                     fmi2Boolean visible, fmi2Boolean logging_on) {
    (void)resources; (void)visible;
    if (!f || !f->logger) return NULL;
    Instance *m = instantiate(2, type == fmi2ModelExchange, name, logging_on);
    if (!m) {
        f->logger(f->componentEnvironment, name, fmi2Error, "logStatusError",
                  "fmi2Instantiate: out of memory");
        return NULL;
    }
    m->cb2 = *f;
    if (type != fmi2ModelExchange && type != fmi2CoSimulation) {
        logf_(m, ERROR, "fmi2Instantiate: fmuType %d is not allowed: 0 (model exchange) or 1 "
              "(co-simulation)", (int)type);
        free_instance(m);
        return NULL;
    }
    if (!token_ok(m, guid)) { free_instance(m); return NULL; }
    return m;
}

EXPORT void fmi2FreeInstance(fmi2Component c) {
    Instance *m = (Instance *)c;
    if (m && m->magic == MAGIC) free_instance(m);
}

EXPORT fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tol_defined, fmi2Real tol,
                                      fmi2Real start, fmi2Boolean stop_defined, fmi2Real stop) {
    (void)tol_defined; (void)tol; (void)stop_defined; (void)stop;
    CHECK(c, fmi2SetupExperiment, fmi2Error);
    if (!isfinite(start)) {
        logf_(m, ERROR, "fmi2SetupExperiment: startTime=%.17g is not a finite number", start);
        return fmi2Error;
    }
    return fmi2OK;
}

EXPORT fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    CHECK(c, fmi2EnterInitializationMode, fmi2Error);
    m->d.phase = INIT;
    return fmi2OK;
}

EXPORT fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    CHECK(c, fmi2ExitInitializationMode, fmi2Error);
    return (fmi2Status)exit_init(m);
}

EXPORT fmi2Status fmi2Terminate(fmi2Component c) {
    CHECK(c, fmi2Terminate, fmi2Error);
    m->d.phase = TERMINATED;
    return fmi2OK;
}

EXPORT fmi2Status fmi2Reset(fmi2Component c) {
    CHECK(c, fmi2Reset, fmi2Error);
    reset(m);
    return fmi2OK;
}

EXPORT fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n,
                                      const fmi2String cats[]) {
    CHECK(c, fmi2SetDebugLogging, fmi2Error);
    return (fmi2Status)debug_logging(m, "fmi2SetDebugLogging", on, n, cats);
}

#define IO_CHECK(call) NOT_NULL(vr, n, call); NOT_NULL(v, n, call)
EXPORT fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                              fmi2Real v[]) {
    CHECK(c, fmi2GetReal, fmi2Error);
    IO_CHECK(fmi2GetReal);
    return (fmi2Status)get_reals(m, "fmi2GetReal", vr, n, v);
}

EXPORT fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                              const fmi2Real v[]) {
    CHECK(c, fmi2SetReal, fmi2Error);
    IO_CHECK(fmi2SetReal);
    return (fmi2Status)set_reals(m, "fmi2SetReal", vr, n, v);
}

EXPORT fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                                 fmi2Integer v[]) {
    CHECK(c, fmi2GetInteger, fmi2Error);
    IO_CHECK(fmi2GetInteger);
    return (fmi2Status)get_ints(m, "fmi2GetInteger", vr, n, (int32_t *)v);
}

EXPORT fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                                 const fmi2Integer v[]) {
    CHECK(c, fmi2SetInteger, fmi2Error);
    IO_CHECK(fmi2SetInteger);
    return (fmi2Status)set_ints(m, "fmi2SetInteger", vr, n, (const int32_t *)v);
}

#define FMI2_NONE(fn, T, call)                                                            \
    EXPORT fmi2Status fn(fmi2Component c, const fmi2ValueReference vr[], size_t n, T v[]) { \
        CHECK(c, call, fmi2Error);                                                        \
        IO_CHECK(call);                                                                   \
        return (fmi2Status)no_such_type(m, #fn, vr, n);                                   \
    }
FMI2_NONE(fmi2GetBoolean, fmi2Boolean, fmi2GetBoolean)
FMI2_NONE(fmi2SetBoolean, const fmi2Boolean, fmi2SetBoolean)
FMI2_NONE(fmi2GetString, fmi2String, fmi2GetString)
FMI2_NONE(fmi2SetString, const fmi2String, fmi2SetString)

EXPORT fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s) {
    CHECK(c, fmi2GetFMUstate, fmi2Error);
    return (fmi2Status)get_state(m, "fmi2GetFMUstate", s);
}

EXPORT fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) {
    CHECK(c, fmi2SetFMUstate, fmi2Error);
    return (fmi2Status)set_state(m, "fmi2SetFMUstate", s);
}

EXPORT fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s) {
    CHECK(c, fmi2FreeFMUstate, fmi2Error);
    return (fmi2Status)free_state(m, "fmi2FreeFMUstate", s);
}

EXPORT fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *size) {
    CHECK(c, fmi2SerializedFMUstateSize, fmi2Error);
    NOT_NULL(size, 1, fmi2SerializedFMUstateSize);
    if (!s || !find_state(m, s)) {
        logf_(m, ERROR, "fmi2SerializedFMUstateSize: state %p was not handed out by this "
              "instance (or is freed)", s);
        return fmi2Error;
    }
    *size = SERIAL_SIZE;
    return fmi2OK;
}

EXPORT fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte buf[],
                                        size_t size) {
    CHECK(c, fmi2SerializeFMUstate, fmi2Error);
    return (fmi2Status)serialize(m, "fmi2SerializeFMUstate", s, (uint8_t *)buf, size);
}

EXPORT fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte buf[], size_t size,
                                          fmi2FMUstate *s) {
    CHECK(c, fmi2DeSerializeFMUstate, fmi2Error);
    return (fmi2Status)deserialize(m, "fmi2DeSerializeFMUstate", (const uint8_t *)buf, size,
                                   s);
}

EXPORT fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[],
                                               size_t nu, const fmi2ValueReference k[],
                                               size_t nk, const fmi2Real dk[], fmi2Real du[]) {
    (void)u; (void)nu; (void)k; (void)nk; (void)dk; (void)du;
    CHECK(c, fmi2GetDirectionalDerivative, fmi2Error);
    return fmi2Error;
}

EXPORT fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean no_prior) {
    (void)no_prior;
    CHECK(c, fmi2DoStep, fmi2Error);
    return (fmi2Status)do_step(m, "fmi2DoStep", t, h);
}

EXPORT fmi2Status fmi2CancelStep(fmi2Component c) {
    CHECK(c, fmi2CancelStep, fmi2Error);
    return fmi2Error;
}

EXPORT fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                              size_t n, const fmi2Integer o[],
                                              const fmi2Real v[]) {
    (void)vr; (void)n; (void)o; (void)v;
    CHECK(c, fmi2SetRealInputDerivatives, fmi2Error);
    return fmi2Error;
}

EXPORT fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                               size_t n, const fmi2Integer o[], fmi2Real v[]) {
    (void)vr; (void)n; (void)o; (void)v;
    CHECK(c, fmi2GetRealOutputDerivatives, fmi2Error);
    return fmi2Error;
}

/* fmi2DoStep never returns fmi2Pending: the status queries have nothing to report but the
 * last successful time, which is the end of the last step. */
EXPORT fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind k, fmi2Status *v) {
    (void)k; (void)v;
    CHECK(c, fmi2GetStatus, fmi2Error);
    logf_(m, DISCARD, "fmi2GetStatus: fmi2DoStep never returns fmi2Pending here");
    return fmi2Discard;
}

EXPORT fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind k, fmi2Real *v) {
    CHECK(c, fmi2GetRealStatus, fmi2Error);
    NOT_NULL(v, 1, fmi2GetRealStatus);
    if (k != fmi2LastSuccessfulTime) return fmi2Discard;
    *v = m->d.time;
    return fmi2OK;
}

EXPORT fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind k, fmi2Integer *v) {
    (void)k; (void)v;
    CHECK(c, fmi2GetIntegerStatus, fmi2Error);
    return fmi2Discard;
}

EXPORT fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind k, fmi2Boolean *v) {
    CHECK(c, fmi2GetBooleanStatus, fmi2Error);
    NOT_NULL(v, 1, fmi2GetBooleanStatus);
    if (k != fmi2Terminated) return fmi2Discard;
    *v = 0;
    return fmi2OK;
}

EXPORT fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind k, fmi2String *v) {
    (void)k; (void)v;
    CHECK(c, fmi2GetStringStatus, fmi2Error);
    return fmi2Discard;
}

EXPORT fmi2Status fmi2EnterEventMode(fmi2Component c) {
    CHECK(c, fmi2EnterEventMode, fmi2Error);
    m->d.phase = EVENT;
    return fmi2OK;
}

EXPORT fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *e) {
    CHECK(c, fmi2NewDiscreteStates, fmi2Error);
    NOT_NULL(e, 1, fmi2NewDiscreteStates);
    memset(e, 0, sizeof *e);       /* no discrete states, no events, no time events */
    return fmi2OK;
}

EXPORT fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) {
    CHECK(c, fmi2EnterContinuousTimeMode, fmi2Error);
    m->d.phase = CONT;
    return fmi2OK;
}

EXPORT fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean no_prior,
                                              fmi2Boolean *enter_event, fmi2Boolean *terminate) {
    (void)no_prior;
    CHECK(c, fmi2CompletedIntegratorStep, fmi2Error);
    NOT_NULL(enter_event, 1, fmi2CompletedIntegratorStep);
    NOT_NULL(terminate, 1, fmi2CompletedIntegratorStep);
    *enter_event = 0;
    *terminate = 0;
    return fmi2OK;
}

EXPORT fmi2Status fmi2SetTime(fmi2Component c, fmi2Real t) {
    CHECK(c, fmi2SetTime, fmi2Error);
    return (fmi2Status)set_time(m, "fmi2SetTime", t);
}

EXPORT fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t n) {
    CHECK(c, fmi2SetContinuousStates, fmi2Error);
    return (fmi2Status)set_states(m, "fmi2SetContinuousStates", x, n);
}

EXPORT fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real dx[], size_t n) {
    CHECK(c, fmi2GetDerivatives, fmi2Error);
    return (fmi2Status)get_states(m, "fmi2GetDerivatives", dx, n, 1);
}

EXPORT fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real z[], size_t n) {
    (void)z;
    CHECK(c, fmi2GetEventIndicators, fmi2Error);
    if (n == 0) return fmi2OK;
    logf_(m, ERROR, "fmi2GetEventIndicators: n = %zu: this FMU has no event indicators", n);
    return fmi2Error;
}

EXPORT fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t n) {
    CHECK(c, fmi2GetContinuousStates, fmi2Error);
    return (fmi2Status)get_states(m, "fmi2GetContinuousStates", x, n, 0);
}

EXPORT fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x[], size_t n) {
    CHECK(c, fmi2GetNominalsOfContinuousStates, fmi2Error);
    return (fmi2Status)get_states(m, "fmi2GetNominalsOfContinuousStates", x, n, 2);
}

/* Beyond FMI: the shim's cartpole_doStepIO, the same contract and the same code. */
#include "../shim/step_io.h"

/* ===== FMI 3.0 ============================================================================ */
EXPORT const char *fmi3GetVersion(void) { return "3.0"; }

static Instance *instantiate3(bool me, fmi3String name, fmi3String token, fmi3Boolean logging,
                              fmi3InstanceEnvironment env, fmi3LogMessageCallback log) {
    Instance *m = instantiate(3, me, name, logging);
    if (!m) {
        if (log) log(env, fmi3Error, "logStatusError", "fmi3Instantiate: out of memory");
        return NULL;
    }
    m->log3 = log;
    m->env3 = env;
    if (!token_ok(m, token)) { free_instance(m); return NULL; }
    return m;
}

EXPORT fmi3Instance fmi3InstantiateModelExchange(fmi3String name, fmi3String token,
                                                 fmi3String resources, fmi3Boolean visible,
                                                 fmi3Boolean logging,
                                                 fmi3InstanceEnvironment env,
                                                 fmi3LogMessageCallback log) {
    (void)resources; (void)visible;
    return instantiate3(true, name, token, logging, env, log);
}

EXPORT fmi3Instance fmi3InstantiateCoSimulation(
    fmi3String name, fmi3String token, fmi3String resources, fmi3Boolean visible,
    fmi3Boolean logging, fmi3Boolean event_mode, fmi3Boolean early_return,
    const fmi3ValueReference required[], size_t n_required, fmi3InstanceEnvironment env,
    fmi3LogMessageCallback log, fmi3IntermediateUpdateCallback update) {
    (void)resources; (void)visible; (void)early_return; (void)required; (void)update;
    Instance *m = instantiate3(false, name, token, logging, env, log);
    if (m && n_required > 0) {
        logf_(m, ERROR, "fmi3InstantiateCoSimulation: this FMU provides no intermediate "
              "variables (%zu required)", n_required);
        free_instance(m);
        return NULL;
    }
    if (m && event_mode) {
        logf_(m, ERROR, "fmi3InstantiateCoSimulation: eventModeUsed = true is not allowed: "
              "this FMU has no events (hasEventMode is false)");
        free_instance(m);
        return NULL;
    }
    return m;
}

EXPORT fmi3Instance fmi3InstantiateScheduledExecution(
    fmi3String name, fmi3String token, fmi3String resources, fmi3Boolean visible,
    fmi3Boolean logging, fmi3InstanceEnvironment env, fmi3LogMessageCallback log,
    fmi3ClockUpdateCallback clock, fmi3LockPreemptionCallback lock,
    fmi3UnlockPreemptionCallback unlock) {
    (void)name; (void)token; (void)resources; (void)visible; (void)logging; (void)clock;
    (void)lock; (void)unlock;
    if (log) log(env, fmi3Error, "logStatusError", "fmi3InstantiateScheduledExecution: this "
                 "FMU has no scheduled-execution interface");
    return NULL;
}

EXPORT void fmi3FreeInstance(fmi3Instance c) {
    Instance *m = (Instance *)c;
    if (m && m->magic == MAGIC) free_instance(m);
}

EXPORT fmi3Status fmi3EnterInitializationMode(fmi3Instance c, fmi3Boolean tol_defined,
                                              fmi3Float64 tol, fmi3Float64 start,
                                              fmi3Boolean stop_defined, fmi3Float64 stop) {
    (void)tol_defined; (void)tol; (void)stop_defined; (void)stop;
    CHECK(c, fmi3EnterInitializationMode, fmi3Error);
    if (!isfinite(start)) {
        logf_(m, ERROR, "fmi3EnterInitializationMode: startTime=%.17g is not a finite number",
              start);
        return fmi3Error;
    }
    m->d.phase = INIT;
    return fmi3OK;
}

EXPORT fmi3Status fmi3ExitInitializationMode(fmi3Instance c) {
    CHECK(c, fmi3ExitInitializationMode, fmi3Error);
    return (fmi3Status)exit_init(m);
}

EXPORT fmi3Status fmi3EnterEventMode(fmi3Instance c) {
    CHECK(c, fmi3EnterEventMode, fmi3Error);
    if (!m->model_exchange) {
        logf_(m, ERROR, "fmi3EnterEventMode: this co-simulation instance has no event mode");
        return fmi3Error;
    }
    m->d.phase = EVENT;
    return fmi3OK;
}

EXPORT fmi3Status fmi3Terminate(fmi3Instance c) {
    CHECK(c, fmi3Terminate, fmi3Error);
    m->d.phase = TERMINATED;
    return fmi3OK;
}

EXPORT fmi3Status fmi3Reset(fmi3Instance c) {
    CHECK(c, fmi3Reset, fmi3Error);
    reset(m);
    return fmi3OK;
}

EXPORT fmi3Status fmi3SetDebugLogging(fmi3Instance c, fmi3Boolean on, size_t n,
                                      const fmi3String cats[]) {
    CHECK(c, fmi3SetDebugLogging, fmi3Error);
    return (fmi3Status)debug_logging(m, "fmi3SetDebugLogging", on, n, cats);
}

#define N_VALUES(call)                                                                     \
    if (nv != n) {                                                                         \
        logf_(m, ERROR, "%s: nValues = %zu for %zu scalar variables", #call, nv, n);      \
        return fmi3Error;                                                                  \
    }
EXPORT fmi3Status fmi3GetFloat64(fmi3Instance c, const fmi3ValueReference vr[], size_t n,
                                 fmi3Float64 v[], size_t nv) {
    CHECK(c, fmi3GetFloat64, fmi3Error);
    IO_CHECK(fmi3GetFloat64);
    N_VALUES(fmi3GetFloat64);
    return (fmi3Status)get_reals(m, "fmi3GetFloat64", vr, n, v);
}

EXPORT fmi3Status fmi3SetFloat64(fmi3Instance c, const fmi3ValueReference vr[], size_t n,
                                 const fmi3Float64 v[], size_t nv) {
    CHECK(c, fmi3SetFloat64, fmi3Error);
    IO_CHECK(fmi3SetFloat64);
    N_VALUES(fmi3SetFloat64);
    return (fmi3Status)set_reals(m, "fmi3SetFloat64", vr, n, v);
}

EXPORT fmi3Status fmi3GetInt32(fmi3Instance c, const fmi3ValueReference vr[], size_t n,
                               fmi3Int32 v[], size_t nv) {
    CHECK(c, fmi3GetInt32, fmi3Error);
    IO_CHECK(fmi3GetInt32);
    N_VALUES(fmi3GetInt32);
    return (fmi3Status)get_ints(m, "fmi3GetInt32", vr, n, v);
}

EXPORT fmi3Status fmi3SetInt32(fmi3Instance c, const fmi3ValueReference vr[], size_t n,
                               const fmi3Int32 v[], size_t nv) {
    CHECK(c, fmi3SetInt32, fmi3Error);
    IO_CHECK(fmi3SetInt32);
    N_VALUES(fmi3SetInt32);
    return (fmi3Status)set_ints(m, "fmi3SetInt32", vr, n, v);
}

/* The types this FMU has no variable of: a value reference given is refused. */
#define FMI3_NONE(fn, T, mode)                                                             \
    EXPORT fmi3Status fn(fmi3Instance c, const fmi3ValueReference vr[], size_t n, T v[],   \
                         size_t nv) {                                                      \
        (void)v; (void)nv;                                                                 \
        CHECK(c, fmi3##mode##Other, fmi3Error);                                            \
        NOT_NULL(vr, n, fn);                                                               \
        return (fmi3Status)no_such_type(m, #fn, vr, n);                                    \
    }
FMI3_NONE(fmi3GetFloat32, fmi3Float32, Get)
FMI3_NONE(fmi3GetInt8, fmi3Int8, Get)
FMI3_NONE(fmi3GetUInt8, fmi3UInt8, Get)
FMI3_NONE(fmi3GetInt16, fmi3Int16, Get)
FMI3_NONE(fmi3GetUInt16, fmi3UInt16, Get)
FMI3_NONE(fmi3GetUInt32, fmi3UInt32, Get)
FMI3_NONE(fmi3GetInt64, fmi3Int64, Get)
FMI3_NONE(fmi3GetUInt64, fmi3UInt64, Get)
FMI3_NONE(fmi3GetBoolean, fmi3Boolean, Get)
FMI3_NONE(fmi3GetString, fmi3String, Get)
FMI3_NONE(fmi3SetFloat32, const fmi3Float32, Set)
FMI3_NONE(fmi3SetInt8, const fmi3Int8, Set)
FMI3_NONE(fmi3SetUInt8, const fmi3UInt8, Set)
FMI3_NONE(fmi3SetInt16, const fmi3Int16, Set)
FMI3_NONE(fmi3SetUInt16, const fmi3UInt16, Set)
FMI3_NONE(fmi3SetUInt32, const fmi3UInt32, Set)
FMI3_NONE(fmi3SetInt64, const fmi3Int64, Set)
FMI3_NONE(fmi3SetUInt64, const fmi3UInt64, Set)
FMI3_NONE(fmi3SetBoolean, const fmi3Boolean, Set)
FMI3_NONE(fmi3SetString, const fmi3String, Set)

EXPORT fmi3Status fmi3GetBinary(fmi3Instance c, const fmi3ValueReference vr[], size_t n,
                                size_t sizes[], fmi3Binary v[], size_t nv) {
    (void)sizes; (void)v; (void)nv;
    CHECK(c, fmi3GetOther, fmi3Error);
    NOT_NULL(vr, n, fmi3GetBinary);
    return (fmi3Status)no_such_type(m, "fmi3GetBinary", vr, n);
}

EXPORT fmi3Status fmi3SetBinary(fmi3Instance c, const fmi3ValueReference vr[], size_t n,
                                const size_t sizes[], const fmi3Binary v[], size_t nv) {
    (void)sizes; (void)v; (void)nv;
    CHECK(c, fmi3SetOther, fmi3Error);
    NOT_NULL(vr, n, fmi3SetBinary);
    return (fmi3Status)no_such_type(m, "fmi3SetBinary", vr, n);
}

EXPORT fmi3Status fmi3GetClock(fmi3Instance c, const fmi3ValueReference vr[], size_t n,
                               fmi3Clock v[]) {
    (void)vr; (void)n; (void)v;
    CHECK(c, fmi3Clocks, fmi3Error);
    return fmi3Error;
}

EXPORT fmi3Status fmi3SetClock(fmi3Instance c, const fmi3ValueReference vr[], size_t n,
                               const fmi3Clock v[]) {
    (void)vr; (void)n; (void)v;
    CHECK(c, fmi3Clocks, fmi3Error);
    return fmi3Error;
}

EXPORT fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance c, fmi3ValueReference vr,
                                                      size_t *n) {
    (void)vr; (void)n;
    CHECK(c, fmi3GetNumberOfVariableDependencies, fmi3Error);
    return fmi3Error;
}

EXPORT fmi3Status fmi3GetVariableDependencies(fmi3Instance c, fmi3ValueReference dep,
                                              size_t ei[], fmi3ValueReference ind[],
                                              size_t eii[], fmi3DependencyKind kinds[],
                                              size_t n) {
    (void)dep; (void)ei; (void)ind; (void)eii; (void)kinds; (void)n;
    CHECK(c, fmi3GetVariableDependencies, fmi3Error);
    return fmi3Error;
}

EXPORT fmi3Status fmi3GetFMUState(fmi3Instance c, fmi3FMUState *s) {
    CHECK(c, fmi3GetFMUState, fmi3Error);
    return (fmi3Status)get_state(m, "fmi3GetFMUState", s);
}

EXPORT fmi3Status fmi3SetFMUState(fmi3Instance c, fmi3FMUState s) {
    CHECK(c, fmi3SetFMUState, fmi3Error);
    return (fmi3Status)set_state(m, "fmi3SetFMUState", s);
}

EXPORT fmi3Status fmi3FreeFMUState(fmi3Instance c, fmi3FMUState *s) {
    CHECK(c, fmi3FreeFMUState, fmi3Error);
    return (fmi3Status)free_state(m, "fmi3FreeFMUState", s);
}

EXPORT fmi3Status fmi3SerializedFMUStateSize(fmi3Instance c, fmi3FMUState s, size_t *size) {
    CHECK(c, fmi3SerializedFMUStateSize, fmi3Error);
    NOT_NULL(size, 1, fmi3SerializedFMUStateSize);
    if (!s || !find_state(m, s)) {
        logf_(m, ERROR, "fmi3SerializedFMUStateSize: state %p was not handed out by this "
              "instance (or is freed)", s);
        return fmi3Error;
    }
    *size = SERIAL_SIZE;
    return fmi3OK;
}

EXPORT fmi3Status fmi3SerializeFMUState(fmi3Instance c, fmi3FMUState s, fmi3Byte buf[],
                                        size_t size) {
    CHECK(c, fmi3SerializeFMUState, fmi3Error);
    return (fmi3Status)serialize(m, "fmi3SerializeFMUState", s, buf, size);
}

EXPORT fmi3Status fmi3DeserializeFMUState(fmi3Instance c, const fmi3Byte buf[], size_t size,
                                          fmi3FMUState *s) {
    CHECK(c, fmi3DeserializeFMUState, fmi3Error);
    return (fmi3Status)deserialize(m, "fmi3DeserializeFMUState", buf, size, s);
}

#define FMI3_DERIVATIVE(fn, call)                                                          \
    EXPORT fmi3Status fn(fmi3Instance c, const fmi3ValueReference u[], size_t nu,          \
                         const fmi3ValueReference k[], size_t nk, const fmi3Float64 seed[], \
                         size_t ns, fmi3Float64 sens[], size_t nsens) {                    \
        (void)u; (void)nu; (void)k; (void)nk; (void)seed; (void)ns; (void)sens; (void)nsens; \
        CHECK(c, call, fmi3Error);                                                         \
        return fmi3Error;                                                                  \
    }
FMI3_DERIVATIVE(fmi3GetDirectionalDerivative, fmi3GetDirectionalDerivative)
FMI3_DERIVATIVE(fmi3GetAdjointDerivative, fmi3GetAdjointDerivative)

EXPORT fmi3Status fmi3EnterConfigurationMode(fmi3Instance c) {
    CHECK(c, fmi3EnterConfigurationMode, fmi3Error);
    return fmi3Error;
}

EXPORT fmi3Status fmi3ExitConfigurationMode(fmi3Instance c) {
    CHECK(c, fmi3ExitConfigurationMode, fmi3Error);
    return fmi3Error;
}

/* No clocks: the interval and shift functions are refused by the mask. */
EXPORT fmi3Status fmi3GetIntervalDecimal(fmi3Instance c, const fmi3ValueReference vr[],
                                         size_t n, fmi3Float64 iv[], fmi3IntervalQualifier q[]) {
    (void)vr; (void)n; (void)iv; (void)q;
    CHECK(c, fmi3Clocks, fmi3Error);
    return fmi3Error;
}
EXPORT fmi3Status fmi3GetIntervalFraction(fmi3Instance c, const fmi3ValueReference vr[],
                                          size_t n, fmi3UInt64 cnt[], fmi3UInt64 res[],
                                          fmi3IntervalQualifier q[]) {
    (void)vr; (void)n; (void)cnt; (void)res; (void)q;
    CHECK(c, fmi3Clocks, fmi3Error);
    return fmi3Error;
}
EXPORT fmi3Status fmi3GetShiftDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t n,
                                      fmi3Float64 s[]) {
    (void)vr; (void)n; (void)s;
    CHECK(c, fmi3Clocks, fmi3Error);
    return fmi3Error;
}
EXPORT fmi3Status fmi3GetShiftFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t n,
                                       fmi3UInt64 cnt[], fmi3UInt64 res[]) {
    (void)vr; (void)n; (void)cnt; (void)res;
    CHECK(c, fmi3Clocks, fmi3Error);
    return fmi3Error;
}
EXPORT fmi3Status fmi3SetIntervalDecimal(fmi3Instance c, const fmi3ValueReference vr[],
                                         size_t n, const fmi3Float64 iv[]) {
    (void)vr; (void)n; (void)iv;
    CHECK(c, fmi3Clocks, fmi3Error);
    return fmi3Error;
}
EXPORT fmi3Status fmi3SetIntervalFraction(fmi3Instance c, const fmi3ValueReference vr[],
                                          size_t n, const fmi3UInt64 cnt[],
                                          const fmi3UInt64 res[]) {
    (void)vr; (void)n; (void)cnt; (void)res;
    CHECK(c, fmi3Clocks, fmi3Error);
    return fmi3Error;
}
EXPORT fmi3Status fmi3SetShiftDecimal(fmi3Instance c, const fmi3ValueReference vr[], size_t n,
                                      const fmi3Float64 s[]) {
    (void)vr; (void)n; (void)s;
    CHECK(c, fmi3Clocks, fmi3Error);
    return fmi3Error;
}
EXPORT fmi3Status fmi3SetShiftFraction(fmi3Instance c, const fmi3ValueReference vr[], size_t n,
                                       const fmi3UInt64 cnt[], const fmi3UInt64 res[]) {
    (void)vr; (void)n; (void)cnt; (void)res;
    CHECK(c, fmi3Clocks, fmi3Error);
    return fmi3Error;
}

EXPORT fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance c) {
    CHECK(c, fmi3EvaluateDiscreteStates, fmi3Error);
    return fmi3OK;                   /* no discrete states */
}

EXPORT fmi3Status fmi3UpdateDiscreteStates(fmi3Instance c, fmi3Boolean *need_update,
                                           fmi3Boolean *terminate, fmi3Boolean *nominals,
                                           fmi3Boolean *values, fmi3Boolean *next_defined,
                                           fmi3Float64 *next) {
    CHECK(c, fmi3UpdateDiscreteStates, fmi3Error);
    if (need_update) *need_update = false;
    if (terminate) *terminate = false;
    if (nominals) *nominals = false;
    if (values) *values = false;
    if (next_defined) *next_defined = false;
    if (next) *next = 0.0;
    return fmi3OK;
}

EXPORT fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance c) {
    CHECK(c, fmi3EnterContinuousTimeMode, fmi3Error);
    m->d.phase = CONT;
    return fmi3OK;
}

EXPORT fmi3Status fmi3CompletedIntegratorStep(fmi3Instance c, fmi3Boolean no_prior,
                                              fmi3Boolean *enter_event, fmi3Boolean *terminate) {
    (void)no_prior;
    CHECK(c, fmi3CompletedIntegratorStep, fmi3Error);
    NOT_NULL(enter_event, 1, fmi3CompletedIntegratorStep);
    NOT_NULL(terminate, 1, fmi3CompletedIntegratorStep);
    *enter_event = false;
    *terminate = false;
    return fmi3OK;
}

EXPORT fmi3Status fmi3SetTime(fmi3Instance c, fmi3Float64 t) {
    CHECK(c, fmi3SetTime, fmi3Error);
    return (fmi3Status)set_time(m, "fmi3SetTime", t);
}

EXPORT fmi3Status fmi3SetContinuousStates(fmi3Instance c, const fmi3Float64 x[], size_t n) {
    CHECK(c, fmi3SetContinuousStates, fmi3Error);
    return (fmi3Status)set_states(m, "fmi3SetContinuousStates", x, n);
}

EXPORT fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance c, fmi3Float64 dx[], size_t n) {
    CHECK(c, fmi3GetContinuousStateDerivatives, fmi3Error);
    return (fmi3Status)get_states(m, "fmi3GetContinuousStateDerivatives", dx, n, 1);
}

EXPORT fmi3Status fmi3GetEventIndicators(fmi3Instance c, fmi3Float64 z[], size_t n) {
    (void)z;
    CHECK(c, fmi3GetEventIndicators, fmi3Error);
    if (n == 0) return fmi3OK;
    logf_(m, ERROR, "fmi3GetEventIndicators: n = %zu: this FMU has no event indicators", n);
    return fmi3Error;
}

EXPORT fmi3Status fmi3GetContinuousStates(fmi3Instance c, fmi3Float64 x[], size_t n) {
    CHECK(c, fmi3GetContinuousStates, fmi3Error);
    return (fmi3Status)get_states(m, "fmi3GetContinuousStates", x, n, 0);
}

EXPORT fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance c, fmi3Float64 x[], size_t n) {
    CHECK(c, fmi3GetNominalsOfContinuousStates, fmi3Error);
    return (fmi3Status)get_states(m, "fmi3GetNominalsOfContinuousStates", x, n, 2);
}

EXPORT fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance c, size_t *n) {
    CHECK(c, fmi3GetNumberOfEventIndicators, fmi3Error);
    NOT_NULL(n, 1, fmi3GetNumberOfEventIndicators);
    *n = 0;
    return fmi3OK;
}

EXPORT fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance c, size_t *n) {
    CHECK(c, fmi3GetNumberOfContinuousStates, fmi3Error);
    NOT_NULL(n, 1, fmi3GetNumberOfContinuousStates);
    *n = 4;
    return fmi3OK;
}

EXPORT fmi3Status fmi3EnterStepMode(fmi3Instance c) {
    CHECK(c, fmi3EnterStepMode, fmi3Error);
    if (m->model_exchange) {
        logf_(m, ERROR, "fmi3EnterStepMode: this instance is model exchange: use "
              "fmi3EnterContinuousTimeMode");
        return fmi3Error;
    }
    m->d.phase = STEP;
    return fmi3OK;
}

EXPORT fmi3Status fmi3GetOutputDerivatives(fmi3Instance c, const fmi3ValueReference vr[],
                                           size_t n, const fmi3Int32 o[], fmi3Float64 v[],
                                           size_t nv) {
    (void)vr; (void)n; (void)o; (void)v; (void)nv;
    CHECK(c, fmi3GetOutputDerivatives, fmi3Error);
    return fmi3Error;
}

EXPORT fmi3Status fmi3DoStep(fmi3Instance c, fmi3Float64 t, fmi3Float64 h, fmi3Boolean no_prior,
                             fmi3Boolean *event_needed, fmi3Boolean *terminate,
                             fmi3Boolean *early_return, fmi3Float64 *last_time) {
    (void)no_prior;
    CHECK(c, fmi3DoStep, fmi3Error);
    NOT_NULL(event_needed, 1, fmi3DoStep);
    NOT_NULL(terminate, 1, fmi3DoStep);
    NOT_NULL(early_return, 1, fmi3DoStep);
    NOT_NULL(last_time, 1, fmi3DoStep);
    int status = do_step(m, "fmi3DoStep", t, h);
    *event_needed = false;
    *terminate = false;
    *early_return = false;
    *last_time = status == OK ? m->d.time : t;
    return (fmi3Status)status;
}

EXPORT fmi3Status fmi3ActivateModelPartition(fmi3Instance c, fmi3ValueReference clock,
                                             fmi3Float64 t) {
    (void)clock; (void)t;
    CHECK(c, fmi3ActivateModelPartition, fmi3Error);
    return fmi3Error;
}
