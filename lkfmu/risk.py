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

from lkfmu.geometry import corner_contact_time, corner_distance, vehicle_footprint
from lkfmu.params import VehicleParams
from lkfmu.road import Road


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
        self._obstacle_corners = [obstacle.box.corners() for obstacle in road.obstacles]
        self.box_clearances = [math.inf] * len(self._obstacle_corners)  # m, the least to each box so far
        self._u = None

    def reset(self) -> None:
        """Search the closest point afresh at the next state (after a jump in state)."""
        self._u = None

    def assess(self, state) -> Risk:
        x, y, psi, vx, vy, _ = (float(v) for v in state)
        centre = self.road.centre
        half = self.road.lane_width / 2
        self._u, cog_offset, heading = centre.project(x, y, self._u)
        corners = vehicle_footprint(x, y, psi, self.vehicle).corners()
        offsets = [centre.project(cx, cy, self._u)[1] for cx, cy in corners]
        lane_clearance = half - max(max(offsets), -min(offsets))
        velocity = np.array([vx * math.cos(psi) - vy * math.sin(psi),
                             vx * math.sin(psi) + vy * math.cos(psi)])
        lateral_speed = float(velocity @ (-math.sin(heading), math.cos(heading)))
        if lateral_speed > 1e-9:
            tlc = max(0.0, (half - max(offsets)) / lateral_speed)
        elif lateral_speed < -1e-9:
            tlc = max(0.0, (half + min(offsets)) / -lateral_speed)
        else:
            tlc = math.inf
        clearance, ttc = math.inf, math.inf
        for k, obstacle in enumerate(self._obstacle_corners):
            distance = float(corner_distance(corners, obstacle))
            self.box_clearances[k] = min(self.box_clearances[k], distance)
            clearance = min(clearance, distance)
            ttc = min(ttc, float(corner_contact_time(corners, velocity[0], velocity[1], obstacle)))
        return Risk(tlc=tlc, ttc=ttc, obstacle_clearance=clearance, lane_clearance=lane_clearance,
                    cog_offset=cog_offset,
                    lane_departure_warning=bool(tlc < self.tlc_warning or lane_clearance < 0),
                    collision_warning=bool(ttc < self.ttc_warning))
