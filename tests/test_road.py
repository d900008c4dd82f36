"""Road geometry (Sec. II-B, eqs. 14-15): lines, projection, Hermite detours, tracks."""

import math

import numpy as np
import pytest

from lkfmu.errors import RoadError
from lkfmu.road import (Box, Obstacle, Road, detour_knots, inclined_line, parabolic_line, read_track_csv,
                        spaced_knots, straight_line, waypoint_line)

BOX = Box(10.0, -1.5, 2.0, 0.5)


def test_paper_roads_are_the_polynomials_of_eq_14():
    x = np.linspace(0, 100, 11)
    np.testing.assert_allclose(straight_line(0.7).position(x)[:, 1], 0.7)
    np.testing.assert_allclose(inclined_line(0.1, 2.0).position(x)[:, 1], 0.1 * x + 2.0, atol=1e-12)
    line = parabolic_line(0.006, -1.0)
    np.testing.assert_allclose(line.position(x)[:, 1], 0.006 * x**2 - 1.0, atol=1e-9)
    np.testing.assert_allclose(line.position(x)[:, 0], x)
    assert line.heading(20.0) == pytest.approx(math.atan(2 * 0.006 * 20.0))


@pytest.mark.parametrize("offset", [-1.2, -0.3, 0.0, 0.4, 1.5])
def test_projection_finds_the_foot_of_the_normal(offset):
    line = parabolic_line(0.01)
    u0 = 23.0
    heading = line.heading(u0)
    foot = line.position(u0)[0]
    point = foot + offset * np.array([-math.sin(heading), math.cos(heading)])
    u, lateral, tangent = line.project(*point)
    assert u == pytest.approx(u0, abs=1e-7)
    assert lateral == pytest.approx(offset, abs=1e-9)
    assert tangent == pytest.approx(heading)


@pytest.mark.parametrize("epsilon", [0.5, -0.7])
def test_smooth_detour_is_c1_and_peaks_at_epsilon(epsilon):
    obstacle = Obstacle(10.0, 16.0, epsilon, BOX, "smooth")
    road = Road(parabolic_line(0.005), obstacles=(obstacle,))
    x = np.linspace(0, 30, 3001)
    shift = road.ideal_line.position(x)[:, 1] - road.centre.position(x)[:, 1]
    np.testing.assert_allclose(shift[(x < 10) | (x > 16)], 0.0, atol=1e-12)
    assert shift[np.argmax(np.abs(shift))] == pytest.approx(epsilon)
    assert x[np.argmax(np.abs(shift))] == pytest.approx(13.0)
    slope = np.diff(shift) / np.diff(x)
    curvature_bound = 6 * abs(epsilon) / 3.0**2  # max |y''| of the cubic Hermite pieces
    # C1: the slope changes between neighbouring samples by no more than the curvature allows
    # (a kink, as in the rough detour, would jump by 2 |epsilon| / 3 at once)
    assert np.max(np.abs(np.diff(slope))) <= curvature_bound * 0.01 * 1.01
    h = 1e-6
    for knot in (10.0, 13.0, 16.0):
        left = (obstacle.detour(knot) - obstacle.detour(knot - h)) / h
        right = (obstacle.detour(knot + h) - obstacle.detour(knot)) / h
        assert abs(left) < 1e-5 and abs(right) < 1e-5


def test_rough_detour_is_linear_with_kinks():
    obstacle = Obstacle(10.0, 16.0, 0.6, BOX, "rough")
    assert obstacle.detour(11.5) == pytest.approx(0.3)
    assert obstacle.detour(13.0) == pytest.approx(0.6)
    assert obstacle.detour(14.5) == pytest.approx(0.3)
    road = Road(straight_line(), obstacles=(obstacle,))
    y = road.ideal_line.position([9.0, 12.0, 13.0, 15.0, 17.0])[:, 1]
    np.testing.assert_allclose(y, [0.0, 0.4, 0.6, 0.2, 0.0], atol=1e-12)


def test_eq_15_is_enforced_naming_the_obstacle():
    with pytest.raises(RoadError, match="cone A.*eq. 15"):
        Obstacle(10.0, 12.0, 1.5, BOX, name="cone A")
    Obstacle(10.0, 12.0, 1.0, BOX)  # |epsilon| = (xe - x0)/2 is allowed
    with pytest.raises(RoadError, match="x0 < xe"):
        Obstacle(12.0, 10.0, 0.1, BOX)
    with pytest.raises(RoadError, match="shape"):
        Obstacle(10.0, 12.0, 0.1, BOX, shape="bumpy")


def test_waypoint_track_interpolates_its_points_and_detours_along_the_normal(tmp_path):
    theta = np.linspace(0, math.pi / 2, 12)
    points = np.column_stack([50 * np.sin(theta), 50 * (1 - np.cos(theta))])
    csv = tmp_path / "arc.csv"
    csv.write_text("X,Y\n" + "\n".join(f"{x},{y}" for x, y in points) + "\n")
    line = waypoint_line(read_track_csv(csv))
    assert not line.is_graph
    np.testing.assert_allclose(line.position(line.arrays.breaks), points, atol=1e-9)
    for x, y in points[1:-1]:
        assert abs(line.project(x, y)[1]) < 1e-9
    # a point 1 m inside the arc is 1 m to the left
    assert line.project(50 * math.sin(0.7) - math.sin(0.7), 50 * (1 - math.cos(0.7)) + math.cos(0.7))[1] \
        == pytest.approx(1.0, abs=1e-3)
    obstacle = Obstacle(30.0, 40.0, 0.8, BOX)
    road = Road(line, obstacles=(obstacle,))
    u_peak = 35.0
    px, py = line.position(u_peak)[0]
    heading = line.heading(u_peak)
    shifted = (px - 0.8 * math.sin(heading), py + 0.8 * math.cos(heading))
    assert abs(road.ideal_line.project(*shifted)[1]) < 2e-3


@pytest.mark.parametrize("x0, xe, epsilon", [(38.0, 42.0, 0.0), (38.0, 42.0, 0.6), (38.0000004, 42.1, -0.5)])
def test_a_detour_whose_knots_fall_on_the_tracks_samples_follows_the_normal(x0, xe, epsilon):
    """On a straight track of waypoints 1 m apart (its parameter, the chord length, is X, give or
    take a rounding), detour stations on the 0.2 m samples' grid or within a rounding of them:
    the ideal line is the centre shifted by eq. 15's detour along the normal, and nothing else
    (it raised 'track waypoints coincide', an ECU's road with a blocked lane among them)."""
    line = waypoint_line(np.column_stack([np.arange(101.0), np.zeros(101)]))
    obstacle = Obstacle(x0, xe, epsilon, BOX)
    ideal = Road(line, obstacles=(obstacle,)).ideal_line
    for x in (10.0, x0, 0.5 * (x0 + xe), 41.0, xe, 70.0):
        expected = obstacle.detour(np.array([x]))[0]
        assert ideal.project(x, expected)[1] == pytest.approx(0.0, abs=1e-6), x


def test_knots_closer_than_the_gap_to_the_one_before_are_left_out():
    """`spaced_knots` compares each knot with the one before it, kept or not: a run of knots each
    closer than the gap to its neighbour keeps only its first; a knot the gap or more on stays.
    `detour_knots` gives each detour's start, middle and end in the obstacles' order."""
    knots = np.array([0.0, 0.5e-3, 1.0e-3, 1.3e-3, 2.5e-3, 5.0])
    assert spaced_knots(knots, 1e-3).tolist() == [0.0, 2.5e-3, 5.0]
    assert spaced_knots(knots, 0.4e-3).tolist() == [0.0, 0.5e-3, 1.0e-3, 2.5e-3, 5.0]
    assert detour_knots([Obstacle(38.0, 42.0, 0.5, BOX), Obstacle(10.0, 11.0, 0.0, BOX)]) == [38.0, 40.0, 42.0, 10.0,
                                                                                                10.5, 11.0]


def test_track_input_errors_name_the_problem(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("X,Y\n0,0\n1,oops\n")
    with pytest.raises(RoadError, match="bad.csv:3"):
        read_track_csv(bad)
    with pytest.raises(RoadError, match="cannot read"):
        read_track_csv(tmp_path / "missing.csv")
    with pytest.raises(RoadError, match="coincide"):
        waypoint_line([[0, 0], [1, 1], [1, 1]])
    with pytest.raises(RoadError, match="at least 2"):
        waypoint_line([[0, 0]])


def test_lane_edges_are_half_a_lane_from_the_centre():
    road = Road(parabolic_line(0.01), lane_width=3.5)
    left, right = road.lane_edges(spacing=5.0)
    for point in left[1:-1]:
        assert road.centre.project(*point)[1] == pytest.approx(1.75, abs=1e-9)
    for point in right[1:-1]:
        assert road.centre.project(*point)[1] == pytest.approx(-1.75, abs=1e-9)
    with pytest.raises(RoadError, match="lane width"):
        Road(straight_line(), lane_width=0.0)
