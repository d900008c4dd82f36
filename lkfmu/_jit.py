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
"""

import functools
import hashlib
import importlib.machinery
import importlib.util
import re
import sys
from pathlib import Path

from lkfmu.cache import cache_root

try:
    import numba
except ImportError:  # pragma: no cover - exercised only where numba is absent
    numba = None

PACKAGE_DIR = Path(__file__).resolve().parent
_LKFMU_IMPORT = re.compile(r"^from lkfmu\.([\w.]+) import", re.MULTILINE)
_USES_KERNEL = "from lkfmu._jit import kernel"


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
    digest = hashlib.sha256(numba.__version__.encode() if numba else b"")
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


if numba is not None:
    _register_user_cache_locator()
    _blas_check_without_scipy_linalg()
    _KernelCache = _kernel_cache_class()


def kernel(function):
    """Compile `function` with numba in nopython mode when numba is available.

    Compiled code is cached (see the module's docstring); where no cache location is writable it
    is compiled anew in each process.
    """
    if numba is None:  # pragma: no cover
        return function
    dispatcher = numba.njit(nogil=True)(function)
    dispatcher._cache = _LazyCache(function)  # what cache=True does, with the cache above
    return dispatcher
