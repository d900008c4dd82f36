"""The QP of one Gauss-Newton iteration: condensed over the inputs, solved by a dual active-set method.

Multiple shooting gives x_{k+1} = F(x_k, u_k) + A_k dx_k + B_k du_k (linearised); condensing
eliminates the states, dx_k = G_k du + Phi_k dx_0 + c_k, where c collects the shooting gaps and
dx_0 is the measurement's deviation from the first node. `build_qp` condenses at dx_0 = 0 and
keeps the Jacobians in dx_0 (Phi_k = A_k-1 ... A_0), so the real-time iteration prepares the QP
around the state it predicts before the measurement comes, and `feedback_qp` moves it to the
measurement (Diehl, Bock, Schloeder 2005; acados' rti_phase). What is left is a dense QP
in the input steps du (2 per interval) and three slacks (slip, lane, obstacles), each slack an
L-infinity soft bound priced w1 s + w2 s^2:

    min 1/2 z' H z + g' z   s.t.  C z <= b,  lower <= z <= upper

H = 2 R'R is the Gauss-Newton Hessian of the weighted residuals R z + r0 (deviation and heading
error to the ideal line, speed error to the curvature-aware reference of `speed_profile`, input
rates); the box holds the hard bounds on delta and beta and the first step's slew limit, rows
the later slew limits, the linearised slip angles, the footprint's lane edges and obstacle sides.

Why a dual active-set method of our own (`dense_qp`, Goldfarb-Idnani) rather than a library:
the QP is small and dense (43 variables, about 200 inequalities of which a few are active), so
one Cholesky factorisation and a few rank-one updates solve it exactly. Measured on this loaded
machine (taskset -c 1) on the MPC's QPs: see benchmarks/mpc_timing.py (proxsuite's dense
ProxQP took 20-40 iterations, 2-7 ms, and reported some feasible random QPs primal
infeasible; OSQP 0.5 ms at 1e-6 on a smaller random QP). It needs only numpy (and numba for
speed), as the FMUs do.
"""

import math

import numpy as np

from lkfmu._jit import kernel
from lkfmu.control.mpc.dense_qp import (SOLVED, active_set_sensitivity, dual_active_set, factor, inequality_rows,
                                        satisfied, solve_qp)
from lkfmu.control.mpc.frenet import EPSI, EY, R, VX, VY, wrap_angle

N_SLACKS = 3
SLIP, LANE, OBSTACLE = range(N_SLACKS)
INFINITE = 1e20


SLIP_ROWS, LANE_ROWS = 4, 2  # a node's rows: slip, then lane (upper edge, lower edge), then its obstacle's


def row_counts(n_intervals: int, rate_rows: int, with_obstacles: bool) -> int:
    """Number of inequality rows: slip (4 per node), lane (2), obstacle (1) and slew rows."""
    return n_intervals * (SLIP_ROWS + LANE_ROWS + (1 if with_obstacles else 0)) + rate_rows


@kernel
def footprint_lateral(ey, epsi, front, rear, half_width, upper):
    """Largest (upper) or smallest lateral offset of the footprint's corners and d/d epsi."""
    best, slope = -math.inf if upper else math.inf, 0.0
    ce, se = math.cos(epsi), math.sin(epsi)
    for a in (front, -rear):
        for b in (half_width, -half_width):
            value = ey + a * se + b * ce
            if (upper and value > best) or (not upper and value < best):
                best, slope = value, a * ce - b * se
    return best, slope


@kernel
def _state_row(coef, node, gm, phi, cm, scale, row_du, row_dx0):
    """A quantity linear in the state deviation at a node, coef . dx_node, through the
    condensed states dx_node = G du + Phi dx_0 + c: scale times its row in du added into
    row_du (zero on entry; G's columns from the node's interval on are zero) and in dx_0 into
    row_dx0; returns coef . c, its value from the shooting gaps alone."""
    for s in range(6):
        if coef[s] != 0.0:
            for i in range(2 * node):
                row_du[i] += coef[s] * gm[node, s, i]
    if scale != 1.0:
        for i in range(2 * node):
            row_du[i] *= scale
    for i in range(6):
        acc = 0.0
        for s in range(6):
            acc += coef[s] * phi[node, s, i]
        row_dx0[i] = scale * acc
    value = 0.0
    for s in range(6):
        value += coef[s] * cm[node, s]
    return value


@kernel
def _row_support(row):
    """The columns [first, last) where row `row` of R can be nonzero: a residual at node k + 1
    depends on the inputs of intervals 0..k, the rates of interval k on those of k - 1 and k."""
    k = row // 5
    return (0, 2 * k + 2) if row % 5 < 3 else (max(2 * k - 2, 0), 2 * k + 2)


@kernel
def _gradients(rj, r0, r_dx0, g_out, g_dx0):
    """g_out[:2N] = 2 R' r0 and g_dx0 = 2 R' r_dx0 (2N x 6) over R's nonzeros, in one pass over R."""
    for i in range(rj.shape[1]):
        g_out[i] = 0.0
        for s in range(6):
            g_dx0[i, s] = 0.0
    for row in range(r0.shape[0]):
        first, last = _row_support(row)
        r = r0[row]
        for i in range(first, last):
            rji = rj[row, i]
            g_out[i] += rji * r
            for s in range(6):
                g_dx0[i, s] += rji * r_dx0[row, s]
    for i in range(rj.shape[1]):
        g_out[i] *= 2.0
        for s in range(6):
            g_dx0[i, s] *= 2.0


@kernel
def _row_into(coef, node, gm, phi, cm, row_du, row_dx0):
    """`_state_row` with scale 1 into row_du (its first 2 node entries) and row_dx0."""
    for i in range(2 * node):
        row_du[i] = 0.0
    return _state_row(coef, node, gm, phi, cm, 1.0, row_du, row_dx0)


@kernel
def _put_row(row_du, row_dx0, sign, count, c_out, c_dx0, row):
    """sign times a row from `_row_into` into row `row` of C (its first `count` columns) and of
    the Jacobian in dx_0."""
    for i in range(count):
        c_out[row, i] = sign * row_du[i]
    for i in range(6):
        c_dx0[row, i] = sign * row_dx0[i]


@kernel
def build_qp(xs, us, ends, a, b, errors, error_jac, lengths, taus, u_prev, weights, speed_ref, limits,
             geometry, obstacle_side, obstacle_bound, rate_pairs, with_obstacles,
             h_out, g_out, c_out, b_out, lower, upper, r0, rj, r_dx0, c_dx0, g_dx0, gm, cm, phi):
    """Condense and fill the QP's arrays in place (see the module docstring), at dx_0 = 0.

    weights: w_lateral, w_heading, w_speed, w_steering_rate, w_braking_rate, w_terminal_lateral,
    w_terminal_heading, slack_linear, slack_quadratic. speed_ref (N+1): the speed reference at
    each node (`speed_profile`). limits: delta_min, delta_max,
    beta_min, beta_max, steering rate, braking rate, slip limit. geometry: lf, lr, front length,
    rear length, half width, lane bound left, lane bound right (offsets from the centre line, the
    lane half width less the margin, or the footprint's extent at the first node where it is
    already beyond that: an excess the car starts with is not made worse). rate_pairs (M, 2): (interval k >= 1,
    input j) pairs whose slew limit can bind. r0 and rj receive the residuals and their
    Jacobian in du (rows: lateral, heading, speed per node, two terminal, two rates per
    interval); r_dx0, c_dx0 and g_dx0 the residuals', the inequality rows' and the gradient's
    (2 R' r_dx0, 2N x 6) Jacobians in dx_0, for `feedback_qp`. gm (N+1, 6, 2N), cm (N+1, 6)
    and phi (N+1, 6, 6) receive G, c and Phi; G's columns from node k's interval on are left as
    they are (zero by definition: nothing reads them). Returns True where all the QP's data are
    finite.

    H = 2 R'R and g = 2 R'r0 are summed over the nonzeros of R: a residual at node k depends
    on the first k intervals' inputs, a rate on two (a third of the dense product's work at
    N = 20).
    """
    n_int = us.shape[0]
    n_u = 2 * n_int
    for i in range(6):
        cm[0, i] = 0.0
        for col in range(6):
            phi[0, i, col] = 1.0 if i == col else 0.0
    for k in range(n_int):  # G's columns from interval k on are zero at node k
        for i in range(6):
            for col in range(2 * k):
                gm[k + 1, i, col] = 0.0
            for s in range(6):
                ais = a[k, i, s]
                for col in range(2 * k):
                    gm[k + 1, i, col] += ais * gm[k, s, col]
            gm[k + 1, i, 2 * k] = b[k, i, 0]
            gm[k + 1, i, 2 * k + 1] = b[k, i, 1]
            acc = 0.0
            for s in range(6):
                acc += a[k, i, s] * cm[k, s]
            cm[k + 1, i] = acc + ends[k, i] - xs[k + 1, i]
            for col in range(6):
                acc = 0.0
                for s in range(6):
                    acc += a[k, i, s] * phi[k, s, col]
                phi[k + 1, i, col] = acc
    coef = np.empty(6)
    w_lat, w_head, w_speed, w_sr, w_br, w_tl, w_th, s_lin, s_quad = weights
    rj[:] = 0.0
    r_dx0[:] = 0.0
    row = 0
    for k in range(n_int):
        node = k + 1
        last = node == n_int
        for q in range(3):
            coef[:] = 0.0
            if q < 2:
                scale = math.sqrt((w_lat if q == 0 else w_head) * lengths[k])
                if last:
                    scale = math.sqrt(scale * scale + (w_tl if q == 0 else w_th))
                coef[:3] = error_jac[node, q]
                base = errors[node, q]
            else:
                scale = math.sqrt(w_speed * lengths[k])
                coef[VX] = 1.0
                base = xs[node, VX] - speed_ref[node]
            r0[row] = scale * (base + _state_row(coef, node, gm, phi, cm, scale, rj[row], r_dx0[row]))
            row += 1
        for j in range(2):
            scale = math.sqrt((w_sr if j == 0 else w_br) / taus[k])
            before = u_prev[j] if k == 0 else us[k - 1, j]
            r0[row] = scale * (us[k, j] - before)
            rj[row, 2 * k + j] = scale
            if k > 0:
                rj[row, 2 * (k - 1) + j] = -scale
            row += 1
    h_out[:] = 0.0
    for k in range(n_int):  # the lower triangle of R'R over R's nonzeros: a node's 3 residuals at once
        row = 5 * k
        for i in range(2 * k + 2):
            r1, r2, r3 = rj[row, i], rj[row + 1, i], rj[row + 2, i]
            for j in range(i + 1):
                h_out[i, j] += r1 * rj[row, j] + r2 * rj[row + 1, j] + r3 * rj[row + 2, j]
        for row in range(5 * k + 3, 5 * k + 5):  # its rates
            first, last = _row_support(row)
            for i in range(first, last):
                ri = rj[row, i]
                for j in range(first, i + 1):
                    h_out[i, j] += ri * rj[row, j]
    for i in range(n_u):
        for j in range(i):
            h_out[i, j] *= 2.0
            h_out[j, i] = h_out[i, j]
        h_out[i, i] = 2.0 * h_out[i, i] + 1e-9
    g_out[:] = 0.0
    _gradients(rj, r0, r_dx0, g_out, g_dx0)
    for s in range(N_SLACKS):
        h_out[n_u + s, n_u + s] = 2.0 * s_quad
        g_out[n_u + s] = s_lin
    # box: the hard bounds, and the first step's slew limit from the command being held
    d_min, d_max, b_min, b_max, rate_d, rate_b, slip_limit = limits
    for k in range(n_int):
        lower[2 * k] = d_min - us[k, 0]
        upper[2 * k] = d_max - us[k, 0]
        lower[2 * k + 1] = b_min - us[k, 1]
        upper[2 * k + 1] = b_max - us[k, 1]
    lower[0] = max(lower[0], u_prev[0] - rate_d * taus[0] - us[0, 0])
    upper[0] = min(upper[0], u_prev[0] + rate_d * taus[0] - us[0, 0])
    lower[1] = max(lower[1], u_prev[1] - rate_b * taus[0] - us[0, 1])
    upper[1] = min(upper[1], u_prev[1] + rate_b * taus[0] - us[0, 1])
    for s in range(N_SLACKS):
        lower[n_u + s] = 0.0
        upper[n_u + s] = INFINITE
    lf, lr, front, rear, half_width, lane_left, lane_right = geometry
    row_du, row_dx0 = np.empty(n_u), np.empty(6)  # a row built contiguous, then put into C (Fortran order)
    c_out[:] = 0.0
    c_dx0[:] = 0.0
    row = 0
    for k in range(n_int):
        node = k + 1
        x = xs[node]
        vx, vy, r = x[VX], x[VY], x[R]
        # slip angles at the interval's end under its command (eqs. 8-9), linearised
        for axle in range(2):
            arm = lf if axle == 0 else -lr
            alpha = (vy + arm * r) / vx - (us[k, 0] if axle == 0 else 0.0)
            coef[:] = 0.0
            coef[VX], coef[VY], coef[R] = -(vy + arm * r) / (vx * vx), 1.0 / vx, arm / vx
            gaps = _row_into(coef, node, gm, phi, cm, row_du, row_dx0)
            for sign in (1.0, -1.0):
                value = alpha + gaps
                _put_row(row_du, row_dx0, sign, 2 * node, c_out, c_dx0, row)
                if axle == 0:
                    c_out[row, 2 * k] -= sign
                c_out[row, n_u + SLIP] = -1.0
                b_out[row] = slip_limit - sign * value
                row += 1
        # the footprint inside the lane (offsets from the centre line), and beside an obstacle
        # (side +1: its lowest corner above the bound; -1: its highest below it)
        for kind in range(3 if with_obstacles else 2):
            side = 0 if kind < 2 else obstacle_side[node]
            if kind == 2 and side == 0:
                b_out[row] = INFINITE
                row += 1
                continue
            upper_side = kind == 0 if kind < 2 else side < 0
            sign = (1.0 if upper_side else -1.0) if kind < 2 else -side
            lateral, slope = footprint_lateral(x[EY], x[EPSI], front, rear, half_width, upper_side)
            coef[:] = 0.0
            coef[EY], coef[EPSI] = 1.0, slope
            value = lateral + _row_into(coef, node, gm, phi, cm, row_du, row_dx0)
            _put_row(row_du, row_dx0, sign, 2 * node, c_out, c_dx0, row)
            if kind < 2:
                c_out[row, n_u + LANE] = -1.0
                b_out[row] = (lane_left if upper_side else lane_right) - sign * value
            else:
                c_out[row, n_u + OBSTACLE] = -1.0
                b_out[row] = sign * obstacle_bound[node] - sign * value
            row += 1
    for pair in range(rate_pairs.shape[0]):
        k, j = rate_pairs[pair, 0], rate_pairs[pair, 1]
        limit = (rate_d if j == 0 else rate_b) * taus[k]
        change = us[k, j] - us[k - 1, j]
        for sign in (1.0, -1.0):
            c_out[row, 2 * k + j] = sign
            c_out[row, 2 * (k - 1) + j] = -sign
            b_out[row] = limit - sign * change
            row += 1
    return _finite(h_out) and _finite(g_out) and _finite(c_out.T) and _finite(b_out) and _finite(c_dx0) \
        and _finite(r_dx0) and _finite(g_dx0)


@kernel
def _finite(values):
    """All entries of a C-contiguous array finite (x * 0 is 0 for a finite x, NaN for an
    infinite or NaN one; four sums, so that they run side by side)."""
    flat = values.reshape(values.size)
    a = b = c = d = 0.0
    tail = flat.size - flat.size % 4
    for i in range(0, tail, 4):
        a += flat[i] * 0.0
        b += flat[i + 1] * 0.0
        c += flat[i + 2] * 0.0
        d += flat[i + 3] * 0.0
    for i in range(tail, flat.size):
        a += flat[i] * 0.0
    return a + b + c + d == 0.0


@kernel
def lane_bounds(x, geometry, lane_bound):
    """The lane bounds for `build_qp`'s geometry (left, right offsets from the centre line): the
    lane's half width less the margin `lane_bound`, or the footprint's extent at the first node
    x where it is already beyond that."""
    front, rear, half_width = geometry[2], geometry[3], geometry[4]
    left = footprint_lateral(x[EY], x[EPSI], front, rear, half_width, True)[0]
    right = footprint_lateral(x[EY], x[EPSI], front, rear, half_width, False)[0]
    return max(lane_bound, left), max(lane_bound, -right)


@kernel
def feedback_qp(x0, first_node, geometry, lane_bound, with_obstacles, rj, r0, r_dx0, c_dx0, g_dx0, g_out, b_out, dx0):
    """The QP `build_qp` condensed at dx_0 = 0 around a plan starting at first_node, moved to
    the measurement x0 (the real-time iteration's feedback): `feedback_rows` (its lane shifts
    returned), then the residuals r0 in place (`move_residuals`)."""
    shifts = feedback_rows(x0, first_node, geometry, lane_bound, with_obstacles, c_dx0, g_dx0, g_out, b_out, dx0)
    move_residuals(r0, r_dx0, dx0)
    return shifts


@kernel
def feedback_rows(x0, first_node, geometry, lane_bound, with_obstacles, c_dx0, g_dx0, g_out, b_out, dx0):
    """What the solve needs of `feedback_qp`: dx0 receives x0 - first_node (the heading
    difference wrapped); the gradient (by its Jacobian in dx_0, g_dx0: `build_qp`) and the rows'
    bounds b_out moved in place, the lane rows to the measurement's `lane_bounds`. Returns how
    far the lane rows' bounds moved (left, right): with dx0, the parameters the prepared
    solution moves with (`predict_solution`)."""
    for i in range(6):
        dx0[i] = x0[i] - first_node[i]
    dx0[EPSI] = wrap_angle(dx0[EPSI])
    for i in range(g_dx0.shape[0]):  # g + 2 R' r_dx0 dx0, without reading R
        acc = 0.0
        for s in range(6):
            acc += g_dx0[i, s] * dx0[s]
        g_out[i] += acc
    for row in range(b_out.shape[0]):
        if b_out[row] < INFINITE:
            acc = 0.0
            for i in range(6):
                acc += c_dx0[row, i] * dx0[i]
            b_out[row] -= acc
    left, right = lane_bounds(x0, geometry, lane_bound)
    per_node = SLIP_ROWS + LANE_ROWS + (1 if with_obstacles else 0)
    left, right = left - geometry[5], right - geometry[6]
    for k in range(g_dx0.shape[0] // 2):
        b_out[k * per_node + SLIP_ROWS] += left
        b_out[k * per_node + SLIP_ROWS + 1] += right
    return left, right


@kernel
def move_residuals(r0, r_dx0, dx0):
    """The residuals r0 (at dx_0 = 0) moved to dx0 in place (for the new plan's cost only)."""
    for row in range(r0.shape[0]):
        acc = 0.0
        for i in range(6):
            acc += r_dx0[row, i] * dx0[i]
        r0[row] += acc


@kernel
def step_plan(z, dx0, xs, us, gm, cm, phi, r0, rj, limits, slack_weights, new_xs, new_us, cost):
    """Take the QP's step z (after `feedback_qp`): the inputs us + du clipped exactly into their
    bounds, the states xs + G du + Phi dx0 + c at nodes 1..N, and the new plan's cost from its
    residuals r0 + R du (cost: position, orientation, speed, slip, total; slack_weights: linear,
    quadratic). Returns the largest |du|."""
    n_int = us.shape[0]
    n_u = 2 * n_int
    largest = 0.0
    for k in range(n_int):
        for j in range(2):
            du = z[2 * k + j]
            largest = max(largest, abs(du))
            new_us[k, j] = min(max(us[k, j] + du, limits[2 * j]), limits[2 * j + 1])
    for node in range(1, n_int + 1):
        for i in range(6):
            acc = xs[node, i] + cm[node, i]
            for col in range(2 * node):
                acc += gm[node, i, col] * z[col]
            for s in range(6):
                acc += phi[node, i, s] * dx0[s]
            new_xs[node, i] = acc
    cost[:] = 0.0
    for row in range(r0.shape[0]):
        residual = r0[row]
        first, last = _row_support(row)
        for col in range(first, last):
            residual += rj[row, col] * z[col]
        square = residual * residual
        if row % 5 < 3:  # lateral, heading, speed; then the two rates
            cost[row % 5] += square
        cost[4] += square
    for s in range(N_SLACKS):
        slack = z[n_u + s]
        cost[3] += slack_weights[0] * slack + slack_weights[1] * slack * slack
    cost[4] += cost[3]
    return largest


@kernel
def solve_condensed(dense, h, linv, g, c, b, lower, upper, max_steps, work, lam, z, start=True):
    """Solve the condensed QP into z: from L^-1 of H (`dense_qp.factor`, prepared) with the
    bounds as bounds (`dense_qp.dual_active_set`), or (`dense`, the reference) factorising H
    here with every bound a dense row (`dense_qp.solve_qp`; linv, work and lam unused).
    `start` False: J' = L^-1 is in work already (`dual_active_set`). Returns (solved,
    active-set steps)."""
    if dense:
        nm, nb = inequality_rows(c, b, lower, upper, INFINITE / 2)
        solution, _, status, steps = solve_qp(h, g, nm, nb, max_steps)
        z[:] = solution
    else:
        status, steps, _ = dual_active_set(linv, g, c, b, lower, upper, INFINITE / 2, max_steps, work, z, lam, start)
    return status == SOLVED and _finite(z), steps


N_PARAMETERS = 8  # what the feedback moves the QP by: dx_0 (6), the lane rows' shifts (left, right)


@kernel
def predict_solution(linv, g, c, b, lower, upper, c_dx0, g_dx0, with_obstacles, max_steps, work, lam, z, sens_x,
                     sens_u):
    """The preparation's solve of its QP (at the predicted state, dx_0 = 0; J' = L^-1 in work,
    as `rti.condense` leaves it, and again on return) and how its solution moves with the
    feedback's parameters while its active set stays (`dense_qp.active_set_sensitivity`: the
    gradient by g_dx0, the rows' bounds by c_dx0 and the lane rows' by their shifts, as
    `feedback_rows` moves them): sens_x (1 + N_PARAMETERS, n) receives the solution, then its
    derivatives, a row each; sens_u the same of the active constraints' multipliers (first
    columns). Returns (the number of active constraints, -1 where the QP is not solved, and
    the active-set steps)."""
    n, m, n_u = linv.shape[0], c.shape[0], g_dx0.shape[0]
    status, steps, q = dual_active_set(linv, g, c, b, lower, upper, INFINITE / 2, max_steps, work, z, lam, False)
    found = -1
    if status == SOLVED and _finite(z):
        b_jac = np.zeros((q, N_PARAMETERS))  # of N_A' x >= b_A: a row C_i z <= b_i is -C_i z >= -b_i
        per_node = SLIP_ROWS + LANE_ROWS + (1 if with_obstacles else 0)
        for k in range(q):
            row = int(work[n, k])
            if row < m:
                b_jac[k, :6] = c_dx0[row]
                lane = row % per_node - SLIP_ROWS  # 0: the left edge's row, 1: the right's
                if row < per_node * (n_u // 2) and (lane == 0 or lane == 1):
                    b_jac[k, 6 + lane] = -1.0
            sens_u[0, k] = work[n + 3, k]
        active_set_sensitivity(work, q, b_jac, g_dx0, sens_x[1:], sens_u[1:])
        sens_x[0] = z
        found = q
    work[:n] = linv
    return found, steps


@kernel
def predicted_solution(active, dx0, shifts, sens_x, sens_u, c, b, lower, upper, z, slack):
    """The solution `predict_solution` prepared, moved to the feedback's parameters (dx0 and the
    lane rows' shifts) into z, where it is the QP's (after `feedback_rows`: b the rows' moved
    bounds): the active constraints' multipliers non-negative and every constraint met to the
    solver's tolerance (`dense_qp.satisfied`, slack its scratch). Returns whether it is."""
    parameters = (dx0[0], dx0[1], dx0[2], dx0[3], dx0[4], dx0[5], shifts[0], shifts[1])  # N_PARAMETERS, in order
    z[:] = sens_x[0]
    for k in range(N_PARAMETERS):
        step = parameters[k]
        for i in range(z.shape[0]):
            z[i] += sens_x[1 + k, i] * step
    for a in range(active):
        multiplier = sens_u[0, a]
        for k in range(N_PARAMETERS):
            multiplier += sens_u[1 + k, a] * parameters[k]
        if multiplier < 0.0:
            return False
    return _finite(z) and satisfied(c, b, lower, upper, INFINITE / 2, z, slack)


class QpSolver:
    """The reference solver of the condensed QP as an object (for benchmarks and tests; the MPC
    calls `solve_condensed` in `rti.feedback`): Goldfarb-Idnani's dual active-set method
    (`dense_qp.solve_qp`) on the bounds and rows as one dense set, H factorised in each solve."""

    def __init__(self, max_steps: int = 2000):
        self._max_steps = max_steps

    def prepare(self, h) -> None:
        """Nothing ahead of the solve."""

    def solve(self, h, g, c, b, lower, upper):
        """(z, solved, steps): z is None when the QP is infeasible or ill-posed."""
        n = len(g)
        z = np.empty(n)
        solved, steps = solve_condensed(True, h, np.empty((n, n)), g, c, b, lower, upper, self._max_steps,
                                        np.empty((2 * n + 4, n)), np.empty(len(b) + 2 * n), z)
        return (z if solved else None), solved, int(steps)


class PreparedQpSolver:
    """The same method with the work split as the real-time iteration's: H (which the feedback
    leaves as it is) factorised in the preparation (`prepare`), the bounds kept as bounds, so
    the feedback's solve is only the active-set steps (`dense_qp.dual_active_set`)."""

    def __init__(self, n: int, m: int, max_steps: int = 2000):
        self._max_steps = max_steps
        self._linv = np.empty((n, n))
        self._work = np.empty((2 * n + 4, n))
        self._lam = np.empty(m + 2 * n)
        self._factored = False

    def prepare(self, h) -> None:
        """Factorise H (L^-1 of H = L L')."""
        self._factored = factor(h, self._linv)

    def solve(self, h, g, c, b, lower, upper):
        """(z, solved, steps) as `QpSolver.solve`, with the H of the last `prepare`."""
        if not self._factored:
            return None, False, 0
        z = np.empty(len(g))
        solved, steps = solve_condensed(False, self._linv, self._linv, g, c, b, lower, upper, self._max_steps,
                                        self._work, self._lam, z)  # H itself is not read
        return (z if solved else None), solved, int(steps)
