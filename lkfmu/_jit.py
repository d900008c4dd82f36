"""Optional numba compilation of the numerical kernels.

The kernels are plain scalar Python written in numba's nopython subset. With numba installed
they are compiled (and cached on disk); without it they run as ordinary Python, slower but
with the same results, so an FMU still works in an environment that has only numpy/scipy.
"""

try:
    import numba
except ImportError:  # pragma: no cover - exercised only where numba is absent
    numba = None


def kernel(function):
    """Compile `function` with numba in nopython mode when numba is available.

    Compiled code is cached next to the source; where no cache location is writable (a
    read-only install, set NUMBA_CACHE_DIR to fix that) it is compiled anew in each process.
    """
    if numba is None:  # pragma: no cover
        return function
    try:
        return numba.njit(cache=True, nogil=True)(function)
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        return numba.njit(cache=False, nogil=True)(function)
