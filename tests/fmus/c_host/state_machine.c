/*
 * A plain C host calling every FMI 2.0 function of one FMU (already extracted) in every
 * state an instance can reach: for each state and function, a fresh instance driven into
 * the state, then the function. Prints one line per pair on stdout:
 *     STATE FUNCTION STATUS MESSAGE
 * MESSAGE: the last message the FMU logged during the call ("-" if none). Then a
 * wrong GUID's fmi2Instantiate, a doStep off the last communication point and a
 * second fmi2Terminate.
 *
 * usage: state_machine DIR MODEL_ID VR_INPUT VR_OUTPUT VR_BAD_PARAMETER
 */
#include <dlfcn.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi_host.h"

static char last[8192];

static void logger(void *env, const char *name, int status, const char *category,
                   const char *message, ...) {
    va_list ap;
    va_start(ap, message);
    vsnprintf(last, sizeof last, message, ap);
    va_end(ap);
}

static void *h;
static void *sym(const char *name) {
    void *f = dlsym(h, name);
    if (!f) {
        fprintf(stderr, "missing %s\n", name);
        exit(2);
    }
    return f;
}

static char uri[4200], id[256];
static const char *guid;
static Callbacks cb = {logger, calloc, free, NULL, NULL};
static unsigned vr_in, vr_out, vr_bad;

typedef Comp (*Instantiate)(const char *, int, const char *, const char *, const Callbacks *,
                            int, int);
typedef int (*F0)(Comp);
typedef int (*FSetReal)(Comp, const unsigned *, size_t, const double *);

static Comp fresh(const char *state) {
    Comp c = ((Instantiate)sym("fmi2Instantiate"))(id, 1, guid, uri, &cb, 0, 0);
    if (!c) {
        fprintf(stderr, "fmi2Instantiate returned NULL: %s\n", last);
        exit(3);
    }
    if (!strcmp(state, "instantiated")) return c;
    ((int (*)(Comp, int, double, double, int, double))sym("fmi2SetupExperiment"))(c, 0, 0.0, 0.0,
                                                                                  1, 10.0);
    ((F0)sym("fmi2EnterInitializationMode"))(c);
    if (!strcmp(state, "initializationMode")) return c;
    if (!strcmp(state, "error")) {
        double bad = -1.0;
        ((FSetReal)sym("fmi2SetReal"))(c, &vr_bad, 1, &bad);
        ((F0)sym("fmi2ExitInitializationMode"))(c);
        return c;
    }
    ((F0)sym("fmi2ExitInitializationMode"))(c);
    if (!strcmp(state, "terminated")) ((F0)sym("fmi2Terminate"))(c);
    if (!strcmp(state, "stepFailed")) {
        double nan = NAN;
        ((FSetReal)sym("fmi2SetReal"))(c, &vr_in, 1, &nan);
        ((int (*)(Comp, double, double, int))sym("fmi2DoStep"))(c, 0.0, 1e-3, 1);
    }
    return c;
}

/* Call one function with arguments valid where the table allows it. */
static int call(Comp c, const char *f) {
    double r = 0.0;
    int i = 0;
    void *p = NULL, *st = NULL;
    size_t size = 0;
    if (!strcmp(f, "fmi2SetDebugLogging"))
        return ((int (*)(Comp, int, size_t, const char *const *))sym(f))(c, 1, 0, NULL);
    if (!strcmp(f, "fmi2SetupExperiment"))
        return ((int (*)(Comp, int, double, double, int, double))sym(f))(c, 0, 0.0, 0.0, 1, 10.0);
    if (!strcmp(f, "fmi2EnterInitializationMode") || !strcmp(f, "fmi2ExitInitializationMode") ||
        !strcmp(f, "fmi2Terminate") || !strcmp(f, "fmi2Reset") || !strcmp(f, "fmi2CancelStep"))
        return ((F0)sym(f))(c);
    if (!strcmp(f, "fmi2GetReal"))
        return ((int (*)(Comp, const unsigned *, size_t, double *))sym(f))(c, &vr_out, 1, &r);
    if (!strcmp(f, "fmi2SetReal")) return ((FSetReal)sym(f))(c, &vr_in, 1, &r);
    if (!strncmp(f, "fmi2Get", 7) && strstr(f, "Status") == NULL &&
        strstr(f, "FMUstate") == NULL && strstr(f, "Derivative") == NULL)
        return ((int (*)(Comp, const unsigned *, size_t, void *))sym(f))(c, NULL, 0, NULL);
    if (!strncmp(f, "fmi2Set", 7) && strstr(f, "FMUstate") == NULL &&
        strstr(f, "Derivatives") == NULL)
        return ((int (*)(Comp, const unsigned *, size_t, const void *))sym(f))(c, NULL, 0, NULL);
    if (!strcmp(f, "fmi2GetFMUstate")) {
        int s = ((int (*)(Comp, void **))sym(f))(c, &st);
        if (st) ((int (*)(Comp, void **))sym("fmi2FreeFMUstate"))(c, &st);
        return s;
    }
    if (!strcmp(f, "fmi2DeSerializeFMUstate")) {
        int s = ((int (*)(Comp, const char *, size_t, void **))sym(f))(c, "null", 4, &st);
        if (st) ((int (*)(Comp, void **))sym("fmi2FreeFMUstate"))(c, &st);
        return s;
    }
    if (strstr(f, "FMUstate")) {   /* the others take a state this instance handed out */
        if (((int (*)(Comp, void **))sym("fmi2GetFMUstate"))(c, &st) != 0) return -1;
        int s;
        if (!strcmp(f, "fmi2SetFMUstate")) s = ((int (*)(Comp, void *))sym(f))(c, st);
        else if (!strcmp(f, "fmi2FreeFMUstate")) return ((int (*)(Comp, void **))sym(f))(c, &st);
        else if (!strcmp(f, "fmi2SerializedFMUstateSize"))
            s = ((int (*)(Comp, void *, size_t *))sym(f))(c, st, &size);
        else {
            ((int (*)(Comp, void *, size_t *))sym("fmi2SerializedFMUstateSize"))(c, st, &size);
            char *buffer = malloc(size ? size : 1);
            s = ((int (*)(Comp, void *, char *, size_t))sym(f))(c, st, buffer, size);
            free(buffer);
        }
        ((int (*)(Comp, void **))sym("fmi2FreeFMUstate"))(c, &st);
        return s;
    }
    if (!strcmp(f, "fmi2GetDirectionalDerivative"))
        return ((int (*)(Comp, const unsigned *, size_t, const unsigned *, size_t, const double *,
                         double *))sym(f))(c, NULL, 0, NULL, 0, NULL, NULL);
    if (!strcmp(f, "fmi2SetRealInputDerivatives") || !strcmp(f, "fmi2GetRealOutputDerivatives"))
        return ((int (*)(Comp, const unsigned *, size_t, const int *, void *))sym(f))(c, NULL, 0,
                                                                                    NULL, NULL);
    if (!strcmp(f, "fmi2DoStep"))
        return ((int (*)(Comp, double, double, int))sym(f))(c, 0.0, 1e-3, 1);
    if (!strcmp(f, "fmi2GetRealStatus"))
        return ((int (*)(Comp, int, double *))sym(f))(c, 2, &r);      /* LastSuccessfulTime */
    if (!strcmp(f, "fmi2GetBooleanStatus"))
        return ((int (*)(Comp, int, int *))sym(f))(c, 3, &i);         /* fmi2Terminated */
    if (!strcmp(f, "fmi2GetStringStatus"))
        return ((int (*)(Comp, int, void **))sym(f))(c, 0, &p);
    if (!strcmp(f, "fmi2GetStatus") || !strcmp(f, "fmi2GetIntegerStatus"))
        return ((int (*)(Comp, int, int *))sym(f))(c, 0, &i);
    fprintf(stderr, "unknown function %s\n", f);
    exit(4);
}

static const char *STATES[] = {"instantiated", "initializationMode", "stepComplete",
                               "stepFailed", "terminated", "error"};
static const char *CALLS[] = {
    "fmi2SetDebugLogging", "fmi2SetupExperiment", "fmi2EnterInitializationMode",
    "fmi2ExitInitializationMode", "fmi2Terminate", "fmi2Reset", "fmi2GetReal", "fmi2GetInteger",
    "fmi2GetBoolean", "fmi2GetString", "fmi2SetReal", "fmi2SetInteger", "fmi2SetBoolean",
    "fmi2SetString", "fmi2GetFMUstate", "fmi2SetFMUstate", "fmi2FreeFMUstate",
    "fmi2SerializedFMUstateSize", "fmi2SerializeFMUstate", "fmi2DeSerializeFMUstate",
    "fmi2GetDirectionalDerivative", "fmi2SetRealInputDerivatives", "fmi2GetRealOutputDerivatives",
    "fmi2DoStep", "fmi2CancelStep", "fmi2GetStatus", "fmi2GetRealStatus", "fmi2GetIntegerStatus",
    "fmi2GetBooleanStatus", "fmi2GetStringStatus"};


static void print(const char *state, const char *f, int status) {
    printf("%s %s %d %s\n", state, f, status, last[0] ? last : "-");
}

int main(int argc, char **argv) {
    if (argc != 6) return 1;
    char path[4096];
    snprintf(id, sizeof id, "%s", argv[2]);
    snprintf(path, sizeof path, "%s/binaries/linux64/%s.so", argv[1], id);
    snprintf(uri, sizeof uri, "file://%s/resources", argv[1]);
    guid = read_guid(argv[1]);
    if (!guid[0]) return 5;
    vr_in = (unsigned)atoi(argv[3]);
    vr_out = (unsigned)atoi(argv[4]);
    vr_bad = (unsigned)atoi(argv[5]);
    h = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!h) return 2;
    void (*free_instance)(Comp) = sym("fmi2FreeInstance");
    for (size_t s = 0; s < sizeof STATES / sizeof *STATES; s++)
        for (size_t k = 0; k < sizeof CALLS / sizeof *CALLS; k++) {
            Comp c = fresh(STATES[s]);
            last[0] = '\0';
            int status = call(c, CALLS[k]);
            print(STATES[s], CALLS[k], status);
            free_instance(c);
        }
    /* a wrong GUID: no instance, a message */
    last[0] = '\0';
    Comp c = ((Instantiate)sym("fmi2Instantiate"))(id, 1, "{wrong}", uri, &cb, 0, 0);
    printf("startAndEnd fmi2Instantiate %d %s\n", c ? 0 : 3, last[0] ? last : "-");
    if (c) free_instance(c);
    /* steps 0, 1e-3, then 0 again (refused), then 2e-3 (on time) */
    c = fresh("stepComplete");
    int (*do_step)(Comp, double, double, int) = sym("fmi2DoStep");
    double t[] = {0.0, 1e-3, 0.0, 2e-3};
    for (int k = 0; k < 4; k++) {
        last[0] = '\0';
        int status = do_step(c, t[k], 1e-3, 1);
        printf("step%d fmi2DoStep %d %s\n", k, status, last[0] ? last : "-");
    }
    free_instance(c);
    return 0;
}
