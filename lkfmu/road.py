"""Road geometry (Sec. II-B): centre lines, lane, obstacles with Hermite detours (eqs. 14-15).

Every centre line is a parametric piecewise cubic (X(u), Y(u)). The paper's roads are graphs of
y(x) (straight y = m, inclined y = a x + m, parabolic y = k x^2 + m, eq. 14) with X(u) = u;
those and their cubic-Hermite obstacle detours are represented exactly. A user's track is a
chord-length cubic spline through waypoints. Following HighwayEnv's lane interface, everything
else (closest point, lateral offset, heading) is built once on `position` and `project`.

Obstacle detours shift the ideal line by epsilon between x0 and xe with the peak at the middle:
on graph roads in +y, as in the paper; on waypoint tracks along the left normal, with x0 and xe
read as stations (chord length) along the track.
"""

import csv
import math
import reprlib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import NamedTuple

import numpy as np

from lkfmu._jit import kernel
from lkfmu.errors import RoadError, import_needed
from lkfmu.files import read_text_file

DEFAULT_LANE_WIDTH = 3.5  # m
DEFAULT_ROAD_LENGTH = 100.0  # m (Table 2)
MAX_ROAD_LENGTH = 1e5  # m: a road's or track's length (so that sampling it stays cheap)
MAX_TRACK_BYTES = 8 << 20
MAX_WAYPOINTS = 100_000
MAX_COORDINATE = 1e5  # m: |X|, |Y| of a waypoint
KNOT_GAP = 1e-3  # m: the least distance of a re-splined track's samples from a detour's knots


class LineArrays(NamedTuple):
    """Breakpoints (n+1,) and ascending-power coefficients (n, 4) of X and Y per segment."""

    breaks: np.ndarray
    cx: np.ndarray
    cy: np.ndarray


@kernel
def _segment(breaks, u):
    """Index of the segment holding u; the end segments extend beyond the breakpoints."""
    k = np.searchsorted(breaks, u, side="right") - 1
    return min(max(k, 0), breaks.shape[0] - 2)


@kernel
def line_point(line, u):
    """X, Y and their first and second derivatives in u."""
    k = _segment(line.breaks, u)
    s = u - line.breaks[k]
    a = line.cx[k]
    b = line.cy[k]
    x = a[0] + s * (a[1] + s * (a[2] + s * a[3]))
    y = b[0] + s * (b[1] + s * (b[2] + s * b[3]))
    dx = a[1] + s * (2.0 * a[2] + 3.0 * s * a[3])
    dy = b[1] + s * (2.0 * b[2] + 3.0 * s * b[3])
    ddx = 2.0 * a[2] + 6.0 * s * a[3]
    ddy = 2.0 * b[2] + 6.0 * s * b[3]
    return x, y, dx, dy, ddx, ddy


def line_values(arrays: LineArrays, u: np.ndarray):
    """Points and first and second derivatives in u (each (n, 2)) at the parameters u (n,):
    `line_point`'s operations, in its order, on arrays."""
    k = np.clip(np.searchsorted(arrays.breaks, u, side="right") - 1, 0, len(arrays.breaks) - 2)
    s = (u - arrays.breaks[k])[:, None]
    c = np.stack([arrays.cx[k], arrays.cy[k]], axis=1)  # (n, 2, 4)
    point = c[..., 0] + s * (c[..., 1] + s * (c[..., 2] + s * c[..., 3]))
    return point, c[..., 1] + s * (2.0 * c[..., 2] + 3.0 * s * c[..., 3]), 2.0 * c[..., 2] + 6.0 * s * c[..., 3]


@kernel
def line_third_derivatives(line, u):
    """d^3 X / du^3 and d^3 Y / du^3 at u (constant on a segment)."""
    k = _segment(line.breaks, u)
    return 6.0 * line.cx[k, 3], 6.0 * line.cy[k, 3]


@kernel
def project_point(line, px, py, u):
    """Closest point of the line to (px, py) by Newton's method from the guess u.

    Returns (u, lateral offset, unit tangent x, unit tangent y); the offset is positive to the
    left of the direction of travel.
    """
    for _ in range(12):
        x, y, dx, dy, ddx, ddy = line_point(line, u)
        ex, ey = x - px, y - py
        g = ex * dx + ey * dy
        h = dx * dx + dy * dy + ex * ddx + ey * ddy
        if h <= 0.0:
            h = dx * dx + dy * dy
        step = g / h
        u -= step
        if abs(step) < 1e-10:
            break
    x, y, dx, dy, _, _ = line_point(line, u)
    norm = math.sqrt(dx * dx + dy * dy)
    tx, ty = dx / norm, dy / norm
    return u, tx * (py - y) - ty * (px - x), tx, ty


def curvature(line, u: float) -> float:
    """Signed curvature of a line (a `CentreLine`) at parameter u, left turns positive [1/m]."""
    _, _, dx, dy, ddx, ddy = line_point(line.arrays, float(u))
    return (dx * ddy - dy * ddx) / (dx * dx + dy * dy) ** 1.5


def _shift(coeffs: np.ndarray, c: float) -> np.ndarray:
    """Coefficients of p(s + c) from those of the cubic p(s)."""
    a0, a1, a2, a3 = coeffs
    return np.array([
        a0 + c * (a1 + c * (a2 + c * a3)),
        a1 + c * (2 * a2 + 3 * c * a3),
        a2 + 3 * c * a3,
        a3,
    ])


@dataclass(frozen=True)
class CentreLine:
    """A parametric piecewise-cubic line; `is_graph` when X(u) = u (a graph y(x))."""

    arrays: LineArrays
    is_graph: bool

    @property
    def start(self) -> float:
        return float(self.arrays.breaks[0])

    @property
    def end(self) -> float:
        return float(self.arrays.breaks[-1])

    def position(self, u) -> np.ndarray:
        """Points (..., 2) at parameters u."""
        u = np.atleast_1d(np.asarray(u, dtype=float))
        return line_values(self.arrays, u.ravel())[0].reshape(u.shape + (2,))

    def heading(self, u: float) -> float:
        """Direction of the tangent at u [rad]."""
        _, _, dx, dy, _, _ = line_point(self.arrays, float(u))
        return math.atan2(dy, dx)

    def sample(self, spacing: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
        """Parameters and points at about `spacing` apart along the line, for search and plots."""
        n = max(2, int(math.ceil((self.end - self.start) / spacing)) + 1)
        u = np.linspace(self.start, self.end, n)
        return u, self.position(u)

    def normals(self, spacing: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
        """The points of `sample` and the unit normals (left) there, from the tangent's heading
        as `heading` gives it."""
        u, _ = self.sample(spacing)
        points, tangents, _ = line_values(self.arrays, u)
        headings = np.array([math.atan2(dy, dx) for dx, dy in tangents.tolist()])
        return points, np.column_stack([-np.sin(headings), np.cos(headings)])

    @cached_property
    def _search_grid(self):
        return self.sample(0.5)

    def nearest_sample(self, x: float, y: float) -> float:
        """The parameter of the line's sample (every 0.5 m) nearest (x, y): where `project`
        starts without a guess."""
        u_grid, points = self._search_grid
        return float(u_grid[np.argmin(np.sum((points - (x, y)) ** 2, axis=1))])

    def project(self, x: float, y: float, u_guess: float | None = None) -> tuple[float, float, float]:
        """Closest point to (x, y): (u, lateral offset left-positive, tangent heading)."""
        if u_guess is None:
            u_guess = self.nearest_sample(x, y)
        u, offset, tx, ty = project_point(self.arrays, float(x), float(y), float(u_guess))
        return u, offset, math.atan2(ty, tx)

    def offset_points(self, offset: float, spacing: float = 0.25) -> np.ndarray:
        """Points of the parallel curve at a lateral distance (left positive), e.g. lane edges."""
        points, normals = self.normals(spacing)
        return points + offset * normals


def graph_line(coeffs_y, start: float, length: float, breaks=None) -> CentreLine:
    """The graph y(x) = sum coeffs_y[i] x^i (degree <= 3) over [start, start + length]."""
    if not (math.isfinite(length) and length > 0):
        raise RoadError(f"road length must be > 0, got {length}")
    breaks = np.array([start, start + length] if breaks is None else breaks, dtype=float)
    coeffs = np.zeros(4)
    coeffs[: len(coeffs_y)] = coeffs_y
    cy = np.array([_shift(coeffs, b) for b in breaks[:-1]])
    cx = np.array([[b, 1.0, 0.0, 0.0] for b in breaks[:-1]])
    return CentreLine(LineArrays(breaks, cx, cy), is_graph=True)


def straight_line(m: float = 0.0, length: float = DEFAULT_ROAD_LENGTH, start: float = 0.0):
    """Straight road y = m."""
    return graph_line([m], start, length)


def inclined_line(a: float, m: float = 0.0, length: float = DEFAULT_ROAD_LENGTH, start: float = 0.0):
    """Inclined straight road y = a x + m."""
    return graph_line([m, a], start, length)


def parabolic_line(k: float, m: float = 0.0, length: float = DEFAULT_ROAD_LENGTH, start: float = 0.0):
    """Parabolic road y = k x^2 + m (eq. 14)."""
    return graph_line([m, 0.0, k], start, length)


def waypoint_line(points) -> CentreLine:
    """A C2 cubic spline through waypoints (N, 2), parametrised by chord length."""
    CubicSpline = import_needed("scipy.interpolate", "a track road (road.type = \"track\")").CubicSpline
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 2 or len(points) < 2:
        raise RoadError(f"a track needs at least 2 waypoints of (X, Y), got shape {points.shape}")
    if not np.all(np.isfinite(points)):
        raise RoadError("track waypoints must be finite numbers")
    chords = np.linalg.norm(np.diff(points, axis=0), axis=1)
    if np.any(chords < 1e-6):
        bad = int(np.argmin(chords))
        raise RoadError(f"track waypoints {bad} and {bad + 1} coincide")
    u = np.concatenate([[0.0], np.cumsum(chords)])
    spline = CubicSpline(u, points, bc_type="natural")
    # scipy's c[i, k, dim] holds the coefficient of s^(3 - i); we store ascending powers
    c = spline.c[::-1]
    return CentreLine(LineArrays(u, c[:, :, 0].T.copy(), c[:, :, 1].T.copy()), is_graph=False)


def read_track_csv(path) -> np.ndarray:
    """Waypoints from a CSV of X,Y rows (an optional header line is skipped); each error names
    the file and row: not UTF-8, more than MAX_WAYPOINTS rows, a value beyond MAX_COORDINATE."""
    path = Path(path)
    rows = csv.reader(read_text_file(path, MAX_TRACK_BYTES, RoadError).splitlines())
    points = []
    for number, row in enumerate(rows, start=1):
        if not row or all(not cell.strip() for cell in row):
            continue
        try:
            x, y = (float(cell) for cell in row)
        except ValueError:
            if number == 1:
                continue  # header
            raise RoadError(f"{path}:{number}: expected two numbers X,Y, got {reprlib.repr(row)}") from None
        if not (abs(x) <= MAX_COORDINATE and abs(y) <= MAX_COORDINATE):
            raise RoadError(f"{path}:{number}: X, Y must be in [-{MAX_COORDINATE:.0f}, "
                            f"{MAX_COORDINATE:.0f}] m, got {reprlib.repr(row)}")
        points.append((x, y))
        if len(points) > MAX_WAYPOINTS:
            raise RoadError(f"{path}:{number}: at most {MAX_WAYPOINTS} waypoints")
    return np.array(points).reshape(-1, 2)


_UNIT_CORNERS = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]])  # a box's corners in half-sizes, counter-clockwise


@dataclass(frozen=True)
class Box:
    """A rectangle: centre, length along its heading, width across it [m, rad]."""

    x: float
    y: float
    length: float
    width: float
    heading: float = 0.0

    def __post_init__(self):
        if not (self.length > 0 and self.width > 0):
            raise RoadError(f"box length and width must be > 0, got {self.length} x {self.width}")

    def corners(self) -> np.ndarray:
        """The four corners (4, 2), counter-clockwise."""
        c, s = math.cos(self.heading), math.sin(self.heading)
        return (self.x, self.y) + half_extents(self.length, self.width) @ np.array([[c, s], [-s, c]])


def half_extents(length: float, width: float) -> np.ndarray:
    """A box's corners (4, 2) relative to its centre at heading 0, counter-clockwise."""
    return _UNIT_CORNERS * (length / 2, width / 2)


OBSTACLE_SHAPES = ("smooth", "rough")


@dataclass(frozen=True)
class Obstacle:
    """An obstacle: the detour it asks of the ideal line and the box it occupies.

    The detour has amplitude epsilon between stations x0 and xe, peak at the middle, and
    |epsilon| <= (xe - x0) / 2 (eq. 15). "smooth": C1 cubic Hermite, zero slope at the three
    points; "rough": linear between them (C0, the steep variant).
    """

    x0: float
    xe: float
    epsilon: float
    box: Box
    shape: str = "smooth"
    name: str = "obstacle"

    def __post_init__(self):
        if not (math.isfinite(self.x0) and math.isfinite(self.xe) and self.xe > self.x0):
            raise RoadError(f"{self.name}: needs x0 < xe, got x0={self.x0}, xe={self.xe}")
        half = (self.xe - self.x0) / 2
        if not abs(self.epsilon) <= half:
            raise RoadError(
                f"{self.name}: |epsilon| = {abs(self.epsilon)} m exceeds (xe - x0)/2 = {half} m (eq. 15)"
            )
        if self.shape not in OBSTACLE_SHAPES:
            raise RoadError(f"{self.name}: shape must be one of {OBSTACLE_SHAPES}, got {self.shape!r}")

    def detour_pieces(self) -> list[tuple[float, float, np.ndarray]]:
        """(start, end, ascending coefficients in s = u - start) of each piece of the detour."""
        xm = 0.5 * (self.x0 + self.xe)
        h, e = xm - self.x0, self.epsilon
        if self.shape == "smooth":  # cubic Hermite, zero slopes at x0, xm, xe
            rise = np.array([0.0, 0.0, 3 * e / h**2, -2 * e / h**3])
            fall = np.array([e, 0.0, -3 * e / h**2, 2 * e / h**3])
        else:
            rise = np.array([0.0, e / h, 0.0, 0.0])
            fall = np.array([e, -e / h, 0.0, 0.0])
        return [(self.x0, xm, rise), (xm, self.xe, fall)]

    def detour(self, u) -> np.ndarray:
        """Detour offset at stations u."""
        u = np.asarray(u, dtype=float)
        out = np.zeros_like(u)
        for a, b, c in self.detour_pieces():
            inside = (u >= a) & (u <= b)
            s = u[inside] - a
            out[inside] = c[0] + s * (c[1] + s * (c[2] + s * c[3]))
        return out


def _with_graph_detours(line: CentreLine, obstacles) -> CentreLine:
    """Exact sum of a graph line and its obstacles' detours, as a finer piecewise cubic."""
    base = line.arrays
    cuts = {float(b) for b in base.breaks}
    for obstacle in obstacles:
        for a, b, _ in obstacle.detour_pieces():
            cuts.update((a, b))
    breaks = np.array(sorted(cuts))
    cy = []
    for a, b in zip(breaks[:-1], breaks[1:]):
        k = int(_segment(base.breaks, 0.5 * (a + b)))
        coeffs = _shift(base.cy[k], a - base.breaks[k])
        for obstacle in obstacles:
            for start, end, piece in obstacle.detour_pieces():
                if start <= a and b <= end:
                    coeffs = coeffs + _shift(piece, a - start)
        cy.append(coeffs)
    cx = np.array([[a, 1.0, 0.0, 0.0] for a in breaks[:-1]])
    return CentreLine(LineArrays(breaks, cx, np.array(cy)), is_graph=True)


def detour_knots(obstacles) -> list[float]:
    """Each obstacle's detour start, middle and end: where its pieces meet (a rough one kinks)."""
    return [x for o in obstacles for x in (o.x0, 0.5 * (o.x0 + o.xe), o.xe)]


def spaced_knots(knots: np.ndarray, gap: float) -> np.ndarray:
    """Ascending knots less each closer than `gap` (in the spline's parameter) to the one
    before it, as a spline's knots must not coincide."""
    return knots[np.concatenate([[True], np.diff(knots) >= gap])]


def _with_normal_detours(line: CentreLine, obstacles) -> CentreLine:
    """A waypoint track shifted along its normal by the detours, re-splined densely: at 0.2 m
    and at each detour's start, middle and end (`detour_knots`), a sample within KNOT_GAP of one
    of those (or of an earlier one, `spaced_knots`) left out, as the waypoints of a spline must
    not coincide."""
    u, _ = line.sample(0.2)
    knots = spaced_knots(np.unique(detour_knots(obstacles)), KNOT_GAP)
    u = np.union1d(u[np.abs(u[:, None] - knots).min(axis=1) >= KNOT_GAP], knots)
    points = line.position(u)
    headings = np.array([line.heading(v) for v in u])
    offset = sum(o.detour(u) for o in obstacles)
    shifted = points + offset[:, None] * np.column_stack([-np.sin(headings), np.cos(headings)])
    return waypoint_line(shifted)


@dataclass(frozen=True)
class Road:
    """A lane of given width around a centre line, with obstacles."""

    centre: CentreLine
    lane_width: float = DEFAULT_LANE_WIDTH
    obstacles: tuple[Obstacle, ...] = field(default_factory=tuple)
    ideal: CentreLine | None = field(default=None, repr=False, compare=False)  # the ideal line, where built with the road

    def __post_init__(self):
        if not (math.isfinite(self.lane_width) and self.lane_width > 0):
            raise RoadError(f"lane width must be > 0, got {self.lane_width}")
        object.__setattr__(self, "obstacles", tuple(self.obstacles))

    @cached_property
    def ideal_line(self) -> CentreLine:
        """The line the controller follows: the centre line with every obstacle's detour."""
        if self.ideal is not None:
            return self.ideal
        if not self.obstacles:
            return self.centre
        if self.centre.is_graph:
            return _with_graph_detours(self.centre, self.obstacles)
        return _with_normal_detours(self.centre, self.obstacles)

    def lane_edges(self, spacing: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
        """Left and right lane margins as point arrays (N, 2)."""
        half = self.lane_width / 2
        points, normals = self.centre.normals(spacing)
        return points + half * normals, points + -half * normals
