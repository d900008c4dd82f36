/* FMI 2.0 co-simulation entry points that make a pythonfmu FMU loadable from any host.
 *
 * pythonfmu's binary leaves the Python C API undefined and takes it from the host process, so
 * a C or C++ host fails with "undefined symbol: _Py_NoneStruct". This shim is the FMU's binary:
 * on first use it loads libpython with RTLD_GLOBAL unless the host already provides it (a
 * Python host such as fmpy), then loads pythonfmu's binary from the same folder and forwards
 * every FMI function to it. Where it loads libpython it also starts the interpreter itself, so
 * that pythonfmu does not own it: pythonfmu finalises an interpreter it started from a worker
 * thread at exit, which corrupts the heap once numba's LLVM is loaded.
 *
 * It also mends pythonfmu 0.7's exit order on Linux: its library destructor resets a static
 * std::shared_ptr that exit() has already destroyed (a write to freed memory). An atexit
 * handler registered after loading the library runs before that static's destructor and resets
 * it while it is alive, through the library's own finalizePythonInterpreter().
 *
 * libpython: $LKFMU_LIBPYTHON if set, else the path recorded at build time (LIBPYTHON_PATH),
 * else the soname LIBPYTHON_SONAME on the loader's search path; it must be of the Python version
 * the FMU was built with. The interpreter is the Python that built the FMU (PYTHON_EXECUTABLE:
 * its standard library and site-packages, a venv's too), not the first python3 on the host's
 * PATH, which Python would otherwise search for its prefix; $LKFMU_PYTHONHOME names another
 * Python prefix (PYTHONHOME) instead. When neither is there, the reason is logged and
 * fmi2Instantiate fails.
 * Built by lkfmu/fmu/build.py with -DINNER_LIBRARY, -DLIBPYTHON_PATH, -DLIBPYTHON_SONAME,
 * -DPYTHON_EXECUTABLE and the include folder of that Python (for PyConfig's layout; every
 * Python function is looked up in the libpython loaded).
 */
#define _GNU_SOURCE
#include <Python.h>

#include <dlfcn.h>
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "fmi2Functions.h"

static void *inner;
static char load_error[8192];
static pthread_once_t once = PTHREAD_ONCE_INIT;

static void release_python_state(void)
{
    void (*finalize)(void) = (void (*)(void))dlsym(inner, "finalizePythonInterpreter");
    if (finalize != NULL) {
        finalize();
    }
}

/* NAME_: NAME looked up in LIB, with the type Python.h declares for it */
#define LOOKUP(LIB, NAME) __typeof__(&NAME) NAME##_ = (__typeof__(&NAME))dlsym(LIB, #NAME)

/* Start the interpreter of PYTHON_EXECUTABLE (or $LKFMU_PYTHONHOME); 0 and load_error on failure. */
static int start_python(void *python)
{
    LOOKUP(python, Py_GetVersion);
    LOOKUP(python, PyConfig_InitPythonConfig);
    LOOKUP(python, PyConfig_SetBytesString);
    LOOKUP(python, PyConfig_Clear);
    LOOKUP(python, Py_InitializeFromConfig);
    LOOKUP(python, PyStatus_Exception);
    LOOKUP(python, PyEval_SaveThread);
    if (!Py_GetVersion_ || !PyConfig_InitPythonConfig_ || !PyConfig_SetBytesString_ || !PyConfig_Clear_ ||
        !Py_InitializeFromConfig_ || !PyStatus_Exception_ || !PyEval_SaveThread_) {
        snprintf(load_error, sizeof load_error, "lkfmu shim: the libpython loaded lacks the PyConfig API");
        return 0;
    }
    char built_for[16];
    snprintf(built_for, sizeof built_for, "%d.%d.", PY_MAJOR_VERSION, PY_MINOR_VERSION);
    if (strncmp(Py_GetVersion_(), built_for, strlen(built_for)) != 0) {
        snprintf(load_error, sizeof load_error,
                 "lkfmu shim: the FMU was built with Python %d.%d, the libpython loaded is Python %.20s",
                 PY_MAJOR_VERSION, PY_MINOR_VERSION, Py_GetVersion_());
        return 0;
    }
    const char *home = getenv("LKFMU_PYTHONHOME");
    if ((home == NULL || home[0] == '\0') && access(PYTHON_EXECUTABLE, X_OK) != 0) {
        snprintf(load_error, sizeof load_error,
                 "lkfmu shim: the Python that built this FMU, %s, is not there; set LKFMU_PYTHONHOME to "
                 "the prefix of a Python %d.%d that has numpy and scipy (and LKFMU_LIBPYTHON to its libpython)",
                 PYTHON_EXECUTABLE, PY_MAJOR_VERSION, PY_MINOR_VERSION);
        return 0;
    }
    PyConfig config;
    PyConfig_InitPythonConfig_(&config);
    config.install_signal_handlers = 0; /* the host keeps its signal handlers */
    PyStatus status;
    if (home != NULL && home[0] != '\0') {
        status = PyConfig_SetBytesString_(&config, &config.home, home);
    } else {
        status = PyConfig_SetBytesString_(&config, &config.program_name, PYTHON_EXECUTABLE);
        if (!PyStatus_Exception_(status)) {
            status = PyConfig_SetBytesString_(&config, &config.executable, PYTHON_EXECUTABLE);
        }
    }
    if (!PyStatus_Exception_(status)) {
        status = Py_InitializeFromConfig_(&config);
    }
    PyConfig_Clear_(&config);
    if (PyStatus_Exception_(status)) {
        snprintf(load_error, sizeof load_error, "lkfmu shim: starting Python (%s) failed: %s%s%s",
                 home != NULL && home[0] != '\0' ? home : PYTHON_EXECUTABLE, status.func ? status.func : "",
                 status.func ? ": " : "", status.err_msg ? status.err_msg : "");
        return 0;
    }
    PyEval_SaveThread_();
    return 1;
}

static void load(void)
{
    if (dlsym(RTLD_DEFAULT, "Py_IsInitialized") == NULL) {
        const char *candidates[] = {getenv("LKFMU_LIBPYTHON"), LIBPYTHON_PATH, LIBPYTHON_SONAME};
        void *python = NULL;
        for (size_t i = 0; i < 3 && python == NULL; i++) {
            if (candidates[i] != NULL && candidates[i][0] != '\0') {
                python = dlopen(candidates[i], RTLD_NOW | RTLD_GLOBAL);
            }
        }
        if (python == NULL) {
            snprintf(load_error, sizeof load_error,
                     "lkfmu shim: cannot load libpython (tried $LKFMU_LIBPYTHON, %s, %s): %s",
                     LIBPYTHON_PATH, LIBPYTHON_SONAME, dlerror());
            return;
        }
        if (!start_python(python)) {
            return;
        }
    }
    Dl_info self;
    if (dladdr((void *)&load, &self) == 0 || self.dli_fname == NULL) {
        snprintf(load_error, sizeof load_error, "lkfmu shim: cannot locate its own file");
        return;
    }
    char path[4096];
    snprintf(path, sizeof path, "%s", self.dli_fname);
    char *slash = strrchr(path, '/');
    size_t dir = slash ? (size_t)(slash - path + 1) : 0;
    snprintf(path + dir, sizeof path - dir, "%s", INNER_LIBRARY);
    inner = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (inner == NULL) {
        snprintf(load_error, sizeof load_error, "lkfmu shim: cannot load %s: %s", path, dlerror());
        return;
    }
    atexit(release_python_state);
}

static void *resolve(const char *name)
{
    pthread_once(&once, load);
    if (inner == NULL) {
        fprintf(stderr, "%s\n", load_error);
        return NULL;
    }
    return dlsym(inner, name);
}

FMI2_Export const char *fmi2GetTypesPlatform(void)
{
    fmi2GetTypesPlatformTYPE *f = (fmi2GetTypesPlatformTYPE *)resolve("fmi2GetTypesPlatform");
    return f ? f() : "";
}

FMI2_Export const char *fmi2GetVersion(void)
{
    fmi2GetVersionTYPE *f = (fmi2GetVersionTYPE *)resolve("fmi2GetVersion");
    return f ? f() : "";
}

FMI2_Export fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String guid,
                                          fmi2String resources, const fmi2CallbackFunctions *functions,
                                          fmi2Boolean visible, fmi2Boolean loggingOn)
{
    fmi2InstantiateTYPE *f = (fmi2InstantiateTYPE *)resolve("fmi2Instantiate");
    if (f == NULL) {
        if (functions != NULL && functions->logger != NULL) {
            functions->logger(functions->componentEnvironment, instanceName, fmi2Fatal, "lkfmu", load_error);
        }
        return NULL;
    }
    return f(instanceName, fmuType, guid, resources, functions, visible, loggingOn);
}

FMI2_Export void fmi2FreeInstance(fmi2Component c)
{
    fmi2FreeInstanceTYPE *f = (fmi2FreeInstanceTYPE *)resolve("fmi2FreeInstance");
    if (f) f(c);
}

#define STATUS_FORWARD(NAME, PARAMS, ARGS)                              \
    FMI2_Export fmi2Status fmi2##NAME PARAMS                            \
    {                                                                   \
        fmi2##NAME##TYPE *f = (fmi2##NAME##TYPE *)resolve("fmi2" #NAME); \
        return f ? f ARGS : fmi2Fatal;                                  \
    }

STATUS_FORWARD(SetDebugLogging, (fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cats[]), (c, on, n, cats))
STATUS_FORWARD(SetupExperiment, (fmi2Component c, fmi2Boolean td, fmi2Real tol, fmi2Real start, fmi2Boolean sd, fmi2Real stop), (c, td, tol, start, sd, stop))
STATUS_FORWARD(EnterInitializationMode, (fmi2Component c), (c))
STATUS_FORWARD(ExitInitializationMode, (fmi2Component c), (c))
STATUS_FORWARD(Terminate, (fmi2Component c), (c))
STATUS_FORWARD(Reset, (fmi2Component c), (c))
STATUS_FORWARD(GetReal, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]), (c, vr, n, v))
STATUS_FORWARD(GetInteger, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]), (c, vr, n, v))
STATUS_FORWARD(GetBoolean, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]), (c, vr, n, v))
STATUS_FORWARD(GetString, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]), (c, vr, n, v))
STATUS_FORWARD(SetReal, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]), (c, vr, n, v))
STATUS_FORWARD(SetInteger, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]), (c, vr, n, v))
STATUS_FORWARD(SetBoolean, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]), (c, vr, n, v))
STATUS_FORWARD(SetString, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]), (c, vr, n, v))
STATUS_FORWARD(GetFMUstate, (fmi2Component c, fmi2FMUstate *s), (c, s))
STATUS_FORWARD(SetFMUstate, (fmi2Component c, fmi2FMUstate s), (c, s))
STATUS_FORWARD(FreeFMUstate, (fmi2Component c, fmi2FMUstate *s), (c, s))
STATUS_FORWARD(SerializedFMUstateSize, (fmi2Component c, fmi2FMUstate s, size_t *size), (c, s, size))
STATUS_FORWARD(SerializeFMUstate, (fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t size), (c, s, b, size))
STATUS_FORWARD(DeSerializeFMUstate, (fmi2Component c, const fmi2Byte b[], size_t size, fmi2FMUstate *s), (c, b, size, s))
STATUS_FORWARD(GetDirectionalDerivative, (fmi2Component c, const fmi2ValueReference u[], size_t nu, const fmi2ValueReference z[], size_t nz, const fmi2Real dv[], fmi2Real df[]), (c, u, nu, z, nz, dv, df))
STATUS_FORWARD(SetRealInputDerivatives, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer order[], const fmi2Real v[]), (c, vr, n, order, v))
STATUS_FORWARD(GetRealOutputDerivatives, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer order[], fmi2Real v[]), (c, vr, n, order, v))
STATUS_FORWARD(DoStep, (fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noPrior), (c, t, h, noPrior))
STATUS_FORWARD(CancelStep, (fmi2Component c), (c))
STATUS_FORWARD(GetStatus, (fmi2Component c, const fmi2StatusKind k, fmi2Status *v), (c, k, v))
STATUS_FORWARD(GetRealStatus, (fmi2Component c, const fmi2StatusKind k, fmi2Real *v), (c, k, v))
STATUS_FORWARD(GetIntegerStatus, (fmi2Component c, const fmi2StatusKind k, fmi2Integer *v), (c, k, v))
STATUS_FORWARD(GetBooleanStatus, (fmi2Component c, const fmi2StatusKind k, fmi2Boolean *v), (c, k, v))
STATUS_FORWARD(GetStringStatus, (fmi2Component c, const fmi2StatusKind k, fmi2String *v), (c, k, v))
