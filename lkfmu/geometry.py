"""Rectangles in the plane: the vehicle's footprint, distances and swept contact times.

The distance and contact-time computations are compiled kernels over corner arrays (4, 2),
counter-clockwise; the functions taking `Box` objects are the public interface.
"""

import functools
import math

import numpy as np

from lkfmu._jit import kernel
from lkfmu.params import VehicleParams
from lkfmu.road import Box, half_extents


def _body(p: VehicleParams) -> tuple[float, float]:
    """The body's length and the shift from the CoG to its centre along the heading."""
    front = p.lf + p.front_overhang
    rear = p.lr + p.rear_overhang
    return front + rear, 0.5 * (front - rear)


def vehicle_footprint(x: float, y: float, psi: float, p: VehicleParams) -> Box:
    """The vehicle's body as a box: length lf + lr plus overhangs, width w_t, rotated by psi."""
    length, shift = _body(p)
    return Box(x + shift * math.cos(psi), y + shift * math.sin(psi), length, p.wt, psi)


def footprint_corners(states: np.ndarray, p: VehicleParams) -> np.ndarray:
    """The corners (n, 4, 2) of `vehicle_footprint` at the states' (X, Y, psi) (n, >= 3), with
    the operations of `Box.corners` (numpy's product of the 4x2 half-extents by each 2x2
    rotation in a stack rounds as the single product does), so the same values."""
    half, shift = _footprint(p)
    rotation, centre = np.empty((len(states), 2, 2)), np.empty((len(states), 1, 2))
    _poses(states, shift, rotation, centre)
    return centre + half @ rotation


@functools.cache
def _footprint(p: VehicleParams) -> tuple[np.ndarray, float]:
    """The footprint's half-extents (4, 2) and the shift of its centre from the CoG."""
    length, shift = _body(p)
    half = half_extents(length, p.wt)
    half.flags.writeable = False
    return half, shift


@kernel
def _poses(states, shift, rotation, centre):
    """The footprints' rotations (n, 2, 2) and centres (n, 1, 2), as in `vehicle_footprint`."""
    for i in range(states.shape[0]):
        c, s = math.cos(states[i, 2]), math.sin(states[i, 2])
        rotation[i, 0, 0], rotation[i, 0, 1], rotation[i, 1, 0], rotation[i, 1, 1] = c, s, -s, c
        centre[i, 0, 0], centre[i, 0, 1] = states[i, 0] + shift * c, states[i, 1] + shift * s


@kernel
def _axes(a, b):
    """The four separating-axis candidates of two rectangles: two edge normals of each."""
    axes = np.empty((4, 2))
    for k, corners in enumerate((a, b)):
        for e in range(2):
            ex = corners[e + 1, 0] - corners[e, 0]
            ey = corners[e + 1, 1] - corners[e, 1]
            norm = math.sqrt(ex * ex + ey * ey)
            axes[2 * k + e, 0] = -ey / norm
            axes[2 * k + e, 1] = ex / norm
    return axes


@kernel
def _project(corners, ax, ay):
    low, high = math.inf, -math.inf
    for i in range(4):
        value = corners[i, 0] * ax + corners[i, 1] * ay
        low, high = min(low, value), max(high, value)
    return low, high


@kernel
def _point_segment(px, py, ax, ay, bx, by):
    dx, dy = bx - ax, by - ay
    t = ((px - ax) * dx + (py - ay) * dy) / (dx * dx + dy * dy)
    t = min(max(t, 0.0), 1.0)
    return math.hypot(px - (ax + t * dx), py - (ay + t * dy))


@kernel
def corner_distance(a, b):
    """Smallest distance between two rectangles; negative: penetration depth."""
    overlap = math.inf
    axes = _axes(a, b)
    for k in range(4):
        la, ha = _project(a, axes[k, 0], axes[k, 1])
        lb, hb = _project(b, axes[k, 0], axes[k, 1])
        gap = max(lb - ha, la - hb)
        if gap > 0.0:
            overlap = math.nan
            break
        overlap = min(overlap, -gap)
    if not math.isnan(overlap):
        return -overlap
    best = math.inf
    for p, q in ((a, b), (b, a)):
        for i in range(4):
            for j in range(4):
                k = (j + 1) % 4
                best = min(best, _point_segment(p[i, 0], p[i, 1], q[j, 0], q[j, 1], q[k, 0], q[k, 1]))
    return best


@kernel
def corner_contact_time(moving, vx, vy, fixed):
    """First time `moving` translating at (vx, vy) touches `fixed`; inf: never."""
    enter, leave = -math.inf, math.inf
    axes = _axes(moving, fixed)
    for k in range(4):
        ax, ay = axes[k, 0], axes[k, 1]
        lm, hm = _project(moving, ax, ay)
        lf, hf = _project(fixed, ax, ay)
        speed = vx * ax + vy * ay
        if abs(speed) < 1e-12:
            if hm < lf or hf < lm:
                return math.inf
            continue
        t1, t2 = (lf - hm) / speed, (hf - lm) / speed
        enter, leave = max(enter, min(t1, t2)), min(leave, max(t1, t2))
    if enter > leave or leave < 0.0:
        return math.inf
    return max(enter, 0.0)


def box_distance(a: Box, b: Box) -> float:
    """Smallest distance between two boxes; negative: penetration depth where they overlap."""
    return float(corner_distance(a.corners(), b.corners()))


def time_to_contact(moving: Box, velocity, fixed: Box) -> float:
    """First time at which `moving`, translating at `velocity`, touches `fixed` (inf: never).

    Separating-axis test on the swept boxes; the heading is held, which is the usual
    constant-velocity assumption of a time-to-collision figure.
    """
    vx, vy = (float(v) for v in velocity)
    return float(corner_contact_time(moving.corners(), vx, vy, fixed.corners()))
