"""The FMUs in hosts that are not Python: a small C importer (tests/fmi_host/fmi2_host.c) and
fmusim, the Modelica Association's reference importer, built from ../shared/vendor; the shim's
choice of a Python, its messages, and Python hosts of other versions (tests/fmi_host/ctypes_host.py).
"""

import csv
import glob
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import fmpy
import pytest
from fmpy import extract, read_model_description

from conftest import require_files, require_tool
from harness.fmu_unit import FmuUnit

HOST_SOURCE = Path(__file__).parent / "fmi_host" / "fmi2_host.c"
CASES = {
    "LaneKeepingController": ({"X": 0.01, "Y": -1.0, "vx": 10.0, "vy": 1.0}, ["delta", "beta", "dt", "cost"]),
    "VehicleDynamics": ({"delta": 0.03, "beta": -0.2}, ["X", "Y", "psi", "vx", "vy", "r"]),
}
STEPS, STEP = 6, 0.01


@pytest.fixture(scope="module")
def host(tmp_path_factory):
    compiler = require_tool("gcc", "compiles the C FMI host")
    binary = tmp_path_factory.mktemp("host") / "fmi2_host"
    headers = Path(fmpy.__file__).parent / "c-code"
    subprocess.run([compiler, "-O2", "-Wall", "-Werror", f"-I{headers}", "-o", str(binary), str(HOST_SOURCE),
                    "-ldl"], check=True)
    return binary


@pytest.fixture(scope="module")
def fmus(fmi2_fmus):
    require_tool("gcc", "compiles the FMUs' C-host shim")
    return fmi2_fmus


def _run_host(host, fmu: Path, unzip: Path, name: str, env=None):
    description = read_model_description(str(fmu))
    extract(str(fmu), str(unzip))
    refs = {v.name: v.valueReference for v in description.modelVariables}
    inputs, outputs = CASES[name]
    args = [str(host), str(unzip), name, description.guid, str(STEPS), str(STEP), str(len(inputs))]
    for key, value in inputs.items():
        args += [str(refs[key]), repr(value)]
    args += [str(len(outputs))] + [str(refs[o]) for o in outputs]
    return subprocess.run(args, capture_output=True, text=True, timeout=600, cwd=unzip, env=env)


def _environments(tmp_path: Path) -> dict[str, dict]:
    """Host environments: as the tests run; empty (`env -i`); a desktop PATH; a PATH whose first
    python3 is another Python's (a venv without numpy), which Python would take for its home."""
    other = tmp_path / "other_python"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(other)], check=True)
    return {"as tested": None, "env -i": {}, "desktop PATH": {"PATH": "/usr/local/bin:/usr/bin:/bin"},
            "another python3 first on PATH": {"PATH": f"{other / 'bin'}:/usr/local/bin:/usr/bin:/bin"}}


@pytest.mark.parametrize("name", list(CASES))
def test_c_host_runs_the_fmu_and_matches_fmpy(host, fmus, tmp_path, name):
    environments = _environments(tmp_path)
    runs = {label: _run_host(host, fmus[name], tmp_path / "unzipped", name, env)
            for label, env in environments.items()}
    for label, done in runs.items():
        assert done.returncode == 0, f"{label}: {done.stderr[-2000:]}"
        assert done.stdout == runs["as tested"].stdout, label
    done = runs["as tested"]
    assert done.returncode == 0, done.stderr[-2000:]  # includes a clean exit (no heap corruption)
    rows = [[float(x) for x in line.split()] for line in done.stdout.splitlines()]
    assert len(rows) == STEPS + 1
    inputs, outputs = CASES[name]
    unit = FmuUnit(fmus[name], "reference", tmp_path / "cache")
    try:
        unit.start(0.0, 2.0, {})
        unit.set(inputs)
        for k, row in enumerate(rows):
            assert row[0] == pytest.approx(k * STEP)
            assert row[1:] == unit.get_reals(outputs)
            if k < STEPS:
                unit.fmu.doStep(k * STEP, STEP)
    finally:
        unit.close()


def test_without_the_shim_a_c_host_cannot_load_the_fmu(host, fmus, tmp_path):
    """pythonfmu's own binary takes libpython from its host: a C host fails to load it."""
    name = "VehicleDynamics"
    plain = tmp_path / f"{name}.fmu"
    with zipfile.ZipFile(fmus[name]) as source, zipfile.ZipFile(plain, "w") as target:
        for item in source.infolist():
            if item.filename == f"binaries/linux64/{name}.so":
                continue
            data = source.read(item)
            if item.filename == f"binaries/linux64/{name}_pythonfmu.so":
                target.writestr(f"binaries/linux64/{name}.so", data)
            else:
                target.writestr(item, data)
    done = _run_host(host, plain, tmp_path / "unzipped", name)
    assert done.returncode != 0
    assert "undefined symbol: _Py_NoneStruct" in done.stderr


VENDOR = Path(__file__).resolve().parents[2] / "shared" / "vendor" / "reference-fmus-c8d4e6d"
NEED = "lkfmu FMUs need Python >= 3.11 with numpy"
FMUSIM_START = {"LaneKeepingController": {"Y": -1.0, "vy": 1.0}, "VehicleDynamics": {"delta": 0.03, "beta": -0.2}}
CLEAN = {"PATH": "/nonexistent"}  # `env -i` with no python3 on PATH: only the shim's own choice


def _other_python(minor: int) -> str | None:
    """A CPython 3.<minor> with a shared libpython (pyenv's, or one on PATH), if the machine has one."""
    found = sorted(glob.glob(os.path.expanduser(f"~/.pyenv/versions/3.{minor}.*/bin/python3.{minor}")))
    return found[-1] if found else __import__("shutil").which(f"python3.{minor}")


@pytest.fixture(scope="session")
def fmusim(tmp_path_factory):
    """fmusim built from the vendored sources against Debian's libxml2, minizip, zlib and SUNDIALS 6
    (SUN_COMM_NULL: SUNDIALS 7's name for 6's NULL communicator)."""
    compiler = require_tool("gcc", "compiles fmusim")
    require_files(str(VENDOR / "fmusim" / "fmusim.c"), "fmusim's sources (../shared/vendor)")
    for header in ("libxml2/libxml/parser.h", "minizip/unzip.h", "zlib.h", "cvode/cvode.h"):
        require_files(f"/usr/include/{header}", "fmusim's libraries (libxml2-dev libminizip-dev zlib1g-dev libsundials-dev)")
    binary = tmp_path_factory.mktemp("fmusim") / "fmusim"
    sources = sorted(str(p) for p in (VENDOR / "fmusim").glob("*.c"))
    sources += [str(VENDOR / "src" / f) for f in ("FMI.c", "FMI1.c", "FMI2.c", "FMI3.c",
                                                  "structured_variable_name.yy.c", "structured_variable_name.tab.c")]
    subprocess.run([compiler, "-O1", "-w", "-DSUN_COMM_NULL=NULL", '-DFMUSIM_VERSION="c8d4e6d"',
                    f"-I{VENDOR / 'fmusim'}", f"-I{VENDOR / 'include'}", "-I/usr/include/libxml2",
                    "-I/usr/include/minizip", "-o", str(binary), *sources, "-lxml2", "-lminizip", "-lz",
                    "-lsundials_cvode", "-lsundials_nvecserial", "-lsundials_sunmatrixdense",
                    "-lsundials_sunlinsoldense", "-ldl", "-lm"], check=True, capture_output=True)
    return binary


def _fmusim(fmusim, fmu: Path, out: Path, env: dict, *options):
    """fmusim under `env -i` plus `env`; (process, rows of the output CSV as dicts of floats)."""
    done = subprocess.run(["env", "-i", *(f"{k}={v}" for k, v in env.items()), str(fmusim), "--stop-time",
                           str(STEPS * STEP), "--output-interval", str(STEP), "--output-file", str(out), *options,
                           str(fmu)], capture_output=True, text=True, timeout=600)
    rows = []
    if done.returncode == 0:
        with open(out, newline="") as file:
            rows = [{k: float(v) for k, v in row.items()} for row in csv.DictReader(file)]
    return done, rows


def _start_values(name):
    return [item for key, value in FMUSIM_START[name].items() for item in ("--start-value", key, repr(value))]


@pytest.mark.parametrize("fmi", [2, 3])
@pytest.mark.parametrize("name", list(CASES))
def test_fmusim_runs_each_fmu_under_env_i_as_fmpy(fmusim, fmi2_fmus, fmi3_fmus, tmp_path, fmi, name):
    require_tool("gcc", "compiles the FMUs' C-host shim")
    fmu = (fmi3_fmus if fmi == 3 else fmi2_fmus)[name]
    done, rows = _fmusim(fmusim, fmu, tmp_path / "out.csv", CLEAN, *_start_values(name))
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert len(rows) == STEPS + 1
    outputs = CASES[name][1]
    unit = FmuUnit(fmu, "reference", tmp_path / "cache")
    try:
        unit.start(0.0, STEPS * STEP, FMUSIM_START[name])
        for k, row in enumerate(rows):
            assert row["time"] == pytest.approx(k * STEP)
            assert [row[o] for o in outputs] == pytest.approx(unit.get_reals(outputs), rel=1e-12, abs=1e-12)
            if k < STEPS:
                unit.fmu.doStep(k * STEP, STEP)
    finally:
        unit.close()


@pytest.mark.parametrize("fmi", [2, 3])
def test_with_the_hosts_logging_off_an_error_is_one_line_each(fmusim, fmi2_fmus, fmi3_fmus, tmp_path, fmi):
    """fmusim's default (no --logging-on): the model's error and the failed call, named, no noise."""
    fmu = (fmi3_fmus if fmi == 3 else fmi2_fmus)["VehicleDynamics"]
    done, _ = _fmusim(fmusim, fmu, tmp_path / "out.csv", CLEAN, "--start-value", "vehicle.m", "-5")
    assert done.returncode != 0
    lines = done.stdout.splitlines()
    setter = "setFloat64" if fmi == 3 else "setReal"
    assert "[Error] VehicleDynamics: vehicle.m: -5.0 is out of range, expected a number in [100, 100000.0]" in lines
    assert f"[Fatal] {setter} failed: VehicleDynamics: vehicle.m: -5.0 is out of range, expected a number in " \
           "[100, 100000.0]" in lines
    assert "unknown error" not in done.stdout and "PyObject_CallMethod" not in done.stdout


@pytest.fixture(scope="module")
def orphan_fmus(tmp_path_factory):
    """The vehicle FMU, FMI 2.0 and 3.0, as a receiver gets it: the Python that built it is gone."""
    import lkfmu.fmu.build as build

    require_tool("gcc", "compiles the FMUs' C-host shim")
    gone = str(tmp_path_factory.mktemp("gone") / "bin" / "python3")
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(build, "python_executable", lambda: gone)
        return {fmi: build.build_fmus(tmp_path_factory.mktemp(f"orphan{fmi}"), force=True, fmi=fmi,
                                      names=("VehicleDynamics",))["VehicleDynamics"] for fmi in (2, 3)}


def _venv(folder: Path, python: str, *, pip: bool = False) -> Path:
    subprocess.run([python, "-m", "venv", *([] if pip else ["--without-pip"]), str(folder)], check=True)
    return folder


@pytest.fixture(scope="session")
def venv_312(tmp_path_factory):
    """A receiver's venv of another minor version than the builder's, with numpy from PyPI."""
    python = _other_python(12) if sys.version_info[:2] != (3, 12) else _other_python(13)
    if python is None:
        pytest.skip("no CPython 3.12 or 3.13 on this machine besides the builder's")
    venv = _venv(tmp_path_factory.mktemp("receiver") / "venv", python, pip=True)
    subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "-q", "numpy"], check=True, timeout=900)
    return venv


@pytest.mark.parametrize("fmi", [2, 3])
def test_a_receiver_venv_of_another_python_minor_runs_the_fmu(fmusim, orphan_fmus, fmi2_fmus, fmi3_fmus, venv_312,
                                                              tmp_path, fmi):
    """One shim build serves CPython 3.11-3.13: the orphaned FMU runs on the receiver's venv
    (LKFMU_PYTHONHOME), through that Python's libpython, and gives the builder's numbers."""
    name = "VehicleDynamics"
    cfg = (venv_312 / "pyvenv.cfg").read_text()
    minor = next(line.split("=")[1].strip() for line in cfg.splitlines() if line.startswith("version"))[:4]
    env = {**CLEAN, "LKFMU_PYTHONHOME": venv_312, "LD_DEBUG": "files"}
    done, rows = _fmusim(fmusim, orphan_fmus[fmi], tmp_path / "out.csv", env, *_start_values(name))
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    assert f"libpython{minor}.so" in done.stderr  # LD_DEBUG: the receiver's libpython was loaded
    builder, reference = _fmusim(fmusim, (fmi3_fmus if fmi == 3 else fmi2_fmus)[name], tmp_path / "ref.csv", CLEAN,
                                 *_start_values(name))
    assert builder.returncode == 0 and rows == pytest.approx(reference, rel=1e-12, abs=1e-12)


def test_no_usable_python_is_one_line_naming_each_candidate(fmusim, orphan_fmus, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    done, _ = _fmusim(fmusim, orphan_fmus[3], tmp_path / "out.csv", {"PATH": str(empty), "LKFMU_PYTHONHOME": empty})
    assert done.returncode != 0
    said = [line for line in (done.stdout + done.stderr).splitlines() if "no usable Python" in line]
    assert said, done.stdout + done.stderr
    line = said[0]
    assert NEED in line
    assert f"LKFMU_PYTHONHOME {empty}: no standard library lib/python3.11-3.13 under {empty}" in line
    assert f"the Python that built the FMU {orphan_fmus[3].parent}" not in line  # its own path, not the FMU's
    assert "the Python that built the FMU" in line and ": not there" in line
    assert "; VIRTUAL_ENV: unset; python3 on PATH: unset" in line



def test_an_unusable_pythonhome_is_named_before_another_python_serves(fmusim, fmi2_fmus, tmp_path):
    """LKFMU_PYTHONHOME asks for one Python by name: where it cannot serve, the shim says why on
    stderr before the builder's runs the FMU (a user testing a receiver's Python is not misled)."""
    empty = tmp_path / "empty"
    empty.mkdir()
    done, rows = _fmusim(fmusim, fmi2_fmus["VehicleDynamics"], tmp_path / "out.csv",
                         {**CLEAN, "LKFMU_PYTHONHOME": empty}, *_start_values("VehicleDynamics"))
    assert done.returncode == 0 and len(rows) == STEPS + 1, done.stderr[-2000:]
    said = [line for line in done.stderr.splitlines() if "is not usable" in line]
    assert said == [f"lkfmu shim: LKFMU_PYTHONHOME {empty} is not usable (no standard library lib/python3.11-3.13 "
                    f"under {empty}); trying the other Pythons"]

def test_a_home_and_a_libpython_of_other_versions_are_refused(fmusim, orphan_fmus, tmp_path):
    other = _other_python(12) or _other_python(13)
    if other is None:
        pytest.skip("no CPython 3.12 or 3.13 on this machine besides the builder's")
    libpython = subprocess.run([other, "-c", "import sysconfig, os; print(os.path.join(sysconfig.get_config_var("
                                "'LIBDIR'), sysconfig.get_config_var('INSTSONAME')))"],
                               capture_output=True, text=True, check=True).stdout.strip()
    env = {**CLEAN, "LKFMU_PYTHONHOME": sys.base_prefix, "LKFMU_LIBPYTHON": libpython}
    done, _ = _fmusim(fmusim, orphan_fmus[2], tmp_path / "out.csv", env)
    assert done.returncode != 0
    assert (f"{libpython} is Python 3.1" in done.stderr and
            f"but the standard library at {sys.base_prefix} is Python 3.{sys.version_info.minor}: they must belong "
            "together") in done.stderr, done.stderr


def test_a_prefix_without_a_shared_libpython_says_so(fmusim, orphan_fmus, tmp_path):
    home = tmp_path / "static"
    (home / "lib" / "python3.12").mkdir(parents=True)
    (home / "lib" / "python3.12" / "os.py").write_text("")
    done, _ = _fmusim(fmusim, orphan_fmus[2], tmp_path / "out.csv", {**CLEAN, "LKFMU_PYTHONHOME": home})
    assert done.returncode != 0
    assert f"Python 3.12 at {home} has no shared libpython3.12.so.1.0" in done.stderr


@pytest.mark.parametrize("fmi", [2, 3])
def test_a_python_310_host_gets_the_version_message(orphan_fmus, tmp_path, fmi):
    """A Python 3.10 process that loads the FMU (ctypes, as fmpy does), and a 3.10 prefix named
    to a C host: both are told what is needed."""
    python = _other_python(10)
    if python is None:
        pytest.skip("no CPython 3.10 on this machine")
    version = subprocess.run([python, "-c", "import platform; print(platform.python_version())"],
                             capture_output=True, text=True, check=True).stdout.strip()
    unzipped = tmp_path / "unzipped"
    extract(str(orphan_fmus[fmi]), str(unzipped))
    done = subprocess.run([python, str(HOST_SOURCE.with_name("ctypes_host.py")), str(unzipped), "VehicleDynamics",
                           str(fmi)], capture_output=True, text=True, timeout=300)
    found = json.loads(done.stdout.splitlines()[-1])
    assert found["instance"] is False
    assert found["messages"] == [[4, f"{NEED}; this host runs {version}"]]
    assert done.stderr.count(f"{NEED}; this host runs {version}") == 1  # and once on stderr


def test_a_310_prefix_is_named_as_too_old(fmusim, orphan_fmus, tmp_path):
    python = _other_python(10)
    if python is None:
        pytest.skip("no CPython 3.10 on this machine")
    home = Path(python).resolve().parents[1]
    done, _ = _fmusim(fmusim, orphan_fmus[3], tmp_path / "out.csv", {**CLEAN, "LKFMU_PYTHONHOME": home})
    assert done.returncode != 0
    assert f"LKFMU_PYTHONHOME {home}: Python 3.10 at {home} ({NEED})" in done.stderr


@pytest.mark.parametrize("fmi", [2, 3])
def test_a_host_without_scipy_is_told_a_track_needs_it(fmusim, fmi2_fmus, fmi3_fmus, tmp_path, fmi):
    """The builder's Python as a venv without its site-packages, numpy alone on PYTHONPATH: a
    track scenario fails at once with one line naming scipy and what needs it."""
    import numpy

    venv = _venv(tmp_path / "venv", sys.executable)
    only_numpy = tmp_path / "only_numpy"
    only_numpy.mkdir()
    (only_numpy / "numpy").symlink_to(Path(numpy.__file__).parent)
    env = {**CLEAN, "LKFMU_PYTHONHOME": venv, "PYTHONPATH": only_numpy}
    fmu = (fmi3_fmus if fmi == 3 else fmi2_fmus)["LaneKeepingController"]
    straight, _ = _fmusim(fmusim, fmu, tmp_path / "a.csv", env)
    assert straight.returncode == 0, straight.stdout[-2000:] + straight.stderr[-2000:]  # numpy is enough
    done, _ = _fmusim(fmusim, fmu, tmp_path / "b.csv", env, "--start-value", "scenario", "iso3888_10")
    assert done.returncode != 0
    said = 'scipy is not installed in this Python: a track road (road.type = "track") needs it (pip install scipy)'
    assert any(line.startswith("[Error]") and said in line for line in done.stdout.splitlines()), done.stdout


@pytest.mark.parametrize("fmi", [2, 3])
def test_a_python_host_without_numpy_is_told_so_and_does_not_crash(orphan_fmus, tmp_path, fmi):
    """The builder's Python as a bare venv (no numpy) loading the FMU: pythonfmu3 would crash on
    the entry module's ImportError; the shim asks for numpy first."""
    import platform

    venv = _venv(tmp_path / "bare", sys.executable)
    unzipped = tmp_path / "unzipped"
    extract(str(orphan_fmus[fmi]), str(unzipped))
    done = subprocess.run([str(venv / "bin" / "python"), str(HOST_SOURCE.with_name("ctypes_host.py")), str(unzipped),
                           "VehicleDynamics", str(fmi)], capture_output=True, text=True, timeout=300,
                          env={"PATH": os.environ["PATH"]})
    assert done.returncode == 0, done.stderr[-2000:]
    said = f"{NEED}; this host's Python {platform.python_version()} has no numpy (pip install numpy)"
    assert json.loads(done.stdout.splitlines()[-1]) == {"instance": False, "messages": [[4, said]]}
