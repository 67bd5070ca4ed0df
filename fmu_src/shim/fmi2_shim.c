/*
 * The FMU's linux64 binary: finds and loads a Python runtime when the host has
 * none, then forwards every FMI 2.0 call to pythonfmu's binary, which lies
 * beside this one as pythonfmu-export.so.
 *
 * Why: pythonfmu's binary needs libpython's symbols already loaded globally,
 * so a C or C++ host without Python fails at load (undefined symbol
 * _Py_NoneStruct). This shim makes the FMU load in any host without
 * LD_PRELOAD.
 *
 * Where it looks for Python, in order (docs/how-to/fmus-in-other-tools.md):
 *   1. a Python already in the process (a Python host: fmpy, libcosimpy);
 *   2. CARTPOLE_FMU_LIBPYTHON: a libpython path; when set, the only candidate;
 *   3. resources/python_runtime.txt: the runtime build.py was run with;
 *   4. the python3 on PATH.
 * When none loads, fmi2Instantiate logs what it tried and returns NULL.
 *
 * It also makes the FMU's statuses honest: an error the Python slave logged
 * during a call turns that call's status into fmi2Error (pythonfmu can only
 * signal one through an exception, which it turns into fmi2Fatal). Messages of
 * status warning and above always reach the host; others only with logging
 * on and their category enabled by fmi2SetDebugLogging.
 *
 * Four more jobs (docs/explanation/fmu-internals.md):
 *   - wrong calls are refused with fmi2Error and a message naming the call, the
 *     variable and the rule, before Python sees them: a set of an output, of a
 *     fixed parameter after initialization, of an unknown value reference or of
 *     the wrong type; fmi2DoStep before initialization or with h < 0 or not finite;
 *   - no call is forwarded once the interpreter is finalized (a host's static
 *     destructor at exit): fmi2Error (fmi2FreeInstance: nothing);
 *   - the inputs and outputs live in memory this shim shares with the slave
 *     (cartpole_shim_attach): fmi2Get/Set of them never enter Python, and
 *     fmi2DoStep calls the slave's do_step itself, as pythonfmu would (statuses,
 *     messages and fmi2LastSuccessfulTime alike), without pythonfmu's bridge;
 *   - one export beyond FMI, cartpole_doStepIO: fmi2SetReal, fmi2DoStep and
 *     fmi2GetReal in one call, for the project's master (see it below).
 * The variable table (CARTPOLE_VARIABLES, CARTPOLE_N_SHARED_*) comes from
 * plant/interface.py: build.py generates it per FMU and passes it with -include.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <limits.h>
#include <math.h>
#include <pthread.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>
#include <wchar.h>

#define EXPORT __attribute__((visibility("default")))

#include "fmi2_types.h"

/* The variable table build.py generates (-include): X(name, type, causality, variability,
 * shared index: the slot in the shared reals (Real) or booleans (Boolean), -1 if none). */
#ifndef CARTPOLE_VARIABLES
#error "build.py passes the FMU's variable table with -include (CARTPOLE_VARIABLES)"
#endif
enum { T_REAL, T_INTEGER, T_BOOLEAN, T_STRING };
enum { C_PARAMETER, C_CALCULATED, C_INPUT, C_OUTPUT, C_LOCAL, C_INDEPENDENT };
enum { V_CONSTANT, V_FIXED, V_TUNABLE, V_DISCRETE, V_CONTINUOUS };
typedef struct {
    const char *name;
    int type, causality, variability, shared;
} VarInfo;
#define VAR_ROW(name, type, causality, variability, shared) {name, type, causality, variability, shared},
static const VarInfo VARS[] = {CARTPOLE_VARIABLES(VAR_ROW)};
#define N_VARS (sizeof VARS / sizeof VARS[0])
static const char *const TYPE_NAMES[] = {"Real", "Integer", "Boolean", "String"};
static const char *const CAUSALITY_NAMES[] = {"parameter", "calculatedParameter", "input",
                                              "output", "local", "independent"};

/* FMI 2.0's co-simulation state machine (fmu_src/fmi_states.py, which build.py passes
 * with -include too): its states, and per call CARTPOLE_MASK_<call> (bit i: state i) and
 * CARTPOLE_ALLOWED_<call> (their names). The slave keeps the instance's state in the
 * shim's memory (cartpole_shim_attach); the shim checks every call against it first. */
#ifndef CARTPOLE_STATES
#error "build.py passes the FMU's state table with -include (CARTPOLE_STATES)"
#endif
#ifndef CARTPOLE_GUID
#error "build.py passes the FMU's GUID with -include (CARTPOLE_GUID)"
#endif
#define STATE_ENUM(name) S_##name,
#define STATE_NAME(name) #name,
enum { CARTPOLE_STATES(STATE_ENUM) N_STATES };
static const char *const STATE_NAMES[] = {CARTPOLE_STATES(STATE_NAME)};

#define MAX_CATEGORIES 16
#define MAX_MESSAGE 4096

typedef struct {
    fmi2Component inner;
    fmi2CallbackFunctions host;   /* the host's callbacks */
    fmi2CallbackFunctions mine;   /* given to pythonfmu: our logger, us as environment */
    char *name;
    int logging_on;
    int n_categories;             /* 0 with logging on: every category */
    char *categories[MAX_CATEGORIES];
    int errors;                   /* error messages logged during the current call */
    fmi2FMUstate *states;         /* the states this instance handed out and not yet freed */
    size_t n_states, cap_states;
    int fmi_state;                /* the slave's, in the state machine (written by the slave) */
    int attached;                 /* the slave reads and writes `reals`/`booleans`/`fmi_state` */
    void *slave, *log_queue;      /* borrowed: the Python slave and its log queue (attach) */
    int stepped;                  /* a doStep went the direct way: last_successful is ours */
    double last_successful;       /* fmi2LastSuccessfulTime, as pythonfmu's cppfmu keeps it */
    double reals[CARTPOLE_N_SHARED_REAL > 0 ? CARTPOLE_N_SHARED_REAL : 1];
    fmi2Boolean booleans[CARTPOLE_N_SHARED_BOOLEAN > 0 ? CARTPOLE_N_SHARED_BOOLEAN : 1];
} Shim;

/* The largest serialized state fmi2DeSerializeFMUstate takes (ours are a few kB of JSON). */
#define MAX_SERIALIZED_STATE ((size_t)16 << 20)

/* The forwarded functions of pythonfmu's binary. */
#define INNER_FUNCTIONS(X) \
    X(fmi2Component, fmi2Instantiate, (fmi2String, fmi2Type, fmi2String, fmi2String, const fmi2CallbackFunctions *, fmi2Boolean, fmi2Boolean)) \
    X(void, fmi2FreeInstance, (fmi2Component)) \
    X(fmi2Status, fmi2SetupExperiment, (fmi2Component, fmi2Boolean, fmi2Real, fmi2Real, fmi2Boolean, fmi2Real)) \
    X(fmi2Status, fmi2EnterInitializationMode, (fmi2Component)) \
    X(fmi2Status, fmi2ExitInitializationMode, (fmi2Component)) \
    X(fmi2Status, fmi2Terminate, (fmi2Component)) \
    X(fmi2Status, fmi2Reset, (fmi2Component)) \
    X(fmi2Status, fmi2GetReal, (fmi2Component, const fmi2ValueReference *, size_t, fmi2Real *)) \
    X(fmi2Status, fmi2GetInteger, (fmi2Component, const fmi2ValueReference *, size_t, fmi2Integer *)) \
    X(fmi2Status, fmi2GetBoolean, (fmi2Component, const fmi2ValueReference *, size_t, fmi2Boolean *)) \
    X(fmi2Status, fmi2GetString, (fmi2Component, const fmi2ValueReference *, size_t, fmi2String *)) \
    X(fmi2Status, fmi2SetReal, (fmi2Component, const fmi2ValueReference *, size_t, const fmi2Real *)) \
    X(fmi2Status, fmi2SetInteger, (fmi2Component, const fmi2ValueReference *, size_t, const fmi2Integer *)) \
    X(fmi2Status, fmi2SetBoolean, (fmi2Component, const fmi2ValueReference *, size_t, const fmi2Boolean *)) \
    X(fmi2Status, fmi2SetString, (fmi2Component, const fmi2ValueReference *, size_t, const fmi2String *)) \
    X(fmi2Status, fmi2GetFMUstate, (fmi2Component, fmi2FMUstate *)) \
    X(fmi2Status, fmi2SetFMUstate, (fmi2Component, fmi2FMUstate)) \
    X(fmi2Status, fmi2FreeFMUstate, (fmi2Component, fmi2FMUstate *)) \
    X(fmi2Status, fmi2SerializedFMUstateSize, (fmi2Component, fmi2FMUstate, size_t *)) \
    X(fmi2Status, fmi2SerializeFMUstate, (fmi2Component, fmi2FMUstate, fmi2Byte *, size_t)) \
    X(fmi2Status, fmi2DeSerializeFMUstate, (fmi2Component, const fmi2Byte *, size_t, fmi2FMUstate *)) \
    X(fmi2Status, fmi2GetDirectionalDerivative, (fmi2Component, const fmi2ValueReference *, size_t, const fmi2ValueReference *, size_t, const fmi2Real *, fmi2Real *)) \
    X(fmi2Status, fmi2SetRealInputDerivatives, (fmi2Component, const fmi2ValueReference *, size_t, const fmi2Integer *, const fmi2Real *)) \
    X(fmi2Status, fmi2GetRealOutputDerivatives, (fmi2Component, const fmi2ValueReference *, size_t, const fmi2Integer *, fmi2Real *)) \
    X(fmi2Status, fmi2DoStep, (fmi2Component, fmi2Real, fmi2Real, fmi2Boolean)) \
    X(fmi2Status, fmi2CancelStep, (fmi2Component)) \
    X(fmi2Status, fmi2GetStatus, (fmi2Component, const fmi2StatusKind, fmi2Status *)) \
    X(fmi2Status, fmi2GetRealStatus, (fmi2Component, const fmi2StatusKind, fmi2Real *)) \
    X(fmi2Status, fmi2GetIntegerStatus, (fmi2Component, const fmi2StatusKind, fmi2Integer *)) \
    X(fmi2Status, fmi2GetBooleanStatus, (fmi2Component, const fmi2StatusKind, fmi2Boolean *)) \
    X(fmi2Status, fmi2GetStringStatus, (fmi2Component, const fmi2StatusKind, fmi2String *))

#define DECLARE(ret, name, args) static ret(*inner_##name) args;
INNER_FUNCTIONS(DECLARE)

#include "python_loader.h"   /* append, shim_dir, load_python, load_once: finding a Python */

/* pythonfmu 0.7.0's binary keeps a static std::shared_ptr<PyState> and also resets it
 * in a destructor function, finalizePythonInterpreter. At exit the static's C++
 * destructor (an exit handler) releases the shared state first; the destructor
 * function, run later by _dl_fini, then decrements the freed control block's counts:
 * a write into freed heap memory (valgrind: "Invalid read of size 4 in
 * finalizePythonInterpreter ... free'd by __run_exit_handlers"), which now and then
 * aborts the host with "corrupted double-linked list". Calling it from an exit handler
 * registered after pythonfmu's (so it runs before) releases the state once and leaves
 * the pointer null, so both later steps find nothing to do. */
static void (*inner_finalize)(void);
static void finalize_inner(void) {
    if (inner_finalize) inner_finalize();
}

static int load_inner(char *tried) {
    char dir[PATH_MAX], path[PATH_MAX + 32];
    if (!shim_dir(dir, sizeof dir)) {
        append(tried, "cannot locate the FMU's binary folder; ");
        return 0;
    }
    snprintf(path, sizeof path, "%s/pythonfmu-export.so", dir);
    void *h = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!h) {
        const char *err = dlerror();
        append(tried, "%s: %s; ", path, err ? err : "not loadable");
        return 0;
    }
#define RESOLVE(ret, name, args)                                   \
    inner_##name = (ret(*) args)dlsym(h, #name);                   \
    if (!inner_##name) {                                           \
        append(tried, "%s lacks %s; ", path, #name);               \
        return 0;                                                  \
    }
    INNER_FUNCTIONS(RESOLVE)
    inner_finalize = (void (*)(void))dlsym(h, "finalizePythonInterpreter");
    if (inner_finalize) atexit(finalize_inner);
    return 1;
}

/* ---- is the interpreter alive? -----------------------------------------
 * A host that never freed its instances may call fmi2Terminate or
 * fmi2FreeInstance from a static destructor or a C exit handler after Python was
 * finalized: forwarding then crashes in PyGILState_Ensure. Py_IsInitialized says
 * whether it was; Py_IsFinalizing (3.13) or _Py_IsFinalizing (3.7-3.12) whether
 * Py_FinalizeEx is under way, when no Python thread state may be created. */
static int (*py_is_initialized)(void);
static int (*py_is_finalizing)(void);

/* What fmi2DoStep needs to call the slave's do_step itself (see fmi2DoStep). */
static int (*py_gil_ensure)(void);
static void (*py_gil_release)(int);
static void *(*py_vectorcall_method)(void *, void *const *, size_t, void *);
static void *(*py_float)(double);
static int (*py_is_true)(void *);
static void (*py_decref)(void *);
static ssize_t (*py_list_size)(void *);
static void (*py_err_clear)(void);
static void *(*py_intern)(const char *);
static int direct_step;           /* every one of them resolved */
static void *do_step_name;        /* "do_step", interned once under the GIL */

static void resolve_liveness(void) {
    py_is_initialized = (int (*)(void))dlsym(RTLD_DEFAULT, "Py_IsInitialized");
    py_is_finalizing = (int (*)(void))dlsym(RTLD_DEFAULT, "Py_IsFinalizing");
    if (!py_is_finalizing) py_is_finalizing = (int (*)(void))dlsym(RTLD_DEFAULT, "_Py_IsFinalizing");
#define PY_SYMBOL(var, name) (var = (__typeof__(var))dlsym(RTLD_DEFAULT, name)) != NULL
    direct_step = PY_SYMBOL(py_gil_ensure, "PyGILState_Ensure") &&
                  PY_SYMBOL(py_gil_release, "PyGILState_Release") &&
                  PY_SYMBOL(py_vectorcall_method, "PyObject_VectorcallMethod") &&
                  PY_SYMBOL(py_float, "PyFloat_FromDouble") &&
                  PY_SYMBOL(py_is_true, "PyObject_IsTrue") && PY_SYMBOL(py_decref, "Py_DecRef") &&
                  PY_SYMBOL(py_list_size, "PyList_Size") && PY_SYMBOL(py_err_clear, "PyErr_Clear") &&
                  PY_SYMBOL(py_intern, "PyUnicode_InternFromString");
}

static int python_alive(void) {
    return py_is_initialized && py_is_initialized() && !(py_is_finalizing && py_is_finalizing());
}

/* Load once per process; remember a failure and its reason. */
static int ensure_loaded(void) { return load_once(load_inner, resolve_liveness, "pythonfmu's"); }

/* ---- logging ------------------------------------------------------------ */

static int category_enabled(const Shim *s, fmi2String category) {
    if (!s->logging_on) return 0;
    if (s->n_categories == 0) return 1;
    for (int i = 0; i < s->n_categories; i++)
        if (category && strcmp(category, s->categories[i]) == 0) return 1;
    return 0;
}

/* pythonfmu hands over plain text as the format argument. Hosts differ: C hosts
 * format it with their arguments, fmpy shows it as it is. So pass the text as the
 * format with every '%' doubled and no arguments: right for both. */
static void escape_percent(const char *in, char *out, size_t size) {
    size_t j = 0;
    for (size_t i = 0; in[i] && j + 2 < size; i++) {
        if (in[i] == '%') out[j++] = '%';
        out[j++] = in[i];
    }
    out[j] = '\0';
}

static void shim_logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status,
                        fmi2String category, fmi2String message, ...) {
    Shim *s = (Shim *)env;
    if (!s) return;
    if (status >= fmi2Error) s->errors++;
    if (!s->host.logger) return;
    if (status >= fmi2Warning || category_enabled(s, category)) {
        char text[MAX_MESSAGE];
        escape_percent(message ? message : "", text, sizeof text);
        s->host.logger(s->host.componentEnvironment, name, status, category, text);
    }
}

static fmi2Status honest(Shim *s, fmi2Status status) {
    return (s->errors > 0 && status < fmi2Error) ? fmi2Error : status;
}

/* A call the shim refuses before the slave sees it: fmi2Error, and why, to the host. */
static fmi2Status refuse(Shim *s, const char *fmt, ...) {
    char text[MAX_MESSAGE], escaped[MAX_MESSAGE];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(text, sizeof text, fmt, ap);
    va_end(ap);
    if (s->host.logger) {
        escape_percent(text, escaped, sizeof escaped);
        s->host.logger(s->host.componentEnvironment, s->name, fmi2Error, "logStatusError",
                       escaped);
    }
    return fmi2Error;
}

/* A call that arrives after the interpreter is gone: fmi2Error, and no message, since the
 * host's logger may be a Python callback that died with it (fmpy's is). */
#define ALIVE_OR_ERROR(s)                  \
    if (!python_alive()) return fmi2Error;

/* A call the state machine does not allow in the instance's state: fmi2Error, in the words
 * of fmi_states.StateMachine.refusal, and nothing changes. Without an attached slave the
 * shim does not know the state: the slave's own guard checks what reaches it. */
#define ALLOWED(s, call)                                                                     \
    if (s->attached && !((CARTPOLE_MASK_##call >> s->fmi_state) & 1u))                     \
        return refuse(s, #call " is not allowed in state %s: " CARTPOLE_MACHINE_NAME         \
                      " allows it only in " CARTPOLE_ALLOWED_##call "; the instance stays "  \
                      "in %s", STATE_NAMES[s->fmi_state], STATE_NAMES[s->fmi_state]);

/* ---- the variable table and the shared values ---------------------------- */

/* The instance whose slave is being made (fmi2Instantiate, fmi2Reset): the one
 * cartpole_shim_attach hands its memory to. Per thread: hosts instantiate in parallel. */
static __thread Shim *attaching;

/* Called by the slave (fmu_support.Slave.declare) while it is made: hands it this
 * instance's memory for its inputs and outputs, the layout build.py generated
 * from plant/interface.py; 0 (the slave keeps its own) if the counts differ or no
 * instance is being made. */
EXPORT int cartpole_shim_attach(size_t n_real, size_t n_boolean, double **reals,
                                fmi2Boolean **booleans, int **fmi_state, void *slave,
                                void *log_queue) {
    Shim *s = attaching;
    if (!s || !reals || !booleans || !fmi_state || n_real != CARTPOLE_N_SHARED_REAL ||
        n_boolean != CARTPOLE_N_SHARED_BOOLEAN)
        return 0;
    *reals = s->reals;
    *booleans = s->booleans;
    *fmi_state = &s->fmi_state;
    s->attached = 1;
    s->slave = slave;             /* pythonfmu holds both for the instance's life */
    s->log_queue = log_queue;
    return 1;
}

/* Check every value reference of a get (setting = 0) or set (1) of `type`, with
 * the rule it breaks; *shared: all of them live in the shared memory. */
static int check_refs(Shim *s, const char *call, int type, int setting,
                      const fmi2ValueReference vr[], size_t n, int *shared) {
    *shared = s->attached;
    for (size_t i = 0; i < n; i++) {
        if (vr[i] >= N_VARS) {
            refuse(s, "%s: value reference %u is unknown: this FMU's are 0 to %zu "
                   "(modelDescription.xml)", call, vr[i], N_VARS - 1);
            return 0;
        }
        const VarInfo *var = &VARS[vr[i]];
        if (var->type != type) {
            refuse(s, "%s: %s (value reference %u) is %s %s variable: use fmi2%s%s", call,
                   var->name, vr[i], var->type == T_INTEGER ? "an" : "a", TYPE_NAMES[var->type],
                   setting ? "Set" : "Get",
                   TYPE_NAMES[var->type]);
            return 0;
        }
        if (setting && var->causality != C_INPUT && var->causality != C_PARAMETER) {
            refuse(s, "%s: %s (value reference %u) is %s %s: a host may set only inputs and "
                   "parameters (FMI 2.0); it was left as it was", call, var->name, vr[i],
                   var->causality == C_INPUT || var->causality == C_OUTPUT ||
                   var->causality == C_INDEPENDENT ? "an" : "a",
                   CAUSALITY_NAMES[var->causality]);
            return 0;
        }
        if (setting && var->causality == C_PARAMETER &&
            (var->variability == V_CONSTANT ||
             (var->variability == V_FIXED && s->fmi_state != S_instantiated &&
              s->fmi_state != S_initializationMode))) {
            refuse(s, "%s: %s (value reference %u) is a fixed parameter: a host may set it "
                   "only before fmi2ExitInitializationMode (FMI 2.0), and this instance is %s; "
                   "the value that runs stays (fmi2Reset to choose another)", call, var->name,
                   vr[i], STATE_NAMES[s->fmi_state]);
            return 0;
        }
        if (var->shared < 0) *shared = 0;
    }
    return 1;
}

/* ---- FMU states ----------------------------------------------------------
 * pythonfmu hands out a state as a Python object's address and frees it with a
 * Py_DECREF: a state freed twice, one of another instance or FMU, or any other
 * pointer would corrupt the interpreter. So the shim keeps the states each
 * instance handed out, refuses any other with fmi2Error, nulls the host's pointer
 * when it frees one, and frees those left over with the instance. */

static long state_index(const Shim *s, fmi2FMUstate st) {
    for (size_t i = 0; i < s->n_states; i++)
        if (s->states[i] == st) return (long)i;
    return -1;
}

static int remember_state(Shim *s, fmi2FMUstate st) {
    if (s->n_states == s->cap_states) {
        size_t cap = s->cap_states ? 2 * s->cap_states : 8;
        fmi2FMUstate *grown = realloc(s->states, cap * sizeof *grown);
        if (!grown) return 0;
        s->states = grown;
        s->cap_states = cap;
    }
    s->states[s->n_states++] = st;
    return 1;
}

static void release_state(Shim *s, long i) {
    fmi2FMUstate st = s->states[i];
    s->states[i] = s->states[--s->n_states];
    s->errors = 0;
    inner_fmi2FreeFMUstate(s->inner, &st);
}

#define KNOWN_STATE(call, st)                                                                  \
    if (state_index(s, st) < 0)                                                               \
        return refuse(s, call ": FMUstate %p is not a state this instance handed out (or it "  \
                      "was freed): pass one from its fmi2GetFMUstate or "                     \
                      "fmi2DeSerializeFMUstate", (void *)st);

/* Where a new state goes: a pointer to NULL or to a state this instance handed out. */
static int receivable(Shim *s, const char *call, fmi2FMUstate *st) {
    if (!st) {
        refuse(s, "%s: the FMUstate pointer is NULL", call);
        return 0;
    }
    if (*st && state_index(s, *st) < 0) {
        refuse(s, "%s: *FMUstate %p is not a state this instance handed out (or it was "
               "freed): set it to NULL for a new one", call, *st);
        return 0;
    }
    return 1;
}

/* Hand a new state to the host in *st; a state already there is replaced, as the
 * standard allows (its memory may be reused), and freed. */
static fmi2Status hand_out(Shim *s, const char *call, fmi2Status status, fmi2FMUstate fresh,
                           fmi2FMUstate *st) {
    if (status >= fmi2Error || !remember_state(s, fresh)) {
        if (fresh) inner_fmi2FreeFMUstate(s->inner, &fresh);
        return status >= fmi2Error ? status : refuse(s, "%s: out of memory", call);
    }
    long old = *st ? state_index(s, *st) : -1;
    if (old >= 0) release_state(s, old);
    *st = fresh;
    return status;
}

/* ---- FMI 2.0 ------------------------------------------------------------ */

EXPORT const char *fmi2GetTypesPlatform(void) { return "default"; }
EXPORT const char *fmi2GetVersion(void) { return "2.0"; }

EXPORT fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                                     fmi2String fmuResourceLocation,
                                     const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                                     fmi2Boolean loggingOn) {
    if (loaded == 1 && !python_alive()) return NULL;      /* the host is exiting */
    if (!ensure_loaded()) {
        if (functions && functions->logger) {
            char text[MAX_MESSAGE];
            escape_percent(load_error, text, sizeof text);
            functions->logger(functions->componentEnvironment, instanceName, fmi2Error,
                              "logStatusError", text);
        }
        return NULL;
    }
    /* pythonfmu never looks at the GUID: a host that loaded another build of this FMU (or
     * another FMU under this name) would run it against the wrong modelDescription. */
    if (!fmuGUID || strcmp(fmuGUID, CARTPOLE_GUID) != 0 || fmuType != fmi2CoSimulation) {
        if (functions && functions->logger) {
            char text[MAX_MESSAGE], escaped[MAX_MESSAGE];
            if (fmuType != fmi2CoSimulation)
                snprintf(text, sizeof text, "fmi2Instantiate: fmuType %d is not allowed: this "
                         "FMU is for co-simulation only (fmi2CoSimulation = 1); no instance "
                         "made", (int)fmuType);
            else
                snprintf(text, sizeof text, "fmi2Instantiate: GUID %s%s%s is not this FMU's: "
                         "its modelDescription.xml says %s; no instance made (load the "
                         "modelDescription of the FMU you extracted)", fmuGUID ? "\"" : "",
                         fmuGUID ? fmuGUID : "NULL", fmuGUID ? "\"" : "", CARTPOLE_GUID);
            escape_percent(text, escaped, sizeof escaped);
            functions->logger(functions->componentEnvironment, instanceName, fmi2Error,
                              "logStatusError", escaped);
        }
        return NULL;
    }
    Shim *s = calloc(1, sizeof *s);
    if (!s) return NULL;
    if (functions) s->host = *functions;
    s->mine = s->host;
    s->mine.logger = shim_logger;
    s->mine.componentEnvironment = s;
    s->name = strdup(instanceName ? instanceName : "");
    s->logging_on = loggingOn;
    s->fmi_state = S_instantiated;
    attaching = s;
    s->inner = inner_fmi2Instantiate(instanceName, fmuType, fmuGUID, fmuResourceLocation, &s->mine,
                                     visible, 1 /* filtered here */);
    attaching = NULL;
    if (!s->inner) {
        free(s->name);
        free(s);
        return NULL;
    }
    return s;
}

EXPORT void fmi2FreeInstance(fmi2Component c) {
    Shim *s = (Shim *)c;
    if (!s) return;
    if (!python_alive()) return;          /* at exit, after Python: leave it to the OS */
    while (s->n_states > 0) release_state(s, (long)s->n_states - 1);
    free(s->states);
    inner_fmi2FreeInstance(s->inner);
    for (int i = 0; i < s->n_categories; i++) free(s->categories[i]);
    free(s->name);
    free(s);
}

EXPORT fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                                      const fmi2String categories[]) {
    Shim *s = (Shim *)c;
    if (!s) return fmi2Error;
    ALLOWED(s, fmi2SetDebugLogging)
    for (int i = 0; i < s->n_categories; i++) free(s->categories[i]);
    s->n_categories = 0;
    s->logging_on = loggingOn;
    for (size_t i = 0; i < nCategories && i < MAX_CATEGORIES; i++)
        s->categories[s->n_categories++] = strdup(categories[i] ? categories[i] : "");
    return fmi2OK;
}

/* Every other function: check the state, forward, then report an error the slave logged.
 * The slave moves the instance through the state machine (fmu_support._guarded). */
#define FORWARD(name, params, args)                  \
    EXPORT fmi2Status name params {                  \
        Shim *s = (Shim *)c;                         \
        if (!s) return fmi2Error;                    \
        ALIVE_OR_ERROR(s)                            \
        ALLOWED(s, name)                             \
        s->errors = 0;                               \
        return honest(s, inner_##name args);         \
    }

FORWARD(fmi2SetupExperiment, (fmi2Component c, fmi2Boolean td, fmi2Real tol, fmi2Real t0, fmi2Boolean sd, fmi2Real t1), (s->inner, td, tol, t0, sd, t1))
FORWARD(fmi2EnterInitializationMode, (fmi2Component c), (s->inner))
FORWARD(fmi2ExitInitializationMode, (fmi2Component c), (s->inner))
FORWARD(fmi2Terminate, (fmi2Component c), (s->inner))

EXPORT fmi2Status fmi2Reset(fmi2Component c) {
    Shim *s = (Shim *)c;
    if (!s) return fmi2Error;
    ALIVE_OR_ERROR(s)
    ALLOWED(s, fmi2Reset)
    s->errors = 0;
    s->slave = s->log_queue = NULL;      /* pythonfmu drops the slave ... */
    s->stepped = 0;
    attaching = s;                       /* ... and the one it makes anew attaches again */
    fmi2Status status = honest(s, inner_fmi2Reset(s->inner));
    attaching = NULL;
    return status;
}
/* Getters and setters: pythonfmu reads vr[0..n) and v[0..n) unchecked, so each
 * reference is checked here first (check_refs). When every one is an input or
 * output, the call is served from the shared memory without entering Python
 * (SERVE: the statement for value i); otherwise it is forwarded. */
#define VALUES(name, type, setting, params, args, serve)                                     \
    EXPORT fmi2Status name params {                                                          \
        Shim *s = (Shim *)c;                                                                 \
        if (!s) return fmi2Error;                                                            \
        ALLOWED(s, name)                                                                     \
        if (n > 0 && (!vr || !v))                                                            \
            return refuse(s, #name ": %zu values with the value references at %p and the "   \
                          "values at %p: neither may be NULL", n, (const void *)vr,          \
                          (const void *)v);                                                  \
        int shared;                                                                          \
        if (!check_refs(s, #name, type, setting, vr, n, &shared)) return fmi2Error;         \
        if (shared) {                                                                        \
            for (size_t i = 0; i < n; i++) { serve; }                                        \
            return fmi2OK;                                                                   \
        }                                                                                    \
        ALIVE_OR_ERROR(s)                                                                    \
        s->errors = 0;                                                                       \
        return honest(s, inner_##name args);                                                 \
    }
#define SLOT(i) VARS[vr[i]].shared
#define NOT_SHARED (void)0     /* no Integer or String lives in the shared memory */

VALUES(fmi2GetReal, T_REAL, 0, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]), (s->inner, vr, n, v), v[i] = s->reals[SLOT(i)])
VALUES(fmi2GetInteger, T_INTEGER, 0, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]), (s->inner, vr, n, v), NOT_SHARED)
VALUES(fmi2GetBoolean, T_BOOLEAN, 0, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]), (s->inner, vr, n, v), v[i] = s->booleans[SLOT(i)])
VALUES(fmi2GetString, T_STRING, 0, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]), (s->inner, vr, n, v), NOT_SHARED)
VALUES(fmi2SetReal, T_REAL, 1, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]), (s->inner, vr, n, v), s->reals[SLOT(i)] = v[i])
VALUES(fmi2SetInteger, T_INTEGER, 1, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]), (s->inner, vr, n, v), NOT_SHARED)
VALUES(fmi2SetBoolean, T_BOOLEAN, 1, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]), (s->inner, vr, n, v), s->booleans[SLOT(i)] = v[i] ? 1 : 0)
VALUES(fmi2SetString, T_STRING, 1, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]), (s->inner, vr, n, v), NOT_SHARED)

EXPORT fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *st) {
    Shim *s = (Shim *)c;
    if (!s) return fmi2Error;
    ALIVE_OR_ERROR(s)
    ALLOWED(s, fmi2GetFMUstate)
    if (!receivable(s, "fmi2GetFMUstate", st)) return fmi2Error;
    fmi2FMUstate fresh = NULL;
    s->errors = 0;
    fmi2Status status = honest(s, inner_fmi2GetFMUstate(s->inner, &fresh));
    return hand_out(s, "fmi2GetFMUstate", status, fresh, st);
}

EXPORT fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate st) {
    Shim *s = (Shim *)c;
    if (!s) return fmi2Error;
    ALIVE_OR_ERROR(s)
    ALLOWED(s, fmi2SetFMUstate)
    KNOWN_STATE("fmi2SetFMUstate", st)
    s->errors = 0;
    return honest(s, inner_fmi2SetFMUstate(s->inner, st));
}

EXPORT fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *st) {
    Shim *s = (Shim *)c;
    if (!s) return fmi2Error;
    ALIVE_OR_ERROR(s)
    ALLOWED(s, fmi2FreeFMUstate)
    if (!st || !*st) return fmi2OK;            /* the standard: a NULL state is ignored */
    KNOWN_STATE("fmi2FreeFMUstate", *st)
    release_state(s, state_index(s, *st));
    *st = NULL;
    return honest(s, fmi2OK);
}

EXPORT fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate st, size_t *size) {
    Shim *s = (Shim *)c;
    if (!s) return fmi2Error;
    ALIVE_OR_ERROR(s)
    ALLOWED(s, fmi2SerializedFMUstateSize)
    KNOWN_STATE("fmi2SerializedFMUstateSize", st)
    if (!size) return refuse(s, "fmi2SerializedFMUstateSize: the size pointer is NULL");
    s->errors = 0;
    return honest(s, inner_fmi2SerializedFMUstateSize(s->inner, st, size));
}

EXPORT fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate st, fmi2Byte b[],
                                        size_t size) {
    Shim *s = (Shim *)c;
    if (!s) return fmi2Error;
    ALIVE_OR_ERROR(s)
    ALLOWED(s, fmi2SerializeFMUstate)
    KNOWN_STATE("fmi2SerializeFMUstate", st)
    size_t needed = 0;
    s->errors = 0;
    fmi2Status status = honest(s, inner_fmi2SerializedFMUstateSize(s->inner, st, &needed));
    if (status >= fmi2Error) return status;
    if (!b || size < needed)      /* pythonfmu copies `size` bytes, whatever the state's size */
        return refuse(s, "fmi2SerializeFMUstate: a buffer of %zu bytes at %p cannot hold the "
                      "state's %zu (fmi2SerializedFMUstateSize)", size, (void *)b, needed);
    return honest(s, inner_fmi2SerializeFMUstate(s->inner, st, b, needed));
}

EXPORT fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t size,
                                          fmi2FMUstate *st) {
    Shim *s = (Shim *)c;
    if (!s) return fmi2Error;
    ALIVE_OR_ERROR(s)
    ALLOWED(s, fmi2DeSerializeFMUstate)
    if (!receivable(s, "fmi2DeSerializeFMUstate", st)) return fmi2Error;
    if (!b || size == 0 || size > MAX_SERIALIZED_STATE)
        return refuse(s, "fmi2DeSerializeFMUstate: %zu bytes at %p are not a serialized state "
                      "of this FMU (1 to %zu bytes)", size, (const void *)b,
                      MAX_SERIALIZED_STATE);
    fmi2FMUstate fresh = NULL;
    s->errors = 0;
    fmi2Status status = honest(s, inner_fmi2DeSerializeFMUstate(s->inner, b, size, &fresh));
    return hand_out(s, "fmi2DeSerializeFMUstate", status, fresh, st);
}

FORWARD(fmi2GetDirectionalDerivative, (fmi2Component c, const fmi2ValueReference u[], size_t nu, const fmi2ValueReference z[], size_t nz, const fmi2Real dv[], fmi2Real dz[]), (s->inner, u, nu, z, nz, dv, dz))
FORWARD(fmi2SetRealInputDerivatives, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer order[], const fmi2Real v[]), (s->inner, vr, n, order, v))
FORWARD(fmi2GetRealOutputDerivatives, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer order[], fmi2Real v[]), (s->inner, vr, n, order, v))
EXPORT fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noSetPrior) {
    Shim *s = (Shim *)c;
    if (!s) return fmi2Error;
    ALLOWED(s, fmi2DoStep)
    if (!isfinite(t) || !isfinite(h) || h < 0)
        return refuse(s, "fmi2DoStep(t=%.17g, h=%.17g) is not allowed: t and h must be finite "
                      "and h >= 0 (FMI 2.0: a step never goes back in time); the instance is "
                      "left as it was", t, h);
    ALIVE_OR_ERROR(s)
    s->errors = 0;
    if (!direct_step || !s->slave) return honest(s, inner_fmi2DoStep(s->inner, t, h, noSetPrior));
    /* What pythonfmu's doStep does, without its bridge (~1 us a call): call the slave's
     * do_step(t, h) under the GIL; True is fmi2OK, False fmi2Discard (cppfmu's mapping),
     * and the last successful time is kept as cppfmu keeps it. A message the slave
     * queued is handed over by pythonfmu itself: an fmi2GetReal of nothing runs its
     * clearLogBuffer, so logging and honest() work exactly as through its doStep. */
    int gil = py_gil_ensure();
    if (!do_step_name) do_step_name = py_intern("do_step");
    void *args[3] = {s->slave, py_float(t), py_float(h)};
    void *result = do_step_name && args[1] && args[2]
                       ? py_vectorcall_method(do_step_name, args, 3, NULL) : NULL;
    int ok = result ? py_is_true(result) : -1;
    if (result) py_decref(result);
    if (args[1]) py_decref(args[1]);
    if (args[2]) py_decref(args[2]);
    if (ok < 0) py_err_clear();   /* the slave's guard lets nothing out; this is a failed call */
    ssize_t pending = py_list_size(s->log_queue);
    if (pending < 0) py_err_clear();
    py_gil_release(gil);
    if (pending != 0) inner_fmi2GetReal(s->inner, NULL, 0, NULL);
    if (ok < 0)
        return refuse(s, "fmi2DoStep(t=%.17g, h=%.17g): calling the slave's do_step failed "
                      "(out of memory?)", t, h);
    s->stepped = 1;
    s->last_successful = ok ? t + h : t;
    return honest(s, ok ? fmi2OK : fmi2Discard);
}
#include "step_io.h"
FORWARD(fmi2CancelStep, (fmi2Component c), (s->inner))
FORWARD(fmi2GetStatus, (fmi2Component c, const fmi2StatusKind k, fmi2Status *v), (s->inner, k, v))
EXPORT fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind k, fmi2Real *v) {
    Shim *s = (Shim *)c;
    if (!s) return fmi2Error;
    ALLOWED(s, fmi2GetRealStatus)
    if (s->stepped && k == fmi2LastSuccessfulTime && v) {   /* the shim stepped: its own */
        *v = s->last_successful;
        return fmi2OK;
    }
    ALIVE_OR_ERROR(s)
    s->errors = 0;
    return honest(s, inner_fmi2GetRealStatus(s->inner, k, v));
}
FORWARD(fmi2GetIntegerStatus, (fmi2Component c, const fmi2StatusKind k, fmi2Integer *v), (s->inner, k, v))
FORWARD(fmi2GetBooleanStatus, (fmi2Component c, const fmi2StatusKind k, fmi2Boolean *v), (s->inner, k, v))
FORWARD(fmi2GetStringStatus, (fmi2Component c, const fmi2StatusKind k, fmi2String *v), (s->inner, k, v))
