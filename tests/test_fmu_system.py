"""The closed loop as system files: the SSP in fmpy.ssp and the OSP system structure in libcosim,
each compared with `lkfmu run --can none` of the same scenario.

Both engines are fixed-step Jacobi masters: every FMU steps on the inputs of the previous
communication point, so the command reaches the vehicle one step (h = simulation.step = 1 ms)
late, and the controller's samples start at the first communication point at or after their
end, up to one step late, where lkfmu's master steps to each sample's end exactly. fmpy.ssp also
gives the controller zero inputs in its first step (the first sample waits for a valid state,
one step). A command applied up to 2 h late changes a velocity by at most 2 h times its largest
rate (braking at beta = -0.99 with the paper's loads: 46 m/s^2, so 0.09 m/s in vx; steering at
its bound: about 10 m/s^2 lateral, 0.02 m/s in vy; about 5 rad/s^2 in r), and a position or the
heading by that over the 0.3 s compared (Table 4's transient towards the line, steering at its
bounds, samples up to 40 ms long): TOLERANCE. The two executions of each engine in one process
must agree exactly.
"""

import shutil

import numpy as np
import pytest

from fmpy.ssp.ssd import read_ssv
from lkfmu.control import make_controller
from lkfmu.fmu.system import OSP_FILE, SSP_FILE, write_osp, write_ssp
from lkfmu.scenario import resolve_scenario
from lkfmu.vehicle import STATE_NAMES
from test_fmu_hosts import last_json, run_host

SCENARIO, STOP_TIME, STEP = "table4", 0.3, 0.001
TOLERANCE = {"vx": 2 * STEP * 46.0, "vy": 2 * STEP * 10.0, "r": 2 * STEP * 5.0}  # m/s, rad/s
TOLERANCE |= {"X": TOLERANCE["vx"] * STOP_TIME, "Y": TOLERANCE["vy"] * STOP_TIME, "psi": TOLERANCE["r"] * STOP_TIME}


@pytest.fixture(scope="module")
def system(fmi2_fmus, tmp_path_factory):
    folder = tmp_path_factory.mktemp("system")
    fmus = {name: shutil.copy(path, folder) for name, path in fmi2_fmus.items()}
    return {"ssp": write_ssp(folder, fmus, SCENARIO), "osp": write_osp(folder, SCENARIO), "folder": folder}


@pytest.fixture(scope="module")
def reference(system):
    """`lkfmu run table4 --can none`: time and state per plant step."""
    from harness.cli import main

    out = system["folder"] / "run"
    assert main(["run", SCENARIO, "--out", str(out), "--fmu-dir", str(system["folder"]), "--can", "none",
                 "--no-recording", "--quiet"]) == 0
    table = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True)
    return {name: table[name] for name in ("time", *STATE_NAMES)}


def _deviation(run: dict, reference: dict) -> dict:
    """Largest |run - reference| per state over the run's times (the reference interpolated)."""
    times = np.array(run["time"])
    return {name: float(np.max(np.abs(np.array(run[name]) - np.interp(times, reference["time"], reference[name]))))
            for name in STATE_NAMES}


def _check(runs, reference):
    assert runs[0] == runs[1]  # the second execution in the same process gives the same run
    run = runs[0]
    assert run["time"][0] <= STEP and run["time"][-1] == pytest.approx(STOP_TIME, abs=STEP)
    deviation = _deviation(run, reference)
    for name, bound in TOLERANCE.items():
        assert deviation[name] <= bound, (name, deviation)
    return deviation


LIBCOSIM_HOST = """
    import json, sys
    from libcosimpy.CosimEnums import CosimVariableType
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver
    log_output_level(CosimLogLevel.WARNING)  # libcosim logs to stdout
    osp, stop_time, names = sys.argv[1], float(sys.argv[2]), sys.argv[3].split(",")
    runs = []
    for _ in range(2):  # two executions in a row: libcosim deletes each one's unzip folders
        execution = CosimExecution.from_osp_config_file(osp)
        vehicle = execution.slave_index_from_instance_name("vehicle")
        refs = {v.name.decode(): v.reference for v in execution.slave_variables(vehicle)}
        observer = CosimObserver.create_time_series()
        execution.add_observer(observer)
        for name in names:
            observer.start_time_series(vehicle, refs[name], CosimVariableType.REAL)
        assert execution.simulate_until(int(round(stop_time * 1e9)))
        run = {}
        for name in names:
            times, _, values = observer.time_series_real_samples(vehicle, refs[name], 0, 100000)
            run["time"], run[name] = [t * 1e-9 for t in times], list(values)
        runs.append(run)
        del execution
    print(json.dumps(runs))
"""


def test_libcosim_runs_the_osp_system_structure_twice_like_lkfmu_run(system, reference, tmp_path):
    done = run_host(LIBCOSIM_HOST, system["osp"], STOP_TIME, ",".join(STATE_NAMES), cwd=tmp_path)
    _check(last_json(done), reference)


FMPY_SSP_HOST = """
    import json, sys
    from fmpy.ssp.simulation import simulate_ssp
    from fmpy.ssp.ssd import ParameterSet, read_ssv
    ssp, stop_time, step, names = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), sys.argv[4].split(",")
    # fmpy.ssp applies no parameter binding and sets no String variable: pass the bound values it can
    parameters = ParameterSet(name="scenario")
    for component in ("controller", "vehicle"):
        for parameter in read_ssv(ssp, resource=f"resources/{component}.ssv").parameters:
            if parameter.type != "String":
                parameter.name = f"{component}.{parameter.name}"
                parameters.parameters.append(parameter)
    runs = []
    for _ in range(2):
        result = simulate_ssp(ssp, stop_time=stop_time, step_size=step, parameter_set=parameters)
        # each row holds the values at the end of the step that starts at its time
        runs.append({"time": [float(t) + step for t in result["time"]],
                     **{name: [float(v) for v in result[f"vehicle.{name}"]] for name in names}})
    print(json.dumps(runs))
"""


def test_fmpy_simulates_the_ssp_twice_like_lkfmu_run(system, reference, tmp_path):
    done = run_host(FMPY_SSP_HOST, system["ssp"], STOP_TIME, STEP, ",".join(STATE_NAMES), cwd=tmp_path)
    _check(last_json(done), reference)


def test_the_system_files_carry_the_scenario_and_its_connections(system):
    import xml.etree.ElementTree as ET

    values = {p.name: p.value for p in read_ssv(str(system["ssp"]), resource="resources/controller.ssv").parameters}
    assert values["scenario"] == SCENARIO and float(values["controller.vmax"]) == 9.5  # table4.toml
    assert float(values["obstacle[1].epsilon"]) == 0.1 and "obstacle[2].shape" not in values
    root = ET.parse(system["osp"]).getroot()
    ns = {"osp": root.tag[1:].split("}")[0]}
    pairs = {(c[0].get("simulator"), c[0].get("name"), c[1].get("simulator"), c[1].get("name"))
             for c in root.iterfind("osp:Connections/osp:VariableConnection", ns)}
    assert pairs == ({("vehicle", n, "controller", n) for n in STATE_NAMES}
                     | {("controller", n, "vehicle", n) for n in ("delta", "beta")})
    initial = {v.get("variable"): v[0].get("value")
               for v in root.iterfind("osp:Simulators/osp:Simulator[@name='vehicle']/osp:InitialValues/"
                                      "osp:InitialValue", ns)}
    assert float(initial["initial.y"]) == -1.0 and float(initial["initial.vy"]) == 1.0
    assert system["ssp"].name == SSP_FILE and system["osp"].name == OSP_FILE


LIBCOSIM_FIRST_SAMPLE_HOST = """
    import json, sys
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver
    log_output_level(CosimLogLevel.WARNING)  # libcosim logs to stdout
    execution = CosimExecution.from_osp_config_file(sys.argv[1])
    vehicle = execution.slave_index_from_instance_name("vehicle")
    controller = execution.slave_index_from_instance_name("controller")
    refs = {index: {v.name.decode(): v.reference for v in execution.slave_variables(index)}
            for index in (vehicle, controller)}
    execution.real_initial_value(vehicle, refs[vehicle]["initial.y"], -0.5)
    observer = CosimObserver.create_last_value()
    execution.add_observer(observer)
    assert execution.step(1)
    names = ["delta", "beta", "dt", "predicted.Y"]
    print(json.dumps(observer.last_real_values(controller, [refs[controller][n] for n in names])))
"""


def test_libcosim_hands_the_controller_the_initial_state_it_set(system, tmp_path):
    """libcosim propagates the vehicle's outputs in initialisation mode: with initial.y = -0.5
    set on the vehicle, the controller's first sample starts from Y = -0.5 (not table4's -1)."""
    done = run_host(LIBCOSIM_FIRST_SAMPLE_HOST, system["osp"], cwd=tmp_path)
    state = resolve_scenario(SCENARIO).initial_state.copy()
    state[1] = -0.5
    decision = make_controller(resolve_scenario(SCENARIO)).step(state)
    assert last_json(done) == [decision.delta, decision.beta, decision.dt, decision.predicted_state[1]]
