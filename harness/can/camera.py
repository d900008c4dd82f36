"""The lane camera on the bus: what a camera ECU tells a lane-keeping controller about the lane.

`lane_signals(road, state)` gives the signals of the DBC's lane set (LaneGeometry, LanePreview,
ObstacleAhead, DetourAhead, ObstacleExtent) from the scenario's road, measured at the CoG's
closest point of the centre line: the lateral offset (left positive), the heading error (yaw
minus the tangent direction), the curvature there and `PREVIEW_DISTANCE` further along the line,
the lane width, the curvature profile (5 to 60 m ahead: CurvatureNear, CurvatureFar), the nearest
obstacle box ahead (the arc length to its near end, 0 once the CoG is
alongside it, its left and right edges as offsets from the centre line, its length along the
line from there), and what a path planner states: the detour of the ideal line not yet ended nearest ahead
(eq. 15: the arc lengths to its start and end, its amplitude epsilon, its shape). `CameraNode`
sends the set every cycle of the DBC (50 ms), the seven frames together, their counters advancing
together.
"""

import math

import numpy as np

from lkfmu.lane_road import LaneSet
from lkfmu.road import curvature, line_point
from lkfmu.vehicle import STATE_NAMES

LANE_SET = ("LaneGeometry", "LanePreview", "ObstacleAhead", "DetourAhead", "ObstacleExtent", "CurvatureNear",
            "CurvatureFar")
PROFILE = {"CurvatureNear": {"Curvature5": 5.0, "Curvature10": 10.0, "Curvature15": 15.0},  # signal: distance [m]
           "CurvatureFar": {"Curvature30": 30.0, "Curvature40": 40.0, "Curvature60": 60.0}}
DETOUR_SHAPES = ("none", "smooth", "rough")  # the DBC's DetourShape
PREVIEW_DISTANCE = 20.0  # m along the centre line: about 1-2 s ahead at the shipped speeds
NO_OBSTACLE = 655.35  # the DBC's ObstacleDistance "none"
OUTLINE_POINTS = 17  # points of a box's edge where its extent across the line is measured
ARC_SPACING = 0.05  # m of the line's parameter between the arc-length table's points


class ArcTable:
    """The arc length along a line at parameters ARC_SPACING apart (the trapezoid rule on |c'(u)|,
    once: a lane set then costs a few interpolations, not Newton on quadratures)."""

    def __init__(self, line):
        self.u = np.linspace(line.start, line.end, max(2, math.ceil((line.end - line.start) / ARC_SPACING) + 1))
        speed = np.array([math.hypot(*line_point(line.arrays, float(v))[2:4]) for v in self.u])
        self.s = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(self.u))])

    def arc(self, u0: float, u1: float) -> float:
        """Length of the line from u0 to u1 (negative when u1 < u0) [m]."""
        return float(np.interp(u1, self.u, self.s) - np.interp(u0, self.u, self.s))

    def advance(self, u: float, distance: float) -> float:
        """The parameter `distance` further along the line from u (the line's ends beyond it)."""
        return float(np.interp(np.interp(u, self.u, self.s) + distance, self.s, self.u))


def obstacle_extents(road) -> list[tuple[float, float, float, float]]:
    """Each box's (near, far) parameters on the centre line and (left, right) offsets from it,
    over its outline (every edge at OUTLINE_POINTS points: on a bend a straight box's sides bow
    away from the line between its corners)."""
    extents = []
    weights = np.linspace(0.0, 1.0, OUTLINE_POINTS)[:, None]
    for obstacle in road.obstacles:
        corners = obstacle.box.corners()
        outline = np.vstack([a + weights * (b - a) for a, b in zip(corners, np.roll(corners, -1, axis=0))])
        projected = [road.centre.project(x, y) for x, y in outline]
        extents.append((min(p[0] for p in projected), max(p[0] for p in projected),
                        max(p[1] for p in projected), min(p[1] for p in projected)))
    return extents


def _nearest_obstacle(arcs: ArcTable, u: float, extents) -> tuple[float, float, float, float]:
    """(distance, left edge, right edge, length ahead: from the near end or, alongside, the closest
    point to the far end) of the nearest box not yet passed, or NO_OBSTACLE."""
    best = (NO_OBSTACLE, 0.0, 0.0, 0.0)
    for near, far, left, right in extents:
        if far >= u:  # not passed
            distance = max(0.0, arcs.arc(u, near))
            if distance < best[0]:
                best = (distance, left, right, arcs.arc(max(near, u), far))
    return best


def _nearest_detour(road, arcs: ArcTable, u: float) -> dict:
    """DetourAhead's signals: the detour not yet ended that starts first (x0 and xe are the centre
    line's parameters on every road: X on a graph, the station on a track), or none."""
    ahead = [o for o in road.obstacles if o.xe >= u and o.epsilon != 0]
    if not ahead:
        return {"DetourShape": 0, "DetourStart": 0.0, "DetourEnd": 0.0, "DetourAmplitude": 0.0}
    nearest = min(ahead, key=lambda o: o.x0)
    return {"DetourShape": DETOUR_SHAPES.index(nearest.shape), "DetourStart": arcs.arc(u, nearest.x0),
            "DetourEnd": arcs.arc(u, nearest.xe), "DetourAmplitude": nearest.epsilon}


def lane_signals(road, state, u_guess: float | None = None, extents=None,
                 arcs: ArcTable | None = None) -> tuple[dict[str, dict], float]:
    """The lane set's signals (message: {signal: value}) for the vehicle state, and the closest
    point's parameter (the next call's `u_guess`); `extents`: `obstacle_extents(road)` and
    `arcs`: `ArcTable(road.centre)`, if known."""
    x, y, psi = (float(state[STATE_NAMES.index(n)]) for n in ("X", "Y", "psi"))
    u, offset, heading = road.centre.project(x, y, u_guess)
    arcs = ArcTable(road.centre) if arcs is None else arcs
    distance, left, right, length = _nearest_obstacle(arcs, u, obstacle_extents(road) if extents is None else extents)
    return {"LaneGeometry": {"LateralOffset": offset, "HeadingError": math.remainder(psi - heading, 2 * math.pi),
                             "Curvature": curvature(road.centre, u)},
            "LanePreview": {"CurvaturePreview": curvature(road.centre, arcs.advance(u, PREVIEW_DISTANCE)),
                            "PreviewDistance": PREVIEW_DISTANCE, "LaneWidth": road.lane_width},
            "ObstacleAhead": {"ObstacleDistance": distance, "ObstacleLeft": left, "ObstacleRight": right},
            "DetourAhead": _nearest_detour(road, arcs, u), "ObstacleExtent": {"ObstacleLength": length},
            **{name: {signal: curvature(road.centre, arcs.advance(u, ahead))
                      for signal, ahead in signals.items()} for name, signals in PROFILE.items()}}, u


def lane_set(signals: dict[str, dict]) -> LaneSet:
    """The lane set's content from its decoded signals (message: {signal: value}): the inverse of
    `lane_signals`, for a controller that steers from it."""
    geometry, preview, box, detour = (signals[name] for name in LANE_SET[:4])
    shape = DETOUR_SHAPES[int(detour["DetourShape"])] if int(detour["DetourShape"]) < len(DETOUR_SHAPES) else "none"
    return LaneSet(float(geometry["LateralOffset"]), float(geometry["HeadingError"]), float(geometry["Curvature"]),
                   float(preview["CurvaturePreview"]), float(preview["PreviewDistance"]), float(preview["LaneWidth"]),
                   None if float(box["ObstacleDistance"]) >= NO_OBSTACLE - 1e-9 else
                   (float(box["ObstacleDistance"]), float(box["ObstacleLeft"]), float(box["ObstacleRight"]),
                    float(signals["ObstacleExtent"]["ObstacleLength"])),
                   None if shape == "none" else (float(detour["DetourStart"]), float(detour["DetourEnd"]),
                                                 float(detour["DetourAmplitude"]), shape),
                   tuple((distance, float(signals[name][signal])) for name, profile in PROFILE.items()
                         for signal, distance in profile.items()))


class CameraNode:
    """Sends the lane set of the vehicle's state on `network` (a NodeBus or CanNetwork)."""

    def __init__(self, network, codec, road):
        self.network, self.codec, self.road = network, codec, road
        self.cycle = codec.cycle_time(LANE_SET[0])
        self.counter = 0
        self.u = None  # the last closest point: the next projection's start
        self.extents = obstacle_extents(road)  # the boxes stand still
        self.arcs = ArcTable(road.centre)

    def warm_up(self, state) -> None:
        """Compile the kernels of a lane set from no start guess and from one, before the clock runs
        (about 0.1 s each on first use)."""
        _, u = lane_signals(self.road, state, None, self.extents, self.arcs)
        lane_signals(self.road, state, u, self.extents, self.arcs)

    def send_lane(self, t: float, state) -> None:
        signals, self.u = lane_signals(self.road, state, self.u, self.extents, self.arcs)
        for name in LANE_SET:
            self.network.transmit("camera", name, self.codec.encode(name, signals[name], self.counter), t)
        self.counter += 1
