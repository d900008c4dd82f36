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
from lkfmu.road import line_point, line_third_derivatives, project_point
from lkfmu.tire import lateral_force_slopes, slip_limit_angle
from lkfmu.vehicle import OK, OUT_OF_DOMAIN, _derivatives_into, body_rates, slip_angles

U, EY, EPSI, VX, VY, R = range(6)
N_STATES, N_INPUTS = 6, 2
N_TERMS = 8  # `held_input_terms`


@kernel
def wrap_angle(angle):
    """The angle in [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


@kernel
def _metric(dx, dy, ddx, ddy):
    """g = |c'(u)| and the curvature from the centre line's first and second derivatives."""
    g = math.sqrt(dx * dx + dy * dy)
    return g, (dx * ddy - dy * ddx) / (g * g * g)


@kernel
def centre_frame(line, u):
    """Point, tangent heading, speed of the parameter g = |c'(u)| and curvature at u."""
    x, y, dx, dy, ddx, ddy = line_point(line, u)
    g, kappa = _metric(dx, dy, ddx, ddy)
    return x, y, math.atan2(dy, dx), g, kappa


@kernel
def centre_metric(line, u):
    """g and kappa at u (as `centre_frame`) and their derivatives in u: g' = (X' X'' + Y' Y'') / g,
    kappa' = (X' Y''' - Y' X''') / g^3 - 3 kappa g' / g."""
    _, _, dx, dy, ddx, ddy = line_point(line, u)
    dddx, dddy = line_third_derivatives(line, u)
    g, kappa = _metric(dx, dy, ddx, ddy)
    dg = (dx * ddx + dy * ddy) / g
    return g, kappa, dg, (dx * dddy - dy * dddx) / (g * g * g) - 3.0 * kappa * dg / g


@kernel
def frenet_derivatives(x, delta, beta, line, p, body, rates, out):
    """Write d(x)/dt into `out`; returns OK or OUT_OF_DOMAIN. `body`, `rates`: scratch of 6."""
    _, _, _, g, kappa = centre_frame(line, x[U])
    return _derivatives_in_frame(x, delta, beta, g, kappa, p, body, rates, out)


@kernel
def _in_domain(x, delta, beta):
    """A finite state with vx > 0 and |beta| < 1 (Assumption 4, eq. 13)."""
    for i in range(6):
        if not math.isfinite(x[i]):
            return False
    return x[VX] > 0.0 and abs(beta) < 1.0 and math.isfinite(delta)


@kernel
def _kinematics(x, g, kappa, out):
    """u', ey', epsi' into out[:3] (the module's equations); returns (1 - kappa ey, cos epsi,
    sin epsi, the speed along the centre line). Where 1 - kappa ey <= 0 (beyond the centre of
    curvature) the frame is not defined and out is left as it is."""
    shrink = 1.0 - kappa * x[EY]
    ce, se = math.cos(x[EPSI]), math.sin(x[EPSI])
    if not shrink > 0.0:
        return shrink, ce, se, 0.0
    along = (x[VX] * ce - x[VY] * se) / shrink
    out[U] = along / g
    out[EY] = x[VX] * se + x[VY] * ce
    out[EPSI] = x[R] - kappa * along
    return shrink, ce, se, along


@kernel
def _derivatives_in_frame(x, delta, beta, g, kappa, p, body, rates, out):
    """`frenet_derivatives` with the centre line's g and kappa at x[U] given."""
    if not _in_domain(x, delta, beta):
        return OUT_OF_DOMAIN
    body[0] = 0.0
    body[1] = 0.0
    body[2] = 0.0
    body[3] = x[VX]
    body[4] = x[VY]
    body[5] = x[R]
    _derivatives_into(body, delta, beta, p, rates)
    if not _kinematics(x, g, kappa, out)[0] > 0.0:
        return OUT_OF_DOMAIN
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
def held_rollout(x, delta, beta, duration, predict_step, line, p):
    """(status, end state, its global state) of holding (delta, beta) for `duration` from x, in
    the RK4 steps `rk4_step_count` gives at x's speed; the end is x itself where the model's
    domain is left."""
    status, end = rollout(x, delta, beta, duration, rk4_step_count(duration, x[VX], predict_step, p), line, p)
    if status != OK:
        end[:] = x
    return status, end, frenet_to_global(end, line)


@kernel
def held_input_terms(delta, beta, p, terms):
    """What `frenet_jacobian` needs of a held input, once per interval, into terms (N_TERMS,):
    eta (eq. 13), d eta / d beta, cos and sin of delta, the front longitudinal force, the slip
    limit angles of the front and rear tires (eq. 11) and the rear longitudinal force (eq. 6)."""
    eta = math.sqrt(1.0 - beta * beta)
    terms[0] = eta
    terms[1] = -beta / eta
    terms[2] = math.cos(delta)
    terms[3] = math.sin(delta)
    terms[4] = beta * p.mu * p.fz_front
    terms[5] = slip_limit_angle(eta, p.mu, p.fz_front, p.c_alpha)
    terms[6] = slip_limit_angle(eta, p.mu, p.fz_rear, p.c_alpha)
    terms[7] = beta * p.mu * p.fz_rear


@kernel
def frenet_jacobian(x, delta, beta, terms, line, p, f, jac):
    """f = d(x)/dt (to the bit as `frenet_derivatives`) and its Jacobian jac (6, 8) in
    (x, delta, beta); terms: `held_input_terms` of (delta, beta).

    Analytic (eqs. 1-3, 6-9 differentiated; the centre line's g and kappa by `centre_metric`),
    each tire force and the frame's cos and sin evaluated once for both. Returns OK or
    OUT_OF_DOMAIN."""
    if not _in_domain(x, delta, beta):
        return OUT_OF_DOMAIN
    g, kappa, dg, dkappa = centre_metric(line, x[U])
    shrink, ce, se, along = _kinematics(x, g, kappa, f)
    if not shrink > 0.0:
        return OUT_OF_DOMAIN
    vx, vy, r = x[VX], x[VY], x[R]
    eta, d_eta, cd, sd, fx_f = terms[0], terms[1], terms[2], terms[3], terms[4]
    alpha_f, alpha_r = slip_angles(vx, vy, r, delta, p)
    fy_f, fyf_a, fyf_e = lateral_force_slopes(alpha_f, eta, terms[5], p.mu, p.fz_front, p.c_alpha)
    fy_r, fyr_a, fyr_e = lateral_force_slopes(alpha_r, eta, terms[6], p.mu, p.fz_rear, p.c_alpha)
    body_rates(vx, vy, r, fx_f, fy_f, terms[7], fy_r, cd, sd, p, f)
    for i in range(6):
        for j in range(8):
            jac[i, j] = 0.0
    # w = vx, vy, r, delta, beta: columns 3, 4, 5, 6, 7
    d_alpha_f = (-(vy + p.lf * r) / (vx * vx), 1.0 / vx, p.lf / vx, -1.0, 0.0)
    d_alpha_r = (-(vy - p.lr * r) / (vx * vx), 1.0 / vx, -p.lr / vx, 0.0, 0.0)
    for w in range(5):
        col = 3 + w
        daf = d_alpha_f[w]
        dar = d_alpha_r[w]
        de = d_eta if w == 4 else 0.0
        dfxf = p.mu * p.fz_front if w == 4 else 0.0
        dfxr = p.mu * p.fz_rear if w == 4 else 0.0
        dfyf = fyf_a * daf + fyf_e * de
        dfyr = fyr_a * dar + fyr_e * de
        dfx1 = dfxf * cd - dfyf * sd
        dfy1 = dfxf * sd + dfyf * cd
        if w == 3:
            dfx1 += -fx_f * sd - fy_f * cd
            dfy1 += fx_f * cd - fy_f * sd
        jac[VX, col] = 2.0 * (dfx1 + dfxr) / p.m + (r if w == 1 else 0.0) + (vy if w == 2 else 0.0)
        jac[VY, col] = 2.0 * (dfy1 + dfyr) / p.m - (r if w == 0 else 0.0) - (vx if w == 2 else 0.0)
        jac[R, col] = 2.0 * (p.lf * dfy1 - p.lr * dfyr) / p.jz
    d_along = ((vx * ce - vy * se) * kappa / (shrink * shrink), (-vx * se - vy * ce) / shrink,
               ce / shrink, -se / shrink)  # in ey, epsi, vx, vy
    for i, col in enumerate((EY, EPSI, VX, VY)):
        jac[U, col] = d_along[i] / g
        jac[EPSI, col] = -kappa * d_along[i]
    jac[EY, EPSI] = vx * ce - vy * se
    jac[EY, VX] = se
    jac[EY, VY] = ce
    jac[EPSI, R] = 1.0
    along_u = along * x[EY] * dkappa / shrink  # d along / du, through kappa(u)
    jac[U, U] = (along_u * g - along * dg) / (g * g)
    jac[EPSI, U] = -(dkappa * along + kappa * along_u)
    return OK


@kernel
def linearise_intervals(xs, us, lengths, steps, line, p, ends, a, b):
    """The shooting intervals' end states F(x_k, u_k) and Jacobians A_k = dF/dx, B_k = dF/du.

    xs (N+1, 6) and us (N, 2) are the linearisation point. The sensitivities of the RK4 map
    itself (each stage's slope differentiated with `frenet_jacobian`), so A and B are the exact
    derivatives of what `rollout` computes. Returns OK or OUT_OF_DOMAIN.
    """
    y = np.empty(6)
    terms = np.empty(N_TERMS)
    stage = np.empty(6)
    f = np.empty((4, 6))
    jac = np.empty((6, 8))
    sens = np.empty((6, 8))
    stage_sens = np.empty((6, 8))
    dk = np.empty((4, 6, 8))
    for k in range(us.shape[0]):
        delta, beta = us[k, 0], us[k, 1]
        if not abs(beta) < 1.0:  # outside the model's domain (eta undefined)
            return OUT_OF_DOMAIN
        held_input_terms(delta, beta, p, terms)
        h = lengths[k] / steps[k]
        for i in range(6):
            y[i] = xs[k, i]
            for j in range(8):
                sens[i, j] = 1.0 if i == j else 0.0
        for _ in range(steps[k]):
            for s in range(4):
                fraction = 0.0 if s == 0 else (h if s == 3 else 0.5 * h)
                for i in range(6):
                    stage[i] = y[i] + fraction * f[s - 1, i] if s > 0 else y[i]
                    for j in range(8):
                        stage_sens[i, j] = sens[i, j] + fraction * dk[s - 1, i, j] if s > 0 else sens[i, j]
                if frenet_jacobian(stage, delta, beta, terms, line, p, f[s], jac) != OK:
                    return OUT_OF_DOMAIN
                for i in range(6):  # dk = J_x stage_sens + J_u, over J_x's nonzeros
                    for j in range(8):
                        dk[s, i, j] = jac[i, j] if j >= 6 else 0.0
                    for m in range(6):
                        jim = jac[i, m]
                        if jim != 0.0:
                            for j in range(8):
                                dk[s, i, j] += jim * stage_sens[m, j]
            for i in range(6):
                y[i] += (h / 6.0) * (f[0, i] + 2.0 * f[1, i] + 2.0 * f[2, i] + f[3, i])
                for j in range(8):
                    sens[i, j] += (h / 6.0) * (dk[0, i, j] + 2.0 * dk[1, i, j] + 2.0 * dk[2, i, j] + dk[3, i, j])
        for i in range(6):
            if not math.isfinite(y[i]):
                return OUT_OF_DOMAIN
            ends[k, i] = y[i]
            for j in range(6):
                a[k, i, j] = sens[i, j]
            b[k, i, 0] = sens[i, 6]
            b[k, i, 1] = sens[i, 7]
    return OK


@kernel
def linearise_plan(xs, us, lengths, predict_step, line, p, ends, a, b):
    """`linearise_intervals` with each interval's RK4 steps (`rk4_steps`) at the lower speed
    of its two nodes."""
    speeds = np.empty(us.shape[0])
    for k in range(us.shape[0]):
        speeds[k] = min(xs[k, VX], xs[k + 1, VX])
    return linearise_intervals(xs, us, lengths, rk4_steps(lengths, speeds, predict_step, p), line, p, ends, a, b)


RK4_STABLE = 2.5  # h lambda kept below RK4's stability limit on the real axis (2.785)


@kernel
def rk4_step_count(length, speed, predict_step, p):
    """RK4 steps for an interval: none longer than predict_step, nor than RK4's stability limit
    for the lateral and yaw modes at the speed, whose rates 4 C_alpha / (m vx) + 2 C_alpha
    (lf^2 + lr^2) / (J_z vx) grow as it falls."""
    stiffness = 4.0 * p.c_alpha / p.m + 2.0 * p.c_alpha * (p.lf ** 2 + p.lr ** 2) / p.jz
    largest = min(predict_step, RK4_STABLE * max(speed, 0.1) / stiffness)
    return max(1, int(math.ceil(length / largest - 1e-9)))


@kernel
def rk4_steps(lengths, speeds, predict_step, p):
    """`rk4_step_count` of each interval at its speed."""
    out = np.empty(lengths.shape[0], dtype=np.int64)
    for k in range(lengths.shape[0]):
        out[k] = rk4_step_count(lengths[k], speeds[k], predict_step, p)
    return out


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
    return global_to_frenet_into(state, line, u_guess, np.empty(6))


@kernel
def global_to_frenet_into(state, line, u_guess, out):
    """`global_to_frenet` into out (6,) (the feedback allocates nothing); returns out."""
    u, offset, tx, ty = project_point(line, state[0], state[1], u_guess)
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
