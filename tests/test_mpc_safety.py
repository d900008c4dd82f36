"""The NMPC when it cannot pass (issue 17): it stops short of a box that blocks the lane, never
speeds up past the reference, clears a box on low friction wherever Algorithm 1 does on the same
plant, and where the box is too close brakes fully; the verdict words and figures of each."""

import math
from pathlib import Path

import numpy as np
import pytest

from lkfmu.control.mpc.frenet import VX
from lkfmu.control.mpc.stopping import NoPassageBrake
from lkfmu.evaluation import SAMPLE_NAMES, STEP_NAMES, evaluate, format_verdict, verdict
from lkfmu.params import GRAVITY
from lkfmu.passage import box_room, collision_unavoidable
from lkfmu.scenario import load_scenario, load_scenario_tables, resolve_scenario_path, scenario_from_data
from lkfmu.simulation import COMPLETED, STOPPED, run_closed_loop

DATA = Path(__file__).parent / "data"


def _front_of(scenario) -> float:
    p = scenario.vehicle
    return scenario.initial_state[0] + p.lf + p.front_overhang


def _box_face(scenario) -> float:
    box = scenario.data["obstacles"][0]["box"]
    return box["station"] - 0.5 * box["length"]


@pytest.fixture(scope="module")
def blocked():
    scenario = load_scenario(DATA / "mpc_blocked_lane.toml")
    return scenario, run_closed_loop(scenario)


def test_the_blocked_lane_leaves_no_room_and_room_to_stop(blocked):
    """The box leaves 0.5 m beside it for a 1.63 m car; the stop from 15 m/s needs 11.6 m of the
    37.7 m to the box: only a stop avoids it, and physics allows one."""
    scenario, _ = blocked
    p, half = scenario.vehicle, scenario.road.lane_width / 2
    room = box_room(scenario.road, scenario.road.obstacles[0], p.wt, 0.0, half)
    assert room.left == pytest.approx(half - 1.25) and room.right == pytest.approx(half - 1.25)
    assert room.side == 0 and max(room.left, room.right) < p.wt
    v0, distance = scenario.initial_state[3], _box_face(scenario) - _front_of(scenario)
    assert v0**2 / (2 * p.mu * GRAVITY) < distance
    assert collision_unavoidable(scenario.road, p, scenario.initial_state, -0.99, 0.0) is None


def test_the_mpc_stops_short_of_a_box_that_blocks_the_lane(blocked):
    scenario, result = blocked
    trace = result.trace
    assert result.status == STOPPED
    assert trace.column("obstacle_clearance").min() > 0  # the footprint never touches the box
    assert trace.column("lane_clearance").min() >= 0  # and stays in the lane
    vmax = scenario.mpc.vmax
    assert trace.column("vx").max() <= vmax * (1 + 1e-3)  # never above the reference
    assert trace.column("vx")[-1] == 0.0 and trace.column("X")[-1] + scenario.vehicle.lf \
        + scenario.vehicle.front_overhang < _box_face(scenario)
    statuses = set(map(str, trace.column("status", "samples")))
    assert "braking_to_stop" in statuses
    texts = [text for _, level, text in trace.events if level == "warn"]
    assert any(text.startswith("no passage: braking to stop before blocking box") for text in texts)
    evaluation = evaluate(result)
    checks = {c["check"]: c for c in evaluation["verdict"]["checks"]}
    assert checks["completed"]["success"] and checks["obstacles"]["success"] and evaluation["success"]
    assert evaluation["verdict"]["collision_unavoidable"] is None


def test_a_stop_counts_as_completed_only_when_the_controller_braked_for_a_box(blocked):
    scenario, result = blocked
    steps = {name: result.trace.column(name) for name in STEP_NAMES}
    samples = {name: result.trace.column(name, "samples") for name in SAMPLE_NAMES}
    undeliberate = dict(samples, status=np.array(["converged"] * len(samples["status"])))
    assert not verdict(scenario, STOPPED, steps, undeliberate, result.trace.box_clearances)["checks"][0]["success"]
    assert verdict(scenario, STOPPED, steps, samples, result.trace.box_clearances)["checks"][0]["success"]
    assert verdict(scenario, COMPLETED, steps, undeliberate, result.trace.box_clearances)["checks"][0]["success"]


def test_no_traction_beyond_what_reaches_the_speed_reference():
    """At most the beta whose acceleration (eq. 6) takes an interval's starting speed to v_ref
    by its end, none at or above v_ref: the first interval's bound in the QP's box, the later
    intervals' traction cut from the solved plan."""
    scenario = load_scenario(DATA / "mpc_blocked_lane.toml")
    brake = NoPassageBrake(scenario.road, scenario.mpc, 0.0)
    n = 4
    xs = np.zeros((n + 1, 6))
    xs[:, VX] = [14.0, 15.0, 16.0, 14.9, 15.5]
    speed_ref = np.full(n + 1, 15.0)
    us = np.array([[0.0, 1.5], [0.0, 0.2], [0.0, -0.1], [0.0, 0.5]])
    lengths = np.full(n, 0.1)
    p = scenario.vehicle
    per_beta = p.mu * 2 * (p.fz_front + p.fz_rear) / p.m  # acceleration per unit beta, eq. 6
    lower, upper = np.full(2 * n, -2.0), np.full(2 * n, 2.0)
    brake.bound(xs, us, lengths, speed_ref, lower, upper)
    assert us[0, 1] + upper[1] == pytest.approx(1.0 / (per_beta * 0.1))  # 1 m/s short of v_ref
    assert np.all(upper[3::2] == 2.0) and np.all(upper[::2] == 2.0) and np.all(lower <= upper)
    brake.limit_plan(xs, us, lengths, speed_ref)
    assert us[:, 1] == pytest.approx([1.0 / (per_beta * 0.1), 0.0, -0.1, 0.1 / (per_beta * 0.1)])


def _table4(mu: float, kind: str):
    """table4's road and the paper's box at epsilon 0.5, 12 m/s, vehicle.mu = mu (issue 17)."""
    base = load_scenario_tables(resolve_scenario_path("table4"))
    data = {**base, "name": f"table4_mu_{mu}_{kind}", "vehicle": {**base["vehicle"], "mu": mu},
            "obstacles": [{**base["obstacles"][0], "epsilon": 0.5}],
            "initial": {**base["initial"], "vx": 12.0},
            "controller": {**base["controller"], "kind": kind, "vmax": 12.0},
            "evaluation": {"lane_tolerance": 0.1}}  # Table 4's start is 0.095 m beyond the edge
    return scenario_from_data(data)


@pytest.mark.parametrize("mu", [0.2, 0.3, 1.0])
def test_on_low_friction_the_mpc_clears_the_box_wherever_algorithm_1_does(mu):
    paper = run_closed_loop(_table4(mu, "paper"))
    reference = evaluate(paper)["verdict"]["box_clearances"][0]
    scenario = _table4(mu, "mpc")
    result = run_closed_loop(scenario)
    clearance = evaluate(result)["verdict"]["box_clearances"][0]
    if reference > 0:
        assert clearance > 0, (mu, reference, clearance)
    # no traction commanded at or above the reference (the plan's first node is the state the
    # held command predicts: 0.05 m/s of slack); the speed stays near its start (before the
    # change, the MPC sped up to 16.8-26.7 m/s here)
    sample_times, beta = result.trace.column("time", "samples"), result.trace.column("beta", "samples")
    vx = np.interp(sample_times, result.trace.column("time"), result.trace.column("vx"))
    assert np.all(vx[beta > 1e-9] < scenario.mpc.vmax + 0.05)
    assert result.trace.column("speed").max() < math.hypot(12.0, 1.0) + 0.3


def test_a_box_too_close_to_stop_for_is_hit_as_slowly_as_the_brakes_allow():
    scenario = load_scenario(DATA / "mpc_box_too_close.toml")
    p = scenario.vehicle
    v0, distance = scenario.initial_state[3], _box_face(scenario) - _front_of(scenario)
    deceleration = 0.99 * p.mu * GRAVITY  # the braking bound, eq. 6 with the static loads (sum F_z = m g)
    assert v0**2 / (2 * deceleration) > distance  # no stop in time, and no room beside the box
    result = run_closed_loop(scenario)
    evaluation = evaluate(result)
    crash = evaluation["verdict"]["collision_unavoidable"]
    assert crash["box"] == "close box" and crash["shift_needed"] is None
    assert crash["distance"] == pytest.approx(distance) and crash["speed"] == pytest.approx(v0)
    assert crash["stopping_distance"] == pytest.approx(v0**2 / (2 * deceleration))
    lines = format_verdict(evaluation["verdict"])
    assert any(line.startswith("collision unavoidable from the start state: close box 8.00 m ahead at 15.00 m/s, "
                               "stopping distance 11.58 m") for line in lines)
    clearance, speed = result.trace.column("obstacle_clearance"), result.trace.column("speed")
    impact = speed[np.flatnonzero(clearance < 0)[0]]
    # braking fully from the start: v^2 = v0^2 - 2 a d at the box; without braking it stays v0
    assert impact == pytest.approx(math.sqrt(v0**2 - 2 * deceleration * distance), abs=0.3)
    assert impact < 0.6 * v0


@pytest.mark.parametrize("ahead, unavoidable", [(1.0, True), (12.0, False)])
def test_a_box_with_room_beside_it_is_unavoidable_only_when_too_close_to_steer_round(ahead, unavoidable):
    """The paper's box at the right lane edge (0.5 m deep, room on its left), the car 0.8 m right of
    the centre at 20 m/s: it must move 0.8 + 0.815 - 1.25 = 0.365 m left. 1 m ahead it arrives in
    about 0.05 s and can move 0.5 mu g t^2 ~ 0.01 m: unavoidable; 12 m ahead (0.6 s, 1.8 m) it is not."""
    scenario = load_scenario(DATA / "mpc_blocked_lane.toml")
    p = scenario.vehicle
    station = 2.33 + ahead + 3.0  # the car's front at 2.33 m, the box 6 m long
    data = {**scenario.data, "vehicle": {"parameters": "static"},
            "obstacles": [{"name": "edge box", "x0": station - 3.0, "xe": station + 3.0, "epsilon": 0.0,
                           "box": {"station": station, "offset": -1.5, "length": 6.0, "width": 0.5}}],
            "initial": {"x": 0.0, "y": -0.8, "vx": 20.0}}
    edge = scenario_from_data(data)
    crash = collision_unavoidable(edge.road, p, edge.initial_state, -0.99, 0.0)
    if not unavoidable:
        assert crash is None
        return
    assert crash["distance"] == pytest.approx(ahead) and crash["stopping_distance"] > ahead
    assert crash["shift_needed"] == pytest.approx(-1.25 - (-0.8 - p.wt / 2))
    assert crash["lateral_reach"] < crash["shift_needed"]
