"""The real-time iteration's phases, each one compiled kernel over preallocated arrays.

`MpcController` calls, per sample: `shift_plan` and `condense` (the preparation: the plan
moved on by one period, linearised, the errors to the ideal line, the obstacle sides and the
speed reference at its nodes, the condensed QP and the factor of its Hessian, the QP solved at
the predicted state with how its solution moves with the measurement), then the feedback phase
in two calls over the one buffer of `workspace`: `command_in` (the measurement checked and
projected on the centre line, the QP moved to it and solved: the prepared solution moved with
it where that is the moved QP's, which it checks, else the active-set solve; the command it
gives: what the next period's command needs, nothing else), and, once the command is out,
`complete_in` (the QP's step taken, `step_plan`, or the shifted plan where it failed; on a road
without boxes `finish`: the traction cut of `stopping`, the command clipped into its bounds and
slew limits, the state it leads to). On a road with boxes Python decides the no-passage brake
(`stopping.NoPassageBrake.update`) between `complete_in` and `finish`. Python builds the
Decision from the scalars the kernels return: each phase is one call, its arrays the
controller's, allocated once.
"""

import math

import numpy as np

from lkfmu._jit import kernel
from lkfmu.control.base import CONVERGED, FALLBACK, MAX_ITERATIONS, MIN_SPEED
from lkfmu.control.mpc.dense_qp import factor
from lkfmu.control.mpc.frenet import (OK, OUT_OF_DOMAIN, R, U, VX, VY, global_to_frenet_into, held_rollout,
                                     ideal_errors_along, linearise_plan)
from lkfmu.control.mpc.obstacles import node_sides
from lkfmu.control.mpc.qp import (N_PARAMETERS, N_SLACKS, build_qp, feedback_qp, feedback_rows, lane_bounds,
                                 move_residuals, predict_solution, predicted_solution, solve_condensed, step_plan)
from lkfmu.control.mpc.speed_profile import speeds_at
from lkfmu.road import LineArrays
from lkfmu.control.mpc.stopping import _braking_box, _cut_traction, _traction_cap
from lkfmu.vehicle import STATE_BOUNDS, slip_angles

WORKSPACE = ("h", "g", "c", "rhs", "lower", "upper", "c_dx0", "g_dx0", "linv", "work", "lam", "z", "sens_x",
             "sens_u", "dx0", "x0",
             "geometry", "limits", "command_bounds", "slew", "feedback_in", "breaks", "cx", "cy", "stations", "speeds",
             "ends", "a", "b", "errors", "error_jac", "bounds", "speed_ref", "r0", "rj", "r_dx0", "gm", "cm", "phi",
             "cost", "node_speeds", "weights")  # `workspace`'s; `command_in`'s first (`_command_views`)
HEADER = 4  # `workspace`'s first entries: its sizes (intervals, rows, the centre line's breaks, the speed table's)
# `feedback_in`, what `command_in` reads besides the measurement: per sample (`condense` writes them) the
# projection's guess, whether the QP is finite, the plan's first node and input, the held command, the
# active constraints of the QP's solution at the predicted state and its active-set steps
# (`qp.predict_solution`; -1: none); fixed (the controller's) the lane bound, whether the road has boxes, the
# reference solver, the QP's step limit, the first interval's length and the deceleration per unit of braking
(IN_GUESS, IN_FINITE, IN_NODE, IN_INPUT, IN_HELD, IN_ACTIVE, IN_PREDICTED_STEPS, IN_LANE, IN_OBSTACLES, IN_DENSE,
 IN_STEPS, IN_LENGTH, IN_PER_BETA, FEEDBACK_IN) = (0, 1, 2, 8, 10, 12, 13, 14, 15, 16, 17, 18, 19, 20)
NO_QP = 2  # `condense`: the plan is in the model's domain but its QP's data are not finite (or H not definite)
NOT_STEERABLE = -1  # `sample`: the measurement fails `steerable` (nothing done)
STEP_TOLERANCE = 1e-4  # largest input step [rad, -] of an iteration counted as converged


@kernel
def _take(buf, start, size):
    """buf[start:start + size], or a new array where buf is too short (`workspace`'s sizing)."""
    if start + size <= buf.shape[0]:
        return buf[start:start + size]
    return np.empty(size)


@kernel
def _command_part(buf, n_int, m, n_breaks, n_stations):
    """`workspace`'s first arrays, those `command_in` reads (making a view costs, cold, 0.3 us),
    and where the others start."""
    n_u = 2 * n_int
    n = n_u + N_SLACKS
    o = HEADER
    h = _take(buf, o, n * n).reshape((n, n))
    o += n * n
    g = _take(buf, o, n)
    o += n
    c = _take(buf, o, m * n).reshape((n, m)).T  # Fortran order: a column of C contiguous
    o += m * n
    rhs = _take(buf, o, m)
    o += m
    lower = _take(buf, o, n)
    o += n
    upper = _take(buf, o, n)
    o += n
    c_dx0 = _take(buf, o, m * 6).reshape((m, 6))
    o += m * 6
    g_dx0 = _take(buf, o, n_u * 6).reshape((n_u, 6))
    o += n_u * 6
    linv = _take(buf, o, n * n).reshape((n, n))
    o += n * n
    work = _take(buf, o, (2 * n + 4) * n).reshape((2 * n + 4, n))
    o += (2 * n + 4) * n
    lam = _take(buf, o, m + 2 * n)
    o += m + 2 * n
    z = _take(buf, o, n)
    o += n
    sens_x = _take(buf, o, n * (N_PARAMETERS + 1)).reshape((N_PARAMETERS + 1, n))
    o += n * (N_PARAMETERS + 1)
    sens_u = _take(buf, o, n * (N_PARAMETERS + 1)).reshape((N_PARAMETERS + 1, n))
    o += n * (N_PARAMETERS + 1)
    dx0 = _take(buf, o, 6)
    o += 6
    x0 = _take(buf, o, 6)
    o += 6
    geometry = _take(buf, o, 7)
    o += 7
    limits = _take(buf, o, 7)
    o += 7
    command_bounds = _take(buf, o, 4).reshape((2, 2))
    o += 4
    slew = _take(buf, o, 2)
    o += 2
    feedback_in = _take(buf, o, FEEDBACK_IN)
    o += FEEDBACK_IN
    breaks = _take(buf, o, n_breaks)
    o += n_breaks
    cx = _take(buf, o, (n_breaks - 1) * 4).reshape((n_breaks - 1, 4))
    o += (n_breaks - 1) * 4
    cy = _take(buf, o, (n_breaks - 1) * 4).reshape((n_breaks - 1, 4))
    o += (n_breaks - 1) * 4
    stations = _take(buf, o, n_stations)
    o += n_stations
    speeds = _take(buf, o, n_stations)
    o += n_stations
    return (h, g, c, rhs, lower, upper, c_dx0, g_dx0, linv, work, lam, z, sens_x, sens_u, dx0, x0, geometry, limits,
            command_bounds, slew, feedback_in, breaks, cx, cy, stations, speeds, o)


@kernel
def workspace(buf, n_int, m, n_breaks, n_stations):
    """The real-time iteration's float arrays (WORKSPACE, for n_int intervals, m rows, a centre
    line of n_breaks breaks and a speed table of n_stations) as views of one buffer, in a row
    after its HEADER, `command_in`'s first (`_command_part`), and the length they take. The
    buffer and the measurement are all `command_in` takes (each argument is an object to look
    up and unbox), and its pages are neighbours; from a short buffer (empty) the arrays are new
    ones and the length is the size to allocate. The controller fills the header and the fixed
    ones (geometry, limits, weights, command bounds, slew, feedback_in's fixed part, the centre
    line and the speed table)."""
    (h, g, c, rhs, lower, upper, c_dx0, g_dx0, linv, work, lam, z, sens_x, sens_u, dx0, x0, geometry, limits,
     command_bounds, slew, feedback_in, breaks, cx, cy, stations, speeds, o) = _command_part(buf, n_int, m, n_breaks,
                                                                                             n_stations)
    n_u = 2 * n_int
    ends = _take(buf, o, n_int * 6).reshape((n_int, 6))
    o += n_int * 6
    a = _take(buf, o, n_int * 36).reshape((n_int, 6, 6))
    o += n_int * 36
    b = _take(buf, o, n_int * 12).reshape((n_int, 6, 2))
    o += n_int * 12
    errors = _take(buf, o, (n_int + 1) * 2).reshape((n_int + 1, 2))
    o += (n_int + 1) * 2
    error_jac = _take(buf, o, (n_int + 1) * 6).reshape((n_int + 1, 2, 3))
    o += (n_int + 1) * 6
    bounds = _take(buf, o, n_int + 1)
    o += n_int + 1
    speed_ref = _take(buf, o, n_int + 1)
    o += n_int + 1
    r0 = _take(buf, o, 5 * n_int)
    o += 5 * n_int
    rj = _take(buf, o, 5 * n_int * n_u).reshape((5 * n_int, n_u))
    o += 5 * n_int * n_u
    r_dx0 = _take(buf, o, 5 * n_int * 6).reshape((5 * n_int, 6))
    o += 5 * n_int * 6
    gm = _take(buf, o, (n_int + 1) * 6 * n_u).reshape((n_int + 1, 6, n_u))
    o += (n_int + 1) * 6 * n_u
    cm = _take(buf, o, (n_int + 1) * 6).reshape((n_int + 1, 6))
    o += (n_int + 1) * 6
    phi = _take(buf, o, (n_int + 1) * 36).reshape((n_int + 1, 6, 6))
    o += (n_int + 1) * 36
    cost = _take(buf, o, 5)
    o += 5
    node_speeds = _take(buf, o, n_int + 1)
    o += n_int + 1
    weights = _take(buf, o, 9)
    o += 9
    return (h, g, c, rhs, lower, upper, c_dx0, g_dx0, linv, work, lam, z, sens_x, sens_u, dx0, x0, geometry, limits,
            command_bounds, slew, feedback_in, breaks, cx, cy, stations, speeds, ends, a, b, errors, error_jac, bounds,
            speed_ref, r0, rj, r_dx0, gm, cm, phi, cost, node_speeds, weights, o)


@kernel
def _views(buf):
    """`workspace`'s arrays of a buffer whose header holds its sizes."""
    return workspace(buf, int(buf[0]), int(buf[1]), int(buf[2]), int(buf[3]))


@kernel
def _command_views(buf):
    """`_command_part`'s arrays of a buffer whose header holds its sizes."""
    return _command_part(buf, int(buf[0]), int(buf[1]), int(buf[2]), int(buf[3]))


@kernel
def steerable(state):
    """`control.base.check_state` would pass the global state (6,): finite, within the
    STATE_BOUNDS, vx at MIN_SPEED at least."""
    for i in range(6):
        if not (math.isfinite(state[i]) and abs(state[i]) <= STATE_BOUNDS[i]):
            return False
    return state[3] >= MIN_SPEED


@kernel
def shift_states(xs, inside, node, span, offset, out):
    """The node states xs (N+1, 6) interpolated at the shifted times (`controller._Shift`'s
    nodes inside the horizon; the last state held beyond it) into out."""
    for k in range(xs.shape[0]):
        for i in range(6):
            out[k, i] = xs[-1, i]
    for index in range(inside.shape[0]):
        k, j = inside[index], node[index]
        for i in range(6):
            low, high = xs[j, i], xs[j + 1, i]
            out[k, i] = (high - low) / span[index] * offset[index] + low
    return out


@kernel
def shift_plan(xs, us, x0, inside, node, span, offset, inputs, new_xs, new_us):
    """The plan (xs, us) moved on by one period (`controller._Shift`: `shift_states`, the inputs
    in force at each new interval's midpoint) into (new_xs, new_us), x0 its first node."""
    shift_states(xs, inside, node, span, offset, new_xs)
    for i in range(6):
        new_xs[0, i] = x0[i]
    for k in range(inputs.shape[0]):
        new_us[k, 0] = us[inputs[k], 0]
        new_us[k, 1] = us[inputs[k], 1]


@kernel
def condense(xs, us, ideal_u, u_prev, held, held_beta, u_guess, feedback_in, lengths, taus, predict_step, centre, ideal, p, weights, limits,
             geometry, lane_bound, box_table, box_reach, stations, speeds, rate_pairs, with_obstacles, per_beta,
             factorise, ends, a, b, errors, error_jac, sides, bounds, speed_ref, h, g, c, rhs, lower,
             upper, r0, rj, r_dx0, c_dx0, g_dx0, gm, cm, phi, linv, work, lam, z, sens_x, sens_u):
    """The preparation around the plan (xs, us): the QP of one Gauss-Newton iteration condensed
    into the arrays (`build_qp`), the braking steps' box (`NoPassageBrake.bound`: `held` with
    `held_beta` while braking to a stop) and, with `factorise`, L^-1 of its H into linv and
    into work (J' as the feedback's solve starts, `dual_active_set`, off the command's path),
    and the QP solved at the predicted state with how its solution moves with the measurement
    (`qp.predict_solution`, into sens_x and sens_u; lam and z its scratch), which the feedback
    checks before it solves. ideal_u: the ideal line's parameters at the nodes (warm start,
    updated). Into feedback_in what `command_in` reads of this sample: u_guess (the
    measurement's projection starts there), whether the QP is there, the plan's first node and
    input, the held command u_prev, the predicted solution's active set. Returns OK,
    OUT_OF_DOMAIN (the plan leaves the model's domain: nothing else done) or NO_QP."""
    feedback_in[IN_GUESS] = u_guess
    feedback_in[IN_FINITE] = 0.0
    feedback_in[IN_ACTIVE] = -1.0
    for i in range(6):
        feedback_in[IN_NODE + i] = xs[0, i]
    for j in range(2):
        feedback_in[IN_INPUT + j] = us[0, j]
        feedback_in[IN_HELD + j] = u_prev[j]
    if linearise_plan(xs, us, lengths, predict_step, centre, p, ends, a, b) != OK:
        return OUT_OF_DOMAIN
    ideal_errors_along(xs, centre, ideal, ideal_u, errors, error_jac)
    node_sides(xs, box_table, box_reach, sides, bounds)
    geometry[5], geometry[6] = lane_bounds(xs[0], geometry, lane_bound)
    speeds_at(xs, stations, speeds, speed_ref)
    ready = build_qp(xs, us, ends, a, b, errors, error_jac, lengths, taus, u_prev, weights, speed_ref, limits,
                     geometry, sides, bounds, rate_pairs, with_obstacles, h, g, c, rhs, lower, upper, r0, rj, r_dx0,
                     c_dx0, g_dx0, gm, cm, phi)
    if ready and factorise:
        ready = factor(h, linv)
        n = linv.shape[0]
        work[:n] = linv
    _braking_box(xs, us, lengths, speed_ref, per_beta, held, held_beta, lower, upper)
    if ready and factorise:
        feedback_in[IN_ACTIVE], feedback_in[IN_PREDICTED_STEPS] = predict_solution(
            linv, g, c, rhs, lower, upper, c_dx0, g_dx0, with_obstacles, int(feedback_in[IN_STEPS]), work, lam, z,
            sens_x, sens_u)
    feedback_in[IN_FINITE] = 1.0 if ready else 0.0
    return OK if ready else NO_QP


@kernel
def _solve_moved(fin, dx0, shifts, h, linv, g, c, rhs, lower, upper, work, lam, z, sens_x, sens_u, start):
    """The QP moved to the measurement (`feedback_rows`: by dx0 and the lane rows' shifts)
    solved into z: the solution `condense` prepared moved with it, where it is the QP's
    (`qp.predicted_solution`), else by the active-set method (`qp.solve_condensed`, `start` as
    there). Returns (solved, active-set steps: the preparation's where its solution served)."""
    active = int(fin[IN_ACTIVE])
    if active >= 0 and predicted_solution(active, dx0, shifts, sens_x, sens_u, c, rhs, lower, upper, z, lam):
        return True, int(fin[IN_PREDICTED_STEPS])
    return solve_condensed(fin[IN_DENSE] != 0.0, h, linv, g, c, rhs, lower, upper, int(fin[IN_STEPS]), work, lam, z,
                           start)


@kernel
def feedback(x0, xs, us, geometry, lane_bound, with_obstacles, limits, slack_weights, fin, rj, r0, r_dx0, c_dx0,
             g_dx0, h, g, c, rhs, lower, upper, gm, cm, phi, linv, work, lam, z, sens_x, sens_u, dx0, new_xs, new_us,
             cost):
    """The QP `condense` prepared around the plan (xs, us), moved to the measurement x0
    (`feedback_qp`) and solved (`_solve_moved`): the prepared solution moved with it, or the
    dual active-set method from the prepared L^-1 with the bounds as bounds, or (the reference,
    fin[IN_DENSE]) factorising H here with every bound a dense row. On success the new plan
    into new_xs, new_us and its cost (`step_plan`). Returns (solved, active-set steps, largest
    input step)."""
    shifts = feedback_qp(x0, xs[0], geometry, lane_bound, with_obstacles, rj, r0, r_dx0, c_dx0, g_dx0, g, rhs, dx0)
    solved, steps = _solve_moved(fin, dx0, shifts, h, linv, g, c, rhs, lower, upper, work, lam, z, sens_x, sens_u,
                                 True)
    if not solved:
        return False, steps, 0.0
    largest = step_plan(z, dx0, xs, us, gm, cm, phi, r0, rj, limits, slack_weights, new_xs, new_us, cost)
    new_xs[0] = x0
    return True, steps, largest


@kernel
def _clipped(u, j, u_prev, command_bounds, slew):
    """Input j's value u clipped into the command's bounds and its slew limit from u_prev."""
    low = max(command_bounds[0, j], u_prev[j] - slew[j])
    high = min(command_bounds[1, j], u_prev[j] + slew[j])
    return min(max(u, low), high)


@kernel
def finish(x0, xs, us, u_prev, command_bounds, slew, period, predict_step, lengths, stations, speeds, per_beta,
           braking, braking_beta, cut_traction, centre, p, speed_ref, command, predicted, predicted_global):
    """The plan (xs, us) made the one to follow: its braking held at `braking_beta` while braking
    to a stop, else (with `cut_traction`) its traction cut to the speed reference
    (`NoPassageBrake.limit_plan`); its first input clipped exactly into the bounds and the slew
    limits from the held command u_prev (the QP meets them only to its tolerance) into command,
    and the state holding it for a period leads to, Frenet and global. Returns the slip angles
    there (eqs. 8-9)."""
    if braking:
        for k in range(us.shape[0]):
            us[k, 1] = braking_beta
    elif cut_traction:
        speeds_at(xs, stations, speeds, speed_ref)
        _cut_traction(xs, us, lengths, speed_ref, per_beta)
    for j in range(2):
        command[j] = _clipped(us[0, j], j, u_prev, command_bounds, slew)
    _, end, end_global = held_rollout(x0, command[0], command[1], period, predict_step, centre, p)
    for i in range(6):
        predicted[i] = end[i]
        predicted_global[i] = end_global[i]
    return slip_angles(predicted[VX], predicted[VY], predicted[R], command[0], p)


@kernel
def command_in(state, buf):
    """The feedback phase of one real-time iteration (one Gauss-Newton iteration) up to the
    command, in one call over the one buffer `buf` (`workspace`, its header holding the sizes;
    the rest of what it reads in `feedback_in`, the centre line and the speed table there too,
    so that the call unboxes two arrays): the global measurement `state` checked (`steerable`)
    and projected on the centre line into x0, the QP `condense` prepared around the plan moved
    to it (`feedback_rows`) and solved, and the command `complete_in` gives from its step on a
    road without boxes, to the bit: the first input stepped into its bounds (`step_plan`), its
    traction cut to the speed reference at x0 (`finish`), clipped into the command's bounds
    and slew limits from the held command. Nothing else is read or written: the new plan, its
    cost and the predicted state are `complete_in`'s, after the command is out. Returns
    (status, active-set steps, delta, beta, the measurement's centre-line parameter and
    speed); the status NOT_STEERABLE (nothing done), FALLBACK (no QP or it failed:
    `complete_in` decides the command), CONVERGED or MAX_ITERATIONS."""
    (h, g, c, rhs, lower, upper, c_dx0, g_dx0, linv, work, lam, z, sens_x, sens_u, dx0, x0, geometry, limits,
     command_bounds, slew, fin, breaks, cx, cy, stations, speeds, _) = _command_views(buf)
    if not steerable(state):
        return NOT_STEERABLE, 0, 0.0, 0.0, 0.0, 0.0
    global_to_frenet_into(state, LineArrays(breaks, cx, cy), fin[IN_GUESS], x0)
    if fin[IN_FINITE] == 0.0:
        return FALLBACK, 0, 0.0, 0.0, x0[U], x0[VX]
    shifts = feedback_rows(x0, fin[IN_NODE:IN_NODE + 6], geometry, fin[IN_LANE], fin[IN_OBSTACLES] != 0.0, c_dx0,
                           g_dx0, g, rhs, dx0)
    solved, steps = _solve_moved(fin, dx0, shifts, h, linv, g, c, rhs, lower, upper, work, lam, z, sens_x, sens_u,
                                 False)  # J' prepared in work by `condense`
    if not solved:
        return FALLBACK, 0, 0.0, 0.0, x0[U], x0[VX]
    largest = 0.0
    for i in range(h.shape[0] - N_SLACKS):
        largest = max(largest, abs(z[i]))
    reference = np.interp(x0[U:U + 1], stations, speeds)[0]  # `speeds_at` of the new plan's first node, x0
    held = fin[IN_HELD:IN_HELD + 2]
    delta = _clipped(min(max(fin[IN_INPUT] + z[0], limits[0]), limits[1]), 0, held, command_bounds, slew)
    beta = min(min(max(fin[IN_INPUT + 1] + z[1], limits[2]), limits[3]),
               _traction_cap(x0[VX], reference, fin[IN_LENGTH], fin[IN_PER_BETA]))
    status = CONVERGED if largest <= STEP_TOLERANCE else MAX_ITERATIONS
    return status, steps, delta, _clipped(beta, 1, held, command_bounds, slew), x0[U], x0[VX]


@kernel
def complete_in(status, with_finish, xs, us, plan_xs, plan_us, u_prev, p, inside, node, span, offset, inputs, buf,
                period, predict_step, lengths, new_xs, new_us, command, predicted, predicted_global):
    """The feedback phase after `command_in` (its `status`), over the same buffer (the centre
    line, the speed table and the deceleration per unit of braking its copies, as there): the new plan
    into (new_xs, new_us), the QP's step (`step_plan`, the residuals moved to the measurement
    first: `move_residuals`) with its cost, or (FALLBACK) the last plan (plan_xs, plan_us)
    shifted by one period from x0 (`shift_plan`); and with `with_finish` (no brake to decide)
    `finish` without braking, the traction cut unless falling back, into
    command, predicted and predicted_global. Returns the slip angles and the command (both
    with `with_finish`) and the cost (position, orientation, speed, slip, total; not written
    when falling back)."""
    (_, _, _, _, _, _, _, _, _, _, _, z, _, _, dx0, x0, geometry, limits, command_bounds, slew, fin, breaks, cx, cy,
     stations, speeds, _, _, _, _, _, _, _, r0, rj, r_dx0, gm, cm, phi, cost, node_speeds, weights, _) = _views(buf)
    if status == FALLBACK:
        shift_plan(plan_xs, plan_us, x0, inside, node, span, offset, inputs, new_xs, new_us)
    else:
        move_residuals(r0, r_dx0, dx0)
        step_plan(z, dx0, xs, us, gm, cm, phi, r0, rj, limits, weights[7:], new_xs, new_us, cost)
        new_xs[0] = x0
    alpha_front = alpha_rear = 0.0
    if with_finish:
        alpha_front, alpha_rear = finish(x0, new_xs, new_us, u_prev, command_bounds, slew, period, predict_step,
                                         lengths, stations, speeds, fin[IN_PER_BETA], False, 0.0, status != FALLBACK,
                                         LineArrays(breaks, cx, cy), p, node_speeds, command, predicted,
                                         predicted_global)
    return alpha_front, alpha_rear, command[0], command[1], cost[0], cost[1], cost[2], cost[3], cost[4]
