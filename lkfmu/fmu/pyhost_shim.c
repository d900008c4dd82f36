/* FMI 2.0 or 3.0 co-simulation entry points that make a pythonfmu(3) FMU loadable from any host.
 *
 * pythonfmu's binary leaves the Python C API undefined and takes it from the host process, so
 * a C or C++ host fails with "undefined symbol: _Py_NoneStruct". This shim is the FMU's binary:
 * on first instantiation it finds a Python, loads its libpython with RTLD_GLOBAL and starts it,
 * unless the host already provides one (a Python host such as fmpy), then loads pythonfmu's
 * binary from the same folder (INNER_LIBRARY) and forwards every FMI function to it. Where it
 * starts the interpreter itself pythonfmu does not own it: pythonfmu finalises an interpreter it
 * started from a worker thread at exit, which corrupts the heap once numba's LLVM is loaded.
 *
 * pythonfmu's binaries link no libpython and use only the stable ABI, and this file includes no
 * Python header: one build serves any CPython 3.11 to 3.13. The Python is, in this order, the
 * first usable one of
 *   $LKFMU_PYTHONHOME (a Python prefix, or a venv), the Python that built the FMU
 *   (PYTHON_EXECUTABLE, a venv's too), $VIRTUAL_ENV, python3 on PATH;
 * usable: a standard library lib/python3.X (X = 11..13), a shared libpython3.X beside it (or
 * $LKFMU_LIBPYTHON, which must be of the same version) and numpy in its site-packages. When none
 * is, one line says what each candidate lacks. A venv is started through its own bin/python3
 * (its pyvenv.cfg names the base Python and adds its site-packages), a prefix as its home.
 * A host's own Python older than 3.11, or one without numpy, is refused at instantiation, naming
 * what is needed.
 *
 * Messages: the shim hands pythonfmu a logger of its own with logging always on and passes on
 * warnings and errors whatever the host's logging, the rest only while the host's logging is on.
 * pythonfmu's report of a failed call ("Fatal py exception encountered: [setReal]
 * PyObject_CallMethod" + "unknown error": the model's exception is lost) becomes one line with
 * the model's last error. A failure to load is logged and printed to stderr once.
 *
 * It also mends pythonfmu's exit order on Linux: its library destructor resets a static
 * std::shared_ptr that exit() has already destroyed (a write to freed memory). An atexit
 * handler registered after loading the library runs before that static's destructor and resets
 * it while it is alive, through the library's own finalizePythonInterpreter().
 *
 * Built by lkfmu/fmu/build.py with -DFMI_MAJOR=2 or 3, -DINNER_LIBRARY, -DPYTHON_EXECUTABLE and
 * the FMI headers fmpy ships.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <limits.h>
#include <pthread.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <unistd.h>
#include <wchar.h>

#if FMI_MAJOR == 3
#include "fmi3Functions.h"
#define FMI_(NAME) fmi3##NAME
#define FMI_PREFIX "fmi3"
#define FMI_EXPORT FMI3_Export
#else
#include "fmi2Functions.h"
#define FMI_(NAME) fmi2##NAME
#define FMI_PREFIX "fmi2"
#define FMI_EXPORT FMI2_Export
#endif

#define LOWEST_MINOR 11
#define HIGHEST_MINOR 13
#define NEED "lkfmu FMUs need Python >= 3.11 with numpy"

static void *inner;
static char load_error[8192];
static pthread_once_t once = PTHREAD_ONCE_INIT;

/* -- finding a Python ------------------------------------------------------------------- */

struct python {
    char program[PATH_MAX]; /* the executable Python is started as */
    char home[PATH_MAX];    /* the base prefix: lib/python3.X, libpython */
    char venv[PATH_MAX];    /* the venv's folder, "" if none */
    char libpython[PATH_MAX];
    int minor;
};

static int exists(const char *path)
{
    struct stat s;
    return stat(path, &s) == 0;
}

static void parent(char *path)
{
    char *slash = strrchr(path, '/');
    if (slash != NULL) {
        *(slash == path ? slash + 1 : slash) = '\0';
    }
}

/* The value of KEY in a pyvenv.cfg ("key = value" lines), "" if absent. */
static void venv_value(const char *venv, const char *key, char *value, size_t size)
{
    char path[PATH_MAX], line[PATH_MAX + 64];
    value[0] = '\0';
    snprintf(path, sizeof path, "%s/pyvenv.cfg", venv);
    FILE *cfg = fopen(path, "r");
    if (cfg == NULL) {
        return;
    }
    while (fgets(line, sizeof line, cfg) != NULL) {
        char *equal = strchr(line, '=');
        if (equal == NULL) {
            continue;
        }
        char *end = equal;
        while (end > line && (end[-1] == ' ' || end[-1] == '\t')) end--;
        if ((size_t)(end - line) != strlen(key) || strncmp(line, key, strlen(key)) != 0) {
            continue;
        }
        char *start = equal + 1;
        while (*start == ' ' || *start == '\t') start++;
        start[strcspn(start, "\r\n")] = '\0';
        snprintf(value, size, "%s", start);
        break;
    }
    fclose(cfg);
}

static int has_numpy(const struct python *p)
{
    char path[PATH_MAX];
    const char *folders[] = {p->venv[0] ? p->venv : NULL, p->home};
    for (int i = 0; i < 2; i++) {
        if (folders[i] == NULL) continue;
        snprintf(path, sizeof path, "%s/lib/python3.%d/site-packages/numpy", folders[i], p->minor);
        if (exists(path)) return 1;
        snprintf(path, sizeof path, "%s/local/lib/python3.%d/dist-packages/numpy", folders[i], p->minor);
        if (exists(path)) return 1;
        snprintf(path, sizeof path, "%s/lib/python3/dist-packages/numpy", folders[i]);
        if (exists(path)) return 1;
    }
    const char *user = getenv("HOME");
    if (user != NULL && user[0] != '\0') {
        snprintf(path, sizeof path, "%s/.local/lib/python3.%d/site-packages/numpy", user, p->minor);
        if (exists(path)) return 1;
    }
    const char *pythonpath = getenv("PYTHONPATH");
    if (pythonpath != NULL) {
        char copy[8192], *save = NULL;
        snprintf(copy, sizeof copy, "%s", pythonpath);
        for (char *entry = strtok_r(copy, ":", &save); entry != NULL; entry = strtok_r(NULL, ":", &save)) {
            snprintf(path, sizeof path, "%s/numpy", entry);
            if (exists(path)) return 1;
        }
    }
    return 0;
}

/* Fill P from LOCATION (a prefix or venv folder if FOLDER, else an executable); 1 if usable,
 * else 0 with what it lacks in WHY. */
static int describe(const char *location, int folder, struct python *p, char *why, size_t size)
{
    char path[PATH_MAX];
    memset(p, 0, sizeof *p);
    if (!exists(location)) {
        snprintf(why, size, "not there");
        return 0;
    }
    if (folder) {
        snprintf(path, sizeof path, "%s/pyvenv.cfg", location);
        snprintf(p->program, sizeof p->program, "%s/bin/python3", location);
        if (exists(path)) {
            snprintf(p->venv, sizeof p->venv, "%s", location);
        } else {
            snprintf(p->home, sizeof p->home, "%s", location);
        }
    } else {
        snprintf(path, sizeof path, "%s", location);
        parent(path);
        parent(path);
        char cfg[PATH_MAX + 16];
        snprintf(cfg, sizeof cfg, "%s/pyvenv.cfg", path);
        if (exists(cfg)) {
            snprintf(p->venv, sizeof p->venv, "%s", path);
            snprintf(p->program, sizeof p->program, "%s", location);
        } else if (realpath(location, p->program) != NULL) {
            snprintf(p->home, sizeof p->home, "%s", p->program);
            parent(p->home);
            parent(p->home);
        } else {
            snprintf(why, size, "cannot resolve it");
            return 0;
        }
    }
    if (p->venv[0]) {
        venv_value(p->venv, "home", p->home, sizeof p->home); /* the base Python's bin folder */
        if (p->home[0] == '\0') {
            snprintf(why, size, "a venv whose pyvenv.cfg names no home");
            return 0;
        }
        parent(p->home);
    }
    for (int minor = HIGHEST_MINOR; minor >= LOWEST_MINOR && !p->minor; minor--) {
        snprintf(path, sizeof path, "%s/lib/python3.%d/os.py", p->home, minor);
        if (exists(path)) p->minor = minor;
    }
    if (!p->minor) {
        for (int minor = LOWEST_MINOR - 1; minor >= 6; minor--) {
            snprintf(path, sizeof path, "%s/lib/python3.%d/os.py", p->home, minor);
            if (exists(path)) {
                snprintf(why, size, "Python 3.%d at %s (" NEED ")", minor, p->home);
                return 0;
            }
        }
        snprintf(why, size, "no standard library lib/python3.%d-3.%d under %s", LOWEST_MINOR, HIGHEST_MINOR,
                 p->home);
        return 0;
    }
    const char *folders[] = {"lib", "lib/" MULTIARCH, "lib64"};
    for (int i = 0; i < 3 && !p->libpython[0]; i++) {
        snprintf(path, sizeof path, "%s/%s/libpython3.%d.so.1.0", p->home, folders[i], p->minor);
        if (exists(path)) snprintf(p->libpython, sizeof p->libpython, "%s", path);
    }
    const char *override = getenv("LKFMU_LIBPYTHON");
    if (override != NULL && override[0] != '\0') {
        snprintf(p->libpython, sizeof p->libpython, "%s", override);
    }
    if (!p->libpython[0]) {
        snprintf(why, size, "Python 3.%d at %s has no shared libpython3.%d.so.1.0 (set LKFMU_LIBPYTHON)", p->minor,
                 p->home, p->minor);
        return 0;
    }
    if (!has_numpy(p)) {
        snprintf(why, size, "Python 3.%d at %s has no numpy (pip install numpy)", p->minor,
                 p->venv[0] ? p->venv : p->home);
        return 0;
    }
    return 1;
}

/* The first python3 on PATH, "" if none. */
static void on_path(char *found, size_t size)
{
    const char *path = getenv("PATH");
    found[0] = '\0';
    if (path == NULL) return;
    char copy[8192], *save = NULL;
    snprintf(copy, sizeof copy, "%s", path);
    for (char *entry = strtok_r(copy, ":", &save); entry != NULL; entry = strtok_r(NULL, ":", &save)) {
        snprintf(found, size, "%s/python3", entry);
        if (access(found, X_OK) == 0) return;
    }
    found[0] = '\0';
}

/* The first usable Python of the candidates; 0 and load_error saying what each lacks. */
static int find_python(struct python *p)
{
    char from_path[PATH_MAX];
    on_path(from_path, sizeof from_path);
    const struct {
        const char *label, *location;
        int folder;
    } candidates[] = {
        {"LKFMU_PYTHONHOME", getenv("LKFMU_PYTHONHOME"), 1},
        {"the Python that built the FMU", PYTHON_EXECUTABLE, 0},
        {"VIRTUAL_ENV", getenv("VIRTUAL_ENV"), 1},
        {"python3 on PATH", from_path, 0},
    };
    size_t used = (size_t)snprintf(load_error, sizeof load_error,
                                   "lkfmu shim: no usable Python (" NEED " and a shared libpython):");
    for (size_t i = 0; i < sizeof candidates / sizeof candidates[0]; i++) {
        char why[PATH_MAX + 256];
        if (candidates[i].location == NULL || candidates[i].location[0] == '\0') {
            snprintf(why, sizeof why, "unset");
        } else if (describe(candidates[i].location, candidates[i].folder, p, why, sizeof why)) {
            return 1;
        } else if (i == 0) { /* asked for by name: say so before another Python serves */
            static int warned;
            if (!warned++)
                fprintf(stderr, "lkfmu shim: LKFMU_PYTHONHOME %s is not usable (%s); trying the other Pythons\n",
                        candidates[i].location, why);
        }
        if (used < sizeof load_error) {
            const char *location = candidates[i].location ? candidates[i].location : "";
            used += (size_t)snprintf(load_error + used, sizeof load_error - used, "%s %s%s%s: %s", i ? ";" : "",
                                     candidates[i].label, location[0] ? " " : "", location, why);
        }
    }
    return 0;
}

/* -- starting it -------------------------------------------------------------------------- */

typedef const char *get_version_t(void);
typedef wchar_t *decode_locale_t(const char *, size_t *);
typedef void set_wide_t(const wchar_t *);
typedef void initialize_ex_t(int);
typedef int is_initialized_t(void);
typedef void *save_thread_t(void);

/* Start P's interpreter; 0 and load_error on failure. */
static int start_python(const struct python *p)
{
    void *python = dlopen(p->libpython, RTLD_NOW | RTLD_GLOBAL);
    if (python == NULL) {
        snprintf(load_error, sizeof load_error, "lkfmu shim: cannot load %s: %s", p->libpython, dlerror());
        return 0;
    }
    get_version_t *version = (get_version_t *)dlsym(python, "Py_GetVersion");
    decode_locale_t *decode = (decode_locale_t *)dlsym(python, "Py_DecodeLocale");
    set_wide_t *set_program = (set_wide_t *)dlsym(python, "Py_SetProgramName");
    set_wide_t *set_home = (set_wide_t *)dlsym(python, "Py_SetPythonHome");
    initialize_ex_t *initialize = (initialize_ex_t *)dlsym(python, "Py_InitializeEx");
    is_initialized_t *initialized = (is_initialized_t *)dlsym(python, "Py_IsInitialized");
    save_thread_t *save_thread = (save_thread_t *)dlsym(python, "PyEval_SaveThread");
    if (!version || !decode || !set_program || !set_home || !initialize || !initialized || !save_thread) {
        snprintf(load_error, sizeof load_error, "lkfmu shim: %s is not a libpython 3.%d", p->libpython,
                 p->minor);
        return 0;
    }
    char expected[16];
    snprintf(expected, sizeof expected, "3.%d.", p->minor);
    if (strncmp(version(), expected, strlen(expected)) != 0) {
        snprintf(load_error, sizeof load_error,
                 "lkfmu shim: %s is Python %.10s, but the standard library at %s is Python 3.%d: they must "
                 "belong together (LKFMU_LIBPYTHON)", p->libpython, version(), p->home, p->minor);
        return 0;
    }
    /* Python keeps these strings: they live as long as the process */
    set_program(decode(p->program, NULL));
    if (!p->venv[0]) {
        set_home(decode(p->home, NULL));
    }
    initialize(0); /* 0: the host keeps its signal handlers */
    if (!initialized()) {
        snprintf(load_error, sizeof load_error, "lkfmu shim: starting Python 3.%d (%s) failed", p->minor,
                 p->program);
        return 0;
    }
    save_thread();
    return 1;
}

/* The host's own Python must be 3.11 or newer; 0 and load_error if it is older. */
static int host_python_is_new_enough(get_version_t *version)
{
    int major = 0, minor = 0;
    sscanf(version(), "%d.%d", &major, &minor);
    if (major == 3 && minor >= LOWEST_MINOR) {
        return 1;
    }
    char number[32];
    sscanf(version(), "%31s", number);
    snprintf(load_error, sizeof load_error, NEED "; this host runs %s", number);
    return 0;
}

typedef int gil_ensure_t(void);
typedef void gil_release_t(int);
typedef void *import_t(const char *);
typedef void void_t(void);
typedef void decref_t(void *);

/* numpy imports in the process's Python; 0 and load_error naming the Python if not (pythonfmu3
 * crashes when the entry module cannot be imported, so this is asked before it is loaded). */
static int numpy_imports(void)
{
    gil_ensure_t *ensure = (gil_ensure_t *)dlsym(RTLD_DEFAULT, "PyGILState_Ensure");
    gil_release_t *release = (gil_release_t *)dlsym(RTLD_DEFAULT, "PyGILState_Release");
    import_t *import = (import_t *)dlsym(RTLD_DEFAULT, "PyImport_ImportModule");
    void_t *clear = (void_t *)dlsym(RTLD_DEFAULT, "PyErr_Clear");
    decref_t *decref = (decref_t *)dlsym(RTLD_DEFAULT, "Py_DecRef");
    get_version_t *version = (get_version_t *)dlsym(RTLD_DEFAULT, "Py_GetVersion");
    if (!ensure || !release || !import || !clear || !decref || !version) {
        return 1; /* pythonfmu will say what is missing */
    }
    int gil = ensure();
    void *numpy = import("numpy");
    if (numpy != NULL) {
        decref(numpy);
    } else {
        clear();
    }
    release(gil);
    if (numpy == NULL) {
        char number[32];
        sscanf(version(), "%31s", number);
        snprintf(load_error, sizeof load_error, NEED "; this host's Python %s has no numpy (pip install numpy)",
                 number);
    }
    return numpy != NULL;
}

static void release_python_state(void)
{
    void (*finalize)(void) = (void (*)(void))dlsym(inner, "finalizePythonInterpreter");
    if (finalize != NULL) {
        finalize();
    }
}

static void load(void)
{
    get_version_t *host_version = (get_version_t *)dlsym(RTLD_DEFAULT, "Py_GetVersion");
    if (host_version != NULL) {
        if (!host_python_is_new_enough(host_version)) return;
    } else {
        struct python p;
        if (!find_python(&p) || !start_python(&p)) return;
    }
    if (!numpy_imports()) return;
    Dl_info self;
    if (dladdr((void *)&load, &self) == 0 || self.dli_fname == NULL) {
        snprintf(load_error, sizeof load_error, "lkfmu shim: cannot locate its own file");
        return;
    }
    char path[PATH_MAX];
    snprintf(path, sizeof path, "%s", self.dli_fname);
    parent(path);
    size_t dir = strlen(path);
    snprintf(path + dir, sizeof path - dir, "/%s", INNER_LIBRARY);
    inner = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (inner == NULL) {
        snprintf(load_error, sizeof load_error, "lkfmu shim: cannot load %s: %s", path, dlerror());
        return;
    }
    atexit(release_python_state);
}

/* NAME in pythonfmu's binary, loading it first; NULL (load_error printed once) if it failed. */
static void *resolve(const char *name)
{
    static int told;
    pthread_once(&once, load);
    if (inner == NULL) {
        if (!told) {
            fprintf(stderr, "%s\n", load_error);
            told = 1;
        }
        return NULL;
    }
    return dlsym(inner, name);
}

/* -- messages ------------------------------------------------------------------------------ */

/* One instance: the host's logger and logging switch, and the model's last error. */
struct instance {
    void *component;      /* pythonfmu's instance */
    void *environment;    /* the host's */
    void *host_logger;    /* fmi2CallbackLogger or fmi3LogMessageCallback, may be NULL */
    int logging_on;
    char name[256];
    char last_error[2048];
#if FMI_MAJOR == 2
    fmi2CallbackFunctions callbacks; /* what pythonfmu gets */
#endif
    struct instance *next;
};

static struct instance *instances;
static pthread_mutex_t instances_lock = PTHREAD_MUTEX_INITIALIZER;

static struct instance *find_instance(void *component)
{
    pthread_mutex_lock(&instances_lock);
    struct instance *found = instances;
    while (found != NULL && found->component != component) found = found->next;
    pthread_mutex_unlock(&instances_lock);
    return found;
}

static void forget_instance(void *component)
{
    pthread_mutex_lock(&instances_lock);
    for (struct instance **link = &instances; *link != NULL; link = &(*link)->next) {
        if ((*link)->component == component) {
            struct instance *gone = *link;
            *link = gone->next;
            free(gone);
            break;
        }
    }
    pthread_mutex_unlock(&instances_lock);
}

static void to_host(struct instance *self, int status, const char *category, const char *message);

/* pythonfmu's "Fatal py exception encountered: [CALL] WHAT\nREPR" as "CALL failed: REASON" on
 * one line, REASON the model's last error where pythonfmu lost the exception. */
static void deliver(struct instance *self, int status, const char *category, const char *message)
{
    static const char prefix[] = "Fatal py exception encountered: [";
    if (status >= 3 /* error */ && strncmp(message, prefix, sizeof prefix - 1) != 0) {
        snprintf(self->last_error, sizeof self->last_error, "%s", message);
    }
    if (strncmp(message, prefix, sizeof prefix - 1) == 0) {
        const char *call = message + sizeof prefix - 1, *close = strchr(call, ']');
        const char *reason = strchr(message, '\n');
        if (close != NULL) {
            reason = reason ? reason + 1 : "";
            if ((strcmp(reason, "unknown error") == 0 || reason[0] == '\0') && self->last_error[0]) {
                reason = self->last_error;
            }
            char line[4096];
            snprintf(line, sizeof line, "%.*s failed: %s", (int)(close - call), call, reason);
            for (char *c = line; *c; c++) {
                if (*c == '\n') *c = ' ';
            }
            to_host(self, status, category, line);
            return;
        }
    }
    to_host(self, status, category, message);
}

/* Pass a message on: warnings and worse always, the rest while the host's logging is on. A
 * fatal message with nobody to receive it goes to stderr, once. */
static void to_host(struct instance *self, int status, const char *category, const char *message)
{
    static int told;
    if (status < 1 /* warning */ && !self->logging_on) {
        return;
    }
    if (self->host_logger == NULL) {
        if (status >= 4 && !told) {
            fprintf(stderr, "[%s] %s\n", self->name, message);
            told = 1;
        }
        return;
    }
#if FMI_MAJOR == 3
    ((fmi3LogMessageCallback)self->host_logger)(self->environment, (fmi3Status)status, category, message);
#else
    /* the message is the format: hosts that do not format it (ctypes) read it as it is */
    char format[8192];
    size_t n = 0;
    for (const char *c = message; *c && n + 2 < sizeof format; c++) {
        if (*c == '%') format[n++] = '%';
        format[n++] = *c;
    }
    format[n] = '\0';
    ((fmi2CallbackLogger)self->host_logger)(self->environment, self->name, (fmi2Status)status, category, format);
#endif
}

static struct instance *new_instance(const char *name, void *environment, void *host_logger, int logging_on)
{
    struct instance *self = calloc(1, sizeof *self);
    if (self == NULL) return NULL;
    snprintf(self->name, sizeof self->name, "%s", name ? name : "");
    self->environment = environment;
    self->host_logger = host_logger;
    self->logging_on = logging_on;
    return self;
}

/* Keep SELF for COMPONENT (pythonfmu's instance), or free it when instantiation failed. */
static void *keep_instance(struct instance *self, void *component)
{
    if (component == NULL) {
        free(self);
        return NULL;
    }
    self->component = component;
    pthread_mutex_lock(&instances_lock);
    self->next = instances;
    instances = self;
    pthread_mutex_unlock(&instances_lock);
    return component;
}

/* -- what both FMI versions share ----------------------------------------------------------- */

/* The host's switch is kept for the shim's logger; pythonfmu logs everything to it. */
FMI_EXPORT FMI_(Status) FMI_(SetDebugLogging)(void *instance, FMI_(Boolean) loggingOn, size_t nCategories,
                                              const FMI_(String) categories[])
{
    struct instance *self = find_instance(instance);
    if (self != NULL) self->logging_on = loggingOn;
    (void)nCategories;
    (void)categories;
    FMI_(SetDebugLoggingTYPE) *f = (FMI_(SetDebugLoggingTYPE) *)resolve(FMI_PREFIX "SetDebugLogging");
    return f ? f(instance, FMI_(True), 0, NULL) : FMI_(Fatal);
}

FMI_EXPORT void FMI_(FreeInstance)(void *instance)
{
    FMI_(FreeInstanceTYPE) *f = (FMI_(FreeInstanceTYPE) *)resolve(FMI_PREFIX "FreeInstance");
    if (f) f(instance);
    forget_instance(instance);
}

/* FMI_PREFIX NAME, forwarded to pythonfmu's; fatal if it could not be loaded */
#define STATUS_FORWARD(NAME, PARAMS, ARGS)                                      \
    FMI_EXPORT FMI_(Status) FMI_(NAME) PARAMS                                   \
    {                                                                           \
        FMI_(NAME##TYPE) *f = (FMI_(NAME##TYPE) *)resolve(FMI_PREFIX #NAME);    \
        return f ? f ARGS : FMI_(Fatal);                                        \
    }

/* -- FMI 3.0 ------------------------------------------------------------------------------- */
#if FMI_MAJOR == 3

static void logger3(fmi3InstanceEnvironment environment, fmi3Status status, fmi3String category, fmi3String message)
{
    deliver((struct instance *)environment, (int)status, category ? category : "", message ? message : "");
}

FMI3_Export const char *fmi3GetVersion(void)
{
    return fmi3Version;
}

/* The instance of one of the three kinds, through pythonfmu's NAME; NULL (logged) on failure. */
#define INSTANTIATE(NAME, ...)                                                                        \
    struct instance *self = new_instance(instanceName, instanceEnvironment, (void *)logMessage, loggingOn); \
    if (self == NULL) return NULL;                                                                    \
    NAME##TYPE *f = (NAME##TYPE *)resolve(#NAME);                                                     \
    if (f == NULL) {                                                                                  \
        to_host(self, fmi3Fatal, "lkfmu", load_error);                                                \
        free(self);                                                                                   \
        return NULL;                                                                                  \
    }                                                                                                 \
    return keep_instance(self, f(__VA_ARGS__));

FMI3_Export fmi3Instance fmi3InstantiateCoSimulation(
    fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath, fmi3Boolean visible,
    fmi3Boolean loggingOn, fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
    const fmi3ValueReference requiredIntermediateVariables[], size_t nRequiredIntermediateVariables,
    fmi3InstanceEnvironment instanceEnvironment, fmi3LogMessageCallback logMessage,
    fmi3IntermediateUpdateCallback intermediateUpdate)
{
    INSTANTIATE(fmi3InstantiateCoSimulation, instanceName, instantiationToken, resourcePath, visible, fmi3True,
                eventModeUsed, earlyReturnAllowed, requiredIntermediateVariables, nRequiredIntermediateVariables,
                self, logger3, intermediateUpdate)
}

FMI3_Export fmi3Instance fmi3InstantiateModelExchange(
    fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath, fmi3Boolean visible,
    fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment, fmi3LogMessageCallback logMessage)
{
    INSTANTIATE(fmi3InstantiateModelExchange, instanceName, instantiationToken, resourcePath, visible, fmi3True,
                self, logger3)
}

FMI3_Export fmi3Instance fmi3InstantiateScheduledExecution(
    fmi3String instanceName, fmi3String instantiationToken, fmi3String resourcePath, fmi3Boolean visible,
    fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment, fmi3LogMessageCallback logMessage,
    fmi3ClockUpdateCallback clockUpdate, fmi3LockPreemptionCallback lockPreemption,
    fmi3UnlockPreemptionCallback unlockPreemption)
{
    INSTANTIATE(fmi3InstantiateScheduledExecution, instanceName, instantiationToken, resourcePath, visible,
                fmi3True, self, logger3, clockUpdate, lockPreemption, unlockPreemption)
}

STATUS_FORWARD(EnterInitializationMode, (fmi3Instance instance, fmi3Boolean toleranceDefined, fmi3Float64 tolerance, fmi3Float64 startTime, fmi3Boolean stopTimeDefined, fmi3Float64 stopTime), (instance, toleranceDefined, tolerance, startTime, stopTimeDefined, stopTime))
STATUS_FORWARD(ExitInitializationMode, (fmi3Instance instance), (instance))
STATUS_FORWARD(EnterEventMode, (fmi3Instance instance), (instance))
STATUS_FORWARD(Terminate, (fmi3Instance instance), (instance))
STATUS_FORWARD(Reset, (fmi3Instance instance), (instance))
STATUS_FORWARD(GetFloat32, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3Float32 values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(GetFloat64, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3Float64 values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(GetInt8, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3Int8 values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(GetUInt8, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3UInt8 values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(GetInt16, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3Int16 values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(GetUInt16, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3UInt16 values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(GetInt32, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3Int32 values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(GetUInt32, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3UInt32 values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(GetInt64, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3Int64 values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(GetUInt64, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3UInt64 values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(GetBoolean, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3Boolean values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(GetString, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3String values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(GetBinary, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, size_t valueSizes[], fmi3Binary values[], size_t nValues), (instance, valueReferences, nValueReferences, valueSizes, values, nValues))
STATUS_FORWARD(GetClock, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3Clock values[]), (instance, valueReferences, nValueReferences, values))
STATUS_FORWARD(SetFloat32, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3Float32 values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(SetFloat64, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3Float64 values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(SetInt8, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3Int8 values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(SetUInt8, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3UInt8 values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(SetInt16, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3Int16 values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(SetUInt16, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3UInt16 values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(SetInt32, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3Int32 values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(SetUInt32, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3UInt32 values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(SetInt64, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3Int64 values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(SetUInt64, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3UInt64 values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(SetBoolean, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3Boolean values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(SetString, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3String values[], size_t nValues), (instance, valueReferences, nValueReferences, values, nValues))
STATUS_FORWARD(SetBinary, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const size_t valueSizes[], const fmi3Binary values[], size_t nValues), (instance, valueReferences, nValueReferences, valueSizes, values, nValues))
STATUS_FORWARD(SetClock, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3Clock values[]), (instance, valueReferences, nValueReferences, values))
STATUS_FORWARD(GetNumberOfVariableDependencies, (fmi3Instance instance, fmi3ValueReference valueReference, size_t* nDependencies), (instance, valueReference, nDependencies))
STATUS_FORWARD(GetVariableDependencies, (fmi3Instance instance, fmi3ValueReference dependent, size_t elementIndicesOfDependent[], fmi3ValueReference independents[], size_t elementIndicesOfIndependents[], fmi3DependencyKind dependencyKinds[], size_t nDependencies), (instance, dependent, elementIndicesOfDependent, independents, elementIndicesOfIndependents, dependencyKinds, nDependencies))
STATUS_FORWARD(GetFMUState, (fmi3Instance instance, fmi3FMUState* FMUState), (instance, FMUState))
STATUS_FORWARD(SetFMUState, (fmi3Instance instance, fmi3FMUState FMUState), (instance, FMUState))
STATUS_FORWARD(FreeFMUState, (fmi3Instance instance, fmi3FMUState* FMUState), (instance, FMUState))
STATUS_FORWARD(SerializedFMUStateSize, (fmi3Instance instance, fmi3FMUState FMUState, size_t* size), (instance, FMUState, size))
STATUS_FORWARD(SerializeFMUState, (fmi3Instance instance, fmi3FMUState FMUState, fmi3Byte serializedState[], size_t size), (instance, FMUState, serializedState, size))
STATUS_FORWARD(DeserializeFMUState, (fmi3Instance instance, const fmi3Byte serializedState[], size_t size, fmi3FMUState* FMUState), (instance, serializedState, size, FMUState))
STATUS_FORWARD(GetDirectionalDerivative, (fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns, const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[], size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity), (instance, unknowns, nUnknowns, knowns, nKnowns, seed, nSeed, sensitivity, nSensitivity))
STATUS_FORWARD(GetAdjointDerivative, (fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns, const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[], size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity), (instance, unknowns, nUnknowns, knowns, nKnowns, seed, nSeed, sensitivity, nSensitivity))
STATUS_FORWARD(EnterConfigurationMode, (fmi3Instance instance), (instance))
STATUS_FORWARD(ExitConfigurationMode, (fmi3Instance instance), (instance))
STATUS_FORWARD(GetIntervalDecimal, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3Float64 intervals[], fmi3IntervalQualifier qualifiers[]), (instance, valueReferences, nValueReferences, intervals, qualifiers))
STATUS_FORWARD(GetIntervalFraction, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[], fmi3IntervalQualifier qualifiers[]), (instance, valueReferences, nValueReferences, counters, resolutions, qualifiers))
STATUS_FORWARD(GetShiftDecimal, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3Float64 shifts[]), (instance, valueReferences, nValueReferences, shifts))
STATUS_FORWARD(GetShiftFraction, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[]), (instance, valueReferences, nValueReferences, counters, resolutions))
STATUS_FORWARD(SetIntervalDecimal, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3Float64 intervals[]), (instance, valueReferences, nValueReferences, intervals))
STATUS_FORWARD(SetIntervalFraction, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]), (instance, valueReferences, nValueReferences, counters, resolutions))
STATUS_FORWARD(SetShiftDecimal, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3Float64 shifts[]), (instance, valueReferences, nValueReferences, shifts))
STATUS_FORWARD(SetShiftFraction, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]), (instance, valueReferences, nValueReferences, counters, resolutions))
STATUS_FORWARD(EvaluateDiscreteStates, (fmi3Instance instance), (instance))
STATUS_FORWARD(UpdateDiscreteStates, (fmi3Instance instance, fmi3Boolean* discreteStatesNeedUpdate, fmi3Boolean* terminateSimulation, fmi3Boolean* nominalsOfContinuousStatesChanged, fmi3Boolean* valuesOfContinuousStatesChanged, fmi3Boolean* nextEventTimeDefined, fmi3Float64* nextEventTime), (instance, discreteStatesNeedUpdate, terminateSimulation, nominalsOfContinuousStatesChanged, valuesOfContinuousStatesChanged, nextEventTimeDefined, nextEventTime))
STATUS_FORWARD(EnterContinuousTimeMode, (fmi3Instance instance), (instance))
STATUS_FORWARD(CompletedIntegratorStep, (fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint, fmi3Boolean* enterEventMode, fmi3Boolean* terminateSimulation), (instance, noSetFMUStatePriorToCurrentPoint, enterEventMode, terminateSimulation))
STATUS_FORWARD(SetTime, (fmi3Instance instance, fmi3Float64 time), (instance, time))
STATUS_FORWARD(SetContinuousStates, (fmi3Instance instance, const fmi3Float64 continuousStates[], size_t nContinuousStates), (instance, continuousStates, nContinuousStates))
STATUS_FORWARD(GetContinuousStateDerivatives, (fmi3Instance instance, fmi3Float64 derivatives[], size_t nContinuousStates), (instance, derivatives, nContinuousStates))
STATUS_FORWARD(GetEventIndicators, (fmi3Instance instance, fmi3Float64 eventIndicators[], size_t nEventIndicators), (instance, eventIndicators, nEventIndicators))
STATUS_FORWARD(GetContinuousStates, (fmi3Instance instance, fmi3Float64 continuousStates[], size_t nContinuousStates), (instance, continuousStates, nContinuousStates))
STATUS_FORWARD(GetNominalsOfContinuousStates, (fmi3Instance instance, fmi3Float64 nominals[], size_t nContinuousStates), (instance, nominals, nContinuousStates))
STATUS_FORWARD(GetNumberOfEventIndicators, (fmi3Instance instance, size_t* nEventIndicators), (instance, nEventIndicators))
STATUS_FORWARD(GetNumberOfContinuousStates, (fmi3Instance instance, size_t* nContinuousStates), (instance, nContinuousStates))
STATUS_FORWARD(EnterStepMode, (fmi3Instance instance), (instance))
STATUS_FORWARD(GetOutputDerivatives, (fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3Int32 orders[], fmi3Float64 values[], size_t nValues), (instance, valueReferences, nValueReferences, orders, values, nValues))
STATUS_FORWARD(DoStep, (fmi3Instance instance, fmi3Float64 currentCommunicationPoint, fmi3Float64 communicationStepSize, fmi3Boolean noSetFMUStatePriorToCurrentPoint, fmi3Boolean* eventHandlingNeeded, fmi3Boolean* terminateSimulation, fmi3Boolean* earlyReturn, fmi3Float64* lastSuccessfulTime), (instance, currentCommunicationPoint, communicationStepSize, noSetFMUStatePriorToCurrentPoint, eventHandlingNeeded, terminateSimulation, earlyReturn, lastSuccessfulTime))
STATUS_FORWARD(ActivateModelPartition, (fmi3Instance instance, fmi3ValueReference clockReference, fmi3Float64 activationTime), (instance, clockReference, activationTime))

/* -- FMI 2.0 ------------------------------------------------------------------------------- */
#else

static void logger2(fmi2ComponentEnvironment environment, fmi2String instanceName, fmi2Status status,
                    fmi2String category, fmi2String message, ...)
{
    char text[8192];
    va_list args;
    va_start(args, message);
    vsnprintf(text, sizeof text, message ? message : "", args);
    va_end(args);
    (void)instanceName;
    deliver((struct instance *)environment, (int)status, category ? category : "", text);
}

FMI2_Export const char *fmi2GetTypesPlatform(void)
{
    return fmi2TypesPlatform;
}

FMI2_Export const char *fmi2GetVersion(void)
{
    return fmi2Version;
}

FMI2_Export fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String guid,
                                          fmi2String resources, const fmi2CallbackFunctions *functions,
                                          fmi2Boolean visible, fmi2Boolean loggingOn)
{
    struct instance *self = new_instance(instanceName, functions ? functions->componentEnvironment : NULL,
                                         functions ? (void *)functions->logger : NULL, loggingOn);
    if (self == NULL) return NULL;
    fmi2InstantiateTYPE *f = (fmi2InstantiateTYPE *)resolve("fmi2Instantiate");
    if (f == NULL) {
        to_host(self, fmi2Fatal, "lkfmu", load_error);
        free(self);
        return NULL;
    }
    if (functions != NULL) self->callbacks = *functions;
    self->callbacks.logger = logger2;
    self->callbacks.componentEnvironment = self;
    return keep_instance(self, f(instanceName, fmuType, guid, resources, &self->callbacks, visible, fmi2True));
}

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
#endif
