"""Can the car pass a box, or stop short of it? The room a box leaves in the lane, the stopping
distance, and the collisions no controller avoids from a state.

A box is taken at its station in the centre line's frame (it is aligned with the road there):
its lateral extent [low, high] (offsets, left +) widened by a margin, against the lane's edges
at +/- (lane_width / 2 + allowance). The room on its left is (w/2 + allowance) - (high + margin),
on its right (low - margin) + (w/2 + allowance); a side passes when its room holds the
footprint's width w_t. A box with no such side blocks the lane: only a stop avoids it.

The model's largest deceleration is that of eq. 6 summed over the four wheels at the braking
bound, a_brake = |beta_min| mu sum(F_z) / m (|beta_min| mu g with the static loads), and its
stopping distance from speed v is v^2 / (2 a_brake). No tire force exceeds mu F_z (eqs. 6-7), so
the car's acceleration never exceeds a_tire = mu sum(F_z) / m in any direction: a car d metres
from a box cannot arrive there later than T = (v - sqrt(v^2 - 2 a_tire d)) / a_tire (when it
cannot stop, v^2 > 2 a_tire d), nor have moved sideways by more than v_lat T + a_tire T^2 / 2 by
then. Where the stop is beyond the brakes and that sideways reach short of either side's
clearance, the collision is unavoidable from that state, whatever the controller does.
"""

import math
from dataclasses import dataclass

from lkfmu.protocols import NCAP_LSS_MARGIN
from lkfmu.road import line_point


@dataclass(frozen=True)
class BoxRoom:
    """A box in the lane: where it stands along the centre line, its lateral extent, the room on
    either side and the side a car passes on (+1 left, -1 right, 0 none: the lane is blocked)."""

    name: str
    u: float  # centre-line parameter of the box's centre
    g: float  # |c'(u)| there: metres of arc per unit of u
    half_length: float  # m along the road
    low: float  # lateral extent of the box, offsets from the centre line [m]
    high: float
    left: float  # room between the box (with the margin) and the left lane edge [m]
    right: float
    side: int

    def distance(self, u: float, front: float) -> float:
        """Metres along the road from a footprint whose centre line parameter is u (its front
        `front` metres ahead) to the box's near face."""
        return (self.u - u) * self.g - self.half_length - front


def lane_allowance(evaluation: dict) -> float:
    """How far the footprint may leave the lane under the scenario's criterion (its [evaluation]
    table): the lane tolerance, or Euro NCAP LSS's 0.3 m beyond the marking."""
    return NCAP_LSS_MARGIN if evaluation["criterion"] == "ncap_lss" else evaluation["lane_tolerance"]


def box_room(road, obstacle, width: float, margin: float, edge: float) -> BoxRoom:
    """The room `obstacle`'s box leaves between itself (widened by `margin`) and the lane edges at
    +/- `edge` for a footprint `width` wide; the side the ideal line detours to when both pass."""
    centre, box = road.centre, obstacle.box
    u, offset, _ = centre.project(box.x, box.y)
    g = math.hypot(*line_point(centre.arrays, u)[2:4])
    low, high = offset - 0.5 * box.width, offset + 0.5 * box.width
    left, right = edge - (high + margin), (low - margin) + edge
    ideal_x, ideal_y = road.ideal_line.position(u)[0]
    ideal_left = centre.project(ideal_x, ideal_y, u)[1] >= offset
    sides = [side for side, room in ((1, left), (-1, right)) if room >= width]
    side = (1 if ideal_left else -1) if len(sides) == 2 else (sides[0] if sides else 0)
    return BoxRoom(obstacle.name, float(u), g, 0.5 * box.length, low, high, left, right, side)


def tire_acceleration(vehicle) -> float:
    """a_tire = mu sum(F_z) / m: the most any tire force gives the car, in any direction [m/s^2]."""
    return vehicle.mu * 2.0 * (vehicle.fz_front + vehicle.fz_rear) / vehicle.m


def stopping_distance(speed: float, deceleration: float) -> float:
    """v^2 / (2 a) [m]."""
    return speed * speed / (2.0 * deceleration)


def collision_unavoidable(road, vehicle, state, beta_min: float, allowance: float) -> dict | None:
    """The figures of the first box ahead that no controller avoids from `state` (global) within
    the lane and its `allowance` (see the module docstring), or None."""
    centre = road.centre
    u, offset, _ = centre.project(state[0], state[1])
    epsi = state[2] - centre.heading(u)
    speed = state[3] * math.cos(epsi) - state[4] * math.sin(epsi)  # along the road [m/s]
    lateral = state[3] * math.sin(epsi) + state[4] * math.cos(epsi)  # across it, left + [m/s]
    front, half = vehicle.lf + vehicle.front_overhang, 0.5 * vehicle.wt
    tire = tire_acceleration(vehicle)
    brake = -beta_min * tire
    edge = 0.5 * road.lane_width + allowance
    for obstacle in road.obstacles:
        room = box_room(road, obstacle, vehicle.wt, 0.0, edge)
        distance = room.distance(u, front)
        if distance < 0 or offset - half >= room.high or offset + half <= room.low:
            continue  # beside or behind the car, or not in its way
        stop = stopping_distance(speed, brake)
        if stop <= distance or speed * speed <= 2 * tire * distance:
            return None  # a stop in time, or no bound on the arrival to prove the contrary
        arrival = (speed - math.sqrt(speed * speed - 2 * tire * distance)) / tire
        reach = 0.5 * tire * arrival * arrival
        shifts = {"left": room.high - (offset - half) if room.left >= vehicle.wt else math.inf,
                  "right": (offset + half) - room.low if room.right >= vehicle.wt else math.inf}
        if shifts["left"] <= reach + lateral * arrival or shifts["right"] <= reach - lateral * arrival:
            return None
        shift = min(shifts.values())
        return {"box": room.name, "distance": distance, "speed": speed, "stopping_distance": stop,
                "deceleration": brake, "lateral_reach": reach + abs(lateral) * arrival,
                "shift_needed": shift if math.isfinite(shift) else None}  # None: no room beside the box
    return None
