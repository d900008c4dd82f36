"""Test protocols from their public definitions: the geometry the shipped protocol scenarios use.

- ISO 3888-1 double lane change: three gates of 1.1 b + 0.25, 1.2 b + 0.25 and 1.3 b + 0.25
  (b the vehicle width), 15, 25 and 15 m long, 30 and 25 m apart; the second gate's right-hand
  cone line 3.5 m left of the first's (the lane offset between like cone lines; Project Chrono's
  implementation measures it from the first gate's centre line instead), the third's aligned
  with the first's;
- Euro NCAP LSS lane-keep drift: 72 km/h, lateral speeds 0.2 to 0.5 m/s toward an edge; the
  footprint may go no more than 0.3 m beyond the lane marking;
- the tanh double lane change of Falcone et al. (2007, IEEE TCST 15(3), eq. 20): dy1 = 4.05 m,
  dy2 = 5.7 m, dx1 = 25 m, dx2 = 21.95 m, Xs1 = 27.19 m, Xs2 = 56.46 m, shape 2.4;
- what physics allows a path: the curvature the steering bound reaches (kinematic, delta / L with
  L = lf + lr) and the lateral acceleration the friction allows (mu g).

`write_tracks(folder)` writes the waypoint tracks the shipped scenarios use
(`python -m lkfmu.protocols lkfmu/scenarios/tracks`); the tests check the shipped files against it.
"""

import math
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np

from lkfmu.errors import ScenarioError
from lkfmu.params import GRAVITY, VehicleParams
from lkfmu.road import CentreLine

CRITERIA = ("lane", "iso3888", "ncap_lss")  # the pass criteria of `evaluation.criterion`

NCAP_LSS_SPEED = 72 / 3.6  # m/s
NCAP_LSS_LATERAL_SPEEDS = (0.2, 0.3, 0.4, 0.5)  # m/s
NCAP_LSS_MARGIN = 0.3  # m beyond the inner edge of the marking

ISO3888_LENGTHS = (15.0, 30.0, 25.0, 25.0, 15.0)  # sections 1-5: gate, free, gate, free, gate [m]
ISO3888_OFFSET = 3.5  # m, right-hand cone line of gate 2 from that of gate 1 (left change)

FALCONE_TANH = {"dy1": 4.05, "dy2": 5.7, "dx1": 25.0, "dx2": 21.95, "xs1": 27.19, "xs2": 56.46,
                "shape": 2.4}


class Gate(NamedTuple):
    """A pair of cone lines: from x_start to x_end (ground X), centred on y, `width` apart [m]."""

    x_start: float
    x_end: float
    y: float
    width: float

    @property
    def low(self) -> float:
        return self.y - self.width / 2

    @property
    def high(self) -> float:
        return self.y + self.width / 2


def iso3888_gates(b: float, start: float = 0.0) -> list[Gate]:
    """The three gates of ISO 3888-1 for vehicle width b, the first entered at X = start."""
    widths = (1.1 * b + 0.25, 1.2 * b + 0.25, 1.3 * b + 0.25)
    right = -widths[0] / 2  # gate 1's right-hand cone line
    edges = np.concatenate([[start], start + np.cumsum(ISO3888_LENGTHS)])
    rights = (right, right + ISO3888_OFFSET, right)
    return [Gate(float(edges[2 * k]), float(edges[2 * k + 1]), rights[k] + widths[k] / 2, widths[k])
            for k in range(3)]


def check_gates(where: str, gates) -> list[Gate]:
    """Gates from a scenario's `evaluation.gates` ([x_start, x_end, y, width] each), or a
    ScenarioError naming the entry."""
    out = []
    for index, gate in enumerate(gates):
        path = f"{where}: evaluation.gates[{index}]"
        if not (isinstance(gate, list) and len(gate) == 4
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                        for v in gate)):
            raise ScenarioError(f"{path}: expected [x_start, x_end, y, width] (4 numbers, m), got {gate!r}")
        gate = Gate(*map(float, gate))
        if not (gate.x_start < gate.x_end and gate.width > 0):
            raise ScenarioError(f"{path}: needs x_start < x_end and width > 0, got {list(gate)}")
        out.append(gate)
    return out


def cosine_ramp(x, x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    """From y0 (x <= x0) to y1 (x >= x1) along half a cosine wave."""
    t = np.clip((np.asarray(x, dtype=float) - x0) / (x1 - x0), 0.0, 1.0)
    return y0 + (y1 - y0) * 0.5 * (1 - np.cos(math.pi * t))


# The ideal path through the ISO gates (start = 0): two cosine ramps, placed by
# search (0.5 m grid) for the least curvature at which the footprint of a b = 1.63 m car (the
# shipped vehicle) driven exactly on the path clears every cone line by at least 0.09 m: it
# clears them by 0.098 m, and its curvature peaks at 0.0123 1/m (60 % of the 0.06 rad bound's).
ISO3888_RAMPS = ((10.5, 51.0), (64.5, 101.5))  # (x0, x1) of each ramp [m]


def iso3888_path(x, b: float, ramps=ISO3888_RAMPS) -> np.ndarray:
    """Y of the ideal path at ground X: gate 1's centre, ramp, gate 2's centre, ramp, gate 3's."""
    g1, g2, g3 = iso3888_gates(b)
    (a0, a1), (c0, c1) = ramps
    x = np.asarray(x, dtype=float)
    return np.where(x < 0.5 * (a1 + c0), cosine_ramp(x, a0, a1, g1.y, g2.y), cosine_ramp(x, c0, c1, g2.y, g3.y))


def falcone_tanh(x) -> np.ndarray:
    """Y of Falcone et al.'s double lane change at X (2007, eq. 20)."""
    p = FALCONE_TANH
    z1 = p["shape"] / p["dx1"] * (np.asarray(x, dtype=float) - p["xs1"]) - p["shape"] / 2
    z2 = p["shape"] / p["dx2"] * (np.asarray(x, dtype=float) - p["xs2"]) - p["shape"] / 2
    return p["dy1"] / 2 * (1 + np.tanh(z1)) - p["dy2"] / 2 * (1 + np.tanh(z2))


def drift_heading(speed: float, lateral_speed: float) -> float:
    """Initial yaw angle [rad] for a drift at `lateral_speed` (left +) at `speed` (no side slip)."""
    return math.asin(lateral_speed / speed)


def steering_curvature_limit(vehicle: VehicleParams, delta_max: float) -> float:
    """Largest path curvature the steering bound reaches, kinematically: delta_max / (lf + lr) [1/m]."""
    return delta_max / (vehicle.lf + vehicle.lr)


def line_curvature(line: CentreLine, spacing: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Stations and curvature [1/m] of a line: heading change per arc length between samples
    `spacing` apart (a kink of a C0 line shows as its angle over `spacing`)."""
    _, points = line.sample(spacing)
    steps = np.diff(points, axis=0)
    arc = np.linalg.norm(steps, axis=1)
    heading = np.unwrap(np.arctan2(steps[:, 1], steps[:, 0]))
    stations = np.concatenate([[0.0], np.cumsum(arc)])
    middle = 0.5 * (stations[1:-1] + stations[:-2] + arc[:-1])
    return middle, np.diff(heading) / (0.5 * (arc[1:] + arc[:-1]))


def feasibility(line: CentreLine, vehicle: VehicleParams, delta_max: float, speed: float) -> dict:
    """What the path asks against what physics allows: its largest curvature against the steering
    bound's, and the lateral acceleration speed^2 kappa against mu g; `forbidden` names what it
    exceeds ("curvature", "friction"), and `allowed_speed` is the speed at which the sharpest
    bend needs mu g (None on a straight line)."""
    _, kappa = line_curvature(line)
    peak = float(np.abs(kappa).max()) if len(kappa) else 0.0
    limit = steering_curvature_limit(vehicle, delta_max)
    needed = speed**2 * peak
    friction = vehicle.mu * GRAVITY
    forbidden = [name for name, bad in (("curvature", peak > limit), ("friction", needed > friction)) if bad]
    return {"max_curvature": peak, "curvature_limit": limit, "lateral_acceleration_needed": needed,
            "lateral_acceleration_limit": friction,
            "allowed_speed": math.sqrt(friction / peak) if peak > 0 else None, "forbidden": forbidden}


def iso3888_track(b: float, run_in: float = 30.0, run_out: float = 60.0, spacing: float = 0.5) -> np.ndarray:
    """Waypoints (N, 2) of the ISO 3888-1 ideal path, from X = -run_in to past gate 3."""
    x = np.arange(-run_in, sum(ISO3888_LENGTHS) + run_out + spacing / 2, spacing)
    return np.column_stack([x, iso3888_path(x, b)])


def falcone_track(length: float = 160.0, spacing: float = 0.5) -> np.ndarray:
    """Waypoints (N, 2) of the tanh double lane change from X = 0."""
    x = np.arange(0.0, length + spacing / 2, spacing)
    return np.column_stack([x, falcone_tanh(x)])


def arc_track(radius: float, run_in: float, angle: float, spacing: float = 0.5) -> np.ndarray:
    """Waypoints (N, 2): a straight run-in along +X, then a left arc of constant radius."""
    straight = np.arange(0.0, run_in, spacing)
    phi = np.arange(0.0, angle + 1e-9, spacing / radius)
    arc = np.column_stack([run_in + radius * np.sin(phi), radius * (1 - np.cos(phi))])
    return np.vstack([np.column_stack([straight, np.zeros_like(straight)]), arc])


SHIPPED_WIDTH = 1.63  # m, w_t of Table 1: the footprint width b of the shipped vehicle


def shipped_tracks() -> dict[str, np.ndarray]:
    """File name -> waypoints of the tracks the shipped protocol scenarios use."""
    return {"iso3888_1.csv": iso3888_track(SHIPPED_WIDTH), "falcone_tanh.csv": falcone_track(),
            "curve_r80.csv": arc_track(80.0, 60.0, math.pi)}


def write_tracks(folder) -> list[Path]:
    """Write `shipped_tracks()` as X,Y CSV files (micrometre resolution) into `folder`."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, points in shipped_tracks().items():
        path = folder / name
        path.write_text("X,Y\n" + "".join(f"{x:.6f},{y:.6f}\n" for x, y in points))
        written.append(path)
    return written


if __name__ == "__main__":
    for written_path in write_tracks(sys.argv[1] if len(sys.argv) > 1 else "."):
        print(written_path)
