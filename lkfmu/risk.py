"""Risk assessment, each sample: the figures the paper's title promises but does not compute.

- time to lane crossing (TLC): first-order, the footprint's corner nearest a lane edge moving at
  the vehicle's lateral speed relative to the lane;
- time to collision (TTC) with the nearest obstacle ahead: the footprint translating at the
  current global velocity against each obstacle box (`geometry.corner_contact_time`);
- the smallest clearance to obstacle boxes and to the lane edges (negative: overlap/exceedance);
- warnings: lane departure when TLC < tlc_warning or a corner is beyond a lane edge,
  collision when TTC < ttc_warning.
"""

import math
from dataclasses import dataclass

import numpy as np

from lkfmu._jit import FREE, bind, kernel
from lkfmu.geometry import corner_contact_time, corner_distance, footprint_corners
from lkfmu.params import VehicleParams
from lkfmu.road import LineArrays, Road, project_point


FIGURES = ("tlc", "ttc", "obstacle_clearance", "lane_clearance", "cog_offset",  # the columns of `assess_many`
           "lane_departure_warning", "collision_warning")


@dataclass(frozen=True)
class Risk:
    tlc: float  # s, inf when not moving towards an edge
    ttc: float  # s, inf when no obstacle is on the current course
    obstacle_clearance: float  # m, inf without obstacles; < 0: collision
    lane_clearance: float  # m, from the footprint to the nearer lane edge; < 0: outside
    cog_offset: float  # m, lateral offset of the CoG from the lane centre, left +
    lane_departure_warning: bool
    collision_warning: bool


class RiskMonitor:
    """Computes `Risk` for successive states on one road (the closest point of the centre line
    is searched from the previous state's; `reset` forgets it), and keeps the least clearance
    to each obstacle box over the states assessed (`box_clearances`)."""

    def __init__(self, road: Road, vehicle: VehicleParams, tlc_warning: float, ttc_warning: float):
        self.road = road
        self.vehicle = vehicle
        self.tlc_warning = tlc_warning
        self.ttc_warning = ttc_warning
        self._obstacle_corners = np.array([obstacle.box.corners() for obstacle in road.obstacles]).reshape(-1, 4, 2)
        self.box_clearances = np.full(len(road.obstacles), math.inf)  # m, the least to each box so far
        self._u = None
        self._figures = None  # figures_of bound to `fixed_arguments`, at the first assessment

    def reset(self) -> None:
        """Search the closest point afresh at the next state (after a jump in state)."""
        self._u = None

    def assess(self, state) -> Risk:
        figures = np.empty((1, len(FIGURES)))
        self.assess_many(np.asarray(state, dtype=float).reshape(1, -1), figures)
        tlc, ttc, clearance, lane_clearance, cog_offset, lane, collision = figures[0].tolist()
        return Risk(tlc=tlc, ttc=ttc, obstacle_clearance=clearance, lane_clearance=lane_clearance,
                    cog_offset=cog_offset, lane_departure_warning=bool(lane), collision_warning=bool(collision))

    def assess_many(self, states: np.ndarray, out: np.ndarray) -> None:
        """`assess` of successive states (n, 6) in one compiled call, into the rows of `out`
        (n, FIGURES; the warnings 0 or 1)."""
        if self._figures is None:
            self._figures = bind(figures_of, *self.fixed_arguments(), FREE, FREE, FREE, FREE)
        self.advance(self._figures(*self.state_arguments(states), out))

    def fixed_arguments(self) -> tuple:
        """`figures_of`'s first arguments: the road's and the warnings', the same objects for the
        monitor's life (for `lkfmu._jit.bind`)."""
        return (*self.road.centre.arrays, self.road.lane_width / 2, self._obstacle_corners, self.box_clearances,
                self.tlc_warning, self.ttc_warning)

    def state_arguments(self, states: np.ndarray) -> tuple:
        """`figures_of`'s arguments after `fixed_arguments` but `out`, for successive states (n,
        6): for a kernel that assesses them in its own compiled call; `advance` takes the u it
        returns."""
        if self._u is None:
            self._u = self.road.centre.nearest_sample(float(states[0, 0]), float(states[0, 1]))
        return states, self._u, footprint_corners(states, self.vehicle)

    def advance(self, u: float) -> None:
        """The closest point of the last state assessed, where the next search starts."""
        self._u = u


@kernel
def figures_of(breaks, cx, cy, half, obstacles, least, tlc_warning, ttc_warning, states, u, corners, out):
    """`_figures` and the warnings of each state's row (x, y, psi, vx, vy, ...) and footprint
    corners (n, 4, 2), the closest point searched from the previous one's: rows of `out` (n,
    FIGURES), the last u returned. The line comes as its three arrays (a NamedTuple argument
    costs numba a few microseconds a call)."""
    line = LineArrays(breaks, cx, cy)
    for i in range(states.shape[0]):
        u, cog_offset, lane_clearance, tlc, clearance, ttc = _figures(
            line, half, states[i, 0], states[i, 1], states[i, 2], states[i, 3], states[i, 4], u, corners[i],
            obstacles, least)
        out[i, 0], out[i, 1], out[i, 2], out[i, 3], out[i, 4] = tlc, ttc, clearance, lane_clearance, cog_offset
        out[i, 5] = 1.0 if tlc < tlc_warning or lane_clearance < 0.0 else 0.0
        out[i, 6] = 1.0 if ttc < ttc_warning else 0.0
    return u


@kernel
def _figures(line, half, x, y, psi, vx, vy, u, corners, obstacles, least):
    """(u, cog offset, lane clearance, TLC, obstacle clearance, TTC) of the footprint `corners`
    (4, 2) of a vehicle at (x, y, psi) moving at (vx, vy) in its body frame; the centre line's
    closest point is searched from u, the corners' from the CoG's; obstacles (k, 4, 2); `least`
    (k,): the least clearance to each box so far, lowered in place."""
    u, cog_offset, tx, ty = project_point(line, x, y, u)
    heading = math.atan2(ty, tx)
    low, high = math.inf, -math.inf
    for i in range(4):
        offset = project_point(line, corners[i, 0], corners[i, 1], u)[1]
        low, high = min(low, offset), max(high, offset)
    lane_clearance = half - max(high, -low)
    gx = vx * math.cos(psi) - vy * math.sin(psi)
    gy = vx * math.sin(psi) + vy * math.cos(psi)
    lateral_speed = gx * -math.sin(heading) + gy * math.cos(heading)
    if lateral_speed > 1e-9:
        tlc = max(0.0, (half - high) / lateral_speed)
    elif lateral_speed < -1e-9:
        tlc = max(0.0, (half + low) / -lateral_speed)
    else:
        tlc = math.inf
    clearance, ttc = math.inf, math.inf
    for k in range(obstacles.shape[0]):
        distance = corner_distance(corners, obstacles[k])
        least[k] = min(least[k], distance)
        clearance = min(clearance, distance)
        ttc = min(ttc, corner_contact_time(corners, gx, gy, obstacles[k]))
    return u, cog_offset, lane_clearance, tlc, clearance, ttc
