"""lkfmu's per-user cache folder: numba's compiled kernels (lkfmu/_jit.py) and parsed input
files (`cached`), each keyed by what it was made from, so that a changed input never meets a
stale entry. Where there is no such folder, or it cannot be written, nothing is cached."""

import hashlib
import os
import pickle
import tempfile
from pathlib import Path


def cache_root() -> Path | None:
    """The per-user cache folder of lkfmu (None where there is no home directory)."""
    for variable, suffix in (("LKFMU_CACHE_DIR", ()), ("XDG_CACHE_HOME", ("lkfmu",))):
        if os.environ.get(variable):
            return Path(os.environ[variable], *suffix)
    home = os.path.expanduser("~")
    return Path(home, ".cache", "lkfmu") if home != "~" else None


def cached(kind: str, source: bytes, make):
    """`make()`, or the value it gave before for the same `source` bytes: a pickle in
    `<cache_root>/<kind>/`, named by the SHA-256 of `source`, written whole or not at all and
    holding that digest beside the value. An entry that cannot be read back (damaged, of another
    version) or that is not one of these (a foreign pickle) is made anew; a value that cannot be
    stored is only not cached. (The entries of 21cd654 and before, the bare value under the
    digest's first 32 digits, are another name: the trees of both kinds share a folder.)"""
    digest = hashlib.sha256(source).hexdigest()
    root = cache_root()
    path = root / kind / f"{digest}.pickle" if root else None
    if path is not None and path.is_file():
        try:
            with open(path, "rb") as handle:
                entry = pickle.load(handle)
            if type(entry) is tuple and len(entry) == 2 and entry[0] == digest:
                return entry[1]
        except Exception:  # noqa: BLE001 - any unreadable entry is only a cache miss
            pass
    value = make()
    if path is None:
        return value
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        handle = tempfile.NamedTemporaryFile(dir=path.parent, suffix=".part", delete=False)
    except OSError:  # not writable: the next process makes it again
        return value
    try:
        with handle:
            pickle.dump((digest, value), handle, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(handle.name, path)
    except Exception:  # noqa: BLE001 - a full disk, a value pickle cannot take: not cached
        Path(handle.name).unlink(missing_ok=True)
    return value
