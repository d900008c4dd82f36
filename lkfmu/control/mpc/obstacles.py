"""Obstacle boxes as the MPC sees them: a side to pass on, per prediction node.

Each box is taken into the centre line's frame: a range of the line parameter u (its length
along the road) and a range of lateral offsets (its width). A prediction node whose footprint
overlaps the box's u-range (plus the margin) must keep its footprint on one side of the box: on
the side the ideal line detours to (left if the ideal line passes the box's centre on its left),
fixed for the whole solve.
"""

import numpy as np

from lkfmu.control.mpc.frenet import U, centre_frame


class ObstacleSides:
    """The boxes of a road in the centre line's frame, and the side rule for each node."""

    def __init__(self, road, vehicle, margin: float):
        centre = road.centre
        self.front = vehicle.lf + vehicle.front_overhang
        self.rear = vehicle.lr + vehicle.rear_overhang
        rows = []
        for obstacle in road.obstacles:
            box = obstacle.box
            u_box, offset, _ = centre.project(box.x, box.y)
            g = centre_frame(centre.arrays, u_box)[3]
            ideal_x, ideal_y = road.ideal_line.position(u_box)[0]
            ideal_offset = centre.project(ideal_x, ideal_y, u_box)[1]
            half_u = (0.5 * box.length + margin) / g
            if ideal_offset >= offset:  # pass on the left: the footprint above the box
                side, bound = 1, offset + 0.5 * box.width + margin
            else:
                side, bound = -1, offset - 0.5 * box.width - margin
            rows.append((u_box - half_u, u_box + half_u, side, bound, g))
        self.boxes = rows
        self.any = bool(rows)

    def sides(self, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per node: the side (+1 keep above `bound`, -1 below, 0 free) and the bound [m]."""
        sides = np.zeros(len(xs), dtype=np.int64)
        bounds = np.zeros(len(xs))
        for u_lo, u_hi, side, bound, g in reversed(self.boxes):
            near = (xs[:, U] + self.front / g >= u_lo) & (xs[:, U] - self.rear / g <= u_hi)
            sides[near] = side
            bounds[near] = bound
        return sides, bounds
