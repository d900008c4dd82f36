"""Optional numba compilation of the numerical kernels, cached per user.

The kernels are plain scalar Python written in numba's nopython subset. With numba installed
they are compiled; without it they run as ordinary Python, slower but with the same results, so
an FMU still works in an environment that has only numpy/scipy.

Compiled kernels are cached in a per-user folder, `$LKFMU_CACHE_DIR`, else
`$XDG_CACHE_HOME/lkfmu`, else `~/.cache/lkfmu`, under `numba/<key>`, where the key hashes the
kernel modules and the lkfmu modules they import. numba's own locators key the cache by the
source's folder, which for an FMU is the host's new temporary unzip folder on every run, so
every host run compiled from scratch (seconds in the first doStep); keyed by content, the
kernels compiled once on a machine serve every later run, of the library and of any FMU built
from the same sources. Where that folder cannot be written, numba's locators apply.

Compiled ahead of time (lkfmu/_aot.py), the kernels a run calls from Python, with the argument
types it calls them with, are one extension module in the same folder (`aot/<aot_key>`, keyed by
the kernels' sources, numba's version and the CPU): where it loads, every kernel is a `_Kernel`
that calls the module's function for the argument types it was compiled for and numba, imported
then, for any others, so that a run that stays within the module never imports numba. Without
the module (or with `LKFMU_AOT=0`) the kernels are numba's dispatchers, as they were.
"""

import functools
import hashlib
import importlib.machinery
import importlib.util
import operator
import os
import pickle
import platform
import re
import struct
import sys
from pathlib import Path

import numpy

from lkfmu.cache import cache_root

HAS_NUMBA = importlib.util.find_spec("numba") is not None
PACKAGE_DIR = Path(__file__).resolve().parent
_LKFMU_IMPORT = re.compile(r"^from lkfmu\.([\w.]+) import", re.MULTILINE)
_USES_KERNEL = "from lkfmu._jit import kernel"
AOT_MODULE, AOT_INDEX = "lkfmu_kernels", "kernels.pickle"  # the extension module, {kernel: [(key, export)]}
COLLECT = "LKFMU_AOT_COLLECT"  # lkfmu/_aot.py's: the file where a run notes the kernels it calls from Python
# the scenarios whose runs `lkfmu build` notes the kernels of (harness/cli/build.py): Algorithm
# 1's and the NMPC's. In the module's key, so that a module noted from other runs is built anew.
AOT_SCENARIOS = ("table4", "table4_mpc")
_COLLECTING = bool(os.environ.get(COLLECT))


def numba_version() -> str:
    """numba's version, read from its `_version.py` without importing it ('' without numba)."""
    if not HAS_NUMBA:
        return ""
    folder = Path(list(importlib.util.find_spec("numba").submodule_search_locations)[0])
    found = re.search(r'"version": "([^"]+)"', (folder / "_version.py").read_text()) \
        if (folder / "_version.py").is_file() else None
    if found:
        return found.group(1)
    try:
        import numba
    except ImportError:  # found but not importable (broken, hidden): the kernels stay plain Python (`kernel`)
        return ""
    return numba.__version__  # a numba without versioneer's file


@functools.cache
def kernel_sources_key() -> str:
    """Hash of the modules that define kernels, of the lkfmu modules they import, and of this one."""
    texts = {}
    for path in PACKAGE_DIR.rglob("*.py"):
        name = ".".join(path.relative_to(PACKAGE_DIR).with_suffix("").parts)
        texts[name.removesuffix(".__init__") or "__init__"] = path.read_bytes()
    kernels = {name for name, text in texts.items() if _USES_KERNEL.encode() in text}
    modules = kernels | {"_jit"}
    for name in kernels:
        modules |= set(_LKFMU_IMPORT.findall(texts[name].decode())) & set(texts)
    digest = hashlib.sha256(numba_version().encode())
    for name in sorted(modules):
        digest.update(name.encode() + b"\0" + texts[name] + b"\0")
    return digest.hexdigest()[:16]


def _register_user_cache_locator() -> None:
    """Put a locator for lkfmu's kernels first in numba's list (a numba internal: where it has
    moved, numba's own locators serve)."""
    from numba.core import caching

    impl = getattr(caching, "CacheImpl", None) or getattr(caching, "_CacheImpl", None)  # numba >= 0.61 / older
    if impl is None or not hasattr(caching, "_SourceFileBackedLocatorMixin"):  # pragma: no cover
        return

    class UserCacheLocator(caching._SourceFileBackedLocatorMixin, caching._CacheLocator):
        """lkfmu's kernels in the per-user cache, keyed by their sources, not by their folder."""

        package_dir = PACKAGE_DIR  # each copy of lkfmu in a process (FMUs carry their own) has one

        def __init__(self, py_func, py_file):
            self._py_file = py_file
            self._lineno = py_func.__code__.co_firstlineno
            self._cache_path = str(cache_root() / "numba" / kernel_sources_key())

        def get_cache_path(self):
            return self._cache_path

        @classmethod
        def from_function(cls, py_func, py_file):
            if cache_root() is None or not Path(py_file).resolve().is_relative_to(cls.package_dir):
                return None
            return super().from_function(py_func, py_file)  # None where the folder is not writable

    if not any(getattr(c, "package_dir", None) == PACKAGE_DIR for c in impl._locator_classes):
        impl._locator_classes.insert(0, UserCacheLocator)


def _blas_check_without_scipy_linalg() -> None:
    """numba's first kernel load (compiled or cached) imports numba.np.arraymath, whose BLAS
    check imports scipy.linalg.cython_blas and with it all of scipy.linalg (0.8 s of a run's
    start). The check needs only that extension module: it is loaded alone, where scipy.linalg
    is not imported yet (importing scipy.linalg later is unchanged; kernels that call BLAS,
    np.dot, take its functions from this module as before)."""
    if "scipy.linalg" in sys.modules or "scipy.linalg.cython_blas" in sys.modules:
        return
    spec = importlib.util.find_spec("scipy")
    if spec is None or not spec.submodule_search_locations:
        return  # no scipy: numba finds no BLAS, as before
    folder = Path(list(spec.submodule_search_locations)[0], "linalg")
    path = next((folder / f"cython_blas{suffix}" for suffix in importlib.machinery.EXTENSION_SUFFIXES
                 if (folder / f"cython_blas{suffix}").is_file()), None)
    if path is None:
        return
    import scipy  # noqa: F401  (numba imports it anyway)

    blas = importlib.util.spec_from_file_location("scipy.linalg.cython_blas", path)
    module = importlib.util.module_from_spec(blas)
    blas.loader.exec_module(module)
    sys.modules[blas.name] = module


def _kernel_cache_class():
    """numba's FunctionCache, loading a cached kernel without numba's registry refresh (a numba
    internal: where it has moved, numba's own cache serves).

    numba refreshes its target context before every cache load (`Cache.load_overload`), which
    the first time imports the typing and lowering registries of all of numba's builtins, numpy
    and typed containers (0.19 s of CPU, a third of numba's part of a run's start). Code loaded
    from the cache is not typed or lowered again: it needs the runtime (NRT) initialised, whose
    symbols the object code links to, and the hash secret's symbols (numba.cpython.hashing), the
    only other ones numba registers at an import; both are done here. A kernel compiled later
    (a signature not cached) refreshes the context in numba's compiler as ever."""
    from numba.core import caching

    if not hasattr(caching.Cache, "_guard_against_spurious_io_errors"):  # pragma: no cover
        return caching.FunctionCache

    class KernelCache(caching.FunctionCache):
        def load_overload(self, sig, target_context):
            from numba.core.runtime import rtsys
            from numba.cpython import hashing  # noqa: F401  (registers the hash secret's symbols)

            rtsys.initialize(target_context)
            with self._guard_against_spurious_io_errors():
                return self._load_overload(sig, target_context)

    return KernelCache


class _LazyCache:
    """A kernel's cache, made at its first load or compile rather than at its definition: finding
    the cache folder (numba checks it is writable with a temporary file) costs about half a
    millisecond a kernel, at import, for some 80 kernels of which a run loads a dozen."""

    def __init__(self, function):
        self._function = function
        self._cache = None

    def __getattr__(self, name):  # numba's dispatcher uses load_overload, save_overload, flush, cache_path
        if self._cache is None:
            try:
                self._cache = _KernelCache(self._function)
            except RuntimeError:  # numba: "cannot cache function ...: no locator available"
                from numba.core.caching import NullCache

                self._cache = NullCache()
        return getattr(self._cache, name)


_KernelCache = None  # the kernels' cache class, set with numba (`_numba`)


@functools.cache
def _numba():
    """numba, imported and set up for lkfmu's cache (once, at the first kernel that needs it)."""
    import numba

    global _KernelCache
    _register_user_cache_locator()
    _blas_check_without_scipy_linalg()
    _KernelCache = _kernel_cache_class()
    return numba


def _dispatcher(function):
    """numba's dispatcher of `function`, nopython, its code cached (see the module's docstring)."""
    dispatcher = _numba().njit(nogil=True)(function)
    dispatcher._cache = _LazyCache(function)  # what cache=True does, with the cache above
    return dispatcher


def _cpu() -> bytes:
    """What the compiled code depends on of the machine: the CPU it is compiled for, named by
    `NUMBA_CPU_NAME` (pycc then takes that model's features, whatever this machine's: a module
    built for "generic" on one host serves another, as a virtual machine's guest), else this
    machine's CPU model and features as the kernel reads them (/proc/cpuinfo: a guest's emulated
    CPU has other flags); Python's ABI and numpy's version."""
    name = os.environ.get("NUMBA_CPU_NAME", "")
    if name and name != "host":
        lines = [name.encode()]
    else:
        try:
            with open("/proc/cpuinfo", "rb") as handle:
                lines = [line for line in handle.read().split(b"\n\n")[0].splitlines()
                         if line.startswith((b"model name", b"flags", b"Features", b"CPU part"))]
        except OSError:  # pragma: no cover - not Linux
            lines = [platform.processor().encode()]
    return b"\n".join([*lines, platform.machine().encode(), sys.implementation.cache_tag.encode(),
                       numpy.__version__.encode()])


def aot_folder() -> Path | None:
    """The folder of the kernels compiled ahead of time for these sources, this numba, the runs
    `lkfmu build` notes and this machine (None where there is no cache folder)."""
    root = cache_root()
    if root is None:
        return None
    key = kernel_sources_key().encode() + b"\0" + " ".join(AOT_SCENARIOS).encode() + b"\0" + _cpu()
    return root / "aot" / hashlib.sha256(key).hexdigest()[:16]


def _refused(folder: Path, error: Exception) -> None:
    print(f"lkfmu: ignoring the kernels compiled ahead of time in {folder} ({type(error).__name__}: {error}); "
          "numba compiles them (the next `lkfmu build` compiles the module again)", file=sys.stderr)
    import shutil

    shutil.rmtree(folder, ignore_errors=True)


def _check_whole(path: Path) -> None:
    """ImportError where the module's file is shorter than its ELF header says (a copy cut short
    by a full disk or a kill): loaded, it ends the process with SIGBUS at the first page missing."""
    with open(path, "rb") as handle:
        header, size = handle.read(64), os.fstat(handle.fileno()).st_size
    if len(header) == 64 and header[:5] == b"\x7fELF\x02":  # 64-bit ELF: its section headers end the file
        order = "<" if header[5] == 1 else ">"
        (table,), (entry, count) = struct.unpack_from(order + "Q", header, 0x28), struct.unpack_from(order + "HH",
                                                                                                   header, 0x3A)
        end = table + entry * count
        if size < end:
            raise ImportError(f"{path.name} is cut short: {size} bytes of {end}")


@functools.cache
def _compiled_ahead() -> dict | None:
    """{kernel's module.qualname: {argument types' key: compiled function}} from the module
    compiled ahead of time; {} while lkfmu/_aot.py notes a run's kernels; None without a
    module (then the kernels are numba's dispatchers)."""
    if not HAS_NUMBA or os.environ.get("LKFMU_AOT") == "0":
        return None
    if os.environ.get(COLLECT):
        return {}
    folder = aot_folder()
    if folder is None:
        return None
    try:
        index = (folder / AOT_INDEX).read_bytes()
    except OSError:  # none built, or in a folder this user cannot read (another's, in a shared cache)
        return None
    try:
        index = pickle.loads(index)
        path = folder / (AOT_MODULE + importlib.machinery.EXTENSION_SUFFIXES[0])
        _check_whole(path)
        loader = importlib.machinery.ExtensionFileLoader(AOT_MODULE, str(path))
        module = importlib.util.module_from_spec(importlib.util.spec_from_file_location(AOT_MODULE, path,
                                                                                       loader=loader))
        loader.exec_module(module)
        return {name: {key: getattr(module, export) for key, export in entries} for name, entries in index.items()}
    except Exception as error:  # noqa: BLE001 - any module that does not load is set aside
        _refused(folder, error)
        return None


_SCALARS = {bool: "b1", complex: "c16", str: "str", type(None): "none",
            **{kind: numpy.dtype(kind).str[1:] for kind in (numpy.float64, numpy.float32, numpy.int64, numpy.int32,
                                                             numpy.uint64, numpy.uint32, numpy.uint8, numpy.bool_,
                                                             numpy.complex128)}}  # as numba types them
_TUPLE_KEYS: dict[int, tuple] = {}  # id -> (tuple, key, its arrays' `_ARRAY_KEY`s then): a kernel is mostly
# passed the same parameter tuples; their arrays are checked at each call (a dtype or shape set in place)
_ARRAY_KEY = operator.attrgetter("dtype", "ndim", "flags.num")  # in C: what numba types an array by, and more


def _keys(of, positions: list[int]):
    """A function of the arguments: the tuple of `of` of the arguments at `positions` (None
    for no positions)."""
    if len(positions) > 1:
        pick = operator.itemgetter(*positions)
        return lambda args: tuple(map(of, pick(args)))
    if positions:
        (i,) = positions
        return lambda args: (of(args[i]),)
    return None


def _no_keys(args) -> None:
    """`_keys` of no positions, as a function."""
    return None


def _int64(value: int) -> bool:
    return -2**63 <= value < 2**63


def _type_key(value):
    """A key of the numba type `value` has as an argument (equal keys, equal types), None for
    types this does not know (the call goes to numba)."""
    kind = type(value)
    if kind is float:
        return "f8"
    if kind is numpy.ndarray:
        flags = value.flags
        return (value.dtype, value.ndim, "C" if flags.c_contiguous else "F" if flags.f_contiguous else "A",
                flags.writeable, flags.aligned)
    if kind is int:
        return "i8" if _int64(value) else None
    if isinstance(value, tuple):
        known = _TUPLE_KEYS.get(id(value))
        if known is not None and known[0] is value and known[2](value) == known[3]:
            return known[1]
        items = tuple(map(_type_key, value))
        key = None if None in items else (f"{kind.__module__}:{kind.__qualname__}", items)
        if not any(isinstance(item, tuple) for item in value):  # a nested tuple's arrays are not checked here
            if len(_TUPLE_KEYS) > 256:
                _TUPLE_KEYS.clear()
            arrays = _keys(_ARRAY_KEY, [i for i, item in enumerate(value) if type(item) is numpy.ndarray]) or _no_keys
            _TUPLE_KEYS[id(value)] = (value, key, arrays, arrays(value))
        return key
    return _SCALARS.get(kind)


def _note(kernel: "_Kernel", key: tuple, args: tuple) -> None:
    """Add a kernel called from Python and its signature to the file lkfmu/_aot.py reads."""
    path = Path(os.environ[COLLECT])
    noted = pickle.loads(path.read_bytes()) if path.is_file() else {}
    signature = tuple(kernel.dispatcher.typeof_pyval(a) for a in args)
    noted[kernel.__module__, kernel.__qualname__, key] = signature
    path.write_bytes(pickle.dumps(noted))


class _Plan:
    """How a kernel's calls with one tuple of argument classes find their target: by the
    arrays' `_ARRAY_KEY`s (`arrays`) and the tuples' `_type_key`s (`tuples`; None where some
    type is unknown), the classes fixing the other arguments' types, ints within int64 (`ints`)."""

    __slots__ = ("arrays", "tuples", "ints", "targets")

    def __init__(self, classes: tuple):
        def positions(test):
            return [i for i, kind in enumerate(classes) if test(kind)]

        self.arrays = _keys(_ARRAY_KEY, positions(lambda kind: kind is numpy.ndarray))
        self.tuples = _keys(_type_key, positions(lambda kind: issubclass(kind, tuple)))
        self.ints = _keys(_int64, positions(lambda kind: kind is int))
        self.targets = {}  # (array keys, tuple keys) -> target


class _Kernel:
    """A kernel where a module compiled ahead of time loaded: the module's function for the
    argument types it was compiled for, numba's dispatcher (made at its first need) for others;
    other kernels that numba compiles call it as its dispatcher.

    A call's target is found by its arguments' classes, then its arrays' dtype, ndim and flags
    (`_Plan`), a few dictionary look-ups; the first call of each finds it by the numba type key
    of every argument (`_type_key`)."""

    def __init__(self, function, compiled: dict):
        functools.update_wrapper(self, function)
        self.py_func = function
        self._compiled = compiled
        self._targets, self._plans = {}, {}
        self._numba_dispatcher = None

    @property
    def dispatcher(self):
        if self._numba_dispatcher is None:
            self._numba_dispatcher = _dispatcher(self.py_func)
        return self._numba_dispatcher

    @property
    def _numba_type_(self):  # numba's typeof of a global: another kernel calling this one
        return _numba().core.types.Dispatcher(self.dispatcher)

    def __call__(self, *args, **kwargs):
        if kwargs or not (self._compiled or _COLLECTING):  # none compiled ahead: numba's, which checks the types
            return self.dispatcher(*args, **kwargs)
        plan = self._plans.get(tuple(map(type, args)))
        if plan is not None and (plan.ints is None or False not in plan.ints(args)):
            target = plan.targets.get((plan.arrays and plan.arrays(args), plan.tuples and plan.tuples(args)))
            if target is not None:  # types seen before: found here, without another call's frame
                return target(*args)
        return self._target(self._plans, args, args)(*args)

    def _target(self, plans: dict, args: tuple, whole: tuple):
        """The target of a call whose arguments are `whole`, found by the plan (in `plans`) of
        `args`, the part of them whose types a call site does not fix (`bind`)."""
        classes = tuple(map(type, args))
        plan = plans.get(classes)
        if plan is None:
            plan = plans[classes] = _Plan(classes)
        if plan.ints is not None and False in plan.ints(args):
            return self._resolve(whole)
        key = (plan.arrays and plan.arrays(args), plan.tuples and plan.tuples(args))
        target = plan.targets.get(key)
        if target is None:
            target = self._resolve(whole)
            if not (key[1] and None in key[1]):
                plan.targets[key] = target
        return target

    def _resolve(self, args: tuple):
        """The target of arguments by their numba type key: the module's function or numba's."""
        key = tuple(map(_type_key, args))
        target = self._targets.get(key)
        if target is None:
            target = self._compiled.get(key) if None not in key else None
            if target is None:
                target = self.dispatcher
                if None not in key and _COLLECTING:
                    _note(self, key, args)
            self._targets[key] = target
        return target

    def __getattr__(self, name):  # numba's dispatcher's attributes: signatures, stats, compile, ...
        if name.startswith("__") or name in ("_numba_dispatcher", "py_func", "_compiled", "_targets", "_plans"):
            raise AttributeError(name)
        return getattr(self.dispatcher, name)

    def __reduce__(self):
        return self.__qualname__  # pickled by reference, like a function


class _Free:
    """The place of an argument a bound kernel takes at each call (`bind`)."""

    def __repr__(self):
        return "FREE"


FREE = _Free()


class _Bound:
    """A kernel with some arguments fixed (`bind`): a call finds its target by the other
    arguments' types (`_Kernel._target`), those of the fixed ones being known from the first."""

    __slots__ = ("kernel", "template", "free", "first", "plans")

    def __init__(self, kernel, arguments: tuple):
        self.kernel, self.template, self.plans = kernel, list(arguments), {}
        self.free = [i for i, argument in enumerate(arguments) if argument is FREE]
        tail = self.free == list(range(len(arguments) - len(self.free), len(arguments)))
        self.first = arguments[:len(arguments) - len(self.free)] if tail else None  # all the fixed ones first

    def __call__(self, *free):
        if self.first is not None:
            whole = self.first + free
        else:
            whole = self.template.copy()
            for i, value in zip(self.free, free):
                whole[i] = value
        kernel = self.kernel
        if not isinstance(kernel, _Kernel) or not (kernel._compiled or _COLLECTING):
            return (kernel if not isinstance(kernel, _Kernel) else kernel.dispatcher)(*whole)
        return kernel._target(self.plans, free, whole)(*whole)


def bind(function, *arguments):
    """`function` (a kernel) with its arguments fixed but those given as `FREE`, which a call
    passes in their order (as `functools.partial`, also where they are not the last), for a
    call site that passes the same objects there at every call (a road's arrays, a vehicle's
    parameters): kernels compiled ahead of time check only the free arguments' types at each
    call. The fixed arguments must keep their types for the life of the binding: an array its
    dtype, shape and flags (change its values only)."""
    return _Bound(function, arguments)


def entry_point(function, args):
    """What runs the kernel `function` on arguments of the types of `args` with the least
    dispatch, for a call site that passes arguments of those types ever after: the function of
    the module compiled ahead of time for them; else numba's compiled entry point, once a call
    with them has compiled or loaded it (numba's dispatch types every argument anew at each call:
    about 25 us of the MPC's feedback phase after an idle period); else `function` itself
    (without numba, or for types not compiled yet)."""
    if isinstance(function, _Kernel):
        target = function._resolve(args)
        if target is not function._numba_dispatcher:  # the module's
            return target
    overloads = getattr(function, "overloads", None)
    if overloads is None:
        return function
    found = overloads.get(tuple(function.typeof_pyval(value) for value in args))
    return function if found is None else found.entry_point


def kernel(function):
    """Compile `function` with numba in nopython mode when numba is available.

    Compiled code is cached (see the module's docstring); where no cache location is writable it
    is compiled anew in each process. Where the kernels were compiled ahead of time, a `_Kernel`.
    """
    if not HAS_NUMBA:  # pragma: no cover
        return function
    compiled = _compiled_ahead()
    if compiled is None:
        try:
            return _dispatcher(function)
        except ImportError:  # numba found but not importable (broken, hidden): plain Python, as without it
            return function
    return _Kernel(function, compiled.get(f"{function.__module__}.{function.__qualname__}", {}))
