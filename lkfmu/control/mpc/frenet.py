"""The vehicle model in road-aligned (Frenet) coordinates, and what the MPC measures on it.

State ``[u, ey, epsi, vx, vy, r]``: the parameter u of the closest point of the road's centre
line (X for the paper's roads, chord length on tracks), the lateral offset ey from the centre
line (left +) and the yaw angle epsi relative to its tangent; vx, vy, r as in `lkfmu.vehicle`.
With c(u) the centre line, g = |c'(u)| and kappa its curvature:

    u'    = (vx cos epsi - vy sin epsi) / (g (1 - kappa ey))
    ey'   = vx sin epsi + vy cos epsi
    epsi' = r - kappa g u'

and vx', vy', r' are eqs. 1-3 of `lkfmu.vehicle._derivatives_into` (one model, not a copy), so
the curvature of the road ahead enters the prediction. The frame is the centre line's, which is
smooth on every road (the ideal line is only C0 where a "rough" detour kinks); the deviation and
heading error to the ideal line, detours included, are outputs measured by projecting the
predicted pose on that line (`ideal_errors`).
"""

import math

import numpy as np

from lkfmu._jit import kernel
from lkfmu.road import line_point, project_point
from lkfmu.vehicle import OK, OUT_OF_DOMAIN, _derivatives_into

U, EY, EPSI, VX, VY, R = range(6)
N_STATES, N_INPUTS = 6, 2
_FD_RELATIVE = 1.5e-8  # forward-difference step, relative to max(1, |value|)


@kernel
def wrap_angle(angle):
    """The angle in [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


@kernel
def centre_frame(line, u):
    """Point, tangent heading, speed of the parameter g = |c'(u)| and curvature at u."""
    x, y, dx, dy, ddx, ddy = line_point(line, u)
    g = math.sqrt(dx * dx + dy * dy)
    return x, y, math.atan2(dy, dx), g, (dx * ddy - dy * ddx) / (g * g * g)


@kernel
def frenet_derivatives(x, delta, beta, line, p, body, rates, out):
    """Write d(x)/dt into `out`; returns OK or OUT_OF_DOMAIN. `body`, `rates`: scratch of 6."""
    for i in range(6):
        if not math.isfinite(x[i]):
            return OUT_OF_DOMAIN
    if not (x[VX] > 0.0 and abs(beta) < 1.0 and math.isfinite(delta)):
        return OUT_OF_DOMAIN
    body[0] = 0.0
    body[1] = 0.0
    body[2] = 0.0
    body[3] = x[VX]
    body[4] = x[VY]
    body[5] = x[R]
    _derivatives_into(body, delta, beta, p, rates)
    _, _, _, g, kappa = centre_frame(line, x[U])
    shrink = 1.0 - kappa * x[EY]
    if shrink <= 0.0:  # beyond the centre of curvature: the frame is not defined
        return OUT_OF_DOMAIN
    ce, se = math.cos(x[EPSI]), math.sin(x[EPSI])
    along = (x[VX] * ce - x[VY] * se) / shrink  # speed along the centre line [m/s]
    out[U] = along / g
    out[EY] = x[VX] * se + x[VY] * ce
    out[EPSI] = x[R] - kappa * along
    out[VX] = rates[3]
    out[VY] = rates[4]
    out[R] = rates[5]
    return OK


@kernel
def rk4_interval(x, delta, beta, duration, n_steps, line, p, out, scratch):
    """Integrate with delta and beta held for `duration` in n_steps classical RK4 steps.

    `scratch` (7, 6) holds the stages. Returns OK or OUT_OF_DOMAIN.
    """
    h = duration / n_steps
    k = scratch[:4]
    stage, body, rates = scratch[4], scratch[5], scratch[6]
    for i in range(6):
        out[i] = x[i]
    for _ in range(n_steps):
        if frenet_derivatives(out, delta, beta, line, p, body, rates, k[0]) != OK:
            return OUT_OF_DOMAIN
        for s in range(1, 4):
            fraction = h if s == 3 else 0.5 * h
            for i in range(6):
                stage[i] = out[i] + fraction * k[s - 1, i]
            if frenet_derivatives(stage, delta, beta, line, p, body, rates, k[s]) != OK:
                return OUT_OF_DOMAIN
        for i in range(6):
            out[i] += (h / 6.0) * (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i])
    for i in range(6):
        if not math.isfinite(out[i]):
            return OUT_OF_DOMAIN
    return OK


@kernel
def rollout(x, delta, beta, duration, n_steps, line, p):
    """(status, end state) of one interval; `rk4_interval` with its own buffers."""
    out = np.empty(6)
    return rk4_interval(x, delta, beta, duration, n_steps, line, p, out, np.empty((7, 6))), out


@kernel
def linearise_intervals(xs, us, lengths, steps, line, p, ends, a, b):
    """The shooting intervals' end states F(x_k, u_k) and Jacobians A_k = dF/dx, B_k = dF/du.

    xs (N+1, 6) and us (N, 2) are the linearisation point; forward differences of the RK4 map.
    Returns OK or OUT_OF_DOMAIN.
    """
    trial = np.empty(6)
    moved = np.empty(6)
    scratch = np.empty((7, 6))
    for k in range(us.shape[0]):
        delta, beta = us[k, 0], us[k, 1]
        if rk4_interval(xs[k], delta, beta, lengths[k], steps[k], line, p, ends[k], scratch) != OK:
            return OUT_OF_DOMAIN
        for j in range(8):
            for i in range(6):
                trial[i] = xs[k, i]
            d, e = delta, beta
            if j < 6:
                h = _FD_RELATIVE * max(1.0, abs(trial[j]))
                trial[j] += h
            elif j == 6:
                h = _FD_RELATIVE * max(1.0, abs(delta))
                d += h
            else:
                h = _FD_RELATIVE * max(1.0, abs(beta))
                e += h
            if rk4_interval(trial, d, e, lengths[k], steps[k], line, p, moved, scratch) != OK:
                return OUT_OF_DOMAIN
            for i in range(6):
                if j < 6:
                    a[k, i, j] = (moved[i] - ends[k, i]) / h
                else:
                    b[k, i, j - 6] = (moved[i] - ends[k, i]) / h
    return OK


RK4_STABLE = 2.5  # h lambda kept below RK4's stability limit on the real axis (2.785)


def rk4_steps(lengths, speeds, predict_step: float, p) -> np.ndarray:
    """RK4 steps per interval: none longer than predict_step, nor than RK4's stability limit
    for the lateral and yaw modes at the interval's speed (speeds: one per interval, or one for
    all), whose rates 4 C_alpha / (m vx) + 2 C_alpha (lf^2 + lr^2) / (J_z vx) grow as it falls."""
    stiffness = 4.0 * p.c_alpha / p.m + 2.0 * p.c_alpha * (p.lf ** 2 + p.lr ** 2) / p.jz
    speeds = np.broadcast_to(np.maximum(np.asarray(speeds, dtype=float), 0.1), np.shape(lengths))
    largest = np.minimum(predict_step, RK4_STABLE * speeds / stiffness)
    return np.maximum(1, np.ceil(np.asarray(lengths) / largest - 1e-9)).astype(np.int64)


@kernel
def frenet_to_global(x, line):
    """The global state [X, Y, psi, vx, vy, r] of a Frenet state."""
    px, py, theta, _, _ = centre_frame(line, x[U])
    out = np.empty(6)
    out[0] = px - math.sin(theta) * x[EY]
    out[1] = py + math.cos(theta) * x[EY]
    out[2] = theta + x[EPSI]
    out[3] = x[VX]
    out[4] = x[VY]
    out[5] = x[R]
    return out


@kernel
def global_to_frenet(state, line, u_guess):
    """The Frenet state of a global state, projecting its position on the centre line."""
    u, offset, tx, ty = project_point(line, state[0], state[1], u_guess)
    out = np.empty(6)
    out[U] = u
    out[EY] = offset
    out[EPSI] = wrap_angle(state[2] - math.atan2(ty, tx))
    out[VX] = state[3]
    out[VY] = state[4]
    out[R] = state[5]
    return out


@kernel
def ideal_errors(x, centre, ideal, u_guess):
    """Deviation (left +) and yaw error to the ideal line at a Frenet state, and its parameter."""
    px, py, theta, _, _ = centre_frame(centre, x[U])
    gx = px - math.sin(theta) * x[EY]
    gy = py + math.cos(theta) * x[EY]
    u, offset, tx, ty = project_point(ideal, gx, gy, u_guess)
    return offset, wrap_angle(theta + x[EPSI] - math.atan2(ty, tx)), u


@kernel
def ideal_errors_jacobian(x, centre, ideal, u_guess):
    """The deviation and yaw error to the ideal line and their gradients in (u, ey, epsi).

    Returns (deviation, heading error, ideal parameter, jacobian (2, 3)). Analytic, with the
    foot point moving along the ideal line: P = c(u) + ey n(u) gives dP/du = g (1 - kappa ey) t,
    dP/dey = n; the deviation changes by n_i . dP, the foot point by t_i . dP / (1 - kappa_i e)
    (kappa_i, t_i, n_i: the ideal line's curvature, tangent and normal at the foot), so a kink of
    a "rough" detour (kappa_i = 0 on both sides) gives no spurious derivative.
    """
    e0, h0, ui = ideal_errors(x, centre, ideal, u_guess)
    _, _, theta, g, kappa = centre_frame(centre, x[U])
    _, _, theta_i, _, kappa_i = centre_frame(ideal, ui)
    tx, ty = math.cos(theta), math.sin(theta)
    tix, tiy = math.cos(theta_i), math.sin(theta_i)
    along = g * (1.0 - kappa * x[EY])  # |dP/du|, along the centre line's tangent
    t_dot_ti = tx * tix + ty * tiy
    n_dot_ti = -ty * tix + tx * tiy  # the centre line's normal . the ideal line's tangent
    shrink = 1.0 - kappa_i * e0
    jac = np.zeros((2, 3))
    jac[0, 0] = along * (-tiy * tx + tix * ty)  # n_i . t
    jac[0, 1] = -tiy * (-ty) + tix * tx  # n_i . n
    jac[1, 0] = kappa * g - kappa_i * along * t_dot_ti / shrink
    jac[1, 1] = -kappa_i * n_dot_ti / shrink
    jac[1, 2] = 1.0
    return e0, h0, ui, jac


@kernel
def ideal_errors_along(xs, centre, ideal, ideal_u, errors, error_jac):
    """`ideal_errors_jacobian` at nodes 1..N of a plan, warm-started from (and updating)
    ideal_u; fills errors (N+1, 2) and error_jac (N+1, 2, 3)."""
    for k in range(1, xs.shape[0]):
        e, h, u, jac = ideal_errors_jacobian(xs[k], centre, ideal, ideal_u[k])
        errors[k, 0] = e
        errors[k, 1] = h
        error_jac[k] = jac
        ideal_u[k] = u
