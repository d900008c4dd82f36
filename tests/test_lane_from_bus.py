"""`lkfmu ecu --lane-from bus`: the ECU steering on the road rebuilt from the camera's lane set
(lkfmu/lane_road.py, harness/nodes/lane.py), without the scenario file's road.

The rebuilt road is checked against the true road's geometry within the bounds the DBC's scales
give; the closed loop (the ECU's core and a plant of the library's vehicle model behind the
actuator and the camera, one process, no latency: `pair_run`) against the scenario-file ECU in
the same loop, with tests/test_nodes.py's tolerances (`check_close`), on the shipped protocols;
a road that is not the plant's, given to the ECU, changes nothing; a missing, stale or spoilt
lane set leaves the ECU waiting or drops its request, with events saying why; and the command
line's ECU steers `lkfmu plant`'s road, two processes on udp_multicast in a namespace of the
test's own (as tests/test_nodes.py).
"""

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from conftest import require_tool
from harness.can.actuator import ActuatorLimits, ActuatorNode, acceleration_per_ratio
from harness.can.camera import LANE_SET, CameraNode, lane_set, lane_signals
from harness.can.codec import FrameCodec
from harness.can.nodes import ECU_STATES, VehicleNode
from harness.cosim import with_overrides
from harness.nodes.ecu import REPLAY_STEP, EcuCore
from lkfmu.evaluation import evaluate
from lkfmu.lane_road import BEHIND, LaneMap
from lkfmu.road import Road, curvature, straight_line
from lkfmu.scenario import resolve_scenario
from lkfmu.simulation import COMPLETED, RunResult, run_closed_loop
from lkfmu.trace import Trace
from lkfmu.vehicle import simulate_hold
from test_nodes import WAIT_FOR, check_close

REPO = Path(__file__).parents[1]

CODEC = FrameCodec()
STEP = 1e-3  # s: the plant's step, as `lkfmu plant`'s default


def _scale(message: str, signal: str) -> float:
    return CODEC.message(message).get_signal_by_name(signal).scale


class _Wire:
    """The bus between the two nodes in one process: every frame reaches the other side at once."""

    realtime = False
    spec = "in-process"
    sent = received = 0

    def __init__(self):
        self.to_ecu, self.to_plant = [], []
        self.from_ecu = []  # (name, frame) of every frame the ECU sent

    def transmit(self, node, name, frame, t) -> None:
        (self.to_plant if node == "controller" else self.to_ecu).append((name, frame))
        if node == "controller":
            self.from_ecu.append((name, frame))


def pair_run(plant_scenario, ecu_scenario=None, lane_from: str = "scenario", spoil=None):
    """The ECU core (`ecu_scenario`, default the plant's) and a plant of `plant_scenario` (the
    library's vehicle model at 1 ms behind the actuator node, the feedback every 10 ms, the
    camera's lane set every 50 ms, as `lkfmu plant` sends them) closed through `_Wire`: the
    plant's RunResult and the ECU. `spoil(name, frame, t)` may change or drop (None) a frame to
    the ECU."""
    ecu_scenario = ecu_scenario or plant_scenario
    wire = _Wire()
    core = EcuCore(ecu_scenario, wire, Trace(ecu_scenario), realtime=False, lane_from=lane_from)
    core.warm_up()
    trace = Trace(plant_scenario)
    actuator = ActuatorNode(CODEC, ActuatorLimits(), trace.event)
    vehicle, camera = VehicleNode(wire, CODEC), CameraNode(wire, CODEC, plant_scenario.road)
    every, camera_every = round(0.01 / STEP), round(camera.cycle / STEP)
    state = plant_scenario.initial_state.copy()
    trace.record_step(0.0, 0, state, 0.0, 0.0)
    for k in range(round(plant_scenario.t_end / STEP)):
        t = k * STEP
        if k % every == 0:
            vehicle.send_state(t, state)
        if k % camera_every == 0:
            camera.send_lane(t, state)
        while core.next_deadline() <= t and not core.finished:
            core.service(core.next_deadline() + REPLAY_STEP)
        for name, frame in wire.to_ecu:
            frame = spoil(name, frame, t) if spoil else frame
            if frame is not None:
                core.take(frame, t)
                core.service(t)
        wire.to_ecu.clear()
        for _, frame in wire.to_plant:
            actuator.receive(frame, t)
        wire.to_plant.clear()
        delta, beta = actuator.command(t, STEP)
        state = simulate_hold(state, delta, beta, STEP, plant_scenario.vehicle, plant_scenario.step)
        trace.record_step(t + STEP, 0, state, delta, beta)
    while not core.finished and core.next_deadline() <= plant_scenario.t_end + 0.02:  # the ECU's end
        core.service(core.next_deadline() + REPLAY_STEP)
    report = actuator.report
    extra = {"can": {"fallbacks": report.fallbacks, "rejected": dict(report.rejected)},
             "gain": acceleration_per_ratio(plant_scenario.vehicle)}
    return RunResult(plant_scenario, trace, COMPLETED, "", 0.0, extra), core


# --- the rebuilt road against the true one ----------------------------------------------------------------


def _quantised(signals: dict) -> dict:
    return {name: CODEC.decode(CODEC.encode(name, signals[name], 0)).signals for name in signals}


def _curvature_rate_bound(road, u0: float, length: float) -> float:
    """Largest |d^2 kappa / ds^2| of the true centre line over `length` m from u0 (finite
    differences on a 0.5 m grid): how far kappa strays from the lane set's linear interpolation."""
    u = np.linspace(u0, u0 + length, int(length / 0.5) + 1)
    kappa = np.array([curvature(road.centre, v) for v in u])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(road.centre.position(u), axis=0).T))])
    return float(np.abs(np.diff(np.gradient(kappa, s)) / np.diff(s)).max())


@pytest.mark.parametrize("name", ["table4", "rough_obstacle", "ncap_lss_left_0_5", "inclined_12"])
def test_the_rebuilt_road_is_the_true_one_within_the_dbcs_resolution(name):
    """At the car the rebuilt centre line is where the true one is within half a LateralOffset
    step (and the pose's own rounding, half a PositionX and a PositionY step), its direction
    within half a HeadingError step. Ahead, s metres on, add what those steps and half a Curvature
    step bend over s (s scale / 2, s^2 / 2 scale / 2), and what the curvature's linear
    interpolation between the lane set's knots (5 m apart here) leaves out (h^2 / 8 max|kappa''|,
    over s^2 / 2). The ideal line: the centre line's bound, the detour's stations rounded (half a
    DetourStart step times the detour's slope) and, on a graph road whose detour shifts Y (eq. 15)
    where the lane set's shifts along the normal, |epsilon| (1 - cos theta + slope sin theta)."""
    scenario = resolve_scenario(name)
    road = scenario.road
    lanes = LaneMap()
    pose_step = _scale("VehiclePose", "PositionX")
    offset_step, heading_step = _scale("LaneGeometry", "LateralOffset"), _scale("LaneGeometry", "HeadingError")
    kappa_step, station_step = _scale("LaneGeometry", "Curvature"), _scale("DetourAhead", "DetourStart")
    u0 = road.centre.project(*scenario.initial_state[:2])[0]
    interpolation = 5.0**2 / 8 * _curvature_rate_bound(road, u0, 40.0)
    detour_bound = 0.0
    for o in road.obstacles:
        slope = abs(o.epsilon) / (0.5 * (o.xe - o.x0)) * (1.0 if o.shape == "rough" else 1.5)
        theta = abs(road.centre.heading(0.5 * (o.x0 + o.xe))) if road.centre.is_graph else 0.0
        detour_bound = max(detour_bound, slope * station_step / 2
                           + abs(o.epsilon) * (1 - math.cos(theta) + slope * math.sin(theta)))
    for du in (0.0, 3.0, 7.0, 11.0):
        x, y = road.centre.position(u0 + du)[0]
        heading = road.centre.heading(u0 + du)
        state = np.array([x - 0.4 * math.sin(heading), y + 0.4 * math.cos(heading), heading + 0.03, 10.0, 0.0, 0.0])
        pose = [round(v / pose_step) * pose_step for v in state[:2]] + [state[2]]
        rebuilt = lanes.update(lane_set(_quantised(lane_signals(road, state)[0])), pose)
        at_car = offset_step / 2 + pose_step
        foot = rebuilt.centre.position(lanes.station)[0]
        assert road.centre.project(*foot)[1] == pytest.approx(0.0, abs=at_car)
        assert math.remainder(rebuilt.centre.heading(lanes.station) - heading, 2 * math.pi) == pytest.approx(
            0.0, abs=heading_step / 2 + 1e-9)
        for ahead in (2.0, 5.0, 10.0, 20.0):
            bound = at_car + ahead * heading_step / 2 + ahead**2 / 2 * (kappa_step / 2 + interpolation)
            point = rebuilt.centre.position(lanes.station + ahead)[0]
            assert road.centre.project(*point)[1] == pytest.approx(0.0, abs=bound), (du, ahead)
            ideal = rebuilt.ideal_line.position(rebuilt.ideal_line.project(*point, lanes.station + ahead)[0])[0]
            assert road.ideal_line.project(*ideal)[1] == pytest.approx(0.0, abs=bound + detour_bound), (du, ahead)
        assert rebuilt.lane_width == pytest.approx(road.lane_width, abs=_scale("LanePreview", "LaneWidth") / 2)
    for obstacle in road.obstacles:
        # the box: ObstacleAhead and ObstacleExtent give its extent along and across the line, so
        # the rebuilt box (aligned with the line) holds the true one, as long (the arc at its
        # offset), wider by at most the line's bow over its length (kappa L^2 / 8 each side),
        # within their rounding (1 mm, 1 cm)
        true, kept = obstacle.box, min((o.box for o in rebuilt.obstacles),
                                       key=lambda b: math.hypot(b.x - obstacle.box.x, b.y - obstacle.box.y))
        c, s = math.cos(kept.heading), math.sin(kept.heading)
        local = (true.corners() - (kept.x, kept.y)) @ np.array([[c, -s], [s, c]])
        assert np.all(np.abs(local[:, 0]) <= kept.length / 2 + 0.01) and np.all(np.abs(local[:, 1]) <= kept.width / 2 + 0.002)
        bow = abs(curvature(road.centre, road.centre.project(true.x, true.y)[0])) * true.length**2 / 8
        assert kept.length == pytest.approx(true.length, abs=0.01) and kept.width <= true.width + 2 * bow + 0.002


def test_the_station_goes_on_across_lane_sets():
    """The closest point's station of a lane set 10 m further on is 10 m on (the arc length on a
    straight road), so a warm start carries over; boxes behind are forgotten after BEHIND metres."""
    road = resolve_scenario("rough_obstacle").road
    lanes = LaneMap()
    for x in (0.0, 10.0):
        lanes.update(lane_set(_quantised(lane_signals(road, np.array([x, 0.1, 0.0, 6.0, 0.0, 0.0]))[0])),
                     (x, 0.1, 0.0))
        assert lanes.station == pytest.approx(x, abs=1e-6)
        assert len(lanes.road.obstacles) == 1 and lanes.road.obstacles[0].epsilon == pytest.approx(0.5)
    far = 9.0 + 1.0 + BEHIND + 1.0  # past the box's far end by more than BEHIND
    lanes.update(lane_set(_quantised(lane_signals(road, np.array([far, 0.0, 0.0, 6.0, 0.0, 0.0]))[0])),
                 (far, 0.0, 0.0))
    assert lanes.road.obstacles == ()


# --- the closed loop against the scenario-file ECU ---------------------------------------------------------

PROTOCOLS = [  # (scenario, stop time [s]): Algorithm 1 (table4, straight_6), the MPC (an obstacle, ISO 3888, NCAP,
    # a box that blocks the lane: a box without a detour, the brake to a stop)
    ("table4", 2.0), ("rough_obstacle_mpc", 3.0), ("iso3888_15", 4.0), ("ncap_lss_left_0_5", 2.0), ("straight_6", 2.0),
    ("tests/data/mpc_blocked_lane.toml", 4.0),
]


@pytest.mark.parametrize("name, stop", PROTOCOLS)
def test_the_lane_from_bus_ecu_equals_the_scenario_file_ecu(name, stop):
    scenario = with_overrides(resolve_scenario(str(REPO / name) if name.endswith(".toml") else name), stop_time=stop)
    reference, _ = pair_run(scenario)
    result, core = pair_run(scenario, lane_from="bus")
    report = core.report()
    assert report["lane_sets_used"] >= round(stop / 0.05) - 1 and not any(report["lane_rejected"].values())
    assert not any(report["request_drops"].values())
    check_close(evaluate(result), reference, lag=STEP)


def test_on_a_curve_the_ecu_equals_the_scenario_file_one_where_the_lane_set_resolves_the_bend(monkeypatch):
    """curve_r80_26 (the MPC at 26 m/s into an 80 m bend): the track's natural spline rings at the
    bend's entry (curvature -0.0017, 0.0142 1/m 0.5 m before and after it, 0.0125 on the arc),
    which the scenario-file ECU follows and the lane sets' knots (1.3 m apart at that speed) smooth
    out. Given the curvature every metre, the lane-from-bus ECU equals the scenario-file one; with
    the DBC's lane set it passes the protocol, no farther from the line."""
    scenario = with_overrides(resolve_scenario("curve_r80_26"), stop_time=4.0)
    reference, _ = pair_run(scenario)
    result, _ = pair_run(scenario, lane_from="bus")
    judged, expected = evaluate(result), evaluate(reference)
    assert judged["success"] and expected["success"]
    assert judged["metrics"]["max_lateral_deviation"] <= expected["metrics"]["max_lateral_deviation"]
    dense = {}  # E2E counter: the curvature every metre from the camera's lane set of that counter

    def send_lane(self, t, state):
        u = scenario.road.centre.project(state[0], state[1], self.u)[0]
        dense[self.counter % 16] = tuple((d, curvature(scenario.road.centre, self.arcs.advance(u, d)))
                                         for d in np.arange(1.0, 80.5, 1.0))
        sent(self, t, state)

    sent = CameraNode.send_lane
    monkeypatch.setattr(CameraNode, "send_lane", send_lane)
    monkeypatch.setattr("harness.nodes.lane.lane_set", lambda signals: replace(
        lane_set(signals), profile=dense[int(signals["LaneGeometry"]["Counter"])], preview_distance=0.0))
    resolved, _ = pair_run(scenario, lane_from="bus")
    check_close(evaluate(resolved), reference, lag=STEP)


def test_the_ecu_does_not_read_the_scenario_files_road():
    """An ECU given a scenario whose road is another (straight, 3 m to the right of table4's start,
    no obstacle) steers exactly as on the plant's table4: its road comes from the lane set. Told
    to steer on the file's road, the same ECU heads for that one."""
    scenario = with_overrides(resolve_scenario("table4"), stop_time=1.0)
    wrong = replace(scenario, road=Road(straight_line(m=-4.0, length=100.0), 3.0))
    reference, _ = pair_run(scenario, lane_from="bus")
    result, _ = pair_run(scenario, wrong, lane_from="bus")
    assert np.array_equal(result.trace.column("Y", "steps"), reference.trace.column("Y", "steps"))
    steered, _ = pair_run(scenario, wrong)
    assert steered.trace.column("Y", "steps")[-1] < reference.trace.column("Y", "steps")[-1] - 0.3


# --- bad input ---------------------------------------------------------------------------------------------


def test_without_a_lane_set_the_ecu_waits_and_says_so():
    """A plant that sends no lane set: the ECU reports waiting_for_feedback every cycle, sends no
    command (the actuator stays unarmed) and ends at the scenario's time saying why."""
    scenario = with_overrides(resolve_scenario("straight_6"), stop_time=0.5)
    result, core = pair_run(scenario, lane_from="bus", spoil=lambda name, frame, t: None if name in LANE_SET else frame)
    sent = core.network.from_ecu
    assert core.sample == 0 and {name for name, _ in sent} == {"ControllerStatus"} and len(sent) >= 50
    assert {CODEC.decode(f).signals["EcuState"] for _, f in sent} == {ECU_STATES.index("waiting_for_feedback")}
    assert any("no complete lane set by the scenario's end" in text for _, _, text in core.trace.events)
    assert result.extra["can"]["fallbacks"] == 0 and core.finished


@pytest.mark.parametrize("fault, reason", [("stale", "stale_feedback"), ("bad_crc", "bad_frames")])
def test_a_lost_or_spoilt_lane_set_drops_the_request(fault, reason):
    """From 0.5 s on the camera's frames stop (stale after 10 of its 50 ms cycles) or come with a
    spoilt CRC (3 in a row): the ECU drops its request, names why, and never steers on without a lane."""
    scenario = with_overrides(resolve_scenario("straight_6"), stop_time=1.5)

    def spoil(name, frame, t):
        if name not in LANE_SET or t < 0.5:
            return frame
        if fault == "stale":
            return None
        data = bytearray(frame.data)
        data[0] ^= 0x5A
        frame.data = data
        return frame

    _, core = pair_run(scenario, lane_from="bus", spoil=spoil)
    assert core.drops[reason] == 1 and not core.requesting
    text = next(text for _, _, text in core.trace.events if "request dropped" in text)
    assert f"({reason})" in text and ("LaneGeometry" in text or "lane set" in text)
    if fault == "bad_crc":
        assert core.report()["lane_rejected"]["bad_checksum"] >= 3
    dropped = min(t for t, _, text in core.trace.events if "request dropped" in text)
    assert dropped <= 0.5 + (10 * 0.05 if fault == "stale" else 0.05 * 3) + 0.02


# --- the two processes (`lkfmu ecu --lane-from bus`, `lkfmu plant`) on udp_multicast in a namespace -------

UDP = "udp_multicast:239.74.163.2"
SCALE = 20.0  # wall seconds per simulated second: the machine is shared (a 0.6 s stall is 30 ms, the actuator's stale time)
STOP = 0.6  # s of table4: past the ECU's first lane sets and the car's turn towards the line
WRONG_ROAD = """name = "table4_wrong_road"
description = "table4's settings on a straight road 4 m to the right of table4's start, no obstacle"
[vehicle]
parameters = "paper"
[road]
type = "straight"
m = -4.0
[initial]
x = 0.01
y = -1.0
vx = 10.0
vy = 1.0
[controller]
n_divisions = 50
vmax = 9.5
weights = [0.75, 0.45, 0.1, 0.1]
[simulation]
t_end = 2.0
"""


def test_the_cli_ecu_steers_the_plants_road_from_the_bus(tmp_path, fmi2_fmus):
    """`lkfmu ecu --lane-from bus` with a scenario file whose road is another against `lkfmu plant
    table4`, as two processes: the plant's run is table4's in-process one within check_close's
    tolerances (its lag: the ECU's largest command lateness and one plant step)."""
    require_tool("unshare", "a network namespace of the test's own for udp_multicast (util-linux)")
    require_tool("ip", "the namespace's loopback and multicast route (iproute2)")
    (tmp_path / "wrong.toml").write_text(WRONG_ROAD)
    common = f"--can {UDP} --stop-time {STOP} --time-scale {SCALE} --quiet --no-recording"
    lkfmu = f"{sys.executable} -m harness.cli"
    script = tmp_path / "run.sh"
    script.write_text(f"""set -u
{WAIT_FOR}ip link set lo up
ip route add 224.0.0.0/4 dev lo
cd {REPO}
export PYTHONPATH={REPO}${{PYTHONPATH:+:$PYTHONPATH}}
{lkfmu} ecu {tmp_path / 'wrong.toml'} --lane-from bus {common} --out {tmp_path}/ecu > {tmp_path}/ecu.out 2>&1 &
E=$!
wait_for listening {tmp_path}/ecu.out $E || exit 3
{lkfmu} plant table4 {common} --out {tmp_path}/plant --fmu-dir {Path(fmi2_fmus['VehicleDynamics']).parent} \\
    > {tmp_path}/plant.out 2>&1
echo $? > {tmp_path}/plant.status
wait $E; echo $? > {tmp_path}/ecu.status
""")
    done = subprocess.run(["unshare", "-n", "sh", str(script)], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, (done.stdout[-3000:], done.stderr[-3000:])
    assert (tmp_path / "plant.status").read_text().strip() == "0" and (tmp_path / "ecu.status").read_text().strip() == "0"
    ecu = json.loads((tmp_path / "ecu" / "evaluation.json").read_text())["ecu"]
    assert ecu["lane_from"] == "bus" and ecu["lane_sets_used"] >= STOP / 0.05 - 2 and not any(ecu["request_drops"].values())
    plant = json.loads((tmp_path / "plant" / "evaluation.json").read_text())
    reference = run_closed_loop(with_overrides(resolve_scenario("table4"), stop_time=STOP))
    check_close(plant, reference, lag=ecu["command_lateness_ms"]["max"] / 1e3 + STEP)


def _no_lane_width(start: float, end: float, spoilt: set):
    """A `pair_run` spoil: the lane sets from `start` to `end` s say LaneWidth 0 (within the
    DBC's range, E2E valid); their instants noted in `spoilt`."""
    def spoil(name, frame, t):
        if name != "LanePreview" or not start <= t < end:
            return frame
        decoded = CODEC.decode(frame)
        signals = {k: v for k, v in decoded.signals.items() if k not in ("Checksum", "Counter")}
        spoilt.add(t)
        return CODEC.encode(name, {**signals, "LaneWidth": 0.0}, decoded.counter)
    return spoil


def test_a_lane_set_that_describes_no_road_is_rejected_and_the_ecu_steers_on():
    """From 0.5 s to 0.7 s the camera's lane sets say LaneWidth 0: the ECU rejects each under
    no_lane_width with an event, keeps requesting on the road it has, and takes the lane sets
    after them again; the run ends as the scenario's does."""
    scenario = with_overrides(resolve_scenario("straight_6"), stop_time=1.2)
    spoilt = set()
    result, core = pair_run(scenario, lane_from="bus", spoil=_no_lane_width(0.5, 0.7, spoilt))
    report = core.report()
    assert len(spoilt) == 4 and report["lane_rejected"]["no_lane_width"] == len(spoilt)
    assert not any(report["request_drops"].values()) and core.requesting and core.finished
    assert report["lane_sets_used"] >= round(1.2 / 0.05) - 1 - len(spoilt)
    texts = [text for _, _, text in core.trace.events if "lane set rejected (no_lane_width" in text]
    assert len(texts) == len(spoilt) and all("steering on the road it has" in text for text in texts)
    reference, _ = pair_run(scenario, lane_from="bus")
    check_close(evaluate(result), reference, lag=STEP)


def test_with_no_lane_set_that_gives_a_road_for_a_lane_frames_timeout_the_ecu_drops_its_request():
    """From 0.5 s on every lane set says LaneWidth 0: each is rejected, and once no lane set has
    given a road for 10 of the camera's 50 ms cycles (the frames' own timeout) the ECU drops its
    request (stale_feedback) and never requests on its old road again."""
    scenario = with_overrides(resolve_scenario("straight_6"), stop_time=1.5)
    spoilt = set()
    _, core = pair_run(scenario, lane_from="bus", spoil=_no_lane_width(0.5, math.inf, spoilt))
    assert core.drops["stale_feedback"] == 1 and not core.requesting
    assert core.report()["lane_rejected"]["no_lane_width"] == len(spoilt) >= 15
    dropped = [t for t, _, text in core.trace.events if "request dropped (stale_feedback)" in text]
    assert len(dropped) == 1 and "no lane set that gives a road" in next(
        text for _, _, text in core.trace.events if "request dropped" in text)
    assert min(spoilt) == pytest.approx(0.5)  # the last lane set that gave a road: 0.45 s
    assert 0.45 + 10 * 0.05 < dropped[0] <= 0.45 + 10 * 0.05 + 0.05 + 0.02
