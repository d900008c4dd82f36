"""Hostile lane sets: every lane set the DBC allows (each signal within its range, E2E valid)
gives the ECU's lane input (harness/nodes/lane.py) a road the controllers steer on, or is
rejected under a reason of lkfmu/lane_road.py REJECTIONS, counted with an event, and the road it
had stays. Random raw values over each signal's whole range (its ends, 0 and the "none" values
weighted), sequences of lane sets with the car moving on, then Algorithm 1 (table4) and the MPC
(table4_mpc) made on the road and stepped. Then a regression test per finding: each lane set
that raised out of the lane map before it was rejected; the MPC's stop carried to a road that
forgot a box; a detour round two boxes; a box beyond the rebuilt line. A fixed budget:
derandomized, a set number of examples."""

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from harness.can.actuator import ActuatorLimits
from harness.can.camera import LANE_SET, lane_set
from harness.can.codec import FrameCodec
from harness.nodes.ecu import FeedbackSet
from harness.nodes.lane import LaneInput
from lkfmu.control import make_controller
from lkfmu.errors import ModelDomainError
from lkfmu.lane_road import AHEAD, REJECTIONS, LaneMap, LaneSet, LaneSetRejected
from lkfmu.scenario import resolve_scenario

CODEC = FrameCodec()
CYCLE = 0.01  # s: the feedback's, a lane set's instant is on its grid
BUDGET = settings(derandomize=True, max_examples=150, deadline=None, database=None)
SIGNALS = {name: [s for s in CODEC.message(name).signals if s.name not in ("Checksum", "Counter")] for name in LANE_SET}
SCENARIOS = {name: resolve_scenario(name) for name in ("table4", "table4_mpc")}


def _raw(signal):
    """A raw value of the signal within its DBC range: the ends, 0, near 0, anywhere."""
    low, high = round(signal.minimum / signal.scale), round(signal.maximum / signal.scale)
    return st.one_of(st.sampled_from([low, high, max(low, 0)]), st.integers(max(low, -50), min(high, 50)),
                     st.integers(low, high))


LANE_SIGNALS = st.fixed_dictionaries({name: st.fixed_dictionaries({s.name: _raw(s).map(lambda r, s=s: r * s.scale)
                                                                   for s in signals})
                                      for name, signals in SIGNALS.items()})


def _expected_rejection(signals: dict) -> str | None:
    """The reason a lane set's signals alone are refused for (docs/bus.md), from the DBC's
    values: no lane width; a detour (shape 1 or 2) ending before or at its start, or whose
    amplitude exceeds half its length (eq. 15)."""
    if signals["LanePreview"]["LaneWidth"] == 0:
        return "no_lane_width"
    detour = signals["DetourAhead"]
    if detour["DetourShape"] in (1, 2):
        length = detour["DetourEnd"] - detour["DetourStart"]
        if length < 0:
            return "detour_end_before_start"
        if length == 0:
            return "detour_zero_length"
        if abs(detour["DetourAmplitude"]) > length / 2:
            return "detour_too_steep"
    return None


def _box_may_pass_the_bend_centre(signals: dict) -> bool:
    """A box reported whose middle is as far beside the line as the tightest radius the lane
    set's curvatures give (|kappa| |offset| >= 1): only then may it lie beyond the bend's centre."""
    box, along = signals["ObstacleAhead"], signals["ObstacleExtent"]["ObstacleLength"]
    kappa = max(abs(v) for name in ("LaneGeometry", "LanePreview", "CurvatureNear", "CurvatureFar")
                for k, v in signals[name].items() if k.startswith("Curvature"))
    return (box["ObstacleDistance"] < 655.35 and along > 0 and box["ObstacleLeft"] > box["ObstacleRight"]
            and kappa * abs(box["ObstacleLeft"] + box["ObstacleRight"]) / 2 >= 1 - 1e-9)


def _feed(lanes: LaneInput, signals: dict, counter: int, index: int, state) -> bool:
    """The lane set's seven frames (E2E valid, counter `counter`) at bus time index * CYCLE, then
    its feedback set of `state`: whether the road changed."""
    for name in LANE_SET:
        frame = CODEC.encode(name, signals[name], counter)
        assert CODEC.decode(frame).checksum_ok
        lanes.take(frame, index * CYCLE)
    return lanes.match([FeedbackSet(index, state, index * CYCLE)])


@pytest.mark.parametrize("kind", sorted(SCENARIOS))
@BUDGET
@given(sets=st.lists(LANE_SIGNALS, min_size=1, max_size=3), moves=st.lists(st.sampled_from([0.0, 0.5, 5.0, 25.0]),
                                                                           min_size=3, max_size=3))
def test_a_lane_set_the_dbc_allows_gives_a_road_or_a_named_rejection(kind, sets, moves):
    """Each lane set either gives a road, through the foot point LateralOffset to the car's
    right, its direction the yaw minus HeadingError there, LaneWidth wide, on which the controller
    is made (its warm start carried over) and steps (a ModelDomainError is the ECU's to handle),
    or is rejected under the reason its signals give, counted once with an event, and the road
    stays the one it had."""
    scenario = SCENARIOS[kind]
    events = []
    lanes = LaneInput(CODEC, ActuatorLimits(), lambda t, level, text: events.append(text), CYCLE)
    controller = None
    state = scenario.initial_state.copy()
    for k, (raw, move) in enumerate(zip(sets, moves)):
        signals = {name: CODEC.decode(CODEC.encode(name, raw[name], k)).signals for name in LANE_SET}
        state[0] += move
        before, counted = lanes.road, dict(lanes.report()["lane_rejected"])
        changed = _feed(lanes, signals, k, 10 * (k + 1), state)
        rejected = {r: n - counted[r] for r, n in lanes.report()["lane_rejected"].items() if n != counted[r]}
        expected = _expected_rejection(signals)
        if changed:
            assert expected is None and not rejected
            lane = lane_set(signals)
            road, station = lanes.road, lanes.map.station
            theta = state[2] - lane.heading_error
            foot = road.centre.position(station)[0]
            expected_foot = (state[0] + lane.offset * math.sin(theta), state[1] - lane.offset * math.cos(theta))
            assert np.allclose(foot, expected_foot, atol=1e-9)
            assert math.remainder(road.centre.heading(station) - theta, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
            assert road.lane_width == lane.lane_width
        else:
            assert len(rejected) == 1 and sum(rejected.values()) == 1 and lanes.road is before
            (reason,) = rejected
            assert reason == expected or (expected is None and reason == "box_beyond_bend_centre"
                                          and _box_may_pass_the_bend_centre(signals))
            assert f"lane set rejected ({reason}" in events[-1]
        if lanes.road is None:
            continue
        memory = controller.warm_start() if controller is not None else None
        controller = make_controller(replace(scenario, road=lanes.road))
        if memory is not None:
            controller.restore_warm_start(memory)
        try:
            decision = controller.step(state)
        except ModelDomainError:
            continue
        assert math.isfinite(decision.delta) and math.isfinite(decision.beta)


# --- one lane set each that raised out of LaneMap.update (a RoadError) before it was rejected -------------

STRAIGHT = LaneSet(0.2, 0.01, 0.0, 0.0, 20.0, 3.5)


@pytest.mark.parametrize("lane, reason", [
    (replace(STRAIGHT, lane_width=0.0), "no_lane_width"),  # 'lane width must be > 0, got 0.0'
    (replace(STRAIGHT, box=(3.0, 0.5, -0.5, 4.0), detour=(7.0, 5.0, 0.5, "smooth")),
     "detour_end_before_start"),  # 'obstacle: needs x0 < xe'
    (replace(STRAIGHT, box=(10.0, 0.5, -0.5, 2.0), detour=(11.5, 11.5, 0.0, "rough")), "detour_zero_length"),
    (replace(STRAIGHT, box=(10.0, 0.5, -0.5, 2.0), detour=(5.0, 13.0, 4.5, "smooth")),
     "detour_too_steep"),  # 'obstacle: |epsilon| = 4.5 m exceeds (xe - x0)/2 = 4 m (eq. 15)'
    (replace(STRAIGHT, curvature=0.032767, curvature_preview=0.032767, box=(10.0, 32.767, 31.0, 5.0),
             profile=tuple((d, 0.032767) for d in (5.0, 10.0, 15.0, 30.0, 40.0, 60.0))),
     "box_beyond_bend_centre"),  # 'box length and width must be > 0, got -0.39 x 1.767'
])
def test_a_lane_set_that_describes_no_road_is_rejected_and_the_map_stays(lane, reason):
    """After a good lane set, the hostile one raises LaneSetRejected with its reason and leaves
    the map as it was: the next good lane set gives the road it would have given without it."""
    pose = (0.0, 0.0, 0.0)
    hostile, plain = LaneMap(), LaneMap()
    for lanes in (hostile, plain):
        lanes.update(STRAIGHT, pose)
    with pytest.raises(LaneSetRejected) as raised:
        hostile.update(lane, (1.0, 0.0, 0.0))
    assert raised.value.reason == reason and reason in REJECTIONS
    after = replace(STRAIGHT, box=(8.0, 0.5, -0.5, 2.0), detour=(6.0, 12.0, 0.4, "smooth"))
    road, expected = hostile.update(after, (2.0, 0.0, 0.0)), plain.update(after, (2.0, 0.0, 0.0))
    assert hostile.station == plain.station and np.array_equal(road.centre.arrays.breaks, expected.centre.arrays.breaks)
    assert road.obstacles == expected.obstacles


def test_the_maps_state_cannot_change_in_place():
    """The rejection's rollback restores the map's attributes as they were before the lane set;
    that holds only while none is changed in place: each is a tuple or a read-only array."""
    lanes = LaneMap()
    lanes.update(replace(STRAIGHT, box=(8.0, 0.5, -0.5, 2.0), detour=(6.0, 12.0, 0.4, "smooth")), (0.0, 0.0, 0.0))
    assert len(lanes.boxes) == 1 and len(lanes.detours) == 1 and len(lanes.curvatures)
    with pytest.raises(ValueError, match="read-only"):
        lanes.curvatures[0, 1] = 1.0
    for kept in (lanes.boxes, lanes.detours):
        with pytest.raises(AttributeError):
            kept.append(None)


def test_the_mpcs_stop_carries_over_to_a_road_that_forgot_a_box_passed():
    """The MPC braking to a stop before a box that blocks the lane (mpc_blocked_lane's settings),
    a small box passed 20 m before it: once the lane set's road forgets the passed box (BEHIND
    metres behind), its warm start named the box by an index the new road had not (IndexError in
    the brake before); it brakes on for the blocking box."""
    scenario = resolve_scenario(str(Path(__file__).parent / "data" / "mpc_blocked_lane.toml"))
    lanes = LaneMap()
    lanes.update(replace(STRAIGHT, offset=0.0, heading_error=0.0, box=(2.0, 1.75, 1.2, 1.0)), (0.0, 0.0, 0.0))
    controller = None
    for x, speed in ((10.0, 12.0), (15.5, 12.0), (23.5, 6.0)):
        blocking = (30.0 - x, 5.0, -5.0, 2.0) if x < 23 else None  # reported until the car is within 7 m
        road = lanes.update(replace(STRAIGHT, offset=0.0, heading_error=0.0, box=blocking), (x, 0.0, 0.0))
        memory = controller.warm_start() if controller is not None else None
        controller = make_controller(replace(scenario, road=road))
        if memory is not None:
            controller.restore_warm_start(memory)
        decision = controller.step(np.array([x, 0.0, 0.0, speed, 0.0, 0.0]))
        if x > 15:
            assert decision.status == "braking_to_stop" and decision.beta < 0
    assert [o.box.x for o in road.obstacles] == [pytest.approx(31.0)]  # the passed box forgotten


def test_a_detour_round_two_boxes_shifts_the_ideal_line_once():
    """One detour (20 m, epsilon 1 m) round two boxes: the camera reports the first, then, once
    the car is past it, the second with the same detour. The ideal line is epsilon beside the
    centre line half way (eq. 15), not 2 epsilon (each box's obstacle adding the detour, before)."""
    lanes = LaneMap()
    lanes.update(replace(STRAIGHT, offset=0.0, heading_error=0.0, box=(10.0, 0.0, -1.0, 2.0),
                         detour=(5.0, 25.0, 1.0, "smooth")), (0.0, 0.0, 0.0))
    road = lanes.update(replace(STRAIGHT, offset=0.0, heading_error=0.0, box=(3.0, 0.0, -1.0, 2.0),
                                detour=(-8.0, 12.0, 1.0, "smooth")), (13.0, 0.0, 0.0))
    assert len(road.obstacles) == 2 and all(o.epsilon == 1.0 for o in road.obstacles)
    for u, expected in ((5.0, 0.0), (15.0, 1.0), (25.0, 0.0)):
        assert road.centre.project(*road.ideal_line.position(u)[0], u)[1] == pytest.approx(expected, abs=1e-9)


def test_a_box_beyond_the_rebuilt_stretch_waits_for_it():
    """On a bend of radius 50 m, a box reported 300 m ahead (ObstacleDistance goes to 655 m, the
    rebuilt line to AHEAD): before, it was placed where the last Hermite piece extrapolated to
    (200 m off the circle) and projected 5 m behind the car; it is left until the stretch
    reaches it. A box 10 m ahead and 600 m long is kept as its part on the stretch, on the
    circle: its middle at arc 65 m, (R sin(s/R), R (1 - cos(s/R)))."""
    radius = 50.0
    bend = LaneSet(0.0, 0.0, 1 / radius, 1 / radius, 20.0, 3.5,
                   profile=tuple((d, 1 / radius) for d in (5.0, 10.0, 15.0, 30.0, 40.0, 60.0)))
    road = LaneMap().update(replace(bend, box=(300.0, 0.5, -0.5, 2.0)), (0.0, 0.0, 0.0))
    assert road.obstacles == ()
    road = LaneMap().update(replace(bend, box=(10.0, 0.5, -0.5, 600.0)), (0.0, 0.0, 0.0))
    (obstacle,) = road.obstacles
    assert (obstacle.x0, obstacle.xe) == (pytest.approx(10.0, abs=1e-6), pytest.approx(AHEAD, abs=1e-6))
    s = 0.5 * (10.0 + AHEAD)
    assert (obstacle.box.x, obstacle.box.y) == (pytest.approx(radius * math.sin(s / radius), abs=1e-3),
                                                pytest.approx(radius * (1 - math.cos(s / radius)), abs=1e-3))
