"""The cost function of Sec. II-C (eqs. 16-25), split into its components.

C = p1 (ds^2)^2 + p2 (1 - cos^2 theta)^2 + p3 (vmax - v)^2
    + p4 sum over the four wheels of (lambda - tanh(kappa (xi_t - alpha)) - tanh(kappa (xi_t + alpha)))^2

(eq. 25 as printed; eq. 24's brackets are unbalanced). ds is the distance to the closest point
of the ideal line (eq. 18), theta the angle between the line's tangent there and the global
velocity vector (eqs. 19-22), v the speed (eq. 23). The slip term is a smooth barrier that
vanishes inside |alpha| < xi_t and approaches lambda^2 outside (eq. 24).

C is a weighted sum of squares, C = sum(r_i^2), with the residuals r written by `residuals`;
the controller minimises it with a least-squares method for that reason.
"""

import math
from typing import NamedTuple

import numpy as np

from lkfmu._jit import kernel
from lkfmu.road import project_point
from lkfmu.vehicle import PSI, R, VX, VY, X, Y, check_domain, slip_angles

N_RESIDUALS = 5  # position, orientation, speed, slip front (wheels 1, 2), slip rear (3, 4)
COMPONENTS = ("position", "orientation", "speed", "slip")


class CostParams(NamedTuple):
    """Weights and targets of eq. 25."""

    p1: float  # position weight
    p2: float  # orientation weight
    p3: float  # speed weight
    p4: float  # slip penalty weight
    vmax: float  # target speed xi_3^t [m/s]
    slip_limit: float  # xi_t of the slip barrier [rad] (the text's 4 degrees by default)
    kappa: float  # sharpness of the slip barrier [1/rad]
    lam: float  # lambda; 2 makes the barrier vanish inside the limit


def cost_params(p1: float, p2: float, p3: float, p4: float, vmax: float,
                slip_limit: float = math.radians(4.0), kappa: float = 100.0,
                lam: float = 2.0) -> CostParams:
    """Validated cost parameters."""
    values = dict(p1=p1, p2=p2, p3=p3, p4=p4, vmax=vmax, slip_limit=slip_limit, kappa=kappa, lam=lam)
    for name, value in values.items():
        if not (isinstance(value, (int, float)) and math.isfinite(value)):
            raise ValueError(f"cost parameter {name} must be a finite number, got {value!r}")
    for name in ("p1", "p2", "p3", "p4"):
        if values[name] < 0:
            raise ValueError(f"penalty weight {name} must be >= 0, got {values[name]}")
    for name in ("vmax", "slip_limit", "kappa"):
        if values[name] <= 0:
            raise ValueError(f"cost parameter {name} must be > 0, got {values[name]}")
    return CostParams(**{k: float(v) for k, v in values.items()})


@kernel
def slip_barrier(alpha, cp):
    """lambda - tanh(kappa (xi_t - alpha)) - tanh(kappa (xi_t + alpha)) (eq. 24)."""
    return cp.lam - math.tanh(cp.kappa * (cp.slip_limit - alpha)) - math.tanh(cp.kappa * (cp.slip_limit + alpha))


@kernel
def residuals(state, delta, line, u_guess, vp, cp, out):
    """Write the weighted residuals of eq. 25 into `out` (length N_RESIDUALS).

    Returns the line parameter of the closest point, a warm start for the next projection.
    """
    u, ds, tx, ty = project_point(line, state[X], state[Y], u_guess)
    psi, vx, vy = state[PSI], state[VX], state[VY]
    gx = vx * math.cos(psi) - vy * math.sin(psi)
    gy = vx * math.sin(psi) + vy * math.cos(psi)
    speed = math.sqrt(vx * vx + vy * vy)
    cos_theta = (tx * gx + ty * gy) / speed
    alpha_f, alpha_r = slip_angles(vx, vy, state[R], delta, vp)
    out[0] = math.sqrt(cp.p1) * ds * ds
    out[1] = math.sqrt(cp.p2) * (1.0 - cos_theta * cos_theta)
    out[2] = math.sqrt(cp.p3) * (cp.vmax - speed)
    out[3] = math.sqrt(2.0 * cp.p4) * slip_barrier(alpha_f, cp)  # wheels 1 and 2 (eq. 8)
    out[4] = math.sqrt(2.0 * cp.p4) * slip_barrier(alpha_r, cp)  # wheels 3 and 4 (eq. 9)
    return u


def split_components(r: np.ndarray) -> dict[str, float]:
    """The cost components (and total) from a residual vector."""
    position, orientation, speed, front, rear = (value * value for value in r.tolist())
    parts = {"position": position, "orientation": orientation, "speed": speed, "slip": front + rear}
    parts["total"] = sum(parts.values())
    return parts


def cost_components(state, delta: float, line, vp, cp: CostParams) -> dict[str, float]:
    """Each component of eq. 25 and the total at a state, for logging and tests."""
    state = check_domain(state, delta, 0.0)
    u_guess, _, _ = line.project(state[X], state[Y])
    out = np.empty(N_RESIDUALS)
    residuals(state, float(delta), line.arrays, u_guess, vp, cp, out)
    return split_components(out)
