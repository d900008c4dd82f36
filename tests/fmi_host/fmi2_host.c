/* A minimal FMI 2.0 co-simulation host in C: an importer that is not fmpy nor Python.
 *
 *   fmi2_host UNZIPDIR MODEL_IDENTIFIER GUID STEPS STEP_SIZE N_SET (VR VALUE)... N_OUT VR...
 *
 * Loads UNZIPDIR/binaries/linux64/MODEL_IDENTIFIER.so, instantiates it, sets the N_SET Real
 * variables in initialisation mode, then does STEPS steps of STEP_SIZE, printing the time and
 * the N_OUT Real outputs before each step and after the last. Log messages go to stderr.
 * Exit status: 0, or 1 when a call fails (the failing call is named on stderr).
 */
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>

#include "fmi2Functions.h"

static void logger(fmi2ComponentEnvironment env, fmi2String instance, fmi2Status status,
                   fmi2String category, fmi2String message, ...)
{
    (void)env;
    fprintf(stderr, "[%s] status %d %s: ", instance, (int)status, category ? category : "");
    va_list args;
    va_start(args, message);
    vfprintf(stderr, message, args);
    va_end(args);
    fputc('\n', stderr);
}

static void *lookup(void *library, const char *name)
{
    void *f = dlsym(library, name);
    if (f == NULL) {
        fprintf(stderr, "missing %s\n", name);
        exit(1);
    }
    return f;
}

#define CHECK(CALL, NAME)                                         \
    if ((CALL) > fmi2Warning) {                                   \
        fprintf(stderr, "%s failed\n", NAME);                     \
        return 1;                                                 \
    }

int main(int argc, char **argv)
{
    if (argc < 8) {
        fprintf(stderr, "usage: %s UNZIPDIR MODEL_IDENTIFIER GUID STEPS STEP_SIZE N_SET (VR VALUE)... N_OUT VR...\n", argv[0]);
        return 2;
    }
    const char *dir = argv[1], *id = argv[2], *guid = argv[3];
    int steps = atoi(argv[4]);
    double h = atof(argv[5]);
    int arg = 6;
    int n_set = atoi(argv[arg++]);
    fmi2ValueReference set_vr[64];
    fmi2Real set_value[64];
    for (int i = 0; i < n_set && i < 64; i++) {
        set_vr[i] = (fmi2ValueReference)atoi(argv[arg++]);
        set_value[i] = atof(argv[arg++]);
    }
    int n_out = atoi(argv[arg++]);
    fmi2ValueReference out_vr[64];
    for (int i = 0; i < n_out && i < 64; i++) {
        out_vr[i] = (fmi2ValueReference)atoi(argv[arg++]);
    }

    char path[4096], resources[4096];
    snprintf(path, sizeof path, "%s/binaries/linux64/%s.so", dir, id);
    snprintf(resources, sizeof resources, "file://%s/resources", dir);
    void *library = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (library == NULL) {
        fprintf(stderr, "dlopen failed: %s\n", dlerror());
        return 1;
    }
    fmi2InstantiateTYPE *instantiate = lookup(library, "fmi2Instantiate");
    fmi2SetupExperimentTYPE *setup = lookup(library, "fmi2SetupExperiment");
    fmi2EnterInitializationModeTYPE *enter = lookup(library, "fmi2EnterInitializationMode");
    fmi2ExitInitializationModeTYPE *exit_init = lookup(library, "fmi2ExitInitializationMode");
    fmi2SetRealTYPE *set_real = lookup(library, "fmi2SetReal");
    fmi2GetRealTYPE *get_real = lookup(library, "fmi2GetReal");
    fmi2DoStepTYPE *do_step = lookup(library, "fmi2DoStep");
    fmi2TerminateTYPE *terminate = lookup(library, "fmi2Terminate");
    fmi2FreeInstanceTYPE *free_instance = lookup(library, "fmi2FreeInstance");

    fmi2CallbackFunctions callbacks = {logger, calloc, free, NULL, NULL};
    fmi2Component c = instantiate("c_host", fmi2CoSimulation, guid, resources, &callbacks, fmi2False, fmi2True);
    if (c == NULL) {
        fprintf(stderr, "fmi2Instantiate failed\n");
        return 1;
    }
    CHECK(setup(c, fmi2False, 0.0, 0.0, fmi2False, 0.0), "fmi2SetupExperiment");
    CHECK(enter(c), "fmi2EnterInitializationMode");
    CHECK(set_real(c, set_vr, (size_t)n_set, set_value), "fmi2SetReal");
    CHECK(exit_init(c), "fmi2ExitInitializationMode");
    fmi2Real out[64];
    double t = 0.0;
    for (int k = 0; k <= steps; k++) {
        CHECK(get_real(c, out_vr, (size_t)n_out, out), "fmi2GetReal");
        printf("%.17g", t);
        for (int i = 0; i < n_out; i++) {
            printf(" %.17g", out[i]);
        }
        printf("\n");
        if (k < steps) {
            CHECK(do_step(c, t, h, fmi2True), "fmi2DoStep");
            t += h;
        }
    }
    CHECK(terminate(c), "fmi2Terminate");
    free_instance(c);
    return 0;
}
