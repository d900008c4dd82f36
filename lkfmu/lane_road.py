"""The road rebuilt from a lane set: what a controller steers on without the scenario's map
(`lkfmu ecu --lane-from bus`).

A lane set (the DBC's LaneGeometry, LanePreview, ObstacleAhead, DetourAhead, ObstacleExtent,
CurvatureNear, CurvatureFar) describes the lane in the frame of the car at its instant: the CoG's
lateral offset e from the centre line and its heading error, the curvature at the closest point
and at distances s_k along the line ahead (the preview distance, 5 to 60 m), the lane width, the
nearest box and the detour ahead (eq. 15). `LaneMap.update` rebuilds from it, at each lane set,
the centre line around the car:

    kappa(s) linear between the knots, constant beyond the last and behind the first,
    theta(s) = theta0 + integral of kappa,  c(s) = foot point + integral of (cos theta, sin theta),

with s the arc length from the closest point (BEHIND metres behind it to AHEAD ahead), as cubic
Hermite pieces SEGMENT long (positions by Simpson's rule per piece, tangents exact). The knots
are this lane set's s_k and those of the earlier ones still on the stretch, at their stations
(within MERGE of a newer knot an older one is dropped): the s_k move on with the car, so the sets
together sample the curvature densely (every 0.5 m at 10 m/s), not every 5 to 20 m. It is placed
with the pose of the lane set's instant (the feedback set of the same instant): the foot point is
that position moved e to the right of the line, theta0 that yaw minus the heading error. A later
sample's pose then places the car in it by the motion since that instant alone: the pose serves as
odometry, never as a position on a map (the same road placed anywhere else steers the same).

The line's parameter is a station that goes on across lane sets (the new closest point's station
on the previous road), so that a controller's warm start (Algorithm 1's closest point, the MPC's
plan in the line's frame) carries over to the next road. Boxes and detours are kept while they lie
on the rebuilt stretch (a box stands still; ObstacleAhead reports only the nearest not yet passed,
a detour may go on past its box): a box in the odometry frame, a detour in stations. Each box
becomes an `Obstacle` with the detour that overlaps it (epsilon 0 without one); a detour without
a box is not followed (the scenario format has none). The ideal line (`ideal_from_lane`) is the
centre line shifted along its normal by the detours (one round two boxes counted once), on the
centre line's stations; without a detour (boxes alone: a blocked lane) the centre line itself.

A lane set that describes no road is refused (`LaneSetRejected`, its reason one of REJECTIONS) and
the map stays as it was: no lane width; a detour whose end is before its start or at it, or
whose amplitude exceeds half its length (eq. 15); a box beyond the centre of the line's bend
(its middle's offset kappa * offset >= 1: no arc beside the line there). A box whose near end is
beyond the rebuilt stretch (AHEAD) is left until it is on it, and of a longer one only its part on
the stretch is kept (beyond, the line is not known).
"""

import math
from dataclasses import dataclass

import numpy as np

from lkfmu.errors import LkfmuError
from lkfmu.road import (Box, CentreLine, LineArrays, Obstacle, Road, curvature, detour_knots, line_values,
                        spaced_knots)

BEHIND = 20.0  # m of centre line behind the closest point
AHEAD = 120.0  # m ahead: the MPC's horizon (about 1.5 s) at up to 80 m/s; Algorithm 1's samples a few metres
SEGMENT = 1.0  # m: the length of a Hermite piece
MERGE = 0.25  # m: an earlier lane set's curvature this close to a newer one's is dropped
BREAK_GAP = 1e-6  # m of station: the least distance between the ideal line's breaks (`ideal_from_lane`)
REJECTIONS = ("no_lane_width", "detour_end_before_start", "detour_zero_length", "detour_too_steep",
              "box_beyond_bend_centre")  # why a lane set gives no road (`LaneSetRejected.reason`)


class LaneSetRejected(LkfmuError):
    """A lane set that describes no road: `reason` (one of REJECTIONS) and the words why."""

    def __init__(self, reason: str, words: str):
        super().__init__(words)
        self.reason = reason


@dataclass(frozen=True)
class LaneSet:
    """One lane set's content (the DBC's signals, in SI units)."""

    offset: float  # CoG's lateral offset from the centre line, left + [m]
    heading_error: float  # yaw minus the centre line's direction [rad]
    curvature: float  # at the closest point, left + [1/m]
    curvature_preview: float  # preview_distance further along the line [1/m]
    preview_distance: float  # m
    lane_width: float  # m
    box: tuple[float, float, float, float] | None = None  # near end's distance, left and right edges, length on [m]
    detour: tuple[float, float, float, str] | None = None  # start, end distances, amplitude [m], shape
    profile: tuple[tuple[float, float], ...] = ()  # further (distance [m], curvature [1/m]) ahead

    def knots(self) -> tuple[np.ndarray, np.ndarray]:
        """The distances ahead (from 0, ascending) and the curvature at each."""
        known = {0.0: self.curvature, **dict(self.profile)}
        if self.preview_distance > 0:
            known[self.preview_distance] = self.curvature_preview
        distances = np.array(sorted(known))
        return distances, np.array([known[d] for d in distances])

    def check(self) -> None:
        """Raise LaneSetRejected where the signals alone describe no road (the box's bend is
        checked on the rebuilt line, `LaneMap`)."""
        if self.lane_width <= 0:
            raise LaneSetRejected("no_lane_width", f"lane width {self.lane_width:g} m")
        if self.detour is not None:
            begin, end, epsilon, _ = self.detour
            if end < begin:
                raise LaneSetRejected("detour_end_before_start", f"detour from {begin:g} m to {end:g} m ahead")
            if end == begin:
                raise LaneSetRejected("detour_zero_length", f"detour from {begin:g} m to {end:g} m ahead")
            if abs(epsilon) > (end - begin) / 2:
                raise LaneSetRejected("detour_too_steep", f"detour amplitude {epsilon:g} m over half its length "
                                      f"{(end - begin) / 2:g} m (eq. 15)")


def lane_heading(s, theta0: float, distances: np.ndarray, kappa: np.ndarray) -> np.ndarray:
    """theta(s) of the rebuilt line, theta0 at s = 0: the curvature linear between the knots
    (distances ascending, kappa), constant beyond the last and behind the first."""
    s = np.asarray(s, dtype=float)
    if distances[0] != 0.0:
        return theta0 + _turned(s, distances, kappa) - _turned(np.zeros(1), distances, kappa)[0]
    return theta0 + _turned(s, distances, kappa)


def _turned(s: np.ndarray, distances: np.ndarray, kappa: np.ndarray) -> np.ndarray:
    """The integral of the interpolated curvature from the first knot to s."""
    inside = np.clip(s, distances[0], distances[-1])
    lengths = np.diff(distances)
    turned = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * lengths)])  # theta at the knots
    k = np.clip(np.searchsorted(distances, inside, side="right") - 1, 0, max(len(distances) - 2, 0))
    into = inside - distances[k]
    slope = np.diff(kappa)[k] / lengths[k] if len(distances) > 1 else 0.0
    return (turned[k] + kappa[k] * into + 0.5 * slope * into**2
            + np.where(s > distances[-1], kappa[-1], kappa[0]) * (s - inside))


def centre_from_lane(x: float, y: float, theta0: float, distances, kappa, station: float) -> CentreLine:
    """The centre line through (x, y) with direction theta0 there (parameter `station`), its
    curvature `kappa` at `distances` from there (ascending); BEHIND to AHEAD metres, Hermite
    pieces SEGMENT long."""
    nodes = np.arange(-BEHIND, AHEAD + SEGMENT / 2, SEGMENT)
    heading = lambda s: lane_heading(s, theta0, distances, kappa)  # noqa: E731
    theta, middle = heading(nodes), heading(nodes[:-1] + SEGMENT / 2)
    steps = SEGMENT / 6 * np.column_stack([np.cos(theta[:-1]) + 4 * np.cos(middle) + np.cos(theta[1:]),
                                           np.sin(theta[:-1]) + 4 * np.sin(middle) + np.sin(theta[1:])])
    points = np.vstack([[0.0, 0.0], np.cumsum(steps, axis=0)])
    points += np.array([x, y]) - points[int(round(BEHIND / SEGMENT))]
    tangents = np.column_stack([np.cos(theta), np.sin(theta)])
    return _hermite(station + nodes, points[:-1], points[1:], tangents[:-1], tangents[1:])


def _hermite(breaks, starts, ends, start_slopes, end_slopes) -> CentreLine:
    """Cubic Hermite pieces between `breaks`: each from its start to its end point (n, 2) with the
    derivatives in u given at either end (one-sided where the line kinks)."""
    h = np.diff(breaks)[:, None]
    chord = (ends - starts) / h
    a2 = (3 * chord - 2 * start_slopes - end_slopes) / h
    a3 = (start_slopes + end_slopes - 2 * chord) / h**2
    coefficients = [np.column_stack([starts[:, k], start_slopes[:, k], a2[:, k], a3[:, k]]) for k in range(2)]
    return CentreLine(LineArrays(np.asarray(breaks, dtype=float), *coefficients), is_graph=False)


def _detours(obstacles, u: np.ndarray):
    """The detours' offset (eq. 15) and its derivative at u."""
    offset, slope = np.zeros_like(u), np.zeros_like(u)
    for obstacle in obstacles:
        for a, b, c in obstacle.detour_pieces():
            inside = (u >= a) & (u <= b)
            s = u[inside] - a
            offset[inside] += c[0] + s * (c[1] + s * (c[2] + s * c[3]))
            slope[inside] += c[1] + s * (2 * c[2] + 3 * s * c[3])
    return offset, slope


def ideal_from_lane(centre: CentreLine, obstacles) -> CentreLine:
    """The centre line shifted along its left normal n by the detours d (eq. 15): P = c + d n,
    P' = c' + d' n - d kappa |c'| t, as Hermite pieces between the centre's breaks and the
    detours' start, middle and end (where a rough one kinks: its derivatives one-sided)."""
    breaks = centre.arrays.breaks
    marks = [m for m in detour_knots(obstacles) if breaks[0] < m < breaks[-1]]
    breaks = spaced_knots(np.union1d(breaks, marks), BREAK_GAP)

    def at(u, side):
        point, d1, d2 = line_values(centre.arrays, u)
        speed = np.hypot(d1[:, 0], d1[:, 1])
        tangent = d1 / speed[:, None]
        normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
        kappa = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / speed**3
        offset, slope = _detours(obstacles, u + side * 1e-9)
        return (point + offset[:, None] * normal,
                d1 + slope[:, None] * normal - (offset * kappa * speed)[:, None] * tangent)

    (starts, start_slopes), (ends, end_slopes) = at(breaks[:-1], 1.0), at(breaks[1:], -1.0)
    return _hermite(breaks, starts, ends, start_slopes, end_slopes)


class LaneMap:
    """The controller's road, rebuilt at each lane set (`update`); `road` is the latest."""

    def __init__(self):
        self.road: Road | None = None
        self.station = 0.0  # the closest point's station at the last lane set
        # immutable (tuples, a read-only array), so that `update` can restore them after a rejection
        self.boxes: tuple[Box, ...] = ()  # in the odometry frame
        self.detours: tuple[tuple[float, float, float, str], ...] = ()  # (x0, xe, epsilon, shape) in stations
        self.curvatures = _frozen(np.empty((0, 2)))  # (station, curvature) of the lane sets so far, ascending

    def update(self, lane: LaneSet, pose) -> Road:
        """The road of a lane set, placed by the pose (X, Y, psi) of its instant; LaneSetRejected
        (the map as it was) for a lane set that describes no road."""
        lane.check()
        kept = dict(vars(self))  # every attribute immutable: replaced, never changed in place
        try:
            return self._update(lane, pose)
        except LaneSetRejected:
            vars(self).update(kept)
            raise

    def _update(self, lane: LaneSet, pose) -> Road:
        px, py, psi = (float(v) for v in pose)
        theta0 = psi - lane.heading_error
        fx, fy = px + lane.offset * math.sin(theta0), py - lane.offset * math.cos(theta0)
        if self.road is not None:
            self.station = self.road.centre.project(fx, fy, self.station)[0]
        start = self.station - BEHIND
        distances, kappa = self._profile(lane)
        centre = centre_from_lane(fx, fy, theta0, distances - self.station, kappa, self.station)
        self.boxes = tuple(b for b in self.boxes if centre.project(b.x, b.y, self.station)[0] + b.length / 2 >= start)
        self.detours = tuple(d for d in self.detours if d[1] >= start)
        if lane.box is not None:
            self._keep_box(centre, lane.box)
        if lane.detour is not None:
            begin, end, epsilon, shape = lane.detour
            x0, xe = self.station + begin, self.station + end
            self.detours = (*(d for d in self.detours if d[1] < x0 or d[0] > xe), (x0, xe, epsilon, shape))
        obstacles = tuple(self._obstacles(centre))
        detoured = list({(o.x0, o.xe): o for o in obstacles if o.epsilon != 0}.values())  # round two boxes: once
        self.road = Road(centre, lane.lane_width, obstacles, ideal_from_lane(centre, detoured) if detoured else centre)
        return self.road

    def _profile(self, lane: LaneSet) -> tuple[np.ndarray, np.ndarray]:
        """The curvature at stations: this lane set's knots, and those of earlier ones on the
        rebuilt stretch not within MERGE of a newer knot (the knots move on with the car, so the
        sets together sample the road densely)."""
        distances, kappa = lane.knots()
        new = np.column_stack([self.station + distances, kappa])
        old = self.curvatures[(self.curvatures[:, 0] >= self.station - BEHIND)]
        if len(old):
            old = old[np.abs(old[:, 0, None] - new[None, :, 0]).min(axis=1) > MERGE]
        merged = np.vstack([old, new])
        self.curvatures = _frozen(merged[np.argsort(merged[:, 0], kind="stable")])
        return self.curvatures[:, 0], self.curvatures[:, 1]

    def _keep_box(self, centre: CentreLine, box) -> None:
        """The reported box (its part on the rebuilt stretch), replacing any kept one it overlaps
        along the line; alongside (distance 0: its near end not told), a kept one stays; an empty
        one, or one beyond the stretch, is none."""
        distance, left, right, along = box
        if not (along > 0 and left > right) or distance >= AHEAD:  # nothing left ahead, no box, or not yet on
            return  # the rebuilt stretch (a later lane set reports it again)
        along = min(along, AHEAD - distance)  # the part on the stretch: beyond, the line is not known
        middle = self.station + distance + along / 2
        x, y = centre.position(middle)[0]
        heading = centre.heading(middle)
        offset = (left + right) / 2
        bend = curvature(centre, middle) * offset
        if bend >= 1:
            raise LaneSetRejected("box_beyond_bend_centre", f"box {offset:g} m beside a line of radius "
                                  f"{offset / bend:g} m there")
        length = along * (1 - bend)  # the arc beside the line, at the box
        new = Box(x - math.sin(heading) * offset, y + math.cos(heading) * offset, length, left - right, heading)

        def apart(kept: Box) -> bool:
            u = centre.project(kept.x, kept.y, middle)[0]
            return abs(u - middle) > (kept.length + along) / 2

        others = tuple(b for b in self.boxes if apart(b))
        if distance > 0 or len(others) == len(self.boxes):
            self.boxes = (*others, new)

    def _obstacles(self, centre: CentreLine):
        """Each kept box with the detour that overlaps it along the line."""
        for box in self.boxes:
            u = centre.project(box.x, box.y, self.station)[0]
            near, far = u - box.length / 2, u + box.length / 2
            detour = next((d for d in self.detours if d[0] <= far and d[1] >= near), None)
            if detour is None:
                yield Obstacle(near, far, 0.0, box)
            else:
                yield Obstacle(detour[0], detour[1], detour[2], box, detour[3])


def _frozen(array: np.ndarray) -> np.ndarray:
    """`array`, made read-only."""
    array.flags.writeable = False
    return array
