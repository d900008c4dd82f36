"""Obstacle boxes as the MPC sees them: a side to pass on, per prediction node.

Each box is taken into the centre line's frame (`lkfmu.passage.box_room`): a range of the line
parameter u (its length along the road) and a range of lateral offsets (its width). A prediction
node whose footprint overlaps the box's u-range (plus the margin) must keep its footprint on one
side of the box: on the side the ideal line detours to (left if the ideal line passes the box's
centre on its left) when the lane leaves room for the footprint on both, else on the side that
has room, fixed for the whole solve. A box that leaves room on neither side blocks the lane: it
has no side rows (steering cannot help; `stopping` brakes for it).
"""

import numpy as np

from lkfmu._jit import kernel
from lkfmu.control.mpc.frenet import EPSI, EY, U


class ObstacleSides:
    """The passable boxes of a road in the centre line's frame (`rooms`: the `BoxRoom` of every
    box), and the side rule for each node."""

    def __init__(self, rooms, vehicle, margin: float):
        self.front = vehicle.lf + vehicle.front_overhang
        self.rear = vehicle.lr + vehicle.rear_overhang
        self.half_width = 0.5 * vehicle.wt
        self.margin = margin
        rows = []
        for index, room in enumerate(rooms):
            if room.side == 0:
                continue
            half_u = (room.half_length + margin) / room.g
            bound = room.high + margin if room.side > 0 else room.low - margin
            rows.append((room.u - half_u, room.u + half_u, room.side, bound, room.g, index))
        self.boxes = rows
        self.any = bool(rows)
        # for `node_sides`: u_lo, u_hi, side, bound, g per box, and the footprint's front and rear
        self.table = np.array([row[:5] for row in rows], dtype=float).reshape(-1, 5)
        self.reach = np.array([self.front, self.rear])

    def _near(self, xs, u_lo, u_hi, g):
        return (xs[:, U] + self.front / g >= u_lo) & (xs[:, U] - self.rear / g <= u_hi)

    def sides(self, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per node: the side (+1 keep above `bound`, -1 below, 0 free) and the bound [m]."""
        sides = np.zeros(len(xs), dtype=np.int64)
        bounds = np.zeros(len(xs))
        node_sides(xs, self.table, self.reach, sides, bounds)
        return sides, bounds

    def contact(self, xs: np.ndarray) -> int | None:
        """The index (in `rooms`) of the first box the plan's footprint runs into: a node beside
        it whose footprint crosses its side bound by more than the margin, into the box itself."""
        if not self.boxes:
            return None
        ce, se = np.cos(xs[:, EPSI]), np.sin(xs[:, EPSI])
        corners = [xs[:, EY] + a * se + b * ce for a in (self.front, -self.rear)
                   for b in (self.half_width, -self.half_width)]
        lowest, highest = np.min(corners, axis=0), np.max(corners, axis=0)
        for u_lo, u_hi, side, bound, g, index in self.boxes:
            near = self._near(xs, u_lo + self.margin / g, u_hi - self.margin / g, g)
            crossing = (bound - lowest) if side > 0 else (highest - bound)
            if np.any(near & (crossing > self.margin)):
                return index
        return None


@kernel
def node_sides(xs, table, reach, sides, bounds):
    """`ObstacleSides.sides` into sides and bounds: the first box (in `table`'s order) whose
    u-range the node's footprint overlaps decides."""
    for k in range(xs.shape[0]):
        sides[k] = 0
        bounds[k] = 0.0
        u = xs[k, U]
        for box in range(table.shape[0]):
            u_lo, u_hi, side, bound, g = table[box]
            if u + reach[0] / g >= u_lo and u - reach[1] / g <= u_hi:
                sides[k] = int(side)
                bounds[k] = bound
                break
