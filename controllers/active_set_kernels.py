"""The compiled inner loops of :mod:`lexbus.controllers.active_set`: :func:`chain_kernel` for
:func:`~lexbus.controllers.active_set.solve_rank_one_chain` and :func:`active_set_kernel` for
:func:`~lexbus.controllers.active_set.solve_active_set`.

Why compiled: the chain is ~30 active-set iterations per plan of the paper's LexP (10) on
n = 10 variables and ~100 one-sided rows. Written with NumPy, each iteration is ~15 array calls
on vectors of 10 entries plus a LAPACK QR, and the interpreter and call overhead dwarf the
~3,000 flops of actual work. Compiled by numba (``cache=True``: once per installation, then
loaded from ``__pycache__``); the timings are in docs/performance.md, "Solvers".
The algorithm, working-set rules and tolerances are
exactly those documented in :mod:`lexbus.controllers.active_set`; only the
factorisation differs in form: the full Q of A_W^T = Q [R; 0] is kept and updated by one
Householder reflection per added row and by Givens rotations when a row leaves (O(n^2)
each instead of a new factorisation), and projections are repeated when they cancel (see
:func:`_project`). Floating-point errors follow NumPy (``error_model="numpy"``: inf/nan,
never an exception); the callers check every result for finiteness and feasibility.
Rows and arrays are copied element by element, never by slice assignment (``A[k, :] = c``):
numba compiles a formatted shape-mismatch error for every slice assignment, which was a third
of the kernels' first-use compile time.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def _qr_append(Q: np.ndarray, R: np.ndarray, k: int, a: np.ndarray) -> None:
    """Update A^T = Q [R; 0] (Q n x n orthogonal, R[:k, :k]) in place for a new row a of A.

    One Householder reflection H of the trailing part t = (Q^T a)[k:] onto alpha e_1
    (alpha = -sign(t_0) |t|, no cancellation): Q[:, k:] <- Q[:, k:] H, and R gains the column
    ((Q^T a)[:k], alpha). The row must be independent of the others (|t| > 0); every row the
    chain adds is: it has a nonzero component along the step, which lies in the null space of
    the others.
    """
    n = Q.shape[0]
    w = np.zeros(n)
    for i in range(n):  # w = Q^T a, row by row (contiguous), over the nonzeros of a
        ai = a[i]
        if ai != 0.0:
            for j in range(n):
                w[j] += Q[i, j] * ai
    sigma = 0.0
    for j in range(k, n):
        sigma += w[j] * w[j]
    sigma = math.sqrt(sigma)
    alpha = -sigma if w[k] >= 0.0 else sigma
    v = w[k:].copy()
    v[0] -= alpha
    vv = 0.0
    for j in range(v.size):
        vv += v[j] * v[j]
    if vv > 0.0:
        f = 2.0 / vv
        for i in range(n):
            d = 0.0
            for j in range(v.size):
                d += Q[i, k + j] * v[j]
            d *= f
            for j in range(v.size):
                Q[i, k + j] -= d * v[j]
    for i in range(k):
        R[i, k] = w[i]
    R[k, k] = alpha


@njit(cache=True, error_model="numpy")
def _qr_rebuild(A: np.ndarray, k: int, Q: np.ndarray, R: np.ndarray) -> None:
    """Q (n x n) and R (k x k) of A[:k]^T = Q [R; 0] from scratch, one row at a time."""
    n = Q.shape[0]
    for i in range(n):
        for j in range(n):
            Q[i, j] = 1.0 if i == j else 0.0
    for kk in range(k):
        _qr_append(Q, R, kk, A[kk])


@njit(cache=True, error_model="numpy")
def _qr_delete(Q: np.ndarray, R: np.ndarray, k: int, pos: int) -> None:
    """Update A^T = Q [R; 0] in place when row ``pos`` of A (column pos of A^T) leaves.

    Removing column pos of R leaves an upper Hessenberg block; Givens rotations of rows
    (j, j + 1), j = pos..k-2, restore the triangle and rotate columns j, j + 1 of Q alike
    (O(n k) instead of a new factorisation).
    """
    n = Q.shape[0]
    for j in range(pos, k - 1):
        for i in range(k):
            R[i, j] = R[i, j + 1]
    for i in range(k):
        R[i, k - 1] = 0.0
    for j in range(pos, k - 1):
        a = R[j, j]
        b = R[j + 1, j]
        h = math.hypot(a, b)
        if h == 0.0:
            continue
        cg, sg = a / h, b / h
        for jj in range(j, k - 1):
            x, z = R[j, jj], R[j + 1, jj]
            R[j, jj] = cg * x + sg * z
            R[j + 1, jj] = -sg * x + cg * z
        R[j + 1, j] = 0.0
        for i in range(n):
            x, z = Q[i, j], Q[i, j + 1]
            Q[i, j] = cg * x + sg * z
            Q[i, j + 1] = -sg * x + cg * z


@njit(cache=True, error_model="numpy")
def _back_substitute(r: np.ndarray, k: int, b: np.ndarray) -> np.ndarray:
    """x with R[:k, :k] x = b (R upper triangular)."""
    x = np.empty(k)
    for i in range(k - 1, -1, -1):
        s = b[i]
        for j in range(i + 1, k):
            s -= r[i, j] * x[j]
        x[i] = s / r[i, i]
    return x


@njit(cache=True, error_model="numpy")
def _project(q: np.ndarray, k: int, c: np.ndarray, w1: np.ndarray, pc: np.ndarray) -> float:
    """w1 = Q1^T c, pc = c - Q1 w1 (the part of c off the working rows' span); returns |pc|^2.

    Projected twice when |pc| < |c| / 2 (Daniel-Gragg-Kaufman-Stewart reorthogonalisation):
    one pass leaves pc with a component of ~eps |c| in the span, and when |pc| is ~1e-9 |c|
    (a task nearly pinned by the working rows) the step pc |res| / |pc|^2 then moves the
    working rows by ~1e-7 of its length -- enough for a row in their span to pass the ratio
    test's round-off threshold and enter the working set as a dependent row (a zero pivot).
    """
    n = c.size
    cn2 = 0.0
    for i in range(n):
        pc[i] = c[i]
        cn2 += c[i] * c[i]
    for j in range(k):
        w1[j] = 0.0
    pc2 = cn2
    for _ in range(2):
        for j in range(k):
            s = 0.0
            for i in range(n):
                s += q[i, j] * pc[i]
            w1[j] += s
            for i in range(n):
                pc[i] -= q[i, j] * s
        pc2 = 0.0
        for i in range(n):
            pc2 += pc[i] * pc[i]
        if pc2 >= 0.25 * cn2:
            break
    return pc2


@njit(cache=True, error_model="numpy")
def _drop_row(A: np.ndarray, rows: np.ndarray, sides: np.ndarray, k: int, pos: int,
              g_up: np.ndarray, g_lo: np.ndarray, excluded: np.ndarray) -> int:
    """Remove working row ``pos`` (a constraint row: its one-sided rows rejoin the ratio
    test); returns the new count."""
    i_out = rows[pos]
    if g_up[i_out] >= 0:
        excluded[g_up[i_out]] = False
    if g_lo[i_out] >= 0:
        excluded[g_lo[i_out]] = False
    for kk in range(pos, k - 1):
        for i in range(A.shape[1]):
            A[kk, i] = A[kk + 1, i]
        rows[kk] = rows[kk + 1]
        sides[kk] = sides[kk + 1]
    return k - 1


@njit(cache=True, error_model="numpy")
def _ratio_step(G: np.ndarray, p: np.ndarray, excluded: np.ndarray, slack: np.ndarray,
                thresh: float, Gp: np.ndarray, y: np.ndarray) -> int:
    """Ratio test and step: the rows of G not excluded (working rows) that p moves towards
    their bound by more than ``thresh`` can block; y += alpha p with the largest alpha <= 1
    they allow, slack -= alpha G p. Returns the blocking row of G, or -1 (a full step)."""
    ng, n = G.shape
    g_block = -1
    best_ratio = math.inf
    for g in range(ng):
        s = 0.0
        for i in range(n):
            s += G[g, i] * p[i]
        if excluded[g]:
            s = 0.0
        Gp[g] = s
        if s > thresh:
            ratio = slack[g] / s
            if ratio < best_ratio:
                best_ratio, g_block = ratio, g
    alpha = 1.0
    if g_block >= 0 and best_ratio < 1.0:
        alpha = max(best_ratio, 0.0)
    else:
        g_block = -1
    for i in range(n):
        y[i] += alpha * p[i]
    for g in range(ng):
        slack[g] -= alpha * Gp[g]
    return g_block


@njit(cache=True, error_model="numpy")
def _add_row(A: np.ndarray, rows: np.ndarray, sides: np.ndarray, k: int, i_in: int, side: int,
             C: np.ndarray, g_up: np.ndarray, g_lo: np.ndarray, excluded: np.ndarray) -> int:
    """Constraint row i_in joins the working set (its one-sided rows leave the ratio test);
    returns the new count. The caller updates the factorisation."""
    for i in range(A.shape[1]):
        A[k, i] = C[i_in, i]
    rows[k] = i_in
    sides[k] = side
    if g_up[i_in] >= 0:
        excluded[g_up[i_in]] = True
    if g_lo[i_in] >= 0:
        excluded[g_lo[i_in]] = True
    return k + 1


@njit(cache=True, error_model="numpy")
def _initial_working_set(C: np.ndarray, init_rows: np.ndarray, init_sides: np.ndarray,
                         g_up: np.ndarray, g_lo: np.ndarray, ng: int, q0: np.ndarray,
                         r0: np.ndarray):
    """Working-set arrays (A, rows, sides, excluded, Q, R, count) holding the initial rows,
    factored: from q0 (n x n) and r0 when given, else here (empty q0: 0 x 0)."""
    n = C.shape[1]
    A = np.zeros((n, n))
    rows = np.empty(n, dtype=np.int64)
    sides = np.zeros(n, dtype=np.int64)
    excluded = np.zeros(ng, dtype=np.bool_)
    q = np.zeros((n, n))
    r = np.zeros((n, n))
    # np.int64 sentinels and counters, not literals: a literal that reaches a compiled call
    # types the argument as Literal[int] and compiles the callee a second time.
    k = np.int64(0)
    for kk in range(init_rows.size):
        k = _add_row(A, rows, sides, k, init_rows[kk], init_sides[kk], C, g_up, g_lo, excluded)
    if q0.shape[0] == n:
        for i in range(n):
            for jj in range(n):
                q[i, jj] = q0[i, jj]
        for i in range(k):
            for jj in range(k):
                r[i, jj] = r0[i, jj] if jj >= i else 0.0
    else:
        _qr_rebuild(A, k, q, r)
    return A, rows, sides, excluded, q, r, k


@njit(cache=True, error_model="numpy")
def chain_kernel(
    cs: np.ndarray,
    rs: np.ndarray,
    C: np.ndarray,
    G: np.ndarray,
    slack: np.ndarray,
    orig: np.ndarray,
    nu: int,
    g_up: np.ndarray,
    g_lo: np.ndarray,
    free: np.ndarray,
    pins: np.ndarray,
    init_rows: np.ndarray,
    init_sides: np.ndarray,
    skip_tol: float,
    max_iter: int,
    row_scale: float,
):
    """The chain of :func:`~lexbus.controllers.active_set.solve_rank_one_chain` from y = 0.

    Args (arrays, float64 unless stated):
        cs, rs: (t, n) task rows and (t,) residuals at y = 0.
        C: (m, n) constraint rows; G, slack: one-sided rows G y <= h and h (y = 0), the
            first ``nu`` rows with a finite upper bound; orig (int): row of C behind each
            row of G; g_up, g_lo (int, -1 if none): rows of G of each row of C.
        free, pins (bool): per task, as in ``solve_rank_one_chain``.
        init_rows, init_sides (int): an independent initial working set of constraint rows.
        skip_tol, max_iter, row_scale: tolerances as in ``solve_rank_one_chain``.

    Returns (y, working rows, their sides, their count, iterations per task, solved per task,
    start residual per task, converged); working rows of tasks are -1 - task with side 0.
    """
    t, n = cs.shape
    ng = G.shape[0]
    y = np.zeros(n)
    A, rows, sides, excluded, q, r, k = _initial_working_set(
        C, init_rows, init_sides, g_up, g_lo, ng, np.zeros((0, 0)), np.zeros((0, 0)))
    w1 = np.zeros(n)
    pc = np.zeros(n)
    p = np.zeros(n)
    Gp = np.zeros(ng)
    iterations = np.zeros(t, dtype=np.int64)
    solved = np.zeros(t, dtype=np.bool_)
    start = np.zeros(t)
    converged = True
    for j in range(t):
        # ---- the previous task's row joins the working set for good
        if j > 0 and pins[j - 1]:
            c_prev = cs[j - 1]
            cn2 = 0.0
            for i in range(n):
                cn2 += c_prev[i] * c_prev[i]
            if k == n:
                _project(q, k, c_prev, w1, pc)
                dependent = True
            elif k > 0:
                dependent = _project(q, k, c_prev, w1, pc) <= 1e-18 * cn2
            else:
                dependent = False
            if dependent:
                # Swap out the constraint row with the largest coefficient in c_prev's
                # expansion: the span (hence point and null space) stays the same.
                coef = _back_substitute(r, k, w1)
                best, best_val, coef_max = np.int64(-1), 0.0, 0.0
                for kk in range(k):
                    a = abs(coef[kk])
                    if a > coef_max:
                        coef_max = a
                    if sides[kk] != 0 and a > best_val:
                        best, best_val = kk, a
                if best >= 0 and best_val > 1e-9 * coef_max:
                    _qr_delete(q, r, k, best)
                    k = _drop_row(A, rows, sides, k, best, g_up, g_lo, excluded)
                    dependent = False
            if not dependent:
                for i in range(c_prev.size):
                    A[k, i] = c_prev[i]
                rows[k] = -1 - (j - 1)
                sides[k] = 0
                _qr_append(q, r, k, c_prev)
                k += 1
        c = cs[j]
        res = rs[j]
        cn2 = 0.0
        c_inf = 0.0
        for i in range(n):
            res += c[i] * y[i]
            cn2 += c[i] * c[i]
            c_inf = max(c_inf, abs(c[i]))
        start[j] = res
        if not free[j] or abs(res) <= skip_tol or cn2 == 0.0:
            continue
        solved[j] = True
        zero_tol = 1e-18 * cn2
        done = False
        for it in range(max_iter):
            if k > 0:
                pc2 = _project(q, k, c, w1, pc)
            else:
                pc2 = cn2
                for i in range(n):
                    pc[i] = c[i]
            if pc2 <= zero_tol:
                if k == 0:
                    iterations[j] = it + 1
                    done = True
                    break
                # c is pinned by the working rows: multipliers 2 res c + A^T mu = 0.
                for i in range(k):
                    w1[i] *= -2.0 * res
                mu = _back_substitute(r, k, w1)
                worst, worst_val = np.int64(-1), -1e-10 * (1.0 + 2.0 * abs(res) * c_inf)
                for kk in range(k):
                    if sides[kk] != 0 and sides[kk] * mu[kk] < worst_val:
                        worst, worst_val = kk, sides[kk] * mu[kk]
                if worst < 0:
                    iterations[j] = it + 1
                    done = True
                    break
                _qr_delete(q, r, k, worst)
                k = _drop_row(A, rows, sides, k, worst, g_up, g_lo, excluded)
                continue
            # Step to the zero of the residual on the face, unless a bound blocks it first.
            f = -res / pc2
            for i in range(n):
                p[i] = pc[i] * f
            thresh = row_scale * abs(res) / math.sqrt(pc2)
            g_block = _ratio_step(G, p, excluded, slack, thresh, Gp, y)
            res = rs[j]
            for i in range(n):
                res += c[i] * y[i]
            if g_block < 0:
                iterations[j] = it + 1
                done = True
                break
            _qr_append(q, r, k, C[orig[g_block]])
            k = _add_row(A, rows, sides, k, orig[g_block], 1 if g_block < nu else -1, C, g_up,
                         g_lo, excluded)
        if not done:
            converged = False
            iterations[j] = max_iter
    return y, rows, sides, k, iterations, solved, start, converged


@njit(cache=True, error_model="numpy")
def _psd_solve(M: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A solution of M x = b for symmetric PSD M with b in range(M), by Cholesky with
    diagonal pivoting (LAPACK ``dpstrf``'s rule: stop when the largest remaining diagonal of
    the Schur complement is <= 1e-13 (1 + max |M|)). Directions beyond the rank get 0: for
    the least-squares objectives of the hierarchy every gradient lies in range(M), so any
    solution is a minimiser."""
    d = M.shape[0]
    S = M.copy()
    piv = np.arange(d)
    m_max = 0.0
    for i in range(d):
        for j in range(d):
            m_max = max(m_max, abs(M[i, j]))
    tol = 1e-13 * (1.0 + m_max)
    rank = 0
    for j in range(d):
        best, best_val = j, S[j, j]
        for i in range(j + 1, d):
            if S[i, i] > best_val:
                best, best_val = i, S[i, i]
        if not best_val > tol:
            break
        if best != j:
            for i in range(d):
                S[i, j], S[i, best] = S[i, best], S[i, j]
            for i in range(d):
                S[j, i], S[best, i] = S[best, i], S[j, i]
            piv[j], piv[best] = piv[best], piv[j]
        ujj = math.sqrt(S[j, j])
        S[j, j] = ujj
        for i in range(j + 1, d):
            S[j, i] /= ujj
        for i in range(j + 1, d):
            for ll in range(i, d):
                S[i, ll] -= S[j, i] * S[j, ll]
                S[ll, i] = S[i, ll]
        rank += 1
    x = np.zeros(d)
    if rank == 0:
        return x
    z = np.empty(rank)
    for i in range(rank):  # U^T z = P b
        s = b[piv[i]]
        for j in range(i):
            s -= S[j, i] * z[j]
        z[i] = s / S[i, i]
    for i in range(rank - 1, -1, -1):  # U y = z
        s = z[i]
        for j in range(i + 1, rank):
            s -= S[i, j] * z[j]
        z[i] = s / S[i, i]
    for i in range(rank):
        x[piv[i]] = z[i]
    return x


@njit(cache=True, error_model="numpy")
def active_set_kernel(
    H: np.ndarray,
    g: np.ndarray,
    C: np.ndarray,
    G: np.ndarray,
    slack: np.ndarray,
    orig: np.ndarray,
    nu: int,
    g_up: np.ndarray,
    g_lo: np.ndarray,
    x0: np.ndarray,
    init_rows: np.ndarray,
    init_sides: np.ndarray,
    max_iter: int,
    row_scale: float,
    mu_scale: float,
    q0: np.ndarray,
    r0: np.ndarray,
):
    """The primal active-set method of :func:`~lexbus.controllers.active_set.solve_active_set`.

    Args: H, g the objective; C the constraint rows; G, slack the one-sided rows and their
    slack h - G x0 (updated in place), orig/nu/g_up/g_lo as in :func:`chain_kernel`; x0 the
    feasible start; init_rows/init_sides an independent initial working set; max_iter,
    row_scale (ratio-test threshold per unit |p|_max) and mu_scale (multiplier tolerance);
    q0 (n x n), r0 (k x k upper): A_W^T = q0 [r0; 0] of the initial working set, or empty
    (0 x 0) arrays to factor it here.

    Returns (x, working rows, sides, count, iterations, converged).
    """
    n = x0.size
    ng = G.shape[0]
    x = x0.copy()
    A, rows, sides, excluded, q, r, k = _initial_working_set(
        C, init_rows, init_sides, g_up, g_lo, ng, q0, r0)
    grad = np.empty(n)
    p = np.zeros(n)
    Gp = np.zeros(ng)
    for it in range(max_iter):
        for i in range(n):
            s = g[i]
            for j in range(n):
                s += H[i, j] * x[j]
            grad[i] = s
        # Minimiser on the face {C_W p = 0}: p = Z (Z^T H Z)^+ (-Z^T grad), Z = Q[:, k:].
        d = n - k
        if d > 0:
            HZ = np.zeros((n, d))
            for i in range(n):
                for ll in range(n):
                    h = H[i, ll]
                    if h != 0.0:
                        for jj in range(d):
                            HZ[i, jj] += h * q[ll, k + jj]
            M = np.zeros((d, d))
            b = np.zeros(d)
            for jj in range(d):
                for i in range(n):
                    b[jj] -= q[i, k + jj] * grad[i]
                for j2 in range(jj, d):
                    s = 0.0
                    for i in range(n):
                        s += q[i, k + jj] * HZ[i, j2]
                    M[jj, j2] = s
                    M[j2, jj] = s
            yz = _psd_solve(M, b)
            for i in range(n):
                s = 0.0
                for jj in range(d):
                    s += q[i, k + jj] * yz[jj]
                p[i] = s
        else:
            for i in range(n):
                p[i] = 0.0
        p_max = 0.0
        x_max = 0.0
        for i in range(n):
            p_max = max(p_max, abs(p[i]))
            x_max = max(x_max, abs(x[i]))
        if p_max <= 1e-12 * (1.0 + x_max):
            if k == 0:
                return x, rows, sides, k, it, True
            # Multipliers from the QR of A^T: grad + A^T mu = 0  ->  R mu = -Q1^T grad.
            w1 = np.empty(k)
            g_max = 0.0
            for i in range(n):
                g_max = max(g_max, abs(grad[i]))
            for jj in range(k):
                s = 0.0
                for i in range(n):
                    s -= q[i, jj] * grad[i]
                w1[jj] = s
            mu = _back_substitute(r, k, w1)
            worst, worst_val = np.int64(-1), -mu_scale * (1.0 + g_max)
            for kk in range(k):
                if sides[kk] != 0 and sides[kk] * mu[kk] < worst_val:
                    worst, worst_val = kk, sides[kk] * mu[kk]
            if worst < 0:
                return x, rows, sides, k, it, True
            _qr_delete(q, r, k, worst)
            k = _drop_row(A, rows, sides, k, worst, g_up, g_lo, excluded)
            continue
        # Ratio test over the rows not in W that p moves towards their bound.
        g_block = _ratio_step(G, p, excluded, slack, row_scale * p_max, Gp, x)
        if g_block >= 0:
            _qr_append(q, r, k, C[orig[g_block]])
            k = _add_row(A, rows, sides, k, orig[g_block], 1 if g_block < nu else -1, C, g_up,
                         g_lo, excluded)
    return x, rows, sides, k, max_iter, False
