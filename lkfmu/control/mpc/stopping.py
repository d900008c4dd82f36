"""What the MPC does when it cannot pass: no traction above the speed reference, and a brake to
a stop short of a box it cannot get past.

Speed: an interval gets at most the traction that takes the speed its plan starts with to the
speed reference by the interval's end, none at or above the reference: a bound in the QP's box
for the first interval (the command), a cut of the solved plan for the others. So the MPC never
buys room, or time past a box, by speeding up.

No passage (see `lkfmu.passage`): a box whose room in the lane (the lane bound of the MPC, its
edge widened by the scenario's allowance) holds the footprint on neither side blocks the lane; a
passable box is one the plan runs into (`ObstacleSides.contact`: its footprint predicted into
the box) when steering alone no longer clears it, as on low friction. Ahead of either, the MPC
brakes to stop its footprint `obstacle_margin` short of the box: from the sample at which a
blocked box asks `stop_trigger` of the largest deceleration a_brake (as an emergency brake
would, late), or at once for a box the plan runs into. The braking asks, with 20 % in hand,
the deceleration a = v^2 / (2 d) that stops in the distance d left (eq. 6: a = -beta mu
sum(F_z) / m), at most the braking bound: where a stop is beyond the brakes, full braking
lowers the impact speed. The QP keeps steering with that braking held over its horizon
(eta = sqrt(1 - beta^2) of eq. 13 in its model: braking and steering share the grip), still
bound to the sides of the passable boxes. Status "braking_to_stop", and an event when it begins.
A car that has passed the box drives on.
"""

from lkfmu._jit import kernel
from lkfmu.control.mpc.frenet import U, VX
from lkfmu.passage import box_room, stopping_distance, tire_acceleration

HEADROOM = 1.2  # the braking asks this much more than the deceleration that stops in the distance left
CONFIRM = 3  # samples in a row the plan must run into a passable box (a first plan from rest is rough)


class NoPassageBrake:
    """The braking supervisor of one controller: `update` each sample, `beta` while `active`."""

    def __init__(self, road, config, allowance: float):
        p = config.vehicle
        edge = 0.5 * road.lane_width - config.lane_margin + allowance
        self.rooms = [box_room(road, obstacle, p.wt, config.obstacle_margin, edge) for obstacle in road.obstacles]
        self.front = p.lf + p.front_overhang
        self.gap = config.obstacle_margin
        self.trigger = config.stop_trigger
        self.beta_min = config.beta_bounds[0]
        self.per_beta = tire_acceleration(p)  # deceleration per unit of -beta (eq. 6)
        self.a_brake = -self.beta_min * self.per_beta
        self.reset()

    def reset(self) -> None:
        self.active = None  # index of the box being stopped for
        self.contacts = (None, 0)  # the box the plan runs into, and in how many samples in a row

    def memory(self) -> list:
        """The supervisor's state as plain data (the controller's warm start): the boxes by their
        centre's parameter, not their index, so that it carries over to a road whose boxes are
        others (a road rebuilt from the bus forgets the boxes passed, lkfmu/lane_road.py)."""
        return [self._station(self.active), self._station(self.contacts[0]), self.contacts[1]]

    def restore(self, memory) -> None:
        """Resume from `memory()`'s data (None: a state saved before the supervisor, reset): each
        box the box of this road whose length holds its centre's parameter, or none."""
        if memory is None:
            self.reset()
        else:
            self.active, self.contacts = self._box_at(memory[0]), (self._box_at(memory[1]), memory[2])

    def _station(self, index: int | None) -> float | None:
        """The centre-line parameter of a box's centre (None: no box)."""
        return None if index is None else self.rooms[index].u

    def _box_at(self, u: float | None) -> int | None:
        """The index of the box whose length holds centre-line parameter u, or None."""
        if u is None:
            return None
        return next((i for i, room in enumerate(self.rooms) if abs(room.u - u) * room.g <= room.half_length), None)

    def _distance(self, u: float, index: int) -> float:
        """Metres left to stop in at centre-line parameter u: to the box's near face, less the margin."""
        return self.rooms[index].distance(u, self.front) - self.gap

    def _due(self, u: float, speed: float) -> list[int]:
        """The boxes ahead within `stop_trigger` times the stopping distance at full braking."""
        return [index for index, room in enumerate(self.rooms) if room.distance(u, self.front) >= 0
                and speed ** 2 >= 2 * self.trigger * self.a_brake * max(self._distance(u, index), 0.0)]

    def clear(self, u: float, speed: float) -> bool:
        """Whether `update` at centre-line parameter u and speed would decide nothing, the plan
        unread: no stop under way and none due (then its memory is set as `update` sets it, and
        the sample's command is the plan's first, without the plan: `MpcController.step`)."""
        if self.active is not None or self._due(u, speed):
            return False
        self.contacts = (None, 0)
        return True

    def update(self, x, plan, obstacles) -> list[tuple[str, str]]:
        """Decide from the measurement x (Frenet) and the plan (checked against `obstacles`, an
        `ObstacleSides`, only when a stop is due); the event of a stop begun."""
        if not self.rooms:
            return []
        u, speed = float(x[U]), float(x[VX])
        if self.active is not None and self.rooms[self.active].distance(u, self.front) < \
                -2 * self.rooms[self.active].half_length - self.front:
            self.active = None  # passed it (a detour that worked while braking)
        if self.active is not None:
            return []
        due = self._due(u, speed)
        contact = obstacles.contact(plan) if any(self.rooms[i].side != 0 for i in due) else None
        box, count = self.contacts
        self.contacts = (contact, count + 1 if contact == box else 1) if contact is not None else (None, 0)
        for index in due:
            room = self.rooms[index]
            if room.side == 0 or (index == contact and self.contacts[1] >= CONFIRM):
                self.active = index
                distance, stop = max(self._distance(u, index), 0.0), stopping_distance(speed, self.a_brake)
                return [("warn", f"no passage: braking to stop before {room.name} ({distance:.2f} m "
                                 f"left at {speed:.2f} m/s, stopping distance {stop:.2f} m at "
                                 f"{self.a_brake:.2f} m/s^2)")]
        return []

    def beta(self, x) -> float:
        """The braking ratio while active: HEADROOM times what stops in the distance left."""
        distance = self._distance(float(x[U]), self.active)
        needed = float(x[VX]) ** 2 / (2.0 * max(distance, 1e-3))
        return max(self.beta_min, -HEADROOM * needed / self.per_beta)

    def bound(self, xs, us, lengths, speed_ref, lower, upper) -> None:
        """The QP's box for the braking steps (after `build_qp`): the first interval's traction
        limited (`_traction_caps`); the braking held at `beta` in every interval while active.
        The later intervals' traction is cut from the plan after the solve (`limit_plan`): a bound
        on each would cost the dual active-set solver a step per interval wherever the plan sits
        at zero traction."""
        held = self.active is not None
        _braking_box(xs, us, lengths, speed_ref, self.per_beta, held, self.beta(xs[0]) if held else 0.0,
                     lower, upper)

    def limit_plan(self, xs, us, lengths, speed_ref) -> None:
        """The plan's traction cut, in place, to what takes each interval's speed to the reference
        by its end, and none at or above it (eq. 6: acceleration beta mu sum(F_z) / m)."""
        _cut_traction(xs, us, lengths, speed_ref, self.per_beta)


@kernel
def _traction_cap(vx, reference, length, per_beta):
    """The largest beta that takes vx to the reference within `length` (0 at or above it)."""
    return max(0.0, (reference - vx) / (per_beta * length))


@kernel
def _braking_box(xs, us, lengths, speed_ref, per_beta, held, beta, lower, upper):
    """`NoPassageBrake.bound` on the QP's box rows of beta (2 k + 1: steps from the plan's us)."""
    if not held:
        upper[1] = min(upper[1], _traction_cap(xs[0, VX], speed_ref[0], lengths[0], per_beta) - us[0, 1])
        lower[1] = min(lower[1], upper[1])
        return
    for k in range(us.shape[0]):
        lower[2 * k + 1] = beta - us[k, 1]
        upper[2 * k + 1] = beta - us[k, 1]


@kernel
def _cut_traction(xs, us, lengths, speed_ref, per_beta):
    for k in range(us.shape[0]):
        us[k, 1] = min(us[k, 1], _traction_cap(xs[k, VX], speed_ref[k], lengths[k], per_beta))
