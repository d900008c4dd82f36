"""lkfmu's per-user cache folder: numba's compiled kernels (lkfmu/_jit.py) and parsed input
files (`cached`), each keyed by what it was made from, so that a changed input never meets a
stale entry. Where there is no such folder, or it cannot be written, nothing is cached.
`prune_versions` and `prune_files` remove what no process can use any more (`lkfmu build`)."""

import contextlib
import fcntl
import hashlib
import os
import pickle
import re
import shutil
import tempfile
import time
from pathlib import Path

STALE_DAYS = 14  # a folder of other sources' versions not read or written for this long is removed
LEFTOVER_SECONDS = 3600  # a temporary file this old whose writer is gone (or not known) is removed
VERSION = re.compile(r"[0-9a-f]{16}")  # the name of a version folder: a key's first 16 hex digits
_STALE = ".stale-"  # a version folder being removed (renamed first, so that a kill leaves it marked)


def cache_root() -> Path | None:
    """The per-user cache folder of lkfmu, an absolute path: `$LKFMU_CACHE_DIR` (made absolute
    from the working folder, `~` expanded), else `$XDG_CACHE_HOME/lkfmu` where that is absolute
    (the XDG specification has relative ones ignored), else `~/.cache/lkfmu` (None where there is
    no home directory)."""
    if os.environ.get("LKFMU_CACHE_DIR"):
        return Path(os.path.abspath(os.path.expanduser(os.environ["LKFMU_CACHE_DIR"])))
    if os.path.isabs(os.environ.get("XDG_CACHE_HOME", "")):
        return Path(os.environ["XDG_CACHE_HOME"], "lkfmu")
    home = os.path.expanduser("~")
    return Path(home, ".cache", "lkfmu") if os.path.isabs(home) else None


def cached(kind: str, source: bytes, make):
    """`make()`, or the value it gave before for the same `source` bytes: a pickle in
    `<cache_root>/<kind>/`, named by the SHA-256 of `source`, written whole or not at all and
    holding that digest beside the value. An entry that cannot be read back (damaged, of another
    version) or that is not one of these (a foreign pickle) is made anew; a value that cannot be
    stored is only not cached. (The entries of 21cd654 and before, the bare value under the
    digest's first 32 digits, are another name: the trees of both kinds share a folder.)"""
    digest, root = hashlib.sha256(source).hexdigest(), cache_root()
    if root is None:
        return make()
    path = root / kind / f"{digest}.pickle"
    try:
        with open(path, "rb") as handle:
            entry = pickle.load(handle)
        if type(entry) is tuple and len(entry) == 2 and entry[0] == digest:
            return entry[1]
    except Exception:  # noqa: BLE001 - none, or unreadable (damaged, in another user's folder): a cache miss
        pass
    value = make()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        handle = tempfile.NamedTemporaryFile(dir=path.parent, suffix=".part", delete=False)
    except OSError:  # not writable: the next process makes it again
        return value
    try:
        with handle:
            with contextlib.suppress(OSError):  # a file system without locks: written all the same
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)  # held while writing: see prune_files
            pickle.dump((digest, value), handle, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(handle.name, path)
    except Exception:  # noqa: BLE001 - a full disk, a value pickle cannot take: not cached
        Path(handle.name).unlink(missing_ok=True)
    return value


def last_used(folder: Path) -> float:
    """When `folder` or a file in it was last read or written (access times as the file system
    keeps them: on a `relatime` mount, at least daily)."""
    times = [folder.stat().st_mtime]
    with os.scandir(folder) as entries:
        for entry in entries:
            info = entry.stat(follow_symlinks=False)
            times += [info.st_atime, info.st_mtime]
    return max(times)


def prune_versions(kind: str, keep: str) -> list[Path]:
    """Remove the version folders `<cache_root>/<kind>/<16 hex digits>` other than `keep` not
    used for STALE_DAYS (other sources of lkfmu: an old checkout, another numba), and those an
    earlier prune was cut short in; each is renamed aside before it is removed, so that a
    process that finds it gone makes its own anew and a kill leaves it marked. Returns them."""
    root = cache_root()
    folder = root / kind if root else None
    if folder is None or not folder.is_dir():
        return []
    removed, old = [], time.time() - STALE_DAYS * 86400
    for path in sorted(folder.iterdir()):
        try:
            if path.name.startswith(_STALE):
                shutil.rmtree(path)
            elif VERSION.fullmatch(path.name) and path.name != keep and path.is_dir() and last_used(path) < old:
                aside = path.with_name(f"{_STALE}{path.name}-{os.getpid()}")
                path.rename(aside)
                shutil.rmtree(aside)
            else:
                continue
            removed.append(path)
        except OSError:  # removed meanwhile, not ours to remove (permissions), a read-only cache
            pass
    return removed


def prune_files() -> list[Path]:
    """Remove from `<cache_root>/*/` what no process uses: `cached`'s entries not read for
    STALE_DAYS (inputs that changed), its `.part` files older than a minute whose writer's lock
    is free (a killed write), and numba's `*.tmp.*` files older than LEFTOVER_SECONDS, one level
    deeper. Returns them."""
    root = cache_root()
    if root is None or not root.is_dir():
        return []
    removed, now = [], time.time()
    for path in [*root.glob("*/*.pickle"), *root.glob("*/*.part"), *root.glob("*/*/*.tmp.*")]:
        try:
            info = path.stat()
            if path.suffix == ".part":
                if now - info.st_mtime < 60:
                    continue
                with open(path, "rb") as handle:
                    fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)  # BlockingIOError: its writer is alive
                    path.unlink()
            elif now - max(info.st_atime, info.st_mtime) > (STALE_DAYS * 86400 if path.suffix == ".pickle"
                                                            else LEFTOVER_SECONDS):
                path.unlink()
            else:
                continue
            removed.append(path)
        except OSError:  # gone meanwhile, not ours (permissions), a read-only cache
            pass
    return removed
