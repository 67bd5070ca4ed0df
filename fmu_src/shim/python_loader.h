/*
 * Locating and loading a Python runtime for a host that has none: shared by the
 * FMI 2 shim (fmi2_shim.c) and the FMI 3 shim (fmi3_shim.c), each of which
 * includes it once. pythonfmu's and pythonfmu3's binaries both need libpython's
 * symbols loaded globally before they load.
 *
 * Where it looks, in order:
 *   1. a Python already in the process (a Python host: fmpy, libcosimpy);
 *   2. CARTPOLE_FMU_LIBPYTHON: a libpython path; when set, the only candidate;
 *   3. resources/python_runtime.txt: the runtime build.py was run with;
 *   4. the python3 on PATH.
 * The includer defines MAX_MESSAGE (the size of the `tried` buffers) first.
 */
#ifndef CARTPOLE_PYTHON_LOADER_H
#define CARTPOLE_PYTHON_LOADER_H
#include <dlfcn.h>
#include <limits.h>
#include <pthread.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>
#include <wchar.h>

/* ---- locating and loading Python ---------------------------------------- */

static void append(char *buf, const char *fmt, ...) {
    size_t len = strlen(buf);
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(buf + len, MAX_MESSAGE - len, fmt, ap);
    va_end(ap);
}

static int file_exists(const char *path) { return access(path, R_OK) == 0; }

/* The directory of this shim (binaries/linux64). */
static int shim_dir(char *out, size_t size) {
    Dl_info info;
    if (!dladdr((void *)&shim_dir, &info) || !info.dli_fname) return 0;
    snprintf(out, size, "%s", info.dli_fname);
    char *slash = strrchr(out, '/');
    if (!slash) return 0;
    *slash = '\0';
    return 1;
}

/* Read "key=value" from resources/python_runtime.txt next to binaries/. */
static int recorded(const char *key, char *out, size_t size) {
    char dir[PATH_MAX], path[PATH_MAX + 64], line[PATH_MAX + 64];
    if (!shim_dir(dir, sizeof dir)) return 0;
    snprintf(path, sizeof path, "%s/../../resources/python_runtime.txt", dir);
    FILE *f = fopen(path, "r");
    if (!f) return 0;
    size_t klen = strlen(key);
    int found = 0;
    while (fgets(line, sizeof line, f)) {
        if (strncmp(line, key, klen) == 0 && line[klen] == '=') {
            line[strcspn(line, "\r\n")] = '\0';
            snprintf(out, size, "%s", line + klen + 1);
            found = out[0] != '\0';
            break;
        }
    }
    fclose(f);
    return found;
}

/* Ask the python3 on PATH for its libpython and home. */
static int from_path(char *lib, size_t lsize, char *home, size_t hsize) {
    FILE *p = popen("python3 -c \"import os,sys,sysconfig as s;"
                    "print(os.path.join(s.get_config_var('LIBDIR') or '',"
                    "s.get_config_var('INSTSONAME') or ''));print(sys.base_prefix)\" 2>/dev/null",
                    "r");
    if (!p) return 0;
    int ok = fgets(lib, (int)lsize, p) != NULL && fgets(home, (int)hsize, p) != NULL;
    int rc = pclose(p);
    if (!ok || rc != 0) return 0;
    lib[strcspn(lib, "\r\n")] = '\0';
    home[strcspn(home, "\r\n")] = '\0';
    return lib[0] != '\0';
}

static int try_load(const char *what, const char *lib, char *tried) {
    if (dlopen(lib, RTLD_NOW | RTLD_GLOBAL)) return 1;
    const char *err = dlerror();
    append(tried, "%s %s: %s; ", what, lib, err ? err : "not loadable");
    return 0;
}

/* Start the interpreter we loaded, with its home checked first: a wrong home
 * makes Py_Initialize abort the whole process. */
static int start_python(const char *home, char *tried) {
    int (*is_init)(void) = (int (*)(void))dlsym(RTLD_DEFAULT, "Py_IsInitialized");
    if (!is_init) {
        append(tried, "the loaded library has no Py_IsInitialized; ");
        return 0;
    }
    if (is_init()) return 1;
    const char *(*get_version)(void) = (const char *(*)(void))dlsym(RTLD_DEFAULT, "Py_GetVersion");
    void (*set_home)(const wchar_t *) = (void (*)(const wchar_t *))dlsym(RTLD_DEFAULT, "Py_SetPythonHome");
    wchar_t *(*decode)(const char *, size_t *) =
        (wchar_t * (*)(const char *, size_t *)) dlsym(RTLD_DEFAULT, "Py_DecodeLocale");
    void (*init)(int) = (void (*)(int))dlsym(RTLD_DEFAULT, "Py_InitializeEx");
    void *(*save_thread)(void) = (void *(*)(void))dlsym(RTLD_DEFAULT, "PyEval_SaveThread");
    if (!get_version || !init || !save_thread) {
        append(tried, "the loaded library lacks the Python C API; ");
        return 0;
    }
    if (home && home[0] && !getenv("PYTHONHOME") && set_home && decode) {
        int major = 0, minor = 0;
        char landmark[PATH_MAX + 64];
        sscanf(get_version(), "%d.%d", &major, &minor);
        snprintf(landmark, sizeof landmark, "%s/lib/python%d.%d/os.py", home, major, minor);
        if (!file_exists(landmark)) {
            append(tried, "home %s has no %s; ", home, landmark);
            return 0;
        }
        set_home(decode(home, NULL)); /* kept for the interpreter's lifetime */
    }
    init(0);          /* no signal handlers: they belong to the host */
    save_thread();    /* release the GIL: pythonfmu takes it per call, from any thread */
    return 1;
}

static int load_python(char *tried) {
    char lib[PATH_MAX], home[PATH_MAX];
    if (dlsym(RTLD_DEFAULT, "Py_IsInitialized")) return 1;   /* a Python host */
    const char *forced = getenv("CARTPOLE_FMU_LIBPYTHON");
    if (forced && forced[0]) {
        if (!try_load("CARTPOLE_FMU_LIBPYTHON", forced, tried)) return 0;
        const char *forced_home = getenv("CARTPOLE_FMU_PYTHONHOME");
        return start_python(forced_home, tried);
    }
    if (recorded("libpython", lib, sizeof lib)) {
        if (!recorded("home", home, sizeof home)) home[0] = '\0';
        if (try_load("resources/python_runtime.txt", lib, tried) && start_python(home, tried))
            return 1;
    } else {
        append(tried, "resources/python_runtime.txt: missing or without libpython=; ");
    }
    if (from_path(lib, sizeof lib, home, sizeof home)) {
        if (try_load("python3 on PATH:", lib, tried) && start_python(home, tried)) return 1;
    } else {
        append(tried, "python3 on PATH: not found or not usable; ");
    }
    return 0;
}

static pthread_mutex_t load_lock = PTHREAD_MUTEX_INITIALIZER;
static int loaded = 0;
static char load_error[MAX_MESSAGE];   /* why loading failed, for every later instance */

/* Load a Python, then the exporter's binary (load_inner, named `exporter` in the
 * messages), once per process; on_loaded runs once both are. Remembers a failure and
 * its reason (load_error) for every later instance. */
static int load_once(int (*load_inner)(char *tried), void (*on_loaded)(void),
                     const char *exporter) {
    pthread_mutex_lock(&load_lock);
    if (!loaded) {
        char tried[MAX_MESSAGE] = "";
        if (!load_python(tried)) {
            snprintf(load_error, sizeof load_error,
                     "no usable Python runtime: the FMU runs on a Python 3 interpreter and looked "
                     "for one in the host process, then %s(set CARTPOLE_FMU_LIBPYTHON to a "
                     "libpython3.X.so to choose one)", tried);
            loaded = -1;
        } else if (!load_inner(tried)) {
            snprintf(load_error, sizeof load_error, "cannot load %s binary: %s", exporter, tried);
            loaded = -1;
        } else {
            on_loaded();
            loaded = 1;
        }
    }
    int ok = loaded == 1;
    pthread_mutex_unlock(&load_lock);
    return ok;
}

#endif
