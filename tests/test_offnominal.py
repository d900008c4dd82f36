"""The car is not the model ([plant], [sensors], [actuators]: lkfmu/offnominal.py) in every path,
and the in-process controller node's feedback rules under a delayed or lost feedback message."""

import copy
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from harness.can.actuator import ActuatorLimits
from harness.can.loop import CanOptions
from harness.compare import ENVELOPE, scenario_data
from harness.cosim import CosimOptions, cosimulate
from lkfmu.evaluation import evaluate
from lkfmu.fmu.model import ParameterStore, schema_parameters
from lkfmu.offnominal import ActuatorModel, PlantModel, SensorModel
from lkfmu.scenario import load_scenario, resolve_scenario, scenario_from_data
from lkfmu.simulation import COMPLETED, run_closed_loop
from lkfmu.vehicle import STATE_NAMES, plant_substeps, simulate_hold

NO_SLEW = ActuatorLimits(max_steering_rate=1e6, max_braking_rate=1e6)  # only the DBC acts
OFF = Path(__file__).parent / "data" / "offnominal_table4.toml"  # every table, on table4's road


def _states(result) -> np.ndarray:
    return np.array([[row[k] for k in STATE_NAMES] for row in result.trace.steps])


def _sensors(**tables) -> SensorModel:
    data = copy.deepcopy(resolve_scenario("table4").data)
    for key, value in tables.items():
        if isinstance(value, dict):
            data["sensors"][key].update(value)
        else:
            data["sensors"][key] = value
    return SensorModel(data)


def test_noise_is_reproducible_by_seed_and_has_its_bias_and_deviation():
    def measured(seed):
        sensors = _sensors(seed=seed, y={"noise": 0.05, "bias": 0.1, "rate": 100.0})
        sensors.observe(0.0, np.zeros(6))
        return np.array([sensors.measure(k / 100.0)[1] for k in range(4000)])

    a, b, c = measured(7), measured(7), measured(8)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert abs(a.mean() - 0.1) < 4 * 0.05 / math.sqrt(4000) and a.std() == pytest.approx(0.05, rel=0.05)
    sensors = _sensors(seed=7, y={"noise": 0.05, "rate": 100.0})
    sensors.observe(0.0, np.zeros(6))
    assert sensors.measure(0.013)[1] == sensors.measure(0.019)[1]  # one sample of a 100 Hz sensor
    assert sensors.measure(0.013)[[0, 2, 3, 4, 5]].tolist() == [0.0] * 5  # the other states: ideal


def test_a_sensor_gives_the_state_of_its_last_sample_a_dead_time_ago():
    sensors = _sensors(delay=0.01, x={"delay": 0.02, "rate": 50.0})
    for k in range(201):  # a ramp observed every ms: x = t, psi = 2 t, measured as it goes
        t = k * 1e-3
        sensors.observe(t, np.array([t, 0.0, 2 * t, 10.0, 0.0, 0.0]))
        x, _, psi = sensors.measure(t)[:3]
        assert x == pytest.approx(max(0.0, math.floor(t * 50 + 1e-9) / 50 - 0.03), abs=1e-9), t
        assert psi == pytest.approx(2 * max(0.0, t - 0.01), abs=1e-9), t  # sensors.delay alone, continuous


def test_the_steering_follows_after_its_dead_time_through_its_lag():
    actuators = ActuatorModel(steering_lag=0.05, steering_dead_time=0.02, braking_lag=0.0)
    h, seen = 1e-3, []
    for k in range(200):
        seen.append(actuators.apply(k * h, 0.04, -0.3, h))
    delta = np.array([d for d, _ in seen])
    assert np.all(delta[:20] == 0.0)  # the command reaches the steering 20 ms late
    # from then on a first-order lag: 1 - exp(-(t - 0.02) / 0.05) of the command at t
    t = (np.arange(200) + 1) * h
    assert delta[20:] == pytest.approx(0.04 * (1 - np.exp(-(t[20:] - 0.02) / 0.05)), abs=1e-12)
    assert all(beta == -0.3 for _, beta in seen)  # braking_lag 0: the braking ratio as commanded


def test_the_plant_takes_the_friction_zone_under_its_cog():
    scenario = load_scenario(OFF)
    plant = PlantModel(scenario)
    mu_at = [plant.params_at(np.array([x, 0.005 * x**2, 0, 10, 0, 0])).mu for x in (2.0, 8.0, 13.0, 18.0)]
    assert mu_at == [1.0, 0.5, 1.0, 0.8]  # the car's own mu, the patch, between, the split
    assert plant.params.m == 2400.0 and scenario.vehicle.m == 2050.0  # the controller keeps [vehicle]
    assert scenario.controller.vehicle == scenario.vehicle == scenario.mpc.vehicle


def test_the_simulated_car_is_the_plant_and_the_controller_sees_its_sensors():
    """In-process: replaying the recorded commands through the [plant] car gives the trace's
    states, which the [vehicle] car does not; the evaluation says what the run was tested under."""
    scenario = load_scenario(OFF)
    result = run_closed_loop(scenario)
    assert result.status == COMPLETED
    samples = list(result.trace.samples)
    states = _states(result)
    plant = PlantModel(scenario)  # its own friction zones and actuators, fed the same commands
    state, replayed, t = scenario.initial_state, [scenario.initial_state], 0.0
    for sample in samples:
        duration = sample["dt_applied"]
        n = plant_substeps(duration, scenario.step)
        for i in range(n):
            state = plant.step(t + duration * i / n, state, sample["delta"], sample["beta"], duration / n)
            replayed.append(state)
        t += duration
    assert np.abs(np.array(replayed) - states).max() < 1e-9
    first = plant_substeps(samples[0]["dt_applied"], scenario.step)
    model_car = simulate_hold(scenario.initial_state, samples[0]["delta"], samples[0]["beta"],
                              samples[0]["dt_applied"], scenario.vehicle, scenario.step)
    assert np.abs(model_car - states[first]).max() > 1e-6  # the [vehicle] car would be elsewhere
    under = evaluate(result)["tested_under"]
    assert under["plant"] == {"m": 2400.0, "c_alpha": 70000.0, "patch": [5.0, 12.0, 0.5], "split": [15.0, 0.8]}
    assert under["sensors"]["y"] == {"noise": 0.02, "rate": 100.0} and under["sensors"]["seed"] == 3
    assert under["actuators"] == {"steering_lag": 0.03, "steering_dead_time": 0.01, "braking_lag": 0.02}
    assert evaluate(run_closed_loop(resolve_scenario("table4")))["tested_under"]["nominal"]


def test_the_vehicle_fmu_is_the_same_car_as_the_in_process_plant(fmi2_fmus, tmp_path):
    scenario = load_scenario(OFF)
    direct = run_closed_loop(scenario)
    cosim = cosimulate(scenario, CosimOptions(fmi2_fmus["LaneKeepingController"], fmi2_fmus["VehicleDynamics"],
                                              tmp_path))
    assert cosim.status == COMPLETED
    assert np.abs(_states(direct) - _states(cosim)).max() < 1e-9  # same car, same sensors, same samples
    bus = cosimulate(scenario, CosimOptions(fmi2_fmus["LaneKeepingController"], fmi2_fmus["VehicleDynamics"],
                                            tmp_path, can=CanOptions(state_over_can=True, limits=NO_SLEW)))
    assert bus.status == COMPLETED  # the feedback frames carry the sensed state, quantised by the DBC
    direct_figures, bus_figures = evaluate(direct)["metrics"], evaluate(bus)["metrics"]
    for key in ("rms_lateral_deviation", "max_lateral_deviation"):
        assert bus_figures[key] == pytest.approx(direct_figures[key], abs=0.02), key
    # Algorithm 1's braking is a flat direction of its cost (p3 = 0.1): the quantised state moves it
    assert bus_figures["final_speed"] == pytest.approx(direct_figures["final_speed"], abs=0.5)


def test_the_fmu_parameters_name_the_tables():
    names = {p.name for p in schema_parameters(("plant", "sensors", "actuators"))}
    assert {"plant.m", "plant.mu", "plant.patch_mu", "plant.split_station", "sensors.y.noise",
            "sensors.psi.rate", "sensors.delay", "actuators.steering_lag"} <= names
    store = ParameterStore("VehicleDynamics", schema_parameters(("plant", "sensors", "actuators")))
    store.set_scenario(str(OFF))
    assert store.value("plant.m") == 2400.0 and store.value("plant.jz") == 3344.0  # [vehicle]'s
    store.set("sensors.y.noise", 0.1)
    store.set("plant.patch_mu", 0.3)
    scenario = store.scenario()
    assert scenario.data["sensors"]["y"]["noise"] == 0.1 and scenario.data["plant"]["patch"] == [5.0, 12.0, 0.3]


def test_a_sweep_spec_varies_the_tables_by_dotted_path(tmp_path):
    from harness.sweep.spec import parse_spec

    text = (f'name = "t"\nscenario = "{OFF}"\n[vary]\n"plant.mu" = [0.5, 0.9]\n'
            '"sensors.y.noise" = [0.0, 0.1]\n"actuators.steering_lag" = [0.05]\n')
    sweep = parse_spec(text, "t.toml", tmp_path)
    assert len(sweep.cases) == 4
    assert {(c.data["plant"]["mu"], c.data["sensors"]["y"]["noise"]) for c in sweep.cases} == {
        (0.5, 0.0), (0.5, 0.1), (0.9, 0.0), (0.9, 0.1)}


def test_bad_tables_are_named():
    raw = tomllib.loads(OFF.read_text())
    for table, key, value, words in (("plant", "patch", [5.0, 1.0, 0.5], "plant.patch: end"),
                                     ("plant", "split", [5.0, 1.5], "plant.split[1]: mu"),
                                     ("sensors", "y", {"noise": -1.0}, "sensors.y.noise"),
                                     ("actuators", "steering_lag", 9.0, "actuators.steering_lag")):
        bad = copy.deepcopy(raw)
        bad[table][key] = value
        with pytest.raises(Exception, match=words.replace("[", r"\[").replace("]", r"\]")):
            scenario_from_data(bad, "bad.toml")


def test_the_envelope_conditions_are_the_issues():
    data, base, where = scenario_data("iso3888_15", "mpc", "mass +20 %, jz +30 %, mu 0.7, c_alpha -20 %")
    scenario = scenario_from_data(data, where, base)
    model = scenario.vehicle
    assert [scenario.data["plant"][k] for k in ("m", "jz", "mu", "c_alpha")] == pytest.approx(
        [1.2 * model.m, 1.3 * model.jz, 0.7, 0.8 * model.c_alpha])
    assert len(ENVELOPE) == 11 and scenario_data("iso3888_15", "paper")[0]["controller"]["kind"] == "paper"


def test_a_delayed_feedback_message_reaches_the_controller_and_a_lost_one_drops_the_request(fmi2_fmus, tmp_path):
    """ncap_lss_left_0_2 with VehicleMotion 20 ms late drifted 64 m off the lane (the delayed
    frames were released as the controller's own): now the controller decides from the newest
    complete set. With VehiclePose lost from 1 s on it drops its request (event, count)."""
    scenario = resolve_scenario("ncap_lss_left_0_2")
    options = dict(controller_fmu=fmi2_fmus["LaneKeepingController"], vehicle_fmu=fmi2_fmus["VehicleDynamics"],
                   cache=tmp_path)
    delayed = evaluate(cosimulate(scenario, CosimOptions(**options, can=CanOptions(
        state_over_can=True, faults=("delay:message=VehicleMotion,delay=0.02",)))))
    assert delayed["success"] and delayed["metrics"]["max_lateral_deviation"] < 1.0
    assert delayed["can"]["faults_injected"]["delay"] > 100 and delayed["can"]["feedback_accepted"] > 300
    lost = cosimulate(scenario, CosimOptions(**options, stop_time=2.0, can=CanOptions(
        state_over_can=True, faults=("drop:message=VehiclePose,start=1.0",))))
    report = lost.extra["can"]
    assert report["request_drops"]["stale_feedback"] == 1
    drops = [(t, text) for t, _, text in lost.trace.events if "request dropped (stale_feedback)" in text]
    assert len(drops) == 1 and 1.1 <= drops[0][0] <= 1.2 and "VehiclePose" in drops[0][1]


def test_compare_runs_each_condition_and_maps_them(tmp_path):
    from harness.compare import compare, plot_envelope

    rows = compare(["straight_3"], ["paper"], conditions=("nominal", "feedback delay 40 ms"))
    assert [(r["scenario"], r["condition"], r["kind"]) for r in rows] == [
        ("straight_3", "nominal", "paper"), ("straight_3", "feedback delay 40 ms", "paper")]
    assert rows[0]["verdict"] == "pass" and rows[0]["rms_deviation"] != rows[1]["rms_deviation"]
    png = plot_envelope(rows, tmp_path / "map.png", "paper")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_nodes_plant_is_the_same_car(tmp_path):
    """`lkfmu run --nodes` (ECU and plant processes on udp_multicast in a namespace of the
    test's own, on a 10x slowed clock): the plant steps the [plant] car and its feedback frames
    carry the sensed state; the evaluation agrees with the in-process run within what the bus
    explains (tests/test_nodes.py check_close_to_in_process), and says what it was tested under."""
    import json
    import subprocess
    import sys

    from conftest import require_tool
    from harness.cosim import with_overrides

    require_tool("unshare", "a network namespace of the test's own for udp_multicast (util-linux)")
    require_tool("ip", "the namespace's loopback and multicast route (iproute2)")
    repo = Path(__file__).parents[1]
    script = tmp_path / "run.sh"
    script.write_text(f"""set -u
ip link set lo up
ip route add 224.0.0.0/4 dev lo
cd {repo}
export PYTHONPATH={repo}${{PYTHONPATH:+:$PYTHONPATH}}
{sys.executable} -m harness.cli run {OFF} --nodes --can udp_multicast:239.74.163.3 --stop-time 1.0 --time-scale 10 \\
    --quiet --out {tmp_path}/run --fmu-dir {tmp_path}/fmu > {tmp_path}/run.out 2>&1
""")
    done = subprocess.run(["unshare", "-n", "sh", str(script)], capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, ((tmp_path / "run.out").read_text()[-3000:], done.stderr[-2000:])
    plant = json.loads((tmp_path / "run" / "plant" / "evaluation.json").read_text())
    reference = evaluate(run_closed_loop(with_overrides(load_scenario(OFF), stop_time=1.0)))
    assert plant["status"] == "completed" and plant["tested_under"] == reference["tested_under"]
    assert plant["tested_under"]["plant"]["m"] == 2400.0
    for key, tolerance in (("rms_lateral_deviation", 0.03), ("max_lateral_deviation", 0.03),
                           ("max_heading_error", 0.03), ("min_obstacle_clearance", 0.05)):
        assert plant["metrics"][key] == pytest.approx(reference["metrics"][key], abs=tolerance), key
