/*
 * A plain C host of the FMI 3.0 controller FMU: no Python in the process.
 *
 *   fmi3_host FMU_DIR TOKEN N H METHOD OUT.csv VR_METHOD VR_THETA VR_OMEGA VR_X VR_V VR_U
 *
 * Loads binaries/x86_64-linux/<model>.so of the extracted FMU, instantiates it for
 * co-simulation, sets `method`, initializes and takes N steps of H seconds with the
 * inputs theta = 0.1 cos(t), omega = -0.1 sin(t), x = 0.05 t, v = 0.05 (an open loop:
 * the same inputs whatever the force), writing "t,u" rows with %.17g to OUT.csv. Every
 * status is checked; the first above fmi3Warning ends the run with exit status 2 and
 * the call's name on stderr. Then, as a wrong call, fmi3DoStep after fmi3Terminate: its
 * status is printed ("after terminate: fmi3DoStep=STATUS").
 */
#include <dlfcn.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

typedef void *fmi3Instance;
typedef unsigned int fmi3ValueReference;
typedef int fmi3Status;
typedef _Bool fmi3Boolean;
typedef void (*LogMessage)(void *, fmi3Status, const char *, const char *);

static void logger(void *env, fmi3Status status, const char *category, const char *message) {
    fprintf(stderr, "[%d] %s: %s\n", status, category, message);
}

#define FIND(name, ret, args)                                         \
    ret(*name) args = (ret(*) args)dlsym(lib, #name);                 \
    if (!name) { fprintf(stderr, "missing %s\n", #name); return 1; }
#define CHECK(call)                                                   \
    if ((status = (call)) > 1) { fprintf(stderr, "failed: %s = %d\n", #call, status); return 2; }

int main(int argc, char **argv) {
    if (argc != 13) {
        fprintf(stderr, "usage: fmi3_host FMU_DIR TOKEN N H METHOD OUT VR x6\n");
        return 1;
    }
    const char *dir = argv[1], *token = argv[2];
    int n = atoi(argv[3]), method = atoi(argv[5]);
    double h = atof(argv[4]);
    fmi3ValueReference vr_method = atoi(argv[7]), in_vr[4], u_vr = atoi(argv[12]);
    for (int i = 0; i < 4; i++) in_vr[i] = atoi(argv[8 + i]);
    char path[4096], resources[4096];
    snprintf(path, sizeof path, "%s/binaries/x86_64-linux/CartPoleController.so", dir);
    snprintf(resources, sizeof resources, "%s/resources/", dir);
    void *lib = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!lib) { fprintf(stderr, "dlopen: %s\n", dlerror()); return 1; }
    FIND(fmi3InstantiateCoSimulation, fmi3Instance, (const char *, const char *, const char *, fmi3Boolean, fmi3Boolean,
                          fmi3Boolean, fmi3Boolean, const fmi3ValueReference *, size_t, void *,
                          LogMessage, void *))
    FIND(fmi3EnterInitializationMode, fmi3Status, (fmi3Instance, fmi3Boolean, double, double, fmi3Boolean, double))
    FIND(fmi3ExitInitializationMode, fmi3Status, (fmi3Instance))
    FIND(fmi3SetInt32, fmi3Status, (fmi3Instance, const fmi3ValueReference *, size_t,
                                      const int *, size_t))
    FIND(fmi3SetFloat64, fmi3Status, (fmi3Instance, const fmi3ValueReference *, size_t,
                                        const double *, size_t))
    FIND(fmi3GetFloat64, fmi3Status, (fmi3Instance, const fmi3ValueReference *, size_t,
                                        double *, size_t))
    FIND(fmi3DoStep, fmi3Status, (fmi3Instance, double, double, fmi3Boolean, _Bool *,
                                    _Bool *, _Bool *, double *))
    FIND(fmi3Terminate, fmi3Status, (fmi3Instance))
    FIND(fmi3FreeInstance, void, (fmi3Instance))

    fmi3Instance c = fmi3InstantiateCoSimulation("controller", token, resources, 0, 0, 0, 0,
                                                 NULL, 0, NULL, logger, NULL);
    if (!c) { fprintf(stderr, "fmi3InstantiateCoSimulation returned NULL\n"); return 2; }
    fmi3Status status;
    CHECK(fmi3EnterInitializationMode(c, 0, 0.0, 0.0, 1, n * h))
    CHECK(fmi3SetInt32(c, &vr_method, 1, &method, 1))
    CHECK(fmi3ExitInitializationMode(c))
    FILE *out = fopen(argv[6], "w");
    if (!out) { perror(argv[6]); return 1; }
    fprintf(out, "t,u\n");
    for (int k = 0; k < n; k++) {
        double t = k * h, in[4] = {0.1 * cos(t), -0.1 * sin(t), 0.05 * t, 0.05}, u;
        _Bool event, terminate, early;
        double last;
        CHECK(fmi3SetFloat64(c, in_vr, 4, in, 4))
        CHECK(fmi3DoStep(c, t, h, 1, &event, &terminate, &early, &last))
        CHECK(fmi3GetFloat64(c, &u_vr, 1, &u, 1))
        fprintf(out, "%.17g,%.17g\n", t, u);
    }
    fclose(out);
    CHECK(fmi3Terminate(c))
    _Bool event, terminate, early;
    double last;
    fprintf(stderr, "after terminate: fmi3DoStep=%d\n",
            fmi3DoStep(c, n * h, h, 1, &event, &terminate, &early, &last));
    fmi3FreeInstance(c);
    return 0;
}
