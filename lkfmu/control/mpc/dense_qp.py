"""A small dense QP solver: the dual active-set method of Goldfarb and Idnani (1983).

    min 1/2 x' H x + g' x   s.t.   N x >= b        (H symmetric positive definite)

It starts from the unconstrained minimum and adds the most violated constraint at a time,
dropping those whose multiplier would turn negative, keeping the factor J = L^-T Q of the
active set up to date with Givens rotations (the method of quadprog and eiquadprog). It
terminates in finitely many steps with the exact solution, or reports the QP infeasible; no
tolerance-driven iterations, no history between calls, so it is deterministic. For the MPC's
condensed QP (2N inputs and a few slacks, most constraints inactive) it needs one Cholesky
factorisation and a few O(n^2) updates per active constraint.
"""

import math

import numpy as np

from lkfmu._jit import kernel

SOLVED, INFEASIBLE, NOT_POSITIVE_DEFINITE, ITERATION_LIMIT = range(4)
_VIOLATION = 1e-10  # a constraint counts as violated beyond this (units of its row)
_TINY = 1e-14


@kernel
def _givens(a, b):
    """(c, s, h) with [c s; -s c] [a; b] = [h; 0]."""
    h = math.hypot(a, b)
    if h == 0.0:
        return 1.0, 0.0, 0.0
    return a / h, b / h, h


@kernel
def _rotate_rows(jt, i, j, c, s):
    """Rows i, j of J' (columns of J) rotated by [c s; -s c]."""
    for col in range(jt.shape[1]):
        a, b = jt[i, col], jt[j, col]
        jt[i, col] = c * a + s * b
        jt[j, col] = -s * a + c * b


@kernel
def _add_constraint(jt, rm, d, q):
    """Rotate d[q:] onto d[q] (applying the rotations to J, kept as its transpose jt); R's new
    column is d[:q+1]. Returns False if the constraint depends linearly on the active ones."""
    n = jt.shape[0]
    for j in range(n - 1, q, -1):
        c, s, h = _givens(d[j - 1], d[j])
        if s == 0.0:
            continue
        d[j - 1] = h
        d[j] = 0.0
        _rotate_rows(jt, j - 1, j, c, s)
    if abs(d[q]) <= _TINY:
        return False
    for i in range(q + 1):
        rm[i, q] = d[i]
    for i in range(q + 1, n):  # the whole column: R needs no zeroing before a solve
        rm[i, q] = 0.0
    return True


@kernel
def _drop_constraint(jt, rm, active, u, q, k):
    """Remove the k-th active constraint: shift R's columns, restore its triangle with Givens
    rotations (applied to J too, kept as its transpose jt). Returns the new q."""
    n = jt.shape[0]
    for col in range(k, q - 1):
        active[col] = active[col + 1]
        u[col] = u[col + 1]
        for i in range(n):
            rm[i, col] = rm[i, col + 1]
    for i in range(n):
        rm[i, q - 1] = 0.0
    q -= 1
    for j in range(k, q):
        c, s, h = _givens(rm[j, j], rm[j + 1, j])
        if s == 0.0:
            continue
        rm[j, j] = h
        rm[j + 1, j] = 0.0
        for col in range(j + 1, q):
            a, b = rm[j, col], rm[j + 1, col]
            rm[j, col] = c * a + s * b
            rm[j + 1, col] = -s * a + c * b
        _rotate_rows(jt, j, j + 1, c, s)
    return q


@kernel
def inequality_rows(c, upper_rows, lower, upper, infinite):
    """(N, b) of N x >= b from C x <= upper_rows and lower <= x <= upper; bounds at or beyond
    `infinite` are left out."""
    m, n = c.shape
    count = 0
    for i in range(m):
        if upper_rows[i] < infinite:
            count += 1
    for j in range(n):
        if lower[j] > -infinite:
            count += 1
        if upper[j] < infinite:
            count += 1
    nm = np.zeros((count, n))
    b = np.empty(count)
    row = 0
    for i in range(m):
        if upper_rows[i] < infinite:
            for j in range(n):
                nm[row, j] = -c[i, j]
            b[row] = -upper_rows[i]
            row += 1
    for j in range(n):
        if lower[j] > -infinite:
            nm[row, j] = 1.0
            b[row] = lower[j]
            row += 1
        if upper[j] < infinite:
            nm[row, j] = -1.0
            b[row] = -upper[j]
            row += 1
    return nm, b


@kernel
def factor(h, linv):
    """L^-1 into linv, L the Cholesky factor H = L L' (so H^-1 = J J' with J = L^-T, which the
    active-set method keeps as its transpose). Returns False where H is not positive definite.

    Column-oriented: each update is a vector operation over contiguous memory, subtracting in
    the order of the textbook inner products (so to the same bits); here and in
    `dual_active_set` that is most of the speed."""
    n = h.shape[0]
    lt = np.empty((n, n))  # lt[j, i] = L[i, j], i >= j: column j of L, contiguous
    for j in range(n):
        for i in range(j, n):
            lt[j, i] = h[i, j]
    for j in range(n):
        for k in range(j):  # column j less L[j, k] times column k, k in order
            ljk = lt[k, j]
            for i in range(j, n):
                lt[j, i] -= lt[k, i] * ljk
        if not lt[j, j] > 0.0:
            return False
        pivot = math.sqrt(lt[j, j])
        lt[j, j] = pivot
        for i in range(j + 1, n):
            lt[j, i] /= pivot
    linv[:] = 0.0  # L^-1, row i: (e_i - sum_k<i L[i, k] row k) / L[i, i]
    for i in range(n):
        for k in range(i):
            lik = lt[k, i]
            for j in range(k + 1):
                linv[i, j] -= lik * linv[k, j]
        for j in range(i):
            linv[i, j] /= lt[i, i]
        linv[i, i] = 1.0 / lt[i, i]
    return True


@kernel
def _row_slack(c, b, x, p):
    """b_p - C_p x: how far row p is met (negative: violated)."""
    acc = b[p]
    for j in range(x.shape[0]):
        acc -= c[p, j] * x[j]
    return acc


@kernel
def _slacks(c, b, x, slack):
    """slack (m) receives b - C x, how far each row is met (negative: violated): b, then less
    C x column by column (fastest with C in Fortran order)."""
    m, n = c.shape
    for i in range(m):
        slack[i] = b[i]
    for j in range(n):
        xj = x[j]
        for i in range(m):
            slack[i] -= c[i, j] * xj


@kernel
def dual_active_set(linv, g, c, b, lower, upper, infinite, max_steps, work, x, lam, start=True):
    """Solve min 1/2 x'Hx + g'x s.t. C x <= b, lower <= x <= upper, given L^-1 of H = L L'
    (`factor`), leaving out bounds at or beyond `infinite`.

    Constraint i is row i of C (i < m) or bound m + 2j (lower) / m + 2j + 1 (upper) of x_j, the
    order of `inequality_rows`; a bound's normal is a unit vector, so it costs O(1) where a row
    costs O(n); the rows' slacks column by column (`_slacks`). `work` is scratch (2n + 4, n):
    J', four vectors, R (no allocation in the solve); x receives the solution, lam (m + 2n)
    the multipliers (the rows' slacks while it runs).
    `start` False: J' = L^-1 is in work[:n] already (`rti.condense` put it there in the
    preparation; the solve changes it, so once per factorisation). Returns (status, steps, q):
    solved, the active set's factors stay in work (J' = [J1 J2]', J1 its first q rows; R
    (q x q), its columns in the order of the constraints' indices, which work[n, :q] receives;
    their multipliers in work[n + 3, :q]) for `active_set_sensitivity`."""
    m, n = c.shape
    jt = work[:n]  # J' (J = L^-T), updated with the active set
    d, z, r, u = work[n], work[n + 1], work[n + 2], work[n + 3]
    rm = work[n + 4:]  # R: a column written whole where a constraint joins (`_add_constraint`), none read before
    slack = lam[:m]
    if start:
        for i in range(n):
            for j in range(n):
                jt[i, j] = linv[i, j]
    x[:] = 0.0
    for j in range(n):  # unconstrained minimum -J J' g
        acc = 0.0
        for k in range(n):
            acc += jt[j, k] * g[k]
        for i in range(n):
            x[i] -= jt[j, i] * acc
    active = np.zeros(n, dtype=np.int64)
    is_active = np.zeros(m + 2 * n, dtype=np.bool_)
    for i in range(m):  # rows and bounds left out count as active: never added
        is_active[i] = not b[i] < infinite
    for j in range(n):
        is_active[m + 2 * j] = not lower[j] > -infinite
        is_active[m + 2 * j + 1] = not upper[j] < infinite
    q = 0
    steps = 0
    while True:
        _slacks(c, b, x, slack)  # the most violated constraint
        p, worst = -1, -_VIOLATION
        for i in range(m):
            if not is_active[i] and slack[i] < worst:
                p, worst = i, slack[i]
        for j in range(n):
            below, above = x[j] - lower[j], upper[j] - x[j]
            if not is_active[m + 2 * j] and below < worst:
                p, worst = m + 2 * j, below
            if not is_active[m + 2 * j + 1] and above < worst:
                p, worst = m + 2 * j + 1, above
        if p < 0:
            lam[:] = 0.0
            for k in range(q):
                lam[active[k]] = u[k]
                d[k] = active[k]
            return SOLVED, steps, q
        column = (p - m) // 2 if p >= m else -1
        sign = 1.0 if (p - m) % 2 == 0 else -1.0  # a bound's normal: +e_j (lower), -e_j (upper)
        u_plus = 0.0
        while True:
            steps += 1
            if steps > max_steps:
                lam[:] = 0.0
                return ITERATION_LIMIT, steps, q
            for j in range(n):  # d = J' n_p
                if column >= 0:
                    d[j] = sign * jt[j, column]
                else:
                    acc = 0.0
                    for k in range(n):
                        acc -= jt[j, k] * c[p, k]
                    d[j] = acc
            z[:] = 0.0  # primal step direction z = J[:, q:] d[q:]
            for j in range(q, n):
                dj = d[j]
                for i in range(n):
                    z[i] += jt[j, i] * dj
            for k in range(q - 1, -1, -1):  # dual step direction: R r = d[:q]
                acc = d[k]
                for j in range(k + 1, q):
                    acc -= rm[k, j] * r[j]
                r[k] = acc / rm[k, k]
            t1, drop = math.inf, -1  # partial step: an active multiplier reaches zero
            for k in range(q):
                if r[k] > 0.0 and u[k] / r[k] < t1:
                    t1, drop = u[k] / r[k], k
            if column >= 0:  # z . n_p, and p's slack
                zn = sign * z[column]
                slack_p = x[column] - lower[column] if sign > 0.0 else upper[column] - x[column]
            else:
                zn = 0.0
                for k in range(n):
                    zn -= z[k] * c[p, k]
                slack_p = _row_slack(c, b, x, p)
            t2 = -slack_p / zn if abs(zn) > _TINY else math.inf  # full step: p becomes tight
            t = min(t1, t2)
            if t == math.inf:
                lam[:] = 0.0
                return INFEASIBLE, steps, q
            if t2 < math.inf:
                for i in range(n):
                    x[i] += t * z[i]
            for k in range(q):
                u[k] -= t * r[k]
            u_plus += t
            if t2 <= t1:  # full step: p joins the active set
                if not _add_constraint(jt, rm, d, q):
                    lam[:] = 0.0
                    return INFEASIBLE, steps, q
                active[q] = p
                u[q] = u_plus
                is_active[p] = True
                q += 1
                break
            is_active[active[drop]] = False  # partial step: drop the blocking constraint
            q = _drop_constraint(jt, rm, active, u, q, drop)


@kernel
def active_set_sensitivity(work, q, b_jac, g_jac, x_jac, u_jac):
    """How the solution of the QP `dual_active_set` solved (its factors in work, q active) moves
    with parameters p while its active set stays: where its data move as db_A/dp = b_jac (q x P,
    the active constraints' in R's order) and dg/dp = g_jac (zero beyond its rows and columns),
    the solution of the equality-constrained QP on that set (x = J1 R^-T b_A - J2 J2' g,
    multipliers u = R^-1 (R^-T b_A + J1' g)) moves per unit of p_k by x_jac[k] (P x n) and its
    multipliers by u_jac[k, :q]. Vector operations over contiguous rows (J' is work's first n)."""
    n = work.shape[1]
    jt, rm = work[:n], work[n + 4:]
    parameters = b_jac.shape[1]
    n_g, p_g = g_jac.shape
    columns = np.empty((n_g, n))  # J's first n_g rows: J' G as a sum of them
    for j in range(n):
        for i in range(n_g):
            columns[i, j] = jt[j, i]
    w = np.zeros((parameters, n))  # (J' dg/dp)'
    for i in range(n_g):
        for k in range(p_g):
            gik = g_jac[i, k]
            if gik != 0.0:
                for j in range(n):
                    w[k, j] += gik * columns[i, j]
    v = np.empty((parameters, q))  # (R^-T db_A/dp)': R' v = b_jac, forward
    for k in range(parameters):
        for a in range(q):
            acc = b_jac[a, k]
            for j in range(a):
                acc -= rm[j, a] * v[k, j]
            v[k, a] = acc / rm[a, a]
    x_jac[:] = 0.0  # J1 v - J2 (J2' dg/dp), a row of J' at a time
    for j in range(n):
        for k in range(parameters):
            weight = v[k, j] if j < q else -w[k, j]
            if weight != 0.0:
                for i in range(n):
                    x_jac[k, i] += weight * jt[j, i]
    for k in range(parameters):  # R du/dp = v + J1' dg/dp, back
        for a in range(q - 1, -1, -1):
            acc = v[k, a] + w[k, a]
            for j in range(a + 1, q):
                acc -= rm[a, j] * u_jac[k, j]
            u_jac[k, a] = acc / rm[a, a]


@kernel
def satisfied(c, b, lower, upper, infinite, x, slack):
    """x meets C x <= b and lower <= x <= upper (bounds at or beyond `infinite` left out) to
    `dual_active_set`'s tolerance (no constraint violated beyond _VIOLATION, where it stops);
    slack (m) receives b - C x, computed as there (`_slacks`)."""
    m, n = c.shape
    _slacks(c, b, x, slack)
    for i in range(m):
        if b[i] < infinite and slack[i] < -_VIOLATION:
            return False
    for j in range(n):
        if (lower[j] > -infinite and x[j] - lower[j] < -_VIOLATION) or (
                upper[j] < infinite and upper[j] - x[j] < -_VIOLATION):
            return False
    return True


@kernel
def solve_qp(h, g, nm, b, max_steps):
    """Solve min 1/2 x'Hx + g'x s.t. nm x >= b. Returns (x, multipliers (m,), status, steps)."""
    n, m = h.shape[0], nm.shape[0]
    x = np.zeros(n)
    linv = np.empty((n, n))
    if not factor(h, linv):
        return x, np.zeros(m), NOT_POSITIVE_DEFINITE, 0
    lam = np.zeros(m + 2 * n)
    box = np.full(n, math.inf)
    status, steps, _ = dual_active_set(linv, g, -nm, -b, -box, box, math.inf, max_steps, np.empty((2 * n + 4, n)), x,
                                       lam)
    return x, lam[:m], status, steps
