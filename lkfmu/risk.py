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

from lkfmu._jit import kernel
from lkfmu.geometry import corner_contact_time, corner_distance, vehicle_footprint
from lkfmu.params import VehicleParams
from lkfmu.road import Road, project_point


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

    def reset(self) -> None:
        """Search the closest point afresh at the next state (after a jump in state)."""
        self._u = None

    def assess(self, state) -> Risk:
        x, y, psi, vx, vy, _ = map(float, state)
        centre = self.road.centre
        guess = centre.nearest_sample(x, y) if self._u is None else self._u
        corners = vehicle_footprint(x, y, psi, self.vehicle).corners()
        self._u, cog_offset, lane_clearance, tlc, clearance, ttc = _figures(
            centre.arrays, self.road.lane_width / 2, x, y, psi, vx, vy, guess, corners, self._obstacle_corners,
            self.box_clearances)
        return Risk(tlc=tlc, ttc=ttc, obstacle_clearance=clearance, lane_clearance=lane_clearance,
                    cog_offset=cog_offset,
                    lane_departure_warning=bool(tlc < self.tlc_warning or lane_clearance < 0),
                    collision_warning=bool(ttc < self.ttc_warning))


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
