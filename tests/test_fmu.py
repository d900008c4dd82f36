"""The FMUs: build, validation, FMI life cycle, errors, self-containment, co-simulation."""

import json
import os
import subprocess
import sys
import textwrap
import zipfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from csvfiles import read_rows
from harness.cosim import CosimOptions, cosimulate
from harness.fmu_unit import FmuUnit, HarnessError
from lkfmu.control import make_controller
from lkfmu.fmu.build import is_stale
from lkfmu.scenario import resolve_scenario, shipped_scenarios
from lkfmu.simulation import COMPLETED, run_closed_loop
from lkfmu.vehicle import STATE_NAMES



@pytest.fixture(scope="module")
def fmus(fmi2_fmus, tmp_path_factory):
    return {**fmi2_fmus, "cache": tmp_path_factory.mktemp("extracted")}


def _model(path):
    with zipfile.ZipFile(path) as archive:
        return ET.fromstring(archive.read("modelDescription.xml")), archive.namelist()


def _unit(fmus, name, instance="u"):
    return FmuUnit(fmus[name], instance, fmus["cache"])


def test_both_fmus_validate_and_declare_what_hosts_need(fmus):
    modules = set()
    for name in ("LaneKeepingController", "VehicleDynamics"):
        assert validate_fmu(str(fmus[name])) == []
        root, files = _model(fmus[name])
        cs = root.find("CoSimulation")
        assert cs.get("needsExecutionTool") == "false"
        assert cs.get("canGetAndSetFMUstate") == "true" and cs.get("canSerializeFMUstate") == "true"
        experiment = root.find("DefaultExperiment")
        assert float(experiment.get("stopTime")) == 2.0 and float(experiment.get("stepSize")) == 0.001
        for variable in root.iter("ScalarVariable"):
            assert variable.get("description"), variable.get("name")
            kind = next(iter(variable)).tag
            if kind in ("Integer", "Boolean"):
                assert variable.get("variability") in ("fixed", "discrete")
            if variable.get("causality") == "parameter" and kind == "Real":
                assert "[" in variable.get("description"), variable.get("name")  # states its unit
        assert "resources/lkfmu/vehicle.py" in files and "resources/requirements.txt" in files
        with zipfile.ZipFile(fmus[name]) as archive:
            modules.add(archive.read("resources/slavemodule.txt").decode().strip())
            assert json.loads(archive.read("resources/lkfmu_build.json"))["fmu"] == name
        assert not is_stale(fmus[name])
    assert len(modules) == 2


def test_controller_parameters_cover_road_obstacles_weights_bounds_and_vehicle(fmus):
    root, _ = _model(fmus["LaneKeepingController"])
    names = {v.get("name") for v in root.iter("ScalarVariable")}
    assert {"scenario", "road.type", "road.k", "road.lane_width", "road.track", "obstacle[1].x0",
            "obstacle[4].box_width", "controller.p1", "controller.p4", "controller.delta_min",
            "controller.beta_max", "controller.vmax", "controller.n_divisions", "vehicle.m",
            "vehicle.c_alpha", "controller.kind", "mpc.period", "mpc.horizon", "mpc.intervals",
            "mpc.w_lateral", "mpc.steering_rate_limit"} <= names
    assert {"X", "Y", "psi", "vx", "vy", "r", "delta", "beta", "dt", "cost_slip", "tlc", "ttc",
            "alpha_front_predicted", "solver_status", "next_sample_time"} <= names


MPC_SCENARIO = str(Path(__file__).parent / "data" / "mpc_table4.toml")  # controller.kind = "mpc"


@pytest.mark.parametrize("name", [n for n in shipped_scenarios() if resolve_scenario(n).kind == "paper"]
                         + [MPC_SCENARIO])
def test_cosimulation_agrees_with_the_in_process_run(fmus, name):
    scenario = resolve_scenario(name)
    options = CosimOptions(fmus["LaneKeepingController"], fmus["VehicleDynamics"], fmus["cache"])
    cosim, direct = cosimulate(scenario, options), run_closed_loop(scenario)
    assert cosim.status == direct.status == COMPLETED
    # the vehicle FMU takes each sample in one doStep of the in-process loop's RK4 steps: to the bit
    for column in ("time", *STATE_NAMES, "delta", "beta"):
        assert np.array_equal(cosim.trace.column(column), direct.trace.column(column)), column
    assert [s["delta"] for s in cosim.trace.samples] == [s["delta"] for s in direct.trace.samples]


def _drive(unit, steps, h=0.01):
    """Step a controller FMU alone on a fixed state; its outputs per step."""
    state = dict(zip(STATE_NAMES, [0.01, -1.0, 0.0, 10.0, 1.0, 0.0]))
    out = []
    t = 0.0
    for _ in range(steps):
        unit.set(state)
        out.append(unit.get_reals(["delta", "beta", "dt", "cost"]))
        unit.fmu.doStep(t, h)
        t += h
        state["Y"] += 0.01
    return out


@pytest.mark.parametrize("start, command", [({}, (0.03, -0.2)),  # Table 4's car, steered and braked
                                            ({"initial.vx": 0.6}, (0.0, -0.9))])  # braked to rest within
def test_a_vehicle_step_of_20_ms_equals_20_steps_of_1_ms_bit_for_bit(fmus, start, command):
    """One doStep of 20 ms integrates the 20 RK4 steps of 1 ms that 20 doSteps take (the plant's
    own `plant_steps`), and `step_states` holds each step's state exactly; a host that steps every
    1 ms sees one row, its outputs."""
    from lkfmu.fmu.vehicle import STEP_STATES, decode_states
    from lkfmu.offnominal import plant_vehicle
    from lkfmu.vehicle import plant_steps

    long, short = _unit(fmus, "VehicleDynamics", "long"), _unit(fmus, "VehicleDynamics", "short")
    try:
        for unit in (long, short):
            unit.start(0.0, 2.0, start)
            unit.set_reals(("delta", "beta"), command)
        initial = np.array(long.get_reals(STATE_NAMES))
        assert decode_states(long.get_strings([STEP_STATES])[0]).shape == (0, 6)  # before the first doStep
        long.do_step(0.0, 0.02)
        block = decode_states(long.get_strings([STEP_STATES])[0])
        rows = []
        for k in range(20):
            short.do_step(k * 0.001, 0.02 / 20)
            rows.append(short.get_reals(STATE_NAMES))
            assert decode_states(short.get_strings([STEP_STATES])[0]).tolist() == [rows[-1]]
        assert block.tolist() == rows and long.get_reals(STATE_NAMES) == rows[-1]
        expected, error = plant_steps(initial, *command, 0.02, 20, plant_vehicle(resolve_scenario("table4").data))
        assert error is None and expected.tolist()[:len(expected)] == rows[:len(expected)]
        if start:  # it came to rest: the rows after are the state at rest
            assert len(expected) < 20 and rows[-1] == expected.tolist()[-1] and rows[-1][3] == 0.0
    finally:
        long.close()
        short.close()


def test_reset_gives_the_same_run_again(fmus):
    unit = _unit(fmus, "LaneKeepingController")
    try:
        unit.start(0.0, 2.0, {})
        first = _drive(unit, 10)
        unit.fmu.reset()
        unit.fmu.setupExperiment(startTime=0.0)
        unit.fmu.enterInitializationMode()
        unit.fmu.exitInitializationMode()
        assert _drive(unit, 10) == first
    finally:
        unit.close()


def test_several_instances_in_one_process_are_independent(fmus):
    a, b, c = (_unit(fmus, "LaneKeepingController", n) for n in "abc")
    try:
        a.start(0.0, 2.0, {})
        b.start(0.0, 2.0, {"controller.vmax": 5.0})
        c.start(0.0, 2.0, {})
        runs = {"a": [], "b": [], "c": []}
        state = dict(zip(STATE_NAMES, [0.01, -1.0, 0.0, 10.0, 1.0, 0.0]))
        for step in range(8):
            for key, unit in (("a", a), ("b", b), ("c", c)):
                unit.set(state)
                runs[key].append(unit.get_reals(["delta", "beta"]))
                unit.fmu.doStep(step * 0.01, 0.01)
        assert runs["a"] == runs["c"]
        assert runs["a"] != runs["b"]
        assert runs["b"][0][1] < runs["a"][0][1]  # lower vmax, harder braking
    finally:
        for unit in (a, b, c):
            unit.close()


@pytest.mark.parametrize("name", ["LaneKeepingController", "VehicleDynamics"])
def test_fmu_state_get_set_and_serialise(fmus, name):
    unit = _unit(fmus, name)
    inputs = STATE_NAMES if name == "LaneKeepingController" else ("delta", "beta")
    outputs = ["delta", "beta", "cost"] if name == "LaneKeepingController" else ["X", "Y", "vx", "r"]
    try:
        unit.start(0.0, 2.0, {})

        def advance(t0, n):
            values = []
            for k in range(n):
                if name == "VehicleDynamics":
                    unit.set({"delta": 0.02 * (k % 3), "beta": 0.1})
                else:
                    unit.set(dict(zip(inputs, [k * 0.1, -0.5 + 0.05 * k, 0.0, 9.0, 0.2, 0.0])))
                values.append(unit.get_reals(outputs))
                unit.fmu.doStep(t0 + k * 0.01, 0.01)
            return values

        advance(0.0, 5)
        saved = unit.fmu.getFMUstate()
        blob = unit.fmu.serializeFMUstate(saved)
        after = advance(0.05, 6)
        unit.fmu.setFMUstate(saved)
        assert advance(0.05, 6) == after
        unit.fmu.setFMUstate(unit.fmu.deSerializeFMUstate(blob))
        assert advance(0.05, 6) == after
        unit.fmu.freeFMUstate(saved)
    finally:
        unit.close()


def test_risk_outputs_read_late_are_the_latest_samples_with_every_sample_assessed_in_turn():
    """The controller computes a sample's risk figures when one is read: read only after the
    fifth sample they are what a RiskMonitor of its own gives for the fifth state after
    assessing the four before (the closest point searched from the last one's), the same as
    read at every sample; and an FMU state saved before any read holds them."""
    from lkfmu.fmu.controller import ControllerModel
    from lkfmu.fmu.model import finite_or_large
    from lkfmu.risk import RiskMonitor

    scenario = resolve_scenario("table4")
    states = [scenario.initial_state + [2.0 * k, 0.3 * k, 0.02 * k, 0.0, 0.1, 0.0] for k in range(5)]
    risk_names = ("tlc", "ttc", "obstacle_clearance", "lane_clearance", "lane_departure_warning", "collision_warning")

    def run(read_each: bool):
        model = ControllerModel(lambda message, level: None)
        model.enter_initialization_mode()
        model.exit_initialization_mode()
        for state in states:
            model.inputs = dict(zip(STATE_NAMES, state))
            model.time = model.outputs["next_sample_time"]
            model.decide()
            if read_each:
                model.output("tlc")
        saved = model.get_state()["outputs"]
        return [model.output(name) for name in risk_names], [saved[name] for name in risk_names]

    monitor = RiskMonitor(scenario.road, scenario.vehicle, scenario.tlc_warning, scenario.ttc_warning)
    risk = [monitor.assess(state) for state in states][-1]
    expected = [finite_or_large(risk.tlc), finite_or_large(risk.ttc), finite_or_large(risk.obstacle_clearance),
                risk.lane_clearance, risk.lane_departure_warning, risk.collision_warning]
    assert risk.tlc < 1e9 and risk.lane_clearance != 0.0  # figures that tell the states apart
    assert run(read_each=False) == run(read_each=True) == (expected, expected)


@pytest.mark.parametrize("parameters, words", [
    ({"controller.vmax": -1.0}, ["controller.vmax", "out of range"]),
    ({"controller.n_divisions": 0}, ["controller.n_divisions"]),
    ({"road.type": "spiral"}, ["road.type", "parabolic"]),
    ({"scenario": "no_such_scenario"}, ["no_such_scenario"]),
    ({"controller.delta_min": 0.05, "controller.delta_max": -0.05}, ["controller.delta_bounds", "lower bound"]),
    ({"obstacle[1].epsilon": 5.0}, ["obstacle[1]", "eq. 15"]),
    ({"obstacle[2].shape": "smooth", "obstacle[2].x0": 30.0, "obstacle[2].xe": 40.0,
      "obstacle[2].epsilon": 0.2, "obstacle[2].box_length": 2.0}, ["obstacle[2].box_", "out of range"]),
])
def test_bad_parameters_are_errors_naming_the_variable(fmus, parameters, words):
    unit = _unit(fmus, "LaneKeepingController")
    try:
        with pytest.raises(HarnessError) as caught:
            unit.start(0.0, 2.0, parameters)
        logged = " ".join(message for level, message in unit.messages if level in ("error", "fatal"))
        for word in words:
            assert word in logged and word in str(caught.value), logged
    finally:
        unit.close()


def test_obstacle_parameters_build_the_scenario_obstacles(fmus):
    unit = _unit(fmus, "LaneKeepingController")
    try:
        unit.start(0.0, 2.0, {"scenario": "straight_6", "obstacle[1].shape": "rough",
                              "obstacle[1].x0": 10.0, "obstacle[1].xe": 16.0, "obstacle[1].epsilon": 0.5})
        state = dict(zip(STATE_NAMES, [11.0, 0.0, 0.0, 6.0, 0.0, 0.0]))
        unit.set(state)
        deviation_cost = unit.get_reals(["cost_position"])[0]
        assert deviation_cost > 0  # on the centre line but 1/3 of the way up the 0.5 m detour
    finally:
        unit.close()


@pytest.mark.parametrize("name, inputs, words", [
    ("LaneKeepingController", {"vx": -2.0}, ["vx", "Assumption 4"]),
    ("LaneKeepingController", {"Y": float("nan")}, ["Y", "finite"]),
    ("VehicleDynamics", {"beta": 1.0}, ["beta", "eq. 13"]),
])
def test_a_state_outside_the_domain_is_refused_naming_it(fmus, name, inputs, words):
    unit = _unit(fmus, name)
    try:
        unit.start(0.0, 2.0, {})
        t = unit.get_reals(["next_sample_time"])[0] if name == "LaneKeepingController" else 0.01
        unit.fmu.doStep(0.0, t)  # the controller's first sample, from its valid start values
        unit.set(inputs)
        with pytest.raises(FMICallException) as caught:
            unit.fmu.doStep(t, 0.01)
        assert caught.value.status == 2  # fmi2Discard
        logged = " ".join(message for level, message in unit.messages if level == "error")
        for word in words:
            assert word in logged, logged
    finally:
        unit.close()


def test_the_first_sample_waits_for_a_state_in_the_domain(fmus):
    """fmpy.ssp's master gives every input 0 in its first step: the controller holds 0, 0."""
    unit = _unit(fmus, "LaneKeepingController")
    try:
        unit.start(0.0, 2.0, {})
        unit.set(dict.fromkeys(STATE_NAMES, 0.0))
        unit.fmu.doStep(0.0, 0.01)
        assert unit.get_reals(["delta", "beta"]) == [0.0, 0.0]
        assert unit.get_integers(["sample"]) == [-1]
        assert any(level == "warning" and "vx" in message for level, message in unit.messages)
        state = dict(zip(STATE_NAMES, [0.01, -1.0, 0.0, 10.0, 1.0, 0.0]))
        unit.set(state)
        unit.fmu.doStep(0.01, 0.01)
        assert unit.get_integers(["sample"]) == [0]
        reference = make_controller(resolve_scenario("table4")).step(np.array(list(state.values())))
        assert unit.get_reals(["delta", "beta", "dt"]) == [reference.delta, reference.beta, reference.dt]
    finally:
        unit.close()


def test_external_vehicle_fmu_is_matched_by_names(fmus):
    options = CosimOptions(fmus["LaneKeepingController"], fmus["LaneKeepingController"], fmus["cache"])
    with pytest.raises(HarnessError, match="lacks.*input delta.*output X"):
        cosimulate(resolve_scenario("table4"), options)


def test_the_fmu_runs_without_the_lkfmu_package_installed(fmus, tmp_path):
    """In a fresh interpreter where `import lkfmu` fails, the FMU runs the copy it carries."""
    script = textwrap.dedent(f"""
        import sys
        # hide an editable install of lkfmu (its finder and its path hook)
        sys.meta_path[:] = [f for f in sys.meta_path if not getattr(f, "__module__", "").startswith("__editable__")]
        sys.path[:] = [p for p in sys.path if "__editable__" not in p]
        try:
            import lkfmu
            raise SystemExit("lkfmu is importable: the test proves nothing")
        except ImportError:
            pass
        from fmpy import simulate_fmu
        result = simulate_fmu({str(fmus["LaneKeepingController"])!r}, stop_time=0.05, step_size=0.01,
                              start_values={{"vx": 10.0, "Y": -1.0, "vy": 1.0}},
                              output=["delta", "beta", "dt"])
        import lkfmu
        print(lkfmu.__file__)
        print(float(result["delta"][-1]), float(result["dt"][-1]))
    """)
    done = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True,
                          timeout=600, env={**os.environ, "PYTHONPATH": ""})
    assert done.returncode == 0, done.stderr[-3000:]
    location, values = done.stdout.strip().splitlines()[-2:]
    assert "resources" in location and "/lkfmu/" in location
    delta, dt = map(float, values.split())
    assert -0.06 <= delta <= 0.06 and 0.0 < dt <= 0.04


def test_run_options_step_stop_time_and_an_external_vehicle_fmu(fmus, tmp_path):
    from harness.cli import main

    out = tmp_path / "run"
    assert main(["run", "straight_3", "--out", str(out), "--fmu-dir", str(fmus["LaneKeepingController"].parent),
                 "--can", "none", "--step", "0.0005", "--stop-time", "1.0", "--no-recording", "--quiet",
                 "--vehicle-fmu", str(fmus["VehicleDynamics"])]) == 0
    evaluation = json.loads((out / "evaluation.json").read_text())
    assert evaluation["metrics"]["simulated_time"] == pytest.approx(1.0)
    samples = read_rows(out / "samples.csv")
    assert max(float(row["dt"]) for row in samples) <= 1.0 / 75 + 1e-12  # dt_max = t_end / N_d
    times = [float(row["time"]) for row in read_rows(out / "timeseries.csv")]
    assert max(b - a for a, b in zip(times, times[1:])) <= 0.0005 + 1e-12
    assert main(["run", "straight_3", "--vehicle-fmu", str(tmp_path / "missing.fmu"),
                 "--fmu-dir", str(fmus["LaneKeepingController"].parent), "--out", str(tmp_path / "x")]) == 2
