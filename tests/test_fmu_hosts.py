"""The FMUs in hosts other than lkfmu's harness: loads in a row, initialisation, bad input.

Hosts run in subprocesses where lkfmu is not importable (as for any user of the FMUs), so that
the FMUs run the copy of lkfmu they carry and a crash shows as the subprocess's exit status.
"""

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np

from harness.fmu_unit import FmuUnit
from lkfmu._jit import cache_root, kernel_sources_key
from lkfmu.control import make_controller
from lkfmu.scenario import resolve_scenario
from lkfmu.vehicle import STATE_NAMES

WITHOUT_LKFMU = """
import sys
sys.meta_path[:] = [f for f in sys.meta_path if not getattr(f, "__module__", "").startswith("__editable__")]
sys.path[:] = [p for p in sys.path if "__editable__" not in p and p not in ("", ".")]
"""


def run_host(script: str, *args, cwd: Path, without_lkfmu: bool = True, env=None) -> subprocess.CompletedProcess:
    """Run a host script in a fresh interpreter (lkfmu hidden unless asked, `env` added to the
    environment); its last stdout line is JSON."""
    code = (WITHOUT_LKFMU if without_lkfmu else "") + textwrap.dedent(script)
    env = {**os.environ, "PYTHONPATH": "" if without_lkfmu else str(Path(__file__).parents[1]), **(env or {})}
    return subprocess.run([sys.executable, "-c", code, *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, timeout=900, env=env)


def last_json(done: subprocess.CompletedProcess):
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_fmpy_simulates_each_fmu_twice_in_one_process(fmi2_fmus, tmp_path):
    """fmpy.simulate_fmu extracts each FMU into a new folder and deletes it after the run: the
    second run of an FMU, and the first of the other one, find the lkfmu of a deleted folder."""
    done = run_host("""
        import json, sys
        from pathlib import Path
        from fmpy import simulate_fmu
        controller, vehicle = sys.argv[1:3]
        cases = [(controller, {"vx": 10.0, "Y": -1.0, "vy": 1.0}, ["delta", "beta", "dt"]),
                 (vehicle, {"delta": 0.02, "beta": -0.1, "initial.y": -0.5}, ["X", "Y", "vx"])]
        runs, folders = [], []
        for path, start, outputs in cases + cases:
            result = simulate_fmu(path, stop_time=0.05, step_size=0.01, start_values=start, output=outputs)
            runs.append([[float(v) for v in row] for row in result])
            import lkfmu
            folders.append(str(Path(lkfmu.__file__).parent))
        print(json.dumps({"runs": runs, "folders": folders}))
    """, fmi2_fmus["LaneKeepingController"], fmi2_fmus["VehicleDynamics"], cwd=tmp_path)
    found = last_json(done)
    runs, folders = found["runs"], found["folders"]
    assert runs[0] == runs[2] and runs[1] == runs[3]
    assert all(not Path(folder).exists() and "resources" in folder for folder in folders)
    assert len(set(folders)) >= 2  # a later run took lkfmu from its own folder
    assert runs[1][0][2] == -0.5  # Y at t = 0: initial.y
    assert -0.06 <= runs[0][-1][1] <= 0.06 and 0 < runs[0][-1][3] <= 0.04


def test_outputs_read_in_initialisation_mode_follow_the_parameters(fmi2_fmus, tmp_path):
    """A master that propagates values during initialisation (as libcosim does): the vehicle's
    state outputs are its initial.* parameters' before fmi2ExitInitializationMode, so the
    controller's first sample starts from them."""
    vehicle = FmuUnit(fmi2_fmus["VehicleDynamics"], "vehicle", tmp_path)
    controller = FmuUnit(fmi2_fmus["LaneKeepingController"], "controller", tmp_path)
    units = (vehicle, controller)
    try:
        for unit in units:
            unit.instantiate()
            unit.fmu.setupExperiment(startTime=0.0)
            unit.fmu.enterInitializationMode()
        vehicle.set({"initial.y": -0.5, "initial.vx": 7.0, "initial.r": 0.1})
        state = vehicle.get_reals(STATE_NAMES)
        assert state == [0.01, -0.5, 0.0, 7.0, 1.0, 0.1]  # table4's x, psi, vy and the values set
        assert vehicle.get_reals(["speed"]) == [np.hypot(7.0, 1.0)]
        controller.set(dict(zip(STATE_NAMES, state)))
        for unit in units:
            unit.fmu.exitInitializationMode()
        controller.fmu.doStep(0.0, 0.001)
        table4 = resolve_scenario("table4")
        reference = make_controller(table4).step(np.array(state))
        assert controller.get_reals(["delta", "beta", "dt"]) == [reference.delta, reference.beta, reference.dt]
        assert vehicle.get_reals(STATE_NAMES) == state  # after initialisation: the integrated state
    finally:
        for unit in units:
            unit.close()


BAD_INPUT_HOST = """
    import json, math, sys
    from harness.fmu_unit import FmuUnit, HarnessError
    from fmpy.fmi1 import FMICallException
    controller, vehicle, bad_toml, cache = sys.argv[1:5]
    nan, inf = math.nan, math.inf
    PARAMETERS = [  # (fmu, parameters): each must fail initialisation with a logged error
        (controller, {"controller.vmax": nan}), (controller, {"controller.vmax": inf}),
        (controller, {"road.k": -inf}), (controller, {"controller.n_divisions": -5}),
        (controller, {"road.type": ""}), (controller, {"scenario": "/nowhere/missing.toml"}),
        (controller, {"scenario": bad_toml}), (vehicle, {"initial.vx": 1000.0}),
        (vehicle, {"initial.y": nan}), (vehicle, {"vehicle.m": -1.0}), (vehicle, {"simulation.step": inf}),
    ]
    INPUTS = [  # (fmu, inputs set after a first valid step): doStep must fail with a logged error
        (controller, {"vx": nan}), (controller, {"X": inf}), (controller, {"vx": -inf}),
        (vehicle, {"delta": nan}), (vehicle, {"beta": inf}), (vehicle, {"beta": -1.0}),
    ]
    found = []
    for k, (fmu, parameters) in enumerate(PARAMETERS):
        unit = FmuUnit(fmu, f"p{k}", cache)
        try:
            unit.start(0.0, 2.0, parameters)
            found.append([repr(parameters), "accepted", ""])
        except HarnessError:
            found.append([repr(parameters), unit.messages[-1][0], unit.last_error()])
        unit.close()
    for k, (fmu, inputs) in enumerate(INPUTS):
        unit = FmuUnit(fmu, f"i{k}", cache)
        unit.start(0.0, 2.0, {})
        unit.fmu.doStep(0.0, 0.05)
        unit.set(inputs)
        try:
            unit.fmu.doStep(0.05, 0.01)
            found.append([repr(inputs), "accepted", ""])
        except FMICallException as error:
            found.append([repr(inputs), error.status, unit.last_error()])
        unit.close()
    print(json.dumps(found))
"""


def test_bad_input_is_an_error_status_and_a_message_never_a_crash(fmi2_fmus, tmp_path):
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("name = 'bad'\n[road\n")
    done = run_host(BAD_INPUT_HOST, fmi2_fmus["LaneKeepingController"], fmi2_fmus["VehicleDynamics"], bad_toml,
                    tmp_path / "cache", cwd=tmp_path, without_lkfmu=False)
    found = last_json(done)  # the host process ran every case and exited normally
    assert len(found) == 17
    names = ["controller.vmax", "controller.vmax", "road.k", "controller.n_divisions", "road.type",
             "missing.toml", "bad.toml", "initial.vx", "initial.y", "vehicle.m", "simulation.step",
             "vx", "X", "vx", "delta", "beta", "beta"]
    for (case, status, message), name in zip(found, names):
        assert status not in ("accepted", "ok", "warning", 0, 1), case
        assert name in message, (case, message)
    assert all(status == 2 for _, status, _ in found[11:])  # fmi2Discard


CACHE_HOST = """
    import json, sys
    from pathlib import Path
    from fmpy import extract, simulate_fmu
    unzipped = extract(sys.argv[1], sys.argv[2])
    simulate_fmu(unzipped, stop_time=0.01, step_size=0.001, start_values={"delta": 0.02}, output=["X"])
    print(json.dumps(sorted(str(p) for p in Path(unzipped).rglob("*.nb[ic]"))))
"""


def test_compiled_kernels_outlive_the_unzip_folder(fmi2_fmus, tmp_path):
    """numba's cache goes to the per-user folder keyed by the sources, not next to the unzipped
    sources: a second host run, unzipped elsewhere, compiles nothing and writes nothing. The
    folder starts as a copy of this process's (the same sources, so the same key: what the
    library compiled serves the FMUs) less the kernels of tire.py, which the first run compiles
    and writes there."""
    cache = tmp_path / "user_cache"
    ours = cache_root() / "numba" / kernel_sources_key()
    if ours.is_dir():
        shutil.copytree(ours, cache / "numba" / kernel_sources_key(),
                        ignore=lambda folder, names: [n for n in names if n.startswith("tire.")])
    runs = []
    for k in range(2):
        done = run_host(CACHE_HOST, fmi2_fmus["VehicleDynamics"], tmp_path / f"unzip{k}", cwd=tmp_path,
                        env={"LKFMU_CACHE_DIR": str(cache)})
        assert last_json(done) == []  # nothing cached beside the unzipped sources
        runs.append({p: p.stat().st_mtime_ns for p in cache.rglob("*") if p.is_file()})
    assert any(p.suffix == ".nbi" and p.name.startswith("tire.") for p in runs[0])
    assert runs[1] == runs[0]
