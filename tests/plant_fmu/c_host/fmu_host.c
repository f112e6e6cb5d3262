/*
 * A tiny FMI 2.0 Co-Simulation host for the segment FMU, used by
 * tests/test_c_host.py.  It loads the FMU's shared library the way a C
 * importer on the rig would: dlopen(RTLD_NOW), so that a symbol the library
 * cannot resolve (the classic: sin/cos without -lm) fails at load time, and
 * from a process that does not link libm itself (a Python host does, and so
 * hides that mistake).
 *
 *   fmu_host step   LIB TOKEN THETA0 P1 P2 P3 N H
 *       theta(0) = THETA0 [rad], p_cmd = (P1, P2, P3) [psi], then N doSteps
 *       of H [s] from t = 0; prints "theta <v>" and "tip_z <v>" (%.17g).
 *   fmu_host cycles LIB TOKEN K
 *       K full lifecycles (instantiate, setupExperiment, enter/exit
 *       initialization, one doStep, terminate, free); prints resident memory
 *       (from /proc/self/statm) before and after, and the growth in bytes.
 *
 * TOKEN is the instantiation token (guid) of modelDescription.xml.  Errors go
 * to stderr with exit status 1 (usage: 2).  Build:
 *   cc -std=c99 -O2 -I src/softseg/plant_fmu/c/include fmu_host.c -o fmu_host -ldl
 * The value references default to those of softseg/plant_fmu/variables.py;
 * the test passes them with -DVR_THETA=... so that they cannot drift.
 */
#define _POSIX_C_SOURCE 200809L

#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "fmi2FunctionTypes.h"

#ifndef VR_THETA
#define VR_THETA 1
#endif
#ifndef VR_P_CMD_1
#define VR_P_CMD_1 6
#endif
#ifndef VR_P_CMD_2
#define VR_P_CMD_2 7
#endif
#ifndef VR_P_CMD_3
#define VR_P_CMD_3 8
#endif
#ifndef VR_TIP_Z
#define VR_TIP_Z 12
#endif

static struct {
    fmi2InstantiateTYPE *instantiate;
    fmi2FreeInstanceTYPE *free_instance;
    fmi2SetupExperimentTYPE *setup_experiment;
    fmi2EnterInitializationModeTYPE *enter_init;
    fmi2ExitInitializationModeTYPE *exit_init;
    fmi2TerminateTYPE *terminate;
    fmi2SetRealTYPE *set_real;
    fmi2GetRealTYPE *get_real;
    fmi2DoStepTYPE *do_step;
} api;

static void logger(fmi2ComponentEnvironment env, fmi2String instance, fmi2Status status,
                   fmi2String category, fmi2String message, ...) {
    va_list ap;
    (void)env;
    fprintf(stderr, "[%s] %s (status %d): ", instance ? instance : "?", category ? category : "?",
            (int)status);
    va_start(ap, message);
    vfprintf(stderr, message ? message : "", ap);
    va_end(ap);
    fputc('\n', stderr);
}

static const fmi2CallbackFunctions callbacks = {logger, calloc, free, NULL, NULL};

static void die(const char *what) {
    fprintf(stderr, "fmu_host: %s\n", what);
    exit(1);
}

static void check(fmi2Status s, const char *what) {
    if (s != fmi2OK) {
        fprintf(stderr, "fmu_host: %s returned status %d\n", what, (int)s);
        exit(1);
    }
}

static void *need(void *lib, const char *name) {
    void *f = dlsym(lib, name);
    if (!f) {
        fprintf(stderr, "fmu_host: %s not in the library: %s\n", name, dlerror());
        exit(1);
    }
    return f;
}

static void load(const char *path) {
    /* RTLD_NOW: resolve every symbol now, so a missing one fails here. */
    void *lib = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!lib) {
        fprintf(stderr, "fmu_host: dlopen failed: %s\n", dlerror());
        exit(1);
    }
    *(void **)&api.instantiate = need(lib, "fmi2Instantiate");
    *(void **)&api.free_instance = need(lib, "fmi2FreeInstance");
    *(void **)&api.setup_experiment = need(lib, "fmi2SetupExperiment");
    *(void **)&api.enter_init = need(lib, "fmi2EnterInitializationMode");
    *(void **)&api.exit_init = need(lib, "fmi2ExitInitializationMode");
    *(void **)&api.terminate = need(lib, "fmi2Terminate");
    *(void **)&api.set_real = need(lib, "fmi2SetReal");
    *(void **)&api.get_real = need(lib, "fmi2GetReal");
    *(void **)&api.do_step = need(lib, "fmi2DoStep");
}

static fmi2Component instantiate(const char *token) {
    fmi2Component c = api.instantiate("host", fmi2CoSimulation, token, NULL, &callbacks, fmi2False, fmi2False);
    if (!c) die("fmi2Instantiate returned NULL (see the log above)");
    return c;
}

static double number(const char *s) {
    char *end;
    double x = strtod(s, &end);
    if (end == s || *end) {
        fprintf(stderr, "fmu_host: '%s' is not a number\n", s);
        exit(2);
    }
    return x;
}

static long count(const char *s) {
    char *end;
    long n = strtol(s, &end, 10);
    if (end == s || *end || n < 0) {
        fprintf(stderr, "fmu_host: '%s' is not a count\n", s);
        exit(2);
    }
    return n;
}

static int step_mode(const char *token, char **a) {
    const fmi2ValueReference vr_theta = VR_THETA;
    const fmi2ValueReference vr_cmd[3] = {VR_P_CMD_1, VR_P_CMD_2, VR_P_CMD_3};
    const fmi2ValueReference vr_out[2] = {VR_THETA, VR_TIP_Z};
    const fmi2Real theta0 = number(a[0]);
    const fmi2Real cmd[3] = {number(a[1]), number(a[2]), number(a[3])};
    const long n = count(a[4]);
    const double h = number(a[5]);
    fmi2Real out[2];
    fmi2Component c = instantiate(token);
    long i;

    check(api.setup_experiment(c, fmi2False, 0.0, 0.0, fmi2True, (double)n * h), "fmi2SetupExperiment");
    check(api.set_real(c, &vr_theta, 1, &theta0), "fmi2SetReal(theta)");
    check(api.set_real(c, vr_cmd, 3, cmd), "fmi2SetReal(p_cmd)");
    check(api.enter_init(c), "fmi2EnterInitializationMode");
    check(api.exit_init(c), "fmi2ExitInitializationMode");
    for (i = 0; i < n; i++) check(api.do_step(c, (double)i * h, h, fmi2True), "fmi2DoStep");
    check(api.get_real(c, vr_out, 2, out), "fmi2GetReal");
    printf("theta %.17g\ntip_z %.17g\n", out[0], out[1]);
    check(api.terminate(c), "fmi2Terminate");
    api.free_instance(c);
    return 0;
}

/* Resident set size in bytes, from the second field of /proc/self/statm. */
static long resident_bytes(void) {
    long size = 0, resident = 0;
    FILE *f = fopen("/proc/self/statm", "r");
    if (!f) die("cannot open /proc/self/statm");
    if (fscanf(f, "%ld %ld", &size, &resident) != 2) die("cannot read /proc/self/statm");
    fclose(f);
    return resident * sysconf(_SC_PAGESIZE);
}

static void lifecycle(const char *token) {
    fmi2Component c = instantiate(token);
    check(api.setup_experiment(c, fmi2False, 0.0, 0.0, fmi2False, 0.0), "fmi2SetupExperiment");
    check(api.enter_init(c), "fmi2EnterInitializationMode");
    check(api.exit_init(c), "fmi2ExitInitializationMode");
    check(api.do_step(c, 0.0, 1e-3, fmi2True), "fmi2DoStep");
    check(api.terminate(c), "fmi2Terminate");
    api.free_instance(c);
}

static int cycles_mode(const char *token, const char *k_arg) {
    const long k = count(k_arg);
    long before, after, i;
    lifecycle(token); /* one warm-up cycle: first-use allocations are not a leak */
    before = resident_bytes();
    for (i = 0; i < k; i++) lifecycle(token);
    after = resident_bytes();
    printf("cycles %ld\nrss_before %ld\nrss_after %ld\nrss_growth %ld\n", k, before, after, after - before);
    return 0;
}

int main(int argc, char **argv) {
    if (argc == 10 && strcmp(argv[1], "step") == 0) {
        load(argv[2]);
        return step_mode(argv[3], argv + 4);
    }
    if (argc == 5 && strcmp(argv[1], "cycles") == 0) {
        load(argv[2]);
        return cycles_mode(argv[3], argv[4]);
    }
    fprintf(stderr,
            "usage: %s step LIB TOKEN THETA0 P1 P2 P3 N H\n"
            "       %s cycles LIB TOKEN K\n",
            argv[0], argv[0]);
    return 2;
}
