"""The FMUs in a host that is not Python: a small C importer (tests/fmi_host/fmi2_host.c)."""

import subprocess
import zipfile
from pathlib import Path

import fmpy
import pytest
from fmpy import extract, read_model_description

from conftest import require_tool
from harness.fmu_unit import FmuUnit
from lkfmu.fmu.build import build_fmus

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
def fmus(tmp_path_factory):
    require_tool("gcc", "compiles the FMUs' C-host shim")
    return build_fmus(tmp_path_factory.mktemp("fmus"), force=True)


def _run_host(host, fmu: Path, unzip: Path, name: str):
    description = read_model_description(str(fmu))
    extract(str(fmu), str(unzip))
    refs = {v.name: v.valueReference for v in description.modelVariables}
    inputs, outputs = CASES[name]
    args = [str(host), str(unzip), name, description.guid, str(STEPS), str(STEP), str(len(inputs))]
    for key, value in inputs.items():
        args += [str(refs[key]), repr(value)]
    args += [str(len(outputs))] + [str(refs[o]) for o in outputs]
    return subprocess.run(args, capture_output=True, text=True, timeout=600, cwd=unzip)


@pytest.mark.parametrize("name", list(CASES))
def test_c_host_runs_the_fmu_and_matches_fmpy(host, fmus, tmp_path, name):
    done = _run_host(host, fmus[name], tmp_path / "unzipped", name)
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
