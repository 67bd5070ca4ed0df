/*
 * A plain C FMI 2.0 co-simulation host with no Python of its own: loads the
 * controller and plant FMUs (already extracted), couples them Gauss-Seidel,
 * controller first, like cartpole.master, and writes t,theta,omega,x,v,u.
 *
 * usage: host CTRL_DIR PLANT_DIR N_STEPS STEP METHOD OUT.csv VR...
 *   VR: method, controller theta omega x v u, plant u theta omega x v (11 numbers)
 */
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi_host.h"

typedef struct {
    Comp (*instantiate)(const char *, int, const char *, const char *, const Callbacks *, int, int);
    void (*free_instance)(Comp);
    int (*setup)(Comp, int, double, double, int, double);
    int (*enter_init)(Comp);
    int (*exit_init)(Comp);
    int (*terminate)(Comp);
    int (*set_real)(Comp, const unsigned *, size_t, const double *);
    int (*get_real)(Comp, const unsigned *, size_t, double *);
    int (*set_integer)(Comp, const unsigned *, size_t, const int *);
    int (*do_step)(Comp, double, double, int);
    Comp c;
} Fmu;

static void logger(void *env, const char *name, int status, const char *category,
                   const char *message, ...) {
    va_list ap;
    va_start(ap, message);
    fprintf(stderr, "[%d] %s %s: ", status, name ? name : "", category ? category : "");
    vfprintf(stderr, message, ap);
    fputc('\n', stderr);
    va_end(ap);
}

static void *sym(void *h, const char *name) {
    void *f = dlsym(h, name);
    if (!f) {
        fprintf(stderr, "missing %s\n", name);
        exit(2);
    }
    return f;
}


static Fmu load(const char *dir, const char *id, Callbacks *cb) {
    char path[4096], uri[4200];
    snprintf(path, sizeof path, "%s/binaries/linux64/%s.so", dir, id);
    void *h = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!h) {
        fprintf(stderr, "dlopen %s: %s\n", path, dlerror());
        exit(2);
    }
    Fmu f;
    f.instantiate = sym(h, "fmi2Instantiate");
    f.free_instance = sym(h, "fmi2FreeInstance");
    f.setup = sym(h, "fmi2SetupExperiment");
    f.enter_init = sym(h, "fmi2EnterInitializationMode");
    f.exit_init = sym(h, "fmi2ExitInitializationMode");
    f.terminate = sym(h, "fmi2Terminate");
    f.set_real = sym(h, "fmi2SetReal");
    f.get_real = sym(h, "fmi2GetReal");
    f.set_integer = sym(h, "fmi2SetInteger");
    f.do_step = sym(h, "fmi2DoStep");
    snprintf(uri, sizeof uri, "file://%s/resources", dir);
    f.c = f.instantiate(id, 1, read_guid(dir), uri, cb, 0, 0);
    if (!f.c) {
        fprintf(stderr, "fmi2Instantiate of %s returned NULL\n", id);
        exit(3);
    }
    return f;
}

#define CHECK(call)                                                            \
    do {                                                                       \
        int st_ = (call);                                                      \
        if (st_ > 1) {                                                         \
            fprintf(stderr, "%s failed with status %d\n", #call, st_);         \
            exit(4);                                                           \
        }                                                                      \
    } while (0)

int main(int argc, char **argv) {
    if (argc != 7 + 11) {
        fprintf(stderr, "usage: host CTRL_DIR PLANT_DIR N STEP METHOD OUT.csv VR*11\n");
        return 1;
    }
    int n = atoi(argv[3]);
    double h = atof(argv[4]);
    int method = atoi(argv[5]);
    unsigned vr[11];
    for (int i = 0; i < 11; i++) vr[i] = (unsigned)strtoul(argv[7 + i], NULL, 10);
    Callbacks cb = {logger, calloc, free, NULL, NULL};
    Fmu ctrl = load(argv[1], "CartPoleController", &cb);
    Fmu plant = load(argv[2], "CartPolePlant", &cb);
    const unsigned *c_in = vr + 1, *c_u = vr + 5, *p_u = vr + 6, *p_out = vr + 7;
    CHECK(ctrl.setup(ctrl.c, 0, 0.0, 0.0, 1, n * h));
    CHECK(plant.setup(plant.c, 0, 0.0, 0.0, 1, n * h));
    CHECK(ctrl.enter_init(ctrl.c));
    CHECK(plant.enter_init(plant.c));
    CHECK(ctrl.set_integer(ctrl.c, vr, 1, &method));
    CHECK(ctrl.exit_init(ctrl.c));
    CHECK(plant.exit_init(plant.c));
    double x[4], u;
    CHECK(plant.get_real(plant.c, p_out, 4, x));
    FILE *out = fopen(argv[6], "w");
    fprintf(out, "t,theta,omega,x,v,u\n");
    for (int k = 0; k < n; k++) {
        double t = k * h;
        CHECK(ctrl.set_real(ctrl.c, c_in, 4, x));
        CHECK(ctrl.do_step(ctrl.c, t, h, 1));
        CHECK(ctrl.get_real(ctrl.c, c_u, 1, &u));
        fprintf(out, "%.17g,%.17g,%.17g,%.17g,%.17g,%.17g\n", t, x[0], x[1], x[2], x[3], u);
        CHECK(plant.set_real(plant.c, p_u, 1, &u));
        CHECK(plant.do_step(plant.c, t, h, 1));
        CHECK(plant.get_real(plant.c, p_out, 4, x));
    }
    fclose(out);
    ctrl.terminate(ctrl.c);
    plant.terminate(plant.c);
    ctrl.free_instance(ctrl.c);
    plant.free_instance(plant.c);
    return 0;
}
