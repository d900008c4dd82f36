"""The kernels a run calls from Python compiled ahead of time into one extension module
(numba.pycc), which lkfmu/_jit.py loads without importing numba.

`build(commands)` runs each command (a short run) with `LKFMU_AOT_COLLECT` set, so that every
kernel called from Python notes its argument types' key and numba signature, then compiles
those in a new process into `aot_folder()`: the module and its index ({kernel: [(key, export
name)]}), moved into place whole. Kernels or signatures that pycc cannot compile are left out
(numba serves them at run time); where nothing compiles, or there is no writable cache folder,
there is no module and the kernels are numba's, as without this. `prune()` removes what other
sources' versions and killed builds left in the cache (`lkfmu build` calls both).

    python -m lkfmu._aot compile FOLDER   # FOLDER/signatures.pickle -> FOLDER/<module>, FOLDER/<index>
"""

import fcntl
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from lkfmu._jit import AOT_INDEX, AOT_MODULE, COLLECT, HAS_NUMBA, aot_folder, kernel_sources_key
from lkfmu.cache import LEFTOVER_SECONDS, STALE_DAYS, VERSION, prune_files, prune_versions

SIGNATURES = "signatures.pickle"


def build(commands: list[list[str]]) -> str | None:
    """Compile the kernels `commands` call from Python into `aot_folder()` unless it is there,
    `LKFMU_AOT=0` or there is no numba; a line saying what was done (None for nothing)."""
    folder = aot_folder()
    if folder is None or folder.exists() or not HAS_NUMBA or os.environ.get("LKFMU_AOT") == "0" \
            or COLLECT in os.environ:
        return None
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        lock = open(_lock_path(folder.parent, folder.name), "w")
    except OSError as error:
        return f"lkfmu: kernels not compiled ahead of time: {error}"
    with lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # processes building at once: one builds, the others find it
        return None if folder.exists() else _build(commands, folder)


def _build(commands: list[list[str]], folder: Path) -> str:
    started = time.perf_counter()
    work = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f"{_BUILD}{folder.name}-"))  # its lock held
    try:
        env = {**os.environ, COLLECT: str(work / SIGNATURES)}
        for command in commands:
            done = subprocess.run(command, env=env, cwd=work, capture_output=True, text=True)
            if done.returncode:
                return f"lkfmu: kernels not compiled ahead of time: {' '.join(command[1:])} failed: " \
                       f"{_last_line(done.stderr)}"
        env.pop(COLLECT)
        done = subprocess.run([sys.executable, "-m", "lkfmu._aot", "compile", str(work)], env={**env, "LKFMU_AOT": "0"},
                              cwd=work, capture_output=True, text=True)
        if done.returncode or not (work / AOT_INDEX).is_file():
            said = [line for line in done.stderr.splitlines() if " error: " in line or "failed: " in line]
            return f"lkfmu: kernels not compiled ahead of time: {_last_line(done.stderr)}" \
                   + (f": {said[0].strip()}" if said else "")  # the compiler's or linker's own first error
        for leftover in work.iterdir():  # the module and its index only
            if leftover.name != AOT_INDEX and not leftover.name.startswith(AOT_MODULE + "."):
                shutil.rmtree(leftover) if leftover.is_dir() else leftover.unlink()
        mask = os.umask(0o022)
        os.umask(mask)
        work.chmod(0o777 & ~mask)  # as a folder made with mkdir: mkdtemp's 0700 kept the cache's other users out
        try:
            work.rename(folder)
        except OSError:  # another process put its module there first
            pass
        return f"lkfmu: {done.stdout.strip()} in {time.perf_counter() - started:.0f} s, into {folder}"
    finally:
        shutil.rmtree(work, ignore_errors=True)


_BUILD = ".build-"  # a build's work folder: `.build-<version>-<random>`


def _lock_path(folder: Path, version: str) -> Path:
    return folder / f"{version}.lock"


def prune() -> str | None:
    """Remove from the cache the kernels of other sources' versions not used for STALE_DAYS
    (the modules compiled ahead of time and numba's folders: lkfmu/cache.py `prune_versions`),
    the work folders of builds that died (their version's lock free), the locks of versions
    gone, and the files of writes that died (`prune_files`); a line saying what was removed."""
    folder = aot_folder()
    if folder is None:
        return None
    aot, now = folder.parent, time.time()
    removed = [*prune_versions("aot", folder.name), *prune_versions("numba", kernel_sources_key()), *prune_files()]
    for path in aot.glob(f"{_BUILD}*"):
        version = path.name.removeprefix(_BUILD).split("-")[0]
        if VERSION.fullmatch(version):
            done = _unless_building(aot, version, lambda: shutil.rmtree(path))
        else:  # a build of 9e5d540 or before, named without its version: by its age
            done = now - _modified(path) > LEFTOVER_SECONDS
            if done:
                shutil.rmtree(path, ignore_errors=True)
        if done:
            removed.append(path)
    for path in aot.glob("*.lock"):
        if not (aot / path.stem).exists() and now - _modified(path) > STALE_DAYS * 86400 \
                and _unless_building(aot, path.stem, path.unlink):
            removed.append(path)
    if not removed:
        return None
    count = f"{len(removed)} stale {'entry' if len(removed) == 1 else 'entries'}"
    return f"lkfmu: removed {count} from the cache in {aot.parent} (kernels of other sources not used for " \
           f"{STALE_DAYS} days, leftovers of killed builds and writes)"


def _modified(path: Path) -> float:
    try:
        return path.lstat().st_mtime
    except OSError:  # removed meanwhile (another prune)
        return time.time()


def _unless_building(aot: Path, version: str, remove) -> bool:
    """`remove()` done holding `version`'s build lock, unless a build holds it; whether done."""
    try:
        with open(_lock_path(aot, version), "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)  # BlockingIOError: its build is running
            remove()
        return True
    except OSError:
        return False


def _last_line(text: str) -> str:
    return (text.strip().splitlines() or ["(no message)"])[-1]


def compile_noted(work: Path) -> str:
    """Compile the signatures in `work`/SIGNATURES into `work` (see the module's doc)."""
    import importlib
    import warnings

    from numba.core.errors import NumbaPendingDeprecationWarning

    noted = pickle.loads((work / SIGNATURES).read_bytes())
    entries, index = [], {}
    for number, ((module, qualname, key), signature) in enumerate(sorted(noted.items(), key=repr)):
        function = getattr(importlib.import_module(module), qualname).py_func
        entries.append((f"{module}.{qualname}", key, f"k{number}", function, signature))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumbaPendingDeprecationWarning)
        from numba.pycc import CC
        from setuptools.errors import CCompilerError  # pycc's compiler is setuptools' (distutils')

    def compiled(chosen) -> bool:
        cc = CC(AOT_MODULE)
        cc.output_dir, cc.target_cpu = str(work), os.environ.get("NUMBA_CPU_NAME") or "host"
        for _, _, export, function, signature in chosen:
            cc.export(export, signature)(function)
        try:
            cc.compile()
            return True
        except Exception as error:  # noqa: BLE001 - numba's typing or lowering: those kernels left to numba
            if isinstance(error, CCompilerError):  # the same for every kernel (a full disk): no retries
                raise SystemExit(f"the C compiler failed ({error})") from None
            return False

    if not compiled(entries):  # some kernel pycc cannot compile: those that compile alone
        entries = [entry for entry in entries if compiled([entry])]
        if not entries or not compiled(entries):
            raise SystemExit("pycc compiled none of the kernels")
    for name, key, export, _, _ in entries:
        index.setdefault(name, []).append((key, export))
    (work / AOT_INDEX).write_bytes(pickle.dumps(index))
    return f"compiled {len(entries)} of {len(noted)} kernel signatures ahead of time"


if __name__ == "__main__":
    assert sys.argv[1] == "compile", __doc__
    print(compile_noted(Path(sys.argv[2])))
