/*
 * A plain C host of the native plant FMU, for Linux and (cross-built with mingw-w64) for
 * Windows: FMI 2.0 or FMI 3.0, co-simulation (fmi*DoStep) or model exchange (its own
 * classical RK4 on fmi*GetDerivatives, the plant's substeps and times). It runs the plant
 * alone with a constant force and prints the state after each communication step as hex
 * doubles (%a), so two runs compare bit for bit.
 *
 * usage: native_host BINARY FMI(2|3) cs|me GUID STEPS STEP U SCENARIO SUBSTEPS
 * The value references are the plant's (plant/interface.py): u 0, theta..v 1..4,
 * scenario 9, substeps 20; the test checks them against the modelDescription.
 */
#include <stdarg.h>
#include <stdbool.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#ifdef _WIN32
#include <windows.h>
#define LOAD(p) ((void *)LoadLibraryA(p))
#define SYM(h, n) ((void *)GetProcAddress((HMODULE)(h), n))
#else
#include <dlfcn.h>
#define LOAD(p) dlopen(p, RTLD_NOW | RTLD_LOCAL)
#define SYM(h, n) dlsym(h, n)
#endif

enum { VR_U = 0, VR_SCENARIO = 9, VR_SUBSTEPS = 20 };
static const unsigned VR_X[4] = {1, 2, 3, 4};

typedef struct {
    void (*logger)(void *, const char *, int, const char *, const char *, ...);
    void *(*alloc)(size_t, size_t);
    void (*free)(void *);
    void (*step_finished)(void *, int);
    void *env;
} Callbacks2;

static void on_log2(void *env, const char *name, int status, const char *cat, const char *msg,
                 ...) {
    (void)env;
    fprintf(stderr, "[%s %d %s] %s\n", name, status, cat, msg);
}

static void on_log3(void *env, int status, const char *cat, const char *msg) {
    (void)env;
    fprintf(stderr, "[%d %s] %s\n", status, cat, msg);
}

static void *lib;
static void *sym(const char *name) {
    void *f = SYM(lib, name);
    if (!f) {
        fprintf(stderr, "the binary lacks %s\n", name);
        exit(2);
    }
    return f;
}

#define CALL(expr)                                                   \
    do {                                                             \
        int s_ = (expr);                                             \
        if (s_ > 1) {                                                \
            fprintf(stderr, "%s returned %d\n", #expr, s_);          \
            exit(3);                                                 \
        }                                                            \
    } while (0)

typedef int (*set_t)(void *, const unsigned *, size_t, const void *);
typedef int (*set3_t)(void *, const unsigned *, size_t, const void *, size_t);

int main(int argc, char **argv) {
    if (argc != 10) {
        fprintf(stderr, "usage: native_host BINARY FMI cs|me GUID STEPS STEP U SCENARIO "
                "SUBSTEPS\n");
        return 1;
    }
    int fmi = atoi(argv[2]);
    bool me = strcmp(argv[3], "me") == 0;
    const char *guid = argv[4];
    long steps = atol(argv[5]);
    double step = atof(argv[6]), u = atof(argv[7]);
    int scenario = atoi(argv[8]), substeps = atoi(argv[9]);
    lib = LOAD(argv[1]);
    if (!lib) {
        fprintf(stderr, "cannot load %s\n", argv[1]);
        return 2;
    }
    void *c;
    int ints[2] = {scenario, substeps};
    unsigned int_vr[2] = {VR_SCENARIO, VR_SUBSTEPS};
    unsigned u_vr = VR_U;
    Callbacks2 cb = {on_log2, calloc, free, NULL, NULL};
    if (fmi == 2) {
        void *(*inst)(const char *, int, const char *, const char *, const Callbacks2 *, int,
                      int) = sym("fmi2Instantiate");
        c = inst("plant", me ? 0 : 1, guid, "", &cb, 0, 0);
        if (!c) return 3;
        CALL(((int (*)(void *, int, double, double, int, double))sym("fmi2SetupExperiment"))(
            c, 0, 0.0, 0.0, 0, 0.0));
        CALL(((int (*)(void *))sym("fmi2EnterInitializationMode"))(c));
        CALL(((set_t)sym("fmi2SetInteger"))(c, int_vr, 2, ints));
        CALL(((int (*)(void *))sym("fmi2ExitInitializationMode"))(c));
        if (me) {
            CALL(((int (*)(void *, void *))sym("fmi2NewDiscreteStates"))(c, (char[64]){0}));
            CALL(((int (*)(void *))sym("fmi2EnterContinuousTimeMode"))(c));
        }
    } else {
        if (me) {
            void *(*inst)(const char *, const char *, const char *, bool, bool, void *,
                          void *) = sym("fmi3InstantiateModelExchange");
            c = inst("plant", guid, NULL, false, false, NULL, (void *)on_log3);
        } else {
            void *(*inst)(const char *, const char *, const char *, bool, bool, bool, bool,
                          const unsigned *, size_t, void *, void *, void *) =
                sym("fmi3InstantiateCoSimulation");
            c = inst("plant", guid, NULL, false, false, false, false, NULL, 0, NULL,
                     (void *)on_log3, NULL);
        }
        if (!c) return 3;
        CALL(((int (*)(void *, bool, double, double, bool, double))sym(
            "fmi3EnterInitializationMode"))(c, false, 0.0, 0.0, false, 0.0));
        CALL(((set3_t)sym("fmi3SetInt32"))(c, int_vr, 2, ints, 2));
        CALL(((int (*)(void *))sym("fmi3ExitInitializationMode"))(c));
        if (me) {
            bool b[5];
            double next;
            CALL(((int (*)(void *, bool *, bool *, bool *, bool *, bool *, double *))sym(
                "fmi3UpdateDiscreteStates"))(c, &b[0], &b[1], &b[2], &b[3], &b[4], &next));
            CALL(((int (*)(void *))sym("fmi3EnterContinuousTimeMode"))(c));
        }
    }
    char set_real[16], get_real[16], set_time[16], set_x[32], get_dx[40];
    snprintf(set_real, sizeof set_real, fmi == 2 ? "fmi2SetReal" : "fmi3SetFloat64");
    snprintf(get_real, sizeof get_real, fmi == 2 ? "fmi2GetReal" : "fmi3GetFloat64");
    snprintf(set_time, sizeof set_time, "fmi%dSetTime", fmi);
    snprintf(set_x, sizeof set_x, "fmi%dSetContinuousStates", fmi);
    snprintf(get_dx, sizeof get_dx, fmi == 2 ? "fmi2GetDerivatives"
                                             : "fmi3GetContinuousStateDerivatives");
    void *sr = sym(set_real), *gr = sym(get_real);
    double x[4];
    if (fmi == 2) CALL(((int (*)(void *, const unsigned *, size_t, double *))gr)(c, VR_X, 4, x));
    else CALL(((int (*)(void *, const unsigned *, size_t, double *, size_t))gr)(c, VR_X, 4, x, 4));
    for (long k = 0; k < steps; k++) {
        double t0 = k * step;
        if (fmi == 2) CALL(((set_t)sr)(c, &u_vr, 1, &u));
        else CALL(((set3_t)sr)(c, &u_vr, 1, &u, 1));
        if (!me && fmi == 2) {
            CALL(((int (*)(void *, double, double, int))sym("fmi2DoStep"))(c, t0, step, 1));
        } else if (!me) {
            bool b1, b2, b3;
            double last;
            CALL(((int (*)(void *, double, double, bool, bool *, bool *, bool *, double *))sym(
                "fmi3DoStep"))(c, t0, step, true, &b1, &b2, &b3, &last));
        } else {
            /* classical RK4, as plant.model.rk4_step, through the FMU's derivatives */
            int (*st)(void *, double) = (int (*)(void *, double))sym(set_time);
            int (*sx)(void *, const double *, size_t) =
                (int (*)(void *, const double *, size_t))sym(set_x);
            int (*gd)(void *, double *, size_t) = (int (*)(void *, double *, size_t))sym(get_dx);
            double h = step / substeps;
            for (int i = 0; i < substeps; i++) {
                double t = t0 + i * h, hh = 0.5 * h, k1[4], k2[4], k3[4], k4[4], y[4];
                CALL(st(c, t)); CALL(sx(c, x, 4)); CALL(gd(c, k1, 4));
                for (int j = 0; j < 4; j++) y[j] = x[j] + hh * k1[j];
                CALL(st(c, t + hh)); CALL(sx(c, y, 4)); CALL(gd(c, k2, 4));
                for (int j = 0; j < 4; j++) y[j] = x[j] + hh * k2[j];
                CALL(sx(c, y, 4)); CALL(gd(c, k3, 4));
                for (int j = 0; j < 4; j++) y[j] = x[j] + h * k3[j];
                CALL(st(c, t + h)); CALL(sx(c, y, 4)); CALL(gd(c, k4, 4));
                double h6 = h / 6.0;
                for (int j = 0; j < 4; j++)
                    x[j] = x[j] + h6 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j]);
            }
            CALL(sx(c, x, 4));
        }
        if (fmi == 2) CALL(((int (*)(void *, const unsigned *, size_t, double *))gr)(c, VR_X, 4, x));
        else CALL(((int (*)(void *, const unsigned *, size_t, double *, size_t))gr)(c, VR_X, 4,
                                                                                   x, 4));
        printf("%a %a %a %a\n", x[0], x[1], x[2], x[3]);
    }
    char terminate[20], free_name[20];
    snprintf(terminate, sizeof terminate, "fmi%dTerminate", fmi);
    snprintf(free_name, sizeof free_name, "fmi%dFreeInstance", fmi);
    CALL(((int (*)(void *))sym(terminate))(c));
    ((void (*)(void *))sym(free_name))(c);
    return 0;
}
