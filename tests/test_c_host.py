"""The FMUs in a host that is not Python: a small C importer (tests/fmi_host/fmi2_host.c)."""

import subprocess
import sys
import sysconfig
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
    require_files(str(Path(sysconfig.get_paths()["include"]) / "Python.h"), "the C-host shim needs PyConfig's layout")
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


def test_the_shim_falls_back_from_a_bad_override(host, fmus, tmp_path, monkeypatch):
    """$LKFMU_LIBPYTHON is tried first; the path recorded at build time still serves."""
    monkeypatch.setenv("LKFMU_LIBPYTHON", str(tmp_path / "nowhere" / "libpython.so"))
    done = _run_host(host, fmus["VehicleDynamics"], tmp_path / "unzipped", "VehicleDynamics")
    assert done.returncode == 0, done.stderr[-2000:]


def test_the_shim_names_a_missing_libpython(host, tmp_path, monkeypatch):
    import lkfmu.fmu.build as build

    monkeypatch.setattr(build, "libpython", lambda: ("", "libpython-absent.so.0"))
    fmu = build.build_fmus(tmp_path / "fmus", force=True)["VehicleDynamics"]
    monkeypatch.delenv("LKFMU_LIBPYTHON", raising=False)
    done = _run_host(host, fmu, tmp_path / "unzipped", "VehicleDynamics")
    assert done.returncode != 0
    assert "lkfmu shim: cannot load libpython" in done.stderr and "libpython-absent.so.0" in done.stderr


def test_python_home_can_be_named_and_a_missing_python_is_named(host, fmus, tmp_path, monkeypatch):
    """$LKFMU_PYTHONHOME chooses the Python; without it the building Python must be there."""
    import lkfmu.fmu.build as build

    name = "VehicleDynamics"
    home = _run_host(host, fmus[name], tmp_path / "unzipped", name, {"LKFMU_PYTHONHOME": sys.base_prefix})
    assert home.returncode == 0, home.stderr[-2000:]
    wrong = _run_host(host, fmus[name], tmp_path / "unzipped", name, {"LKFMU_PYTHONHOME": str(tmp_path)})
    assert wrong.returncode != 0 and "lkfmu shim: starting Python" in wrong.stderr

    missing = str(tmp_path / "gone" / "bin" / "python3")
    monkeypatch.setattr(build, "python_executable", lambda: missing)
    fmu = build.build_fmus(tmp_path / "fmus", force=True)[name]
    done = _run_host(host, fmu, tmp_path / "unzipped2", name, {})
    assert done.returncode != 0
    assert f"the Python that built this FMU, {missing}, is not there" in done.stderr
    assert "LKFMU_PYTHONHOME" in done.stderr
