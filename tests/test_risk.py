"""Footprints, box distances, time to contact, and the risk figures."""

import math

import numpy as np
import pytest

from lkfmu.geometry import box_distance, time_to_contact, vehicle_footprint
from lkfmu.params import paper_parameters
from lkfmu.risk import RiskMonitor
from lkfmu.road import Box, Obstacle, Road, straight_line

P = paper_parameters()


def test_footprint_spans_axles_and_overhangs():
    box = vehicle_footprint(0.0, 0.0, 0.0, P)
    corners = box.corners()
    assert corners[:, 0].max() == pytest.approx(P.lf + P.front_overhang)
    assert corners[:, 0].min() == pytest.approx(-(P.lr + P.rear_overhang))
    assert corners[:, 1].max() == pytest.approx(P.wt / 2)
    turned = vehicle_footprint(0.0, 0.0, math.pi / 2, P).corners()
    assert turned[:, 1].max() == pytest.approx(P.lf + P.front_overhang)


@pytest.mark.parametrize("a, b, expected", [
    (Box(0, 0, 2, 1), Box(5, 0, 2, 1), 3.0),  # face to face
    (Box(0, 0, 2, 1), Box(3, 3, 2, 2), math.hypot(1, 1.5)),  # corner to corner
    (Box(0, 0, 2, 1), Box(1.5, 0, 2, 1), -0.5),  # overlap of 0.5 along x
    (Box(0, 0, 2, 2), Box(0, 0, 1, 1), -1.5),  # one inside the other
])
def test_box_distance(a, b, expected):
    assert box_distance(a, b) == pytest.approx(expected)
    assert box_distance(b, a) == pytest.approx(expected)


def test_rotated_box_distance_is_invariant_under_rotation_of_both():
    a, b = Box(0, 0, 4, 2, 0.0), Box(6, 1, 2, 1, 0.4)
    angle = 0.9
    c, s = math.cos(angle), math.sin(angle)
    ra = Box(0, 0, 4, 2, angle)
    rb = Box(6 * c - s, 6 * s + c, 2, 1, 0.4 + angle)
    assert box_distance(ra, rb) == pytest.approx(box_distance(a, b))


def test_time_to_contact():
    a, b = Box(0, 0, 2, 1), Box(10, 0, 2, 1)
    assert time_to_contact(a, (2.0, 0.0), b) == pytest.approx(4.0)
    assert time_to_contact(a, (-2.0, 0.0), b) == math.inf
    assert time_to_contact(a, (0.0, 1.0), b) == math.inf
    assert time_to_contact(a, (2.0, 0.2), b) == pytest.approx(4.0)  # still hits at y = 0.8 < 1
    assert time_to_contact(a, (2.0, 0.5), b) == math.inf  # passes above: y = 2 > 1 at x contact
    assert time_to_contact(Box(0, 0, 2, 1), (1.0, 0.0), Box(0.5, 0, 2, 1)) == 0.0


def test_time_to_lane_crossing_and_clearance():
    road = Road(straight_line(), lane_width=3.5)
    monitor = RiskMonitor(road, P, tlc_warning=1.0, ttc_warning=2.0)
    risk = monitor.assess([0.0, 0.0, 0.0, 10.0, 0.5, 0.0])  # sliding left at 0.5 m/s
    assert risk.lane_clearance == pytest.approx(1.75 - P.wt / 2)
    assert risk.tlc == pytest.approx((1.75 - P.wt / 2) / 0.5)
    assert risk.cog_offset == 0.0 and not risk.lane_departure_warning
    fast = monitor.assess([0.0, 0.0, 0.0, 10.0, -1.0, 0.0])  # towards the right edge at 1 m/s
    assert fast.tlc == pytest.approx(1.75 - P.wt / 2) and fast.lane_departure_warning
    assert monitor.assess([0.0, 0.0, 0.0, 10.0, 0.0, 0.0]).tlc == math.inf
    outside = monitor.assess([0.0, -1.5, 0.0, 10.0, 0.0, 0.0])
    assert outside.lane_clearance == pytest.approx(1.75 - 1.5 - P.wt / 2)
    assert outside.lane_departure_warning


def test_time_to_collision_with_the_obstacle_ahead():
    box = Box(30.0, 0.0, 2.0, 1.0)
    road = Road(straight_line(), obstacles=(Obstacle(25, 35, 0.5, box),))
    risk = RiskMonitor(road, P, 1.0, 2.0).assess([0.0, 0.0, 0.0, 10.0, 0.0, 0.0])
    front = P.lf + P.front_overhang
    assert risk.ttc == pytest.approx((29.0 - front) / 10.0)
    assert risk.obstacle_clearance == pytest.approx(29.0 - front)
    assert not risk.collision_warning
    near = RiskMonitor(road, P, 1.0, 2.0).assess([15.0, 0.0, 0.0, 10.0, 0.0, 0.0])
    assert near.collision_warning and near.ttc == pytest.approx((14.0 - front) / 10.0)
    assert np.isinf(RiskMonitor(road, P, 1.0, 2.0).assess([0.0, 3.0, 0.0, 10.0, 0.0, 0.0]).ttc)
