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
import pytest

from harness.fmu_unit import FmuUnit
from lkfmu._jit import cache_root, kernel_sources_key
from lkfmu.control import make_controller
from lkfmu.scenario import resolve_scenario
from lkfmu.vehicle import STATE_NAMES, tire_state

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
        for c_alpha in (60_000.0, 90_000.0):  # the tire outputs follow each parameter set in turn
            vehicle.set({"vehicle.c_alpha": c_alpha})
            table4 = resolve_scenario("table4")
            expected = tire_state(np.array(state), 0.0, 0.0, table4.vehicle._replace(c_alpha=c_alpha))
            assert vehicle.get_reals(["fy_front", "alpha_rear"]) == [expected.fy_front, expected.alpha_rear]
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


RENAMED_VEHICLE = '''
"""A vehicle FMU of another tool: lkfmu's 3-DOF model under other names, in deg, km/h and deg/s,
with its own defaults (and no `scenario` parameter)."""
import math

from pythonfmu3 import Fmi3Causality, Fmi3Initial, Fmi3Slave, Fmi3Variability, Float64, Unit

KMH, DEG = 1 / 3.6, math.pi / 180
SIGNALS = {  # name: (causality, unit, factor to SI)
    "steering_angle": ("input", "deg", DEG), "brake_ratio": ("input", None, 1.0),
    "pos_x": ("output", "m", 1.0), "pos_y": ("output", "m", 1.0), "yaw": ("output", "deg", DEG),
    "speed_x": ("output", "km/h", KMH), "speed_y": ("output", "km/h", KMH), "yaw_rate": ("output", "deg/s", DEG),
}
PARAMETERS = {"x0": ("m", 1.0, 0.0), "y0": ("m", 1.0, 0.0), "yaw0": ("deg", DEG, 0.0),
              "vx0": ("km/h", KMH, 36.0), "vy0": ("km/h", KMH, 0.0), "r0": ("deg/s", DEG, 0.0),
              "mass": ("kg", 1.0, 1000.0), "max_step": ("s", 1.0, 0.01)}
STATE = ("pos_x", "pos_y", "yaw", "speed_x", "speed_y", "yaw_rate")


class RenamedVehicle(Fmi3Slave):
    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        import numpy as np
        from lkfmu.scenario import resolve_scenario

        self.np = np
        self.params = resolve_scenario("iso3888_15").vehicle
        self.values = {name: default for name, (_, _, default) in PARAMETERS.items()}
        self.values |= {"steering_angle": 0.0, "brake_ratio": 0.0}
        self.state = self.start_state()
        self.register_units([Unit("m", m=1), Unit("s", s=1), Unit("kg", kg=1), Unit("deg", rad=1, factor=DEG),
                             Unit("km/h", m=1, s=-1, factor=KMH), Unit("deg/s", rad=1, s=-1, factor=DEG)])
        self.register_variable(Float64("time", causality=Fmi3Causality.independent,
                                       variability=Fmi3Variability.continuous, unit="s"))
        for name, (causality, unit, factor) in SIGNALS.items():
            extra = {"unit": unit} if unit else {}
            if causality == "input":
                self.register_variable(Float64(name, causality=Fmi3Causality.input, variability=Fmi3Variability.continuous,
                                               getter=lambda n=name: self.values[n],
                                               setter=lambda v, n=name: self.values.__setitem__(n, v), **extra))
            else:
                i = STATE.index(name)
                self.register_variable(Float64(name, causality=Fmi3Causality.output,
                                               variability=Fmi3Variability.continuous, initial=Fmi3Initial.exact,
                                               getter=lambda i=i, f=factor: float(self.state[i]) / f, **extra))
        for name, (unit, factor, default) in PARAMETERS.items():
            self.register_variable(Float64(name, causality=Fmi3Causality.parameter, variability=Fmi3Variability.fixed,
                                           initial=Fmi3Initial.exact, unit=unit, getter=lambda n=name: self.values[n],
                                           setter=lambda v, n=name: self.values.__setitem__(n, v)))

    def start_state(self):
        return self.np.array([self.values[n] * PARAMETERS[n][1] for n in ("x0", "y0", "yaw0", "vx0", "vy0", "r0")])

    def exit_initialization_mode(self):
        self.state = self.start_state()
        self.params = self.params._replace(m=self.values["mass"])

    def do_step(self, current_time, step_size):
        from lkfmu.vehicle import plant_step, plant_substeps

        n = plant_substeps(step_size, self.values["max_step"])
        for _ in range(n):
            self.state = plant_step(self.state, self.values["steering_angle"] * DEG, self.values["brake_ratio"],
                                    step_size / n, self.params)
        return True
'''
VEHICLE_MAP = ("steering_angle=delta,brake_ratio=beta,pos_x=X,pos_y=Y,yaw=psi,speed_x=vx,speed_y=vy,yaw_rate=r,"
               "x0=initial.x,y0=initial.y,yaw0=initial.psi,vx0=initial.vx,vy0=initial.vy,r0=initial.r,"
               "mass=vehicle.m,max_step=simulation.step")


@pytest.fixture(scope="module")
def renamed_vehicle(tmp_path_factory):
    """The foreign vehicle FMU (FMI 3.0), with the C-host shim (which also mends pythonfmu3's exit)."""
    from pythonfmu3 import FmuBuilder

    import lkfmu
    from lkfmu.fmu.build import _add_c_host_shim, c_compiler

    folder = tmp_path_factory.mktemp("renamed")
    script = folder / "renamed_vehicle.py"
    script.write_text(RENAMED_VEHICLE)
    FmuBuilder.build_FMU(script, dest=folder, project_files=[Path(lkfmu.__file__).parent], needsExecutionTool=False,
                         canHandleVariableCommunicationStepSize=True)
    fmu = folder / "RenamedVehicle.fmu"
    if c_compiler():
        _add_c_host_shim(fmu, "RenamedVehicle", 3)
    return fmu


def test_a_renamed_vehicle_fmu_in_other_units_runs_as_ours_from_the_scenarios_start(fmi2_fmus, renamed_vehicle,
                                                                                    tmp_path):
    from harness.cosim import CosimOptions, cosimulate, parse_vehicle_map
    from lkfmu.simulation import COMPLETED

    scenario = resolve_scenario("iso3888_15")
    runs = []
    for vehicle, mapping in ((fmi2_fmus["VehicleDynamics"], None), (renamed_vehicle, parse_vehicle_map(VEHICLE_MAP))):
        options = CosimOptions(fmi2_fmus["LaneKeepingController"], vehicle, tmp_path / "cache", vehicle_map=mapping,
                               stop_time=0.6)
        runs.append(cosimulate(scenario, options))
    assert [run.status for run in runs] == [COMPLETED, COMPLETED]
    ours, theirs = (np.array([[row[k] for k in STATE_NAMES] for row in run.trace.steps]) for run in runs)
    assert list(theirs[0]) == pytest.approx(list(scenario.initial_state), abs=1e-12)  # x = -25, vx = 15 m/s (54 km/h)
    assert ours.shape == theirs.shape and np.max(np.abs(ours - theirs)) < 1e-6  # deg, km/h back and forth
    warnings = [text for _, level, text in runs[1].trace.events if level == "warn"]
    lacking = {f"vehicle.{key}" for key in ("jz", "lf", "lr", "wt", "mu", "c_alpha", "fz_front", "fz_rear",
                                            "front_overhang", "rear_overhang")}
    assert {text.split("has no parameter ")[1].split(":")[0] for text in warnings} == lacking
    assert not [text for _, level, text in runs[0].trace.events if level == "warn"]



def test_a_foreign_vehicle_fmu_is_refused_where_the_scenario_asks_for_another_car_or_sensors(
        fmi2_fmus, renamed_vehicle, tmp_path):
    """[plant], [sensors] and [actuators] are parameters of our vehicle FMU: a foreign one cannot
    apply them, and a run that ignored them would claim conditions it was not tested under."""
    from harness.cosim import CosimOptions, cosimulate, parse_vehicle_map
    from harness.fmu_unit import HarnessError
    from lkfmu.scenario import resolve_scenario_path

    source = resolve_scenario_path("table4").read_text()
    scenario_file = tmp_path / "noisy.toml"
    scenario_file.write_text(source + '\n[sensors.y]\nnoise = 0.05\n\n[plant]\nmu = 0.7\n')
    options = CosimOptions(fmi2_fmus["LaneKeepingController"], renamed_vehicle, tmp_path / "cache",
                           vehicle_map=parse_vehicle_map(VEHICLE_MAP), stop_time=0.2)
    with pytest.raises(HarnessError, match=r"cannot apply the scenario's \[plant\], \[sensors\]"):
        cosimulate(resolve_scenario(str(scenario_file)), options)

def test_a_vehicle_without_vy_and_r_is_refused_naming_what_the_kind_needs(fmi2_fmus, tmp_path):
    from harness.cosim import CosimOptions, cosimulate, parse_vehicle_map
    from harness.fmu_unit import HarnessError

    options = CosimOptions(fmi2_fmus["LaneKeepingController"], fmi2_fmus["VehicleDynamics"], tmp_path / "cache",
                           vehicle_map=parse_vehicle_map("lateral_speed=vy,yaw_rate=r"), stop_time=0.1)
    with pytest.raises(HarnessError) as raised:
        cosimulate(resolve_scenario("table4"), options)
    message = str(raised.value)
    assert "lacks what the harness connects: output vy (lateral_speed), output r (yaw_rate)" in message
    assert "controller kind 'paper' predicts with the 3-DOF model from the whole state, it needs vy, r" in message
    with pytest.raises(HarnessError, match="'speed' is none of ours"):
        parse_vehicle_map("v=speed")
    with pytest.raises(HarnessError, match="is not NAME=OURS"):
        parse_vehicle_map("steering_angle")
    with pytest.raises(HarnessError, match="delta is mapped twice"):
        parse_vehicle_map("a=delta,b=delta")
    with pytest.raises(HarnessError, match=r"steering_angle is mapped to two of ours \(delta, beta\)"):
        parse_vehicle_map("steering_angle=delta,steering_angle=beta")


def test_the_cli_maps_names_and_builds_no_vehicle_fmu_of_its_own(renamed_vehicle, tmp_path):
    fmu_dir, out = tmp_path / "fmus", tmp_path / "run"
    done = subprocess.run([sys.executable, "-m", "harness.cli", "run", "iso3888_15", "--vehicle-fmu",
                           str(renamed_vehicle), "--vehicle-map", VEHICLE_MAP, "--fmu-dir", str(fmu_dir), "--can",
                           "none", "--stop-time", "0.6", "--out", str(out)], capture_output=True, text=True,
                          timeout=900, env={**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])})
    assert done.returncode == 0, done.stderr[-3000:]
    assert sorted(p.name for p in fmu_dir.glob("*.fmu")) == ["LaneKeepingController.fmu"]
    events = (out / "events.log").read_text()
    assert "has no parameter vehicle.jz" in events and "starts elsewhere" not in events
