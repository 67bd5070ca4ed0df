/*
 * A plain C host making wrong FMI calls on the controller FMU (already extracted):
 * prints each call's status as NAME=STATUS on stdout, the FMU's messages on stderr,
 * and finally the Ts that reads back.
 *
 * usage: wrong_calls CTRL_DIR VR_U VR_TS
 */
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi_host.h"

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

int main(int argc, char **argv) {
    if (argc != 4) return 1;
    char path[4096], uri[4200];
    snprintf(path, sizeof path, "%s/binaries/linux64/CartPoleController.so", argv[1]);
    snprintf(uri, sizeof uri, "file://%s/resources", argv[1]);
    void *h = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!h) return 2;
    Comp (*instantiate)(const char *, int, const char *, const char *, const Callbacks *, int,
                        int) = sym(h, "fmi2Instantiate");
    int (*setup)(Comp, int, double, double, int, double) = sym(h, "fmi2SetupExperiment");
    int (*enter_init)(Comp) = sym(h, "fmi2EnterInitializationMode");
    int (*exit_init)(Comp) = sym(h, "fmi2ExitInitializationMode");
    int (*set_real)(Comp, const unsigned *, size_t, const double *) = sym(h, "fmi2SetReal");
    int (*get_real)(Comp, const unsigned *, size_t, double *) = sym(h, "fmi2GetReal");
    int (*do_step)(Comp, double, double, int) = sym(h, "fmi2DoStep");
    int (*terminate)(Comp) = sym(h, "fmi2Terminate");
    void (*free_instance)(Comp) = sym(h, "fmi2FreeInstance");
    Callbacks cb = {logger, calloc, free, NULL, NULL};
    Comp c = instantiate("CartPoleController", 1, read_guid(argv[1]), uri, &cb, 0, 0);
    if (!c) return 3;
    unsigned u = (unsigned)atoi(argv[2]), ts = (unsigned)atoi(argv[3]);
    double value = 0.002, back = 0.0;
    printf("step_before_init=%d\n", do_step(c, 0.0, 0.001, 1));
    setup(c, 0, 0.0, 0.0, 1, 1.0);
    enter_init(c);
    exit_init(c);
    printf("set_output=%d\n", set_real(c, &u, 1, &value));
    printf("set_fixed=%d\n", set_real(c, &ts, 1, &value));
    printf("negative_step=%d\n", do_step(c, 0.0, -0.001, 1));
    printf("good_step=%d\n", do_step(c, 0.0, 0.001, 1));
    get_real(c, &ts, 1, &back);
    fprintf(stderr, "Ts=%.17g\n", back);
    terminate(c);
    free_instance(c);
    return 0;
}
