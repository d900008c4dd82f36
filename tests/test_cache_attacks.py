"""The per-user cache attacked as users meet it (lkfmu/cache.py, lkfmu/_aot.py, `lkfmu build`):
a cache folder given as a relative path, the leftovers of other sources' versions and of killed
builds and writes removed (and nothing that a live process uses), kernels compiled ahead of time
never called with arguments of other types than theirs, FMUs extracted whole or not at all."""

import fcntl
import json
import os
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest
from aot_kernels import SIGNATURES, environment
from conftest import require_tool

from lkfmu.cache import STALE_DAYS, cache_root, cached

ROOT = Path(__file__).resolve().parents[1]


def test_the_cache_folder_is_absolute_whatever_the_variables_say(tmp_path, monkeypatch):
    """A relative LKFMU_CACHE_DIR is taken from the working folder once (`lkfmu build` runs
    its collection and compilation in another folder: with the relative path they looked for
    their files there and compiled nothing), `~` is expanded, and a relative XDG_CACHE_HOME is
    ignored, as the XDG specification says."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("LKFMU_CACHE_DIR", "relative/cache")
    assert cache_root() == tmp_path / "relative" / "cache"
    monkeypatch.setenv("LKFMU_CACHE_DIR", "~/mine")
    assert cache_root() == tmp_path / "home" / "mine"
    monkeypatch.delenv("LKFMU_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", "relative")
    assert cache_root() == tmp_path / "home" / ".cache" / "lkfmu"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_root() == tmp_path / "xdg" / "lkfmu"


def _aged(path: Path, days: float) -> Path:
    """`path` and what it holds last read and written `days` ago."""
    when = time.time() - days * 86400
    for item in [*path.rglob("*"), path] if path.is_dir() else [path]:
        os.utime(item, (when, when), follow_symlinks=False)
    return path


def _file(path: Path, days: float = 0.0, text: str = "x") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return _aged(path, days)


def test_kernels_compiled_for_a_named_cpu_are_found_on_a_machine_with_another(tmp_path, monkeypatch):
    """With NUMBA_CPU_NAME naming the CPU (as the vcan guest's kernels are compiled on the host:
    tests/kernel_cache.py), the module compiled ahead of time is that CPU's whatever the
    machine's (pycc takes the model's features), so a machine whose /proc/cpuinfo says other
    flags (qemu's emulated CPU) looks for it in the same folder; compiled for the host's CPU,
    each machine has its own."""
    import builtins

    from lkfmu._jit import aot_folder

    real_open = builtins.open

    def on_a_machine_with(flags: str):
        def opened(path, *args, **kwargs):
            if path == "/proc/cpuinfo":
                path = tmp_path / flags.replace(" ", "_")
                path.write_text(f"processor\t: 0\nmodel name\t: Some CPU\nflags\t\t: {flags}\n\nprocessor\t: 1\n")
            return real_open(path, *args, **kwargs)
        return opened

    monkeypatch.setenv("LKFMU_CACHE_DIR", str(tmp_path / "cache"))
    folders = {}
    for name in ("", "host", "generic", "znver3"):
        for flags in ("fpu sse2 avx2", "fpu sse2"):
            monkeypatch.setattr(builtins, "open", on_a_machine_with(flags))
            monkeypatch.setenv("NUMBA_CPU_NAME", name) if name else monkeypatch.delenv("NUMBA_CPU_NAME", raising=False)
            folders[name, flags] = aot_folder()
    monkeypatch.setattr(builtins, "open", real_open)
    assert folders["generic", "fpu sse2 avx2"] == folders["generic", "fpu sse2"]
    assert folders["znver3", "fpu sse2 avx2"] == folders["znver3", "fpu sse2"] != folders["generic", "fpu sse2"]
    for name in ("", "host"):  # this machine's CPU
        assert folders[name, "fpu sse2 avx2"] != folders[name, "fpu sse2"]
        assert folders[name, "fpu sse2"] not in (folders["generic", "fpu sse2"], folders["znver3", "fpu sse2"])
    assert folders["", "fpu sse2"] == folders["host", "fpu sse2"]


def test_lkfmu_build_removes_what_no_process_can_use_and_keeps_the_rest(tmp_path, monkeypatch, capsys):
    """`lkfmu build` (compile_kernels, here with LKFMU_AOT=0 so that it compiles nothing)
    removes other sources' kernel folders not used for STALE_DAYS (modules compiled ahead of
    time, numba's), their locks, the work folders of builds that died (their version's lock
    free), a removal cut short, killed writes' `.part` files and numba's old `.tmp.` files,
    and cache entries not read for STALE_DAYS. It keeps this tree's folders, other versions
    used lately, a build's work folder while its lock is held, a `.part` whose writer holds its
    lock, and recent entries; a second pass removes nothing."""
    from harness.cli.build import compile_kernels
    from lkfmu._jit import aot_folder, kernel_sources_key

    monkeypatch.setenv("LKFMU_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("LKFMU_AOT", "0")
    mine, numba = aot_folder(), tmp_path / "cache" / "numba"
    aot = mine.parent
    old, recent, building = "0123456789abcdef", "fedcba9876543210", "00000000000000aa"
    stale = STALE_DAYS + 1
    kept = [_file(mine / "kernels.pickle", stale), _file(aot / f"{mine.name}.lock", stale),
            _file(aot / recent / "kernels.pickle", 1), _file(aot / f"{recent}.lock", stale),
            _file(aot / f".build-{building}-live" / "signatures.pickle"), _file(aot / f"{building}.lock", stale),
            _file(numba / kernel_sources_key() / "k.nbi", stale), _file(numba / recent / "k.nbi", 1),
            _file(numba / recent / "k.nbi.tmp.0123", 0.001),
            _file(tmp_path / "cache" / "dbc" / "fresh.pickle", 1), _file(tmp_path / "cache" / "dbc" / "live.part", 1),
            _file(tmp_path / "cache" / "aot" / "not-a-version" / "mine.txt", stale)]
    gone = [_aged(_file(aot / old / "kernels.pickle").parent, stale), _file(aot / f"{old}.lock", stale),
            _file(aot / f"{'1' * 16}.lock", stale),  # a version whose build failed long ago
            _aged(_file(aot / f".build-{old}-dead" / "signatures.pickle").parent, 0.01),
            _aged(_file(aot / ".build-k2j4x7_q" / "signatures.pickle").parent, 1),  # 9e5d540's name
            _file(aot / f".stale-{recent}-12" / "kernels.pickle").parent,  # a prune killed midway
            _aged(_file(numba / old / "k.nbi").parent, stale), _file(numba / recent / "k.nbc.tmp.4567", 1),
            _file(tmp_path / "cache" / "dbc" / "old.pickle", stale), _file(tmp_path / "cache" / "dbc" / "dead.part", 1),
            _file(tmp_path / "cache" / "fmu-description" / "dead.part", 1)]
    with open(aot / f"{building}.lock", "a") as build_lock, open(kept[10], "rb") as writer:
        fcntl.flock(build_lock, fcntl.LOCK_EX)  # a build of that version is running
        fcntl.flock(writer, fcntl.LOCK_EX)  # so is the write of that entry
        compile_kernels(tmp_path)
        (line,) = capsys.readouterr().err.splitlines()
        assert f"removed {len(gone)} stale entries from the cache in {tmp_path / 'cache'}" in line
        assert [path for path in gone if os.path.lexists(path)] == []
        assert [path for path in kept if not path.exists()] == []
        compile_kernels(tmp_path)
        assert capsys.readouterr().err == ""


def test_a_cache_entry_is_written_under_its_lock_and_a_killed_write_leaves_a_part_prune_removes(tmp_path,
                                                                                                 monkeypatch):
    """`cached` holds a lock on its `.part` file while it writes: a writer killed with SIGKILL
    (here while pickling its value) leaves the file, whose lock is then free, and prune_files
    removes it once a minute old; the entry is made again by the next process."""
    from lkfmu.cache import prune_files

    monkeypatch.setenv("LKFMU_CACHE_DIR", str(tmp_path / "cache"))
    code = ("import os, signal\nfrom lkfmu.cache import cached\n"
            "class Killed:\n    def __reduce__(self):\n        os.kill(os.getpid(), signal.SIGKILL)\n"
            "cached('kind', b'source', Killed)\n")
    done = subprocess.run([sys.executable, "-c", code], env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=120)
    assert done.returncode == -9
    (part,) = (tmp_path / "cache" / "kind").glob("*.part")
    assert prune_files() == []  # under a minute old: it could be a live writer's
    _aged(part, 0.001)
    assert prune_files() == [part] and not part.exists()
    assert cached("kind", b"source", lambda: 42) == 42 and cached("kind", b"source", lambda: 0) == 42


CALL = ("import json, sys, numpy as np, tuple_kernels as k\n"
        "a = np.arange(4.0); p = (a,); first = k.head_sum(p); ahead = 'numba' not in sys.modules\n"
        "if 'once' in sys.argv: print(json.dumps([first, ahead])); sys.exit()\n"
        "a.dtype = np.float32\n"
        "print(json.dumps([first, ahead, k.head_sum(p), float(a.astype(np.float64).sum())]))")


@pytest.fixture(scope="module")
def tuple_module(aot_build) -> dict:
    """The environment of a cache holding TUPLE_KERNELS' head_sum compiled ahead of time for a
    tuple of one float64 array (the session's build of tests/aot_kernels.py, as `lkfmu build`
    builds: lkfmu._aot.build)."""
    assert f"compiled {SIGNATURES} of {SIGNATURES} kernel signatures" in aot_build["line"]
    return environment(aot_build["folder"])


def _call(env: dict, cwd: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", CALL, *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=600)


OTHER_TYPES = """
import json, sys, numpy as np, tuple_kernels as k
class Sub(np.ndarray):
    pass
frozen = np.arange(5.0)
frozen.flags.writeable = False
arrays = [np.arange(4.0), np.arange(5, dtype=np.float32), frozen, np.arange(3.0).view(Sub),
          np.asfortranarray(np.arange(7.0)), np.arange(4, dtype=np.int32) * 0.5]  # the last two: the module's
ahead = [k.head_sum((arrays[0],)), "numba" not in sys.modules]
print(json.dumps([ahead, [k.head_sum((a,)) for a in arrays], [float(np.sum(a, dtype=np.float64)) for a in arrays]]))
"""


def test_kernels_compiled_ahead_of_time_give_other_argument_types_to_numba(tuple_module, tmp_path):
    """The function compiled ahead of time trusts its argument types (given a float32 array
    it reads beyond it, or crashes); a tuple holding an array of another kind (float32,
    read-only, an ndarray subclass; tests/test_start.py has strided and integer arrays) goes to
    numba, and every call sums as numpy does."""
    done = subprocess.run([sys.executable, "-c", OTHER_TYPES], cwd=tmp_path, env=tuple_module, capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    ahead, sums, expected = json.loads(done.stdout)
    assert ahead == [6.0, True] and sums == expected


def test_a_tuple_whose_array_changed_its_dtype_reaches_numba_not_the_module(tuple_module, tmp_path):
    """A kernel compiled ahead of time for a tuple holding a float64 array, called again with
    the same tuple after the array was viewed in place as float32 (`a.dtype = ...`: twice the
    items, the same bytes), must compute numba's result: the module's function, which trusts
    its argument types, read 8 doubles from 32 bytes and crashed."""
    done = _call(tuple_module, tmp_path)
    assert done.returncode == 0, done.stderr
    first, ahead, changed, expected = json.loads(done.stdout)
    assert (first, ahead) == (6.0, True) and changed == expected


def test_a_module_cut_short_is_set_aside_not_loaded(tuple_module, tmp_path):
    """A cache copied with its module cut short (cp on a full disk, a copy interrupted):
    the module is reported in one line, removed, and numba computes, as for a damaged one.
    Loaded, it runs as long as the pages it needs are there: cut at 100 kB, it ended `lkfmu
    simulate` and `fmpy.simulate_fmu` with SIGBUS."""
    import shutil

    from lkfmu._jit import AOT_MODULE

    shutil.copytree(tuple_module["LKFMU_CACHE_DIR"], tmp_path / "copy")
    (module,) = (tmp_path / "copy" / "aot").glob(f"*/{AOT_MODULE}.*")
    module.write_bytes(module.read_bytes()[:module.stat().st_size // 2])
    done = _call({**tuple_module, "LKFMU_CACHE_DIR": str(tmp_path / "copy")}, tmp_path, "once")
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout) == [6.0, False]
    (message,) = [line for line in done.stderr.splitlines() if "compiled ahead of time" in line]
    assert str(module.parent) in message and not module.parent.exists()


def _as_another_user(command: list[str]) -> list[str]:
    """`command` run without root's powers over file modes (as root: setpriv dropping them), so
    that a folder of mode 0 stands for another user's private folder."""
    if os.geteuid() != 0:
        return command
    return [require_tool("setpriv", "drops root's override of file modes (util-linux)"),
            "--bounding-set=-dac_override,-dac_read_search", *command]


def test_the_module_folder_is_readable_by_the_caches_other_users(tuple_module):
    """The folder of the module compiled ahead of time has a folder's usual mode (0777 less the
    umask), as every other folder of the cache: it was mkdtemp's 0700, so in a cache shared by
    several users (LKFMU_CACHE_DIR) only its builder could read it."""
    from lkfmu._jit import AOT_INDEX

    (index,) = Path(tuple_module["LKFMU_CACHE_DIR"]).glob(f"aot/*/{AOT_INDEX}")
    mask = os.umask(0o022)
    os.umask(mask)
    assert index.parent.stat().st_mode & 0o777 == 0o777 & ~mask


def test_a_module_folder_this_user_cannot_read_leaves_the_kernels_to_numba(tuple_module, tmp_path):
    """A shared cache whose module folder this user may not read (another's, made 0700 by
    lkfmu 9e5d540's builds): the kernels are numba's and the run goes on."""
    import shutil

    shutil.copytree(tuple_module["LKFMU_CACHE_DIR"], tmp_path / "shared")
    (folder,) = (tmp_path / "shared" / "aot").glob("*/")
    folder.chmod(0)
    try:
        done = subprocess.run(_as_another_user([sys.executable, "-c", CALL, "once"]), cwd=tmp_path, timeout=600,
                              env={**tuple_module, "LKFMU_CACHE_DIR": str(tmp_path / "shared")},
                              capture_output=True, text=True)
    finally:
        folder.chmod(0o700)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout) == [6.0, False]


def test_cache_entries_in_a_folder_this_user_cannot_read_are_made_anew(tmp_path):
    """`cached` in a shared cache whose entry folder this user may not read (another user's,
    umask 077): the value is made, no error (it raised PermissionError from is_file)."""
    (tmp_path / "cache" / "dbc").mkdir(parents=True)
    (tmp_path / "cache" / "dbc").chmod(0)
    code = "from lkfmu.cache import cached\nprint(cached('dbc', b'source', lambda: 42))"
    try:
        done = subprocess.run(_as_another_user([sys.executable, "-c", code]), capture_output=True, text=True,
                              env={**os.environ, "PYTHONPATH": str(ROOT), "LKFMU_CACHE_DIR": str(tmp_path / "cache")},
                              timeout=120)
    finally:
        (tmp_path / "cache" / "dbc").chmod(0o700)
    assert done.returncode == 0 and done.stdout == "42\n", done.stderr


def _fmu_like(path: Path) -> Path:
    """A zip laid out as pythonfmu's FMUs (the binary before modelDescription.xml, the last entry)."""
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("resources/model.py", "# the slave\n")
        archive.writestr("binaries/linux64/Model.so", b"\x7fELF" + bytes(4096))
        archive.writestr("modelDescription.xml", "<fmiModelDescription/>")
    return path


def test_an_fmu_extraction_never_rewrites_a_folder_another_run_uses(tmp_path, monkeypatch):
    """Two runs of a new FMU at once (a sweep's workers, parallel tests): the second finds no
    modelDescription.xml yet and extracts too; meanwhile the first finished and opened its
    binary. The second's extraction must not write into that file (truncated in place, it is
    a crash in the process that mapped it), and the folder is the FMU's content."""
    from harness import fmu_unit

    fmu = _fmu_like(tmp_path / "Model.fmu")
    opened = {}
    real = fmu_unit.extract

    def second_run(source, target):
        monkeypatch.setattr(fmu_unit, "extract", real)
        first = fmu_unit._extract_once(fmu, tmp_path / "cache", "d1")  # the first run, done meanwhile
        opened["handle"] = open(first / "binaries" / "linux64" / "Model.so", "rb")
        opened["before"] = os.fstat(opened["handle"].fileno()).st_mtime_ns
        time.sleep(0.01)  # the file system's clock moves on
        real(source, target)

    monkeypatch.setattr(fmu_unit, "extract", second_run)
    folder = fmu_unit._extract_once(fmu, tmp_path / "cache", "d1")
    with opened["handle"] as handle:
        assert os.fstat(handle.fileno()).st_mtime_ns == opened["before"]
        assert handle.read() == b"\x7fELF" + bytes(4096)
    assert sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file()) == \
        ["binaries/linux64/Model.so", "modelDescription.xml", "resources/model.py"]


def test_a_c_compiler_that_fails_stops_the_build_at_once_saying_so(tmp_path, monkeypatch):
    """Where pycc's C compiler or linker fails (a full disk: "final link failed: No space left
    on device"), it would fail for every kernel: the build stops after the first attempt with
    the compiler's failure, where it tried each kernel alone (20 more links) and then said that
    pycc compiled none of the kernels."""
    import pickle
    import warnings

    from setuptools.errors import LinkError

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numba's pending deprecation of pycc
        import numba.pycc

    from lkfmu._aot import SIGNATURES, compile_noted

    attempts = []

    class FullDisk:
        def __init__(self, name):
            self.name = name

        def export(self, name, signature):
            return lambda function: function

        def compile(self):
            attempts.append(self.name)
            raise LinkError("command '/usr/bin/gcc' failed with exit code 1")

    monkeypatch.setattr(numba.pycc, "CC", FullDisk)
    noted = {("lkfmu.tire", name, ("f8",)): "f8(f8)" for name in ("lateral_force_slopes", "slip_limit_angle")}
    (tmp_path / SIGNATURES).write_bytes(pickle.dumps(noted))
    with pytest.raises(SystemExit, match=r"the C compiler failed \(command '/usr/bin/gcc' failed"):
        compile_noted(tmp_path)
    assert len(attempts) == 1


def test_two_builds_into_one_folder_leave_a_whole_fmu(tmp_path, monkeypatch):
    """`lkfmu build` twice at once into one folder (two terminals, parallel jobs): the second
    finishes its FMU, shim included, while the first is between pythonfmu's build and its shim.
    The FMU left must hold each entry once, pythonfmu's binary under <model>_pythonfmu.so."""
    from lkfmu.fmu import build

    require_tool(build.c_compiler() or "gcc", "compiles the FMUs' C-host shim")
    real, calls = build._add_c_host_shim, []

    def meanwhile(fmu, name, fmi):
        calls.append(name)
        if len(calls) == 1:
            build._build_one(name, tmp_path, build.source_fingerprint(), fmi)  # the other build, done first
        real(fmu, name, fmi)

    monkeypatch.setattr(build, "_add_c_host_shim", meanwhile)
    fmu = build._build_one("VehicleDynamics", tmp_path, build.source_fingerprint(), 2)
    with zipfile.ZipFile(fmu) as archive:
        names = archive.namelist()
        inner = archive.read("binaries/linux64/VehicleDynamics_pythonfmu.so")
        shim = archive.read("binaries/linux64/VehicleDynamics.so")
    assert len(names) == len(set(names)) and inner != shim
