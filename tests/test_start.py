"""What a command loads before it works: `lkfmu --help` none of the heavy packages, numba's
first kernel load not scipy.linalg (yet BLAS kernels and scipy.linalg still work), a run with
its kernels compiled ahead of time not numba (lkfmu/_aot.py: the same results as numba's, a
damaged module set aside, no module where the cache cannot be written)."""

import json
import os
import subprocess
import sys
from pathlib import Path

from aot_kernels import KERNELS, SIGNATURES

ROOT = Path(__file__).resolve().parents[1]


def _python(code: str, cwd: Path, **env: str) -> dict:
    """Run `code` in a fresh interpreter on this tree (outside it, so that the path is the
    tree's, not the folder's), with `env` added to the environment, and return the JSON it
    prints last."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), **env}
    done = subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.splitlines()[-1])


def test_help_loads_none_of_the_packages_a_run_needs(tmp_path):
    loaded = _python("import json, sys\nfrom harness.cli import build_parser\nbuild_parser().format_help()\n"
                     "print(json.dumps(sorted(m for m in ('numba', 'rerun', 'fmpy', 'can', 'cantools', 'scipy', "
                     "'cryptography', 'matplotlib', 'dask') if m in sys.modules)))", tmp_path)
    assert loaded == []


def test_a_kernel_load_leaves_scipy_linalg_out_and_blas_still_serves(tmp_path):
    code = """
import json, sys
import numpy as np
from lkfmu.scenario import resolve_scenario
resolve_scenario("table4")  # the road's kernels: numba's first load
before = "scipy.linalg" in sys.modules
import numba
@numba.njit
def product(a, b):
    return np.dot(a, b)  # BLAS dgemm through scipy's cython_blas
rng = np.random.default_rng(1)
a, b = rng.normal(size=(5, 4)), rng.normal(size=(4, 3))
import scipy.linalg
m = rng.normal(size=(4, 4)) + 4 * np.eye(4)
x = scipy.linalg.solve(m, b)
print(json.dumps({"linalg_before": before, "dot_error": float(abs(product(a, b) - a @ b).max()),
                  "solve_error": float(abs(m @ x - b).max())}))
"""
    result = _python(code, tmp_path)
    assert result["linalg_before"] is False
    assert result["dot_error"] < 1e-12
    assert result["solve_error"] < 1e-12

# modules only numba's registry refresh imports (CPUContext.load_additional_registries): the
# cached kernels' environments import the others they use (numba.np.arraymath, ...)
REFRESH_ONLY = ("numba.np.polynomial.polynomial_functions", "numba.misc.cffiimpl", "numba.experimental.function_type")


def test_a_run_reaches_its_first_step_without_the_recorder_or_numba_registries(fmi2_fmus, tmp_path):
    """Up to `lkfmu run`'s first doStep (benchmarks/start_time.py's child stops there) nothing
    loads rerun (the recording opens at its first batch), scipy.linalg, matplotlib, dask, or
    numba's typing and lowering registries (the cached kernels load without them); the whole
    run records its events and steps all the same. The kernels are numba's here (LKFMU_AOT=0;
    compiled ahead of time, below, numba stays out)."""
    fmu_dir = fmi2_fmus["VehicleDynamics"].parent
    env = {**os.environ, "PYTHONPATH": str(ROOT), "LKFMU_AOT": "0"}
    run = [sys.executable, "-m", "harness.cli", "run", "table4", "--quiet", "--fmu-dir", str(fmu_dir)]
    done = subprocess.run(run + ["--stop-time", "0.05", "--out", str(tmp_path / "whole")], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=900)  # also fills the kernel cache
    assert done.returncode == 0, done.stderr
    events = (tmp_path / "whole" / "events.log").read_text()
    assert "scenario table4 started" in events and (tmp_path / "whole" / "run.rrd").stat().st_size > 0
    child = [sys.executable, str(ROOT / "benchmarks" / "start_time.py"), "--child", *run[3:]]
    done = subprocess.run(child + ["--out", str(tmp_path / "first")], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=900)
    lines = [line for line in done.stderr.splitlines() if line.startswith("modules ")]
    assert lines, done.stderr
    loaded = set(json.loads(lines[0].removeprefix("modules ")))
    assert {"numba", "can", "cantools", "fmpy"} <= loaded  # the run's own
    assert {"rerun", "scipy.linalg", "matplotlib", "dask", *REFRESH_ONLY} & loaded == set()
    assert not (tmp_path / "first" / "run.rrd").exists()


def test_kernels_loaded_from_the_cache_without_numba_refresh_run_and_compile_anew(tmp_path):
    """A kernel loaded from numba's cache (lkfmu/_jit.py skips numba's registry refresh) returns
    what plain Python does, allocates arrays and hashes strings as CPython; a signature not
    cached is then compiled (with the registries) as ever."""
    (tmp_path / "kernels_here.py").write_text(KERNELS)
    code = """
import json, sys
sys.path.insert(0, ".")
import numpy as np
import kernels_here as k
values = [k.scaled(3.0), k.ramp(4).tolist(), k.hashed("lkfmu") == hash("lkfmu")]
hits = sum(sum(f.stats.cache_hits.values()) for f in (k.scaled, k.ramp, k.hashed))
registries = [name for name in %r if name in sys.modules]
values.append(k.scaled(np.array([1.0, 2.0])).tolist())  # a new signature: compiled here
print(json.dumps({"values": values, "hits": hits, "registries": registries}))
"""
    code %= (REFRESH_ONLY,)
    first = _python(code, tmp_path)  # compiles and caches
    second = _python(code, tmp_path)
    expected = [8.5, [0.0, 0.5, 1.0, 1.5], True, [3.5, 6.0]]
    assert first["values"] == second["values"] == expected
    assert first["hits"] == 0 and second["hits"] == 3
    assert first["registries"] == list(REFRESH_ONLY) and second["registries"] == []


def test_kernels_run_where_no_cache_folder_can_be_written(tmp_path):
    """With every cache folder numba and lkfmu could use unwritable (each below a plain file,
    which stops root too), the kernels are compiled in each process (their cache is made at the
    first call) and give the same results."""
    (tmp_path / "kernels_here.py").write_text(KERNELS)
    (tmp_path / "__pycache__").write_text("")  # numba's folder beside the source
    (tmp_path / "file").write_text("")
    unwritable = str(tmp_path / "file" / "cache")
    code = """
import json, sys
sys.path.insert(0, ".")
import kernels_here as k
values = [k.scaled(3.0), k.ramp(4).tolist(), k.hashed("lkfmu") == hash("lkfmu")]
print(json.dumps({"values": values, "hits": sum(sum(f.stats.cache_hits.values()) for f in (k.scaled, k.ramp, k.hashed)),
                  "path": k.scaled.stats.cache_path}))
"""
    for _ in range(2):
        result = _python(code, tmp_path, LKFMU_CACHE_DIR=unwritable, NUMBA_CACHE_DIR=unwritable,
                         XDG_CACHE_HOME=unwritable, HOME=unwritable)
        assert result == {"values": [8.5, [0.0, 0.5, 1.0, 1.5], True], "hits": 0, "path": None}


def test_the_parsed_dbc_is_cached_by_content_and_never_stale(tmp_path, monkeypatch):
    """load_database keeps the parsed DBC in the per-user cache (lkfmu/cache.py), keyed by the
    file's bytes: the cached database is cantools' parse, a changed DBC is parsed anew, a
    damaged entry is parsed again, and where the cache cannot be written the DBC still loads."""
    import cantools

    from can_dbc import LKFMU_DBC
    from harness.can.codec import load_database

    cache = tmp_path / "cache"
    monkeypatch.setenv("LKFMU_CACHE_DIR", str(cache))
    dbc = tmp_path / "copy.dbc"
    text = LKFMU_DBC.read_text(encoding="cp1252")
    dbc.write_text(text, encoding="cp1252")
    parsed = cantools.database.load_file(str(dbc), strict=True).as_dbc_string()
    assert load_database(dbc).as_dbc_string() == parsed  # parsed and stored
    entries = list((cache / "dbc").glob("*.pickle"))
    assert len(entries) == 1
    assert load_database(dbc).as_dbc_string() == parsed  # from the entry
    changed = text.replace('[-0.06|0.06] "rad"', '[-0.05|0.05] "rad"', 1)
    assert changed != text
    dbc.write_text(changed, encoding="cp1252")
    angle = load_database(dbc).get_message_by_name("SteeringCommand").get_signal_by_name("SteeringAngle")
    assert (angle.minimum, angle.maximum) == (-0.05, 0.05)
    assert len(list((cache / "dbc").glob("*.pickle"))) == 2
    entries[0].write_bytes(b"damaged")
    dbc.write_text(text, encoding="cp1252")
    assert load_database(dbc).as_dbc_string() == parsed
    (tmp_path / "file").write_text("")
    monkeypatch.setenv("LKFMU_CACHE_DIR", str(tmp_path / "file" / "cache"))  # below a plain file: unwritable
    assert load_database(dbc).as_dbc_string() == parsed


def _first_step_modules(run: list[str], out: Path, cwd: Path, env: dict) -> set:
    """The modules loaded when `lkfmu RUN` reaches its first doStep (benchmarks/start_time.py's child)."""
    child = [sys.executable, str(ROOT / "benchmarks" / "start_time.py"), "--child", *run, "--out", str(out)]
    done = subprocess.run(child, cwd=cwd, env=env, capture_output=True, text=True, timeout=900)
    lines = [line for line in done.stderr.splitlines() if line.startswith("modules ")]
    assert lines, done.stderr
    return set(json.loads(lines[0].removeprefix("modules ")))


def test_a_run_with_the_kernels_compiled_ahead_of_time_starts_without_numba_and_gives_the_same_files(
        fmi2_fmus, tmp_path):
    """With the run's kernels compiled ahead of time (harness/cli/build.py compile_kernels, as
    `lkfmu build` does; in the session's cache, once for these sources), `lkfmu run` reaches its
    first doStep without importing numba, and its timeseries, events and frames are the same
    bytes as with numba (LKFMU_AOT=0), on scenarios of their own, one for each controller
    (table3: Algorithm 1, iso3888_15: the NMPC on another road at another speed), longer than
    the short runs the kernels were found by."""
    from harness.cli.build import compile_kernels
    from lkfmu._jit import AOT_INDEX, aot_folder

    fmu_dir = fmi2_fmus["VehicleDynamics"].parent
    compile_kernels(fmu_dir)
    assert (aot_folder() / AOT_INDEX).is_file()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for scenario in ("table3", "iso3888_15"):
        _same_files_without_numba(scenario, fmu_dir, tmp_path / scenario, env)


def _same_files_without_numba(scenario: str, fmu_dir: Path, out: Path, env: dict) -> None:
    """`lkfmu run SCENARIO` reaches its first doStep without numba, and its files are the bytes
    of the same run on numba's kernels."""
    out.mkdir()
    run = ["run", scenario, "--quiet", "--no-recording", "--fmu-dir", str(fmu_dir), "--stop-time", "1.0"]
    loaded = _first_step_modules(run, out / "first", out, env)
    assert "fmpy" in loaded and not any(name == "numba" or name.startswith("numba.") for name in loaded)
    for label, extra in (("aot", {}), ("numba", {"LKFMU_AOT": "0"})):
        done = subprocess.run([sys.executable, "-m", "harness.cli", *run, "--out", str(out / label)],
                              cwd=out, env={**env, **extra}, capture_output=True, text=True, timeout=900)
        assert done.returncode == 0, done.stderr
    for name in ("timeseries.csv", "events.log", "frames.log", "samples.csv"):
        aot, numba = (out / label / name for label in ("aot", "numba"))
        if name == "samples.csv":  # but for the solve-time column
            aot, numba = ([line.rsplit(",", 1)[0] for line in path.read_text().splitlines()] for path in (aot, numba))
            assert aot == numba and len(aot) > 10
        else:
            assert aot.read_bytes() == numba.read_bytes() and aot.stat().st_size > 0


def _build_here(tmp_path: Path, env: dict) -> str | None:
    """lkfmu._aot.build of KERNELS' kernels as a script in `tmp_path` calls them (the scalar,
    the array and the hash kernel), in a fresh interpreter; returns its line."""
    code = ("import sys; sys.path.insert(0, %r); import numpy as np; import kernels_here as k; "
            "k.scaled(3.0); k.ramp(4); k.hashed('lkfmu'); k.total(np.arange(5.0))") % str(tmp_path)
    script = f"""
import json, sys
from lkfmu._aot import build
print(json.dumps(build([[sys.executable, "-c", {code!r}]])))
"""
    return _python(script, tmp_path, **env)


CALLS = """
import json, sys
sys.path.insert(0, ".")
import numpy as np
import kernels_here as k
values = [k.scaled(3.0), k.scaled(np.float64(3.0)), k.ramp(4).tolist(), k.hashed("lkfmu") == hash("lkfmu"),
          k.total(np.arange(4.0)), k.total(np.arange(6.0)[:4])]  # a view with the flags of a new array
compiled_ahead = "numba" not in sys.modules and type(k.scaled).__name__ == "_Kernel"
frozen = np.arange(4.0)
frozen.flags.writeable = False
values += [k.scaled(3), k.scaled(np.array([1.0, 2.0])).tolist(), k.scaled(np.arange(4.0)[::2]).tolist(),
           k.scaled_twice(2.0), k.total(np.arange(8.0)[::2]), k.total(frozen), k.total(np.arange(4, dtype=np.float32)),
           k.total(np.arange(4)), k.total(np.arange(4.0).reshape(2, 2)),
           k.total(np.asfortranarray(np.ones((2, 2))))]  # numba's
print(json.dumps({"values": values, "compiled_ahead": compiled_ahead, "numba": "numba" in sys.modules}))
"""
EXPECTED = [8.5, 8.5, [0.0, 0.5, 1.0, 1.5], True, 7.0, 7.0, 8.5, [3.5, 6.0], [1.0, 6.0], 16.0, 13.0, 7.0, 7.0, 7.0,
            8.0, 6.0]


def test_kernels_compiled_ahead_of_time_compute_what_numba_does_and_hand_other_types_to_numba(aot_build, tmp_path):
    """Compiled ahead of time for the types a run called them with (the session's build of
    tests/aot_kernels.py: KERNELS' 4 signatures and another module's 1), kernels run without
    numba and give numba's results (an array kernel also for a view with the flags of a new
    array); with other argument types (an int, arrays, a strided array; for the array kernel
    other strides, a read-only array, other dtypes and dimensions, Fortran order) numba is
    imported and compiles them, as it compiles a kernel not compiled ahead that calls one that
    was; with LKFMU_AOT=0 they are numba's as before."""
    (tmp_path / "kernels_here.py").write_text(KERNELS)
    env = {"LKFMU_CACHE_DIR": str(aot_build["cache"]), "PYTHONPATH": f"{ROOT}:{tmp_path}"}
    assert f"compiled {SIGNATURES} of {SIGNATURES} kernel signatures ahead of time" in aot_build["line"]
    assert _build_here(tmp_path, env) is None  # there already: nothing to do
    ahead = _python(CALLS, tmp_path, **env)
    assert ahead == {"values": EXPECTED, "compiled_ahead": True, "numba": True}
    numba = _python(CALLS, tmp_path, LKFMU_AOT="0", **env)
    assert numba == {"values": EXPECTED, "compiled_ahead": False, "numba": True}


ENTRY_POINTS = """
import json, sys
sys.path.insert(0, ".")
import kernels_here as k
from lkfmu._jit import entry_point
k.scaled(3.0)  # the call sites' first call, before they ask
ahead = entry_point(k.scaled, (3.0,))
values, numba_after_ahead = [ahead(3.0), ahead(-1.0)], "numba" in sys.modules
k.scaled(3)  # other types: numba compiles them
other = entry_point(k.scaled, (3,))
values.append(other(3))
print(json.dumps({"values": values, "numba_after_ahead": numba_after_ahead, "direct": [ahead is not k.scaled,
                  other is not k.scaled], "kernel": type(k.scaled).__name__}))
"""


def test_a_kernels_entry_point_is_the_modules_function_and_leaves_numba_out(aot_build, tmp_path):
    """`entry_point` (through which the MPC calls its phases' kernels once their argument types
    are known) gives, for types compiled ahead of time, the module's function: numba's results,
    numba not imported (it asked numba's dispatcher for its overloads, which imported numba in
    every MPC run); for other types numba's compiled entry point once numba compiled them; with
    LKFMU_AOT=0, numba's, as before."""
    (tmp_path / "kernels_here.py").write_text(KERNELS)
    env = {"LKFMU_CACHE_DIR": str(aot_build["cache"]), "PYTHONPATH": f"{ROOT}:{tmp_path}"}
    ahead = _python(ENTRY_POINTS, tmp_path, **env)
    assert ahead == {"values": [8.5, -1.5, 8.5], "numba_after_ahead": False, "direct": [True, True],
                     "kernel": "_Kernel"}
    numba = _python(ENTRY_POINTS, tmp_path, LKFMU_AOT="0", **env)
    assert numba == {"values": [8.5, -1.5, 8.5], "numba_after_ahead": True, "direct": [True, True],
                     "kernel": "CPUDispatcher"}


def test_a_damaged_module_is_set_aside_with_a_message_and_an_unwritable_cache_builds_none(aot_build, tmp_path):
    """A module compiled ahead of time that does not load (in a copy of the session's cache) is
    reported in one line, removed (so that the next build makes it anew) and numba serves;
    where the cache cannot be written, nothing is built and the kernels are numba's."""
    import shutil

    from lkfmu._jit import AOT_MODULE

    (tmp_path / "kernels_here.py").write_text(KERNELS)
    env = {"LKFMU_CACHE_DIR": str(tmp_path / "cache"), "PYTHONPATH": f"{ROOT}:{tmp_path}"}
    shutil.copytree(aot_build["cache"], tmp_path / "cache")
    (module,) = (tmp_path / "cache" / "aot").glob(f"*/{AOT_MODULE}.*")
    module.write_bytes(b"damaged")
    done = subprocess.run([sys.executable, "-c", CALLS], cwd=tmp_path, env={**os.environ, **env},
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["values"] == EXPECTED and json.loads(done.stdout)["compiled_ahead"] is False
    (message,) = [line for line in done.stderr.splitlines() if "compiled ahead of time" in line]
    assert str(module.parent) in message and "numba compiles them" in message
    assert not module.parent.exists()
    (tmp_path / "file").write_text("")
    unwritable = {**env, "LKFMU_CACHE_DIR": str(tmp_path / "file" / "cache")}
    assert "kernels not compiled ahead of time" in _build_here(tmp_path, unwritable)
    assert _python(CALLS, tmp_path, **unwritable)["compiled_ahead"] is False
