"""Rectangles in the plane: the vehicle's footprint, distances and swept contact times."""

import math

import numpy as np

from lkfmu.params import VehicleParams
from lkfmu.road import Box


def vehicle_footprint(x: float, y: float, psi: float, p: VehicleParams) -> Box:
    """The vehicle's body as a box: length lf + lr plus overhangs, width w_t, rotated by psi."""
    front = p.lf + p.front_overhang
    rear = p.lr + p.rear_overhang
    shift = 0.5 * (front - rear)  # from the CoG to the box centre, along the heading
    return Box(x + shift * math.cos(psi), y + shift * math.sin(psi), front + rear, p.wt, psi)


def _axes(corners: np.ndarray) -> np.ndarray:
    edges = np.roll(corners, -1, axis=0) - corners
    normals = np.column_stack([-edges[:, 1], edges[:, 0]])[:2]
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def _point_segment_distance(point, a, b) -> float:
    ab = b - a
    t = np.clip(np.dot(point - a, ab) / np.dot(ab, ab), 0.0, 1.0)
    return float(np.linalg.norm(point - (a + t * ab)))


def box_distance(a: Box, b: Box) -> float:
    """Smallest distance between two boxes; negative: penetration depth where they overlap."""
    ca, cb = a.corners(), b.corners()
    overlap = math.inf
    for axis in np.vstack([_axes(ca), _axes(cb)]):
        pa, pb = ca @ axis, cb @ axis
        gap = max(pb.min() - pa.max(), pa.min() - pb.max())
        if gap > 0:
            break
        overlap = min(overlap, -gap)
    else:
        return -overlap
    return min(min(_point_segment_distance(p, q[i], q[(i + 1) % 4]) for p in r for i in range(4))
               for r, q in ((ca, cb), (cb, ca)))


def time_to_contact(moving: Box, velocity, fixed: Box) -> float:
    """First time at which `moving`, translating at `velocity`, touches `fixed` (inf: never).

    Separating-axis test on the swept boxes; the heading is held, which is the usual
    constant-velocity assumption of a time-to-collision figure.
    """
    cm, cf = moving.corners(), fixed.corners()
    velocity = np.asarray(velocity, dtype=float)
    enter, leave = -math.inf, math.inf
    for axis in np.vstack([_axes(cm), _axes(cf)]):
        pm, pf = cm @ axis, cf @ axis
        speed = float(velocity @ axis)
        if abs(speed) < 1e-12:
            if pm.max() < pf.min() or pf.max() < pm.min():
                return math.inf
            continue
        t1, t2 = (pf.min() - pm.max()) / speed, (pf.max() - pm.min()) / speed
        enter, leave = max(enter, min(t1, t2)), min(leave, max(t1, t2))
    if enter > leave or leave < 0:
        return math.inf
    return max(enter, 0.0)
