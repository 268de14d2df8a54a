"""An exact primal active-set solver for the small dense QPs of a lexicographic hierarchy.

    minimise  1/2 x^T H x + g^T x   subject to  l <= C x <= u      (H positive semi-definite)

Why not only proxsuite: the levels of the paper's hierarchies are degenerate by nature: a slack
level has no curvature in the motion variables (an LP in disguise), a speed level has rank-one
curvature, and their optima are faces, not points. Measured here on the paper's Figs. 2-5,
proxsuite 0.8 (eps_abs 1e-6..1e-10, with or without Tikhonov regularisation, with finite or
infinite bounds) needed 10^4-10^5 iterations on such levels (0.2-10 s per plan), flagged
feasible levels as primal infeasible, and stopped 1e-7-4e-2 m/s^2 away from the optimum. The
hierarchy's QPs are tiny (n <= ~25, m <= ~80), and each starts from a known feasible point (the
previous level's solution, with the slacks at the current violation), which is exactly what a
primal active-set method needs. It terminates at an exact vertex/face of the active set (round-off
only), and warm-started with the previous solve's working set it typically needs 0-2 iterations
in closed loop. proxsuite remains the solver of the single, well-posed QP (11) and is available
to :class:`controllers.lexqp.LexQP` as ``backend="proxsuite"``.

Method (Nocedal & Wright, *Numerical Optimization*, Alg. 16.3, null-space variant): keep a
working set W of active bounds with linearly independent rows; step to the minimiser of the
objective on {C_W p = 0} (a least-squares solve in the null space, well defined for singular H
because every gradient here lies in range(H)); if the step is blocked, add the blocking bound;
if the step is zero, drop the bound whose multiplier has the wrong sign, or stop. The ratio test
runs on the finite bounds as one-sided rows G x <= h with their slack h - G x updated by each
step (``_one_sided``, its structure cached per pattern of finite bounds), and it ignores rows
whose |C_i p| is within round-off of a row in the span of W (1e-12 |C|_max n |p|): such a row
blocking at a zero step would enter W dependent on it and make the method cycle.

Two specialisations for one-row equality tasks (rank-one Hessian 2 c c^T, the speed levels of
the paper's LexPs), where each step has a closed form: :func:`solve_rank_one` (one task) and
:func:`solve_rank_one_chain` (a lexicographic run of them as one active set, its working set
and factorisation carried from task to task).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack


@dataclass
class ActiveSetResult:
    """Solution x, final working set (row, side), iterations and whether KKT was reached."""

    x: np.ndarray
    working_set: list[tuple[int, int]]
    iterations: int
    converged: bool


def _qr_complete(AT: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Full Q (n x n) and the k x k triangle R of A^T = Q [R; 0], by LAPACK directly.

    numpy.linalg costs ~35 us per call on such tiny matrices (wrapper overhead); the raw
    LAPACK routines cost ~5 us. R is returned with the strict lower triangle left as LAPACK's
    reflector data: only ``dtrtrs`` (which reads the upper triangle alone) uses it.
    """
    n, k = AT.shape
    qr, tau, _, _ = lapack.dgeqrf(AT)
    full = np.zeros((n, n), order="F")
    full[:, :k] = qr
    q, _, _ = lapack.dorgqr(full, tau)
    return q, qr[:k, :k]


def _qr_append(Q: np.ndarray, R: np.ndarray, k: int, a: np.ndarray) -> None:
    """Update A^T = Q [R; 0] (Q n x n, R[:k, :k]) in place for a new last row a of A.

    One Householder reflection H of the trailing part t = (Q^T a)[k:] onto alpha e_1
    (alpha = -sign(t_0) |t|, no cancellation): Q[:, k:] <- Q[:, k:] H, and R gains the column
    ((Q^T a)[:k], alpha). The row must be independent of the others (|t| > 0), as every row a
    blocking step adds is (it has a nonzero component along the step, which lies in the null
    space of the others).
    """
    w = Q.T @ a
    t = w[k:]
    sigma = math.sqrt(float(t @ t))
    alpha = -sigma if t[0] >= 0.0 else sigma
    v = t.copy()
    v[0] -= alpha
    vv = float(v @ v)
    if vv > 0.0:
        Q2 = Q[:, k:]
        Q2 -= np.outer(Q2 @ v, v * (2.0 / vv))
    R[:k, k] = w[:k]
    R[k, k] = alpha


def _psd_solve(M: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A solution of M x = b for symmetric PSD M with b in range(M) (pivoted Cholesky).

    Directions in the null space of M get 0: for the least-squares objectives of the
    hierarchy every gradient lies in range(M), so any solution is a minimiser.
    """
    tol = 1e-13 * (1.0 + abs(M).max())
    c, piv, rank, _ = lapack.dpstrf(M, tol=tol, lower=0)
    if rank == 0 or c[0, 0] ** 2 <= tol:  # dpstrf never tests the first pivot against tol
        return np.zeros_like(b)
    perm = piv[:rank] - 1
    U = c[:rank, :rank]
    y = lapack.dtrtrs(U, b[perm], lower=0, trans=1)[0]
    y = lapack.dtrtrs(U, y, lower=0, trans=0)[0]
    x = np.zeros_like(b)
    x[perm] = y
    return x


def _independent_rows(C: np.ndarray, candidates: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """A maximal linearly independent subset of the candidate rows.

    One LAPACK QR with column pivoting (dgeqp3) of the candidates' transpose: the first
    ``rank`` pivots index independent rows.
    """
    if not candidates:
        return []
    rows = C[[i for i, _ in candidates]]
    qr, jpvt, _, _, _ = lapack.dgeqp3(np.asfortranarray(rows.T))
    k = min(qr.shape)
    diag = np.abs(np.diag(qr[:k, :k]))
    if diag.size == 0 or diag[0] == 0.0:
        return []
    rank = int(np.sum(diag > 1e-9 * diag[0]))
    return [candidates[j - 1] for j in sorted(jpvt[:rank])]


def _one_sided(
    C: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    cache: dict | None = None,
) -> tuple[np.ndarray, np.ndarray, list[int], int, dict[int, list[int]]]:
    """The finite bounds of lower <= C x <= upper as one-sided rows G x <= h.

    Returns (G, h, orig, nu, where): G stacks C's rows with a finite upper bound (the first
    ``nu``) and the negated rows with a finite lower bound; ``orig[g]`` is the row of C behind
    row g of G and ``where[i]`` the rows of G that come from row i of C. Everything but h
    depends on C and on which bounds are finite only: with a ``cache`` (a dict owned by the
    caller, for one C) it is built once per pattern of finite bounds.
    """
    fin_u = np.isfinite(upper)
    fin_l = np.isfinite(lower)
    key = (fin_u.tobytes(), fin_l.tobytes())
    entry = None if cache is None else cache.get(key)
    if entry is None:
        up_rows = np.flatnonzero(fin_u)
        lo_rows = np.flatnonzero(fin_l)
        G = np.vstack([C[up_rows], -C[lo_rows]])
        orig = np.concatenate([up_rows, lo_rows]).tolist()
        where: dict[int, list[int]] = {}
        for gi, i in enumerate(orig):
            where.setdefault(i, []).append(gi)
        entry = (G, up_rows, lo_rows, orig, up_rows.size, where)
        if cache is not None:
            if len(cache) >= 16:
                cache.clear()
            cache[key] = entry
    G, up_rows, lo_rows, orig, nu, where = entry
    h = np.concatenate([upper[up_rows], -lower[lo_rows]])
    return G, h, orig, nu, where


def solve_active_set(
    H: np.ndarray,
    g: np.ndarray,
    C: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    x0: np.ndarray,
    working_set: list[tuple[int, int]] | None = None,
    max_iter: int = 100,
    tol: float = 1e-10,
    cache: dict | None = None,
) -> ActiveSetResult:
    """Solve the QP from the feasible point ``x0``.

    Args:
        H, g: objective (H symmetric PSD, with g in range(H) or H positive definite).
        C, lower, upper: constraint rows and bounds (+-inf allowed; lower == upper for equalities).
        x0: a feasible starting point (feasibility within ``tol`` is assumed, not checked).
        working_set: rows (index, side) to try first (side +1 upper, -1 lower, 0 equality),
            typically the previous solve's final working set.
        max_iter: bound on active-set changes.
        tol: feasibility/step tolerance (relative to the scale of the bounds).
        cache: a dict the caller keeps for repeated solves with the same C (structures
            that depend on C and on which bounds are finite only; see ``_one_sided``).
    """
    x = np.array(x0, dtype=float)
    n = x.size
    m = C.shape[0]
    Cx = C @ x
    is_eq = lower == upper
    fin_u = np.isfinite(upper)
    fin_l = np.isfinite(lower)
    # A hinted bound counts as active only when x0 is at it up to round-off: a looser test
    # would hold rows at their current value instead of at their bound, and LexQP's bands are
    # of the order of 1e-9, far above round-off.
    bound_scale = 1.0 + np.abs(np.where(fin_u, upper, 0.0)) + np.abs(np.where(fin_l, lower, 0.0))
    act_tol = 1e-3 * tol * bound_scale
    # Initial working set: equalities, then hinted rows active at x0, independent of the others.
    candidates: list[tuple[int, int]] = [(int(i), 0) for i in np.flatnonzero(is_eq)]
    if working_set:
        seen = {i for i, _ in candidates}
        for i, side in working_set:
            if i < m and side != 0 and i not in seen:
                bound = upper[i] if side > 0 else lower[i]
                if abs(Cx[i] - bound) <= act_tol[i]:
                    candidates.append((i, side))
                    seen.add(i)
    W = _independent_rows(C, candidates)
    # One-sided form of the finite bounds for the ratio test: G x <= h (see
    # solve_rank_one_chain); slack = h - G x is updated with every step.
    G, slack, orig, nu, where_g = _one_sided(C, lower, upper, cache)
    slack -= G @ x
    excluded = [g for i, _ in W for g in where_g.get(i, ())]
    ratio = np.empty(len(orig))
    row_scale = 1e-12 * float(np.abs(C).max(initial=0.0)) * n
    mu_scale = 1e-10
    q = None
    R = np.zeros((n, n))  # R[:k, :k] of C_W^T = Q [R; 0] (upper triangle; below it: unused)
    factored = False
    for it in range(max_iter):
        k = len(W)
        grad = H @ x + g
        if k:
            if not factored:
                q, r0 = _qr_complete(C[[i for i, _ in W]].T)
                R[:k, :k] = r0
                factored = True
            r = R[:k, :k]
            Z = q[:, k:]
            if Z.shape[1]:
                p = Z @ _psd_solve(Z.T @ H @ Z, -(Z.T @ grad))
            else:
                p = np.zeros(n)
        else:
            p = _psd_solve(H, -grad)
        p_max = float(np.abs(p).max(initial=0.0))
        if p_max <= 1e-12 * (1.0 + float(np.abs(x).max(initial=0.0))):
            if not k:
                return ActiveSetResult(x, W, it, True)
            # Multipliers from the QR of A^T: grad + A^T mu = 0  ->  R mu = -Q1^T grad.
            mu = lapack.dtrtrs(r, -(q[:, :k].T @ grad), lower=0)[0].tolist()
            worst, worst_val = -1, -mu_scale * (1.0 + float(np.abs(grad).max(initial=0.0)))
            for j, (_, side) in enumerate(W):
                if side and side * mu[j] < worst_val:
                    worst, worst_val = j, side * mu[j]
            if worst < 0:
                return ActiveSetResult(x, W, it, True)
            for gi in where_g.get(W[worst][0], ()):
                excluded.remove(gi)
            del W[worst]
            factored = False
            continue
        # Ratio test: rows not in W that p moves towards their bound, by more than the
        # round-off of a row in the span of W (~1e-16 |C_i| |p|; such a row must never block).
        Gp = G @ p
        if excluded:
            Gp[excluded] = 0.0
        ratio.fill(np.inf)
        np.divide(slack, Gp, out=ratio, where=Gp > row_scale * p_max)
        g_block = int(ratio.argmin()) if ratio.size else -1
        alpha = 1.0
        if g_block >= 0 and ratio[g_block] < 1.0:
            alpha = max(float(ratio[g_block]), 0.0)
        else:
            g_block = -1
        x += alpha * p
        slack -= alpha * Gp
        if g_block >= 0:
            i_in = orig[g_block]
            W.append((i_in, 1 if g_block < nu else -1))
            excluded.extend(where_g[i_in])
            if factored and k < n:
                _qr_append(q, R, k, C[i_in])  # Householder update instead of a new QR
            else:
                factored = False
    return ActiveSetResult(x, W, max_iter, False)


def _factor(C: np.ndarray, W: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
    """Q1 (n x k, orthonormal columns) and R (k x k, upper part) of C_W^T = Q1 R, unpivoted.

    The rows of ``W`` must be linearly independent (they are: a row enters the working set
    only when the current step has a nonzero component along it, i.e. outside the span of
    the others, and dropping a row keeps the rest independent).
    """
    qr, tau, _, _ = lapack.dgeqrf(C[[i for i, _ in W]].T)
    q, _, _ = lapack.dorgqr(qr, tau)
    return q, qr


def _factor_independent(
    C: np.ndarray, candidates: list[tuple[int, int]]
) -> tuple[list[tuple[int, int]], np.ndarray | None, np.ndarray | None]:
    """A maximal independent subset of the candidate rows, in the order of its factors.

    One QR with column pivoting (``dgeqp3``) of the candidates' transpose: its first ``rank``
    pivots are independent rows, and Q1 of their factorisation follows from the same
    reflectors (``dorgqr``); R is the leading ``rank x rank`` block.
    """
    if not candidates:
        return [], None, None
    qr, jpvt, tau, _, _ = lapack.dgeqp3(C[[i for i, _ in candidates]].T)
    k = min(qr.shape)
    diag = np.abs(np.diag(qr[:k, :k]))
    if diag.size == 0 or diag[0] == 0.0:
        return [], None, None
    rank = int(np.sum(diag > 1e-9 * diag[0]))
    W = [candidates[j - 1] for j in jpvt[:rank]]
    q, _, _ = lapack.dorgqr(qr[:, :rank], tau[:rank])
    return W, q, qr[:rank, :rank]


def solve_rank_one(
    c: np.ndarray,
    r0: float,
    C: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    working_set: list[tuple[int, int]] | None = None,
    max_iter: int = 100,
    tol: float = 1e-10,
) -> ActiveSetResult:
    """Minimise (c^T y + r0)^2 subject to lower <= C y <= upper, from the feasible y = 0.

    The QP of a one-row equality task of a lexicographic hierarchy (a speed level v_k = v_des
    of the paper's (3), in the null space of the levels above): its Hessian 2 c c^T has rank
    one, so it is an LP in disguise -- move c^T y towards -r0 as far as the constraints allow
    -- and every step has a closed form. With the working set W and C_W^T = Q1 R:

    * the step on the face {C_W p = 0} is the projected gradient direction
      p = -(r / |P c|^2) P c with P c = c - Q1 (Q1^T c) and r = c^T y + r0 the residual: it
      zeroes the residual (then y is optimal: the objective is 0) unless a bound blocks it
      first (the ratio test), in which case the blocking row joins W;
    * when P c vanishes (|P c| <= 1e-9 |c|), W pins c^T y; the multipliers solve
      R mu = -2 r Q1^T c (stationarity 2 r c + C_W^T mu = 0) and the row with the most
      wrongly signed one leaves W, or, if none, y is optimal (KKT).

    This is the primal active-set method of :func:`solve_active_set` (same working-set rules,
    tolerances and result) without its general null-space Cholesky: per iteration one QR of
    C_W^T (LAPACK ``dgeqrf`` + ``dorgqr``), two matrix-vector products and the ratio test.

    Args:
        c, r0: the objective's row and constant (the residual at y = 0).
        C, lower, upper: constraint rows and bounds (+-inf allowed; lower == upper for
            equalities, never dropped); y = 0 must satisfy them (within ``tol``).
        working_set: rows (index, side) to try first, as in :func:`solve_active_set`; kept
            only when active at y = 0 and independent of the rows before them.
        max_iter: bound on active-set changes.
        tol: feasibility tolerance, as in :func:`solve_active_set`.
    """
    n = c.size
    m = C.shape[0]
    y = np.zeros(n)
    res = float(r0)
    cnorm2 = float(c @ c)
    if res == 0.0 or cnorm2 == 0.0:
        return ActiveSetResult(y, [], 0, True)
    is_eq = lower == upper
    candidates: list[tuple[int, int]] = [(int(i), 0) for i in np.flatnonzero(is_eq)]
    if working_set:
        # A hinted bound counts as active only when y = 0 is at it up to round-off (see
        # solve_active_set for why the test is this strict).
        seen = {i for i, _ in candidates}
        for i, side in working_set:
            if side and i < m and i not in seen:
                bound = upper[i] if side > 0 else lower[i]
                if abs(bound) <= 1e-3 * tol * (1.0 + abs(bound)):
                    candidates.append((i, side))
                    seen.add(i)
    W, q, r = _factor_independent(C, candidates)
    in_W = np.zeros(m, dtype=bool)
    if W:
        in_W[[i for i, _ in W]] = True
    Cy = np.zeros(m)
    zero_tol = 1e-18 * cnorm2  # |P c| <= 1e-9 |c|
    # A row counts in the ratio test only if |C_i p| exceeds the round-off of a row in the
    # span of W (~1e-16 |C_i| |p|) by far: a row parallel to working rows must never block.
    row_scale = 1e-12 * float(np.abs(C).max(initial=0.0)) * n
    for it in range(max_iter):
        if W:
            w1 = q.T @ c
            pc = c - q @ w1
        else:
            w1 = None
            pc = c
        pc2 = float(pc @ pc)
        if pc2 <= zero_tol:
            if not W:
                return ActiveSetResult(y, W, it, True)
            mu = lapack.dtrtrs(r, (-2.0 * res) * w1, lower=0)[0]
            mu_tol = 1e-10 * (1.0 + 2.0 * abs(res) * float(np.abs(c).max()))
            worst, worst_val = -1, -mu_tol
            for j, (_, side) in enumerate(W):
                if side and side * mu[j] < worst_val:
                    worst, worst_val = j, side * mu[j]
            if worst < 0:
                return ActiveSetResult(y, W, it, True)
            in_W[W[worst][0]] = False
            del W[worst]
            if W:
                q, r = _factor(C, W)
            continue
        p = pc * (-res / pc2)
        Cp = C @ p
        thresh = row_scale * float(np.abs(p).max())
        gap = np.where(Cp > 0.0, upper - Cy, lower - Cy)
        ratio = np.full(m, np.inf)
        np.divide(gap, Cp, out=ratio, where=(np.abs(Cp) > thresh) & ~in_W)
        block = int(np.argmin(ratio)) if m else -1
        alpha = 1.0
        if block >= 0 and ratio[block] < 1.0:
            alpha = max(float(ratio[block]), 0.0)
        else:
            block = -1
        y += alpha * p
        Cy = C @ y
        res = float(c @ y) + r0
        if block < 0:
            return ActiveSetResult(y, W, it + 1, True)
        W.append((block, 1 if Cp[block] > 0.0 else -1))
        in_W[block] = True
        q, r = _factor(C, W)
    return ActiveSetResult(y, W, max_iter, False)


@dataclass
class ChainResult:
    """Result of :func:`solve_rank_one_chain`.

    Attributes:
        y: the point after the last task.
        working_set: final working set of constraint rows (index, side), for a warm start.
        iterations: active-set iterations per task (0 for a skipped one).
        solved: per task, whether it needed a step (False: skipped, residual already below
            the skip tolerance or no freedom left).
        start_residuals: per task, its residual when it started (after the tasks above).
        converged: whether every task reached its KKT point within ``max_iter``.
    """

    y: np.ndarray
    working_set: list[tuple[int, int]]
    iterations: list[int]
    solved: list[bool]
    start_residuals: np.ndarray
    converged: bool


def solve_rank_one_chain(
    cs: np.ndarray,
    rs: np.ndarray,
    C: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    free: Sequence[bool],
    pins: Sequence[bool],
    working_set: list[tuple[int, int]] | None = None,
    skip_tol: float = 1e-12,
    max_iter: int = 100,
    tol: float = 1e-10,
    cache: dict | None = None,
) -> ChainResult:
    """Lexicographically minimise (c_1^T y + r_1)^2, then (c_2^T y + r_2)^2, ... from y = 0.

    A run of one-row equality tasks of a hierarchy (the N speed levels of the paper's LexPs)
    over the same constraints lower <= C y <= upper, which y = 0 satisfies. Task j is
    :func:`solve_rank_one` restricted to {c_i^T y fixed, i < j} (its optimum is unique in
    c_j^T y, and fixing it exactly is what keeps it undegraded). Instead of one QP per task,
    in the null space of the tasks above, the whole run is one active-set method whose
    working set and factorisation carry over from task to task:

    * the rows c_i of solved tasks stay in the working set for good (never dropped);
    * moving to task j + 1 adds c_j. If c_j is already in the span of the working set (the
      constraints that stopped task j pin c_j^T y, the usual case), a constraint row with a
      nonzero coefficient in c_j's expansion is swapped out for it: the span, the point and
      the null space do not change, only which rows own it;
    * within a task the closed-form rank-one step, ratio test and multiplier test of
      :func:`solve_rank_one` apply (multipliers of task rows are not sign-constrained).

    Args:
        cs: (t, n) task rows; rs: (t,) their residuals at y = 0.
        C, lower, upper: constraint rows and bounds (+-inf allowed, lower == upper for
            equalities).
        free: per task, whether it has freedom left after the tasks above (the caller knows
            this from the tasks' null spaces); a task without is skipped, and so is a task
            whose residual is at most ``skip_tol`` when it starts.
        pins: per task, whether its row is independent of the rows of the tasks above (it
            then removes one dimension for the tasks below).
        working_set: constraint rows to try first at y = 0 (kept only if active there).
        max_iter: bound on active-set changes per task.
        tol: feasibility tolerance, as in :func:`solve_active_set`.
        cache: as in :func:`solve_active_set`.
    """
    t, n = cs.shape
    m = C.shape[0]
    y = np.zeros(n)
    candidates: list[tuple[int, int]] = [(int(i), 0) for i in np.flatnonzero(lower == upper)]
    if working_set:
        seen = {i for i, _ in candidates}
        lo_l, up_l = lower.tolist(), upper.tolist()
        for i, side in working_set:
            if side and i < m and i not in seen:
                bound = up_l[i] if side > 0 else lo_l[i]
                if abs(bound) <= 1e-3 * tol * (1.0 + abs(bound)):
                    candidates.append((i, side))
                    seen.add(i)
    W, _, _ = _factor_independent(C, candidates)
    # The working rows, in the order of the factorisation A[:k]^T = Q1 R: constraint rows
    # (index, side) and the rows of solved tasks (-1 - task, 0), never dropped.
    rows: list[tuple[int, int]] = list(W)
    A = np.empty((n, n))
    if rows:
        A[: len(rows)] = C[[i for i, _ in rows]]
        q, r = _qr_of(A, len(rows))
    else:
        q = r = np.zeros((n, 0))
    # One-sided form of the finite bounds for the ratio test: G y <= h, row g of G is
    # sign_g * C[orig_g].
    G, slack, orig, nu, where_g = _one_sided(C, lower, upper, cache)
    excluded: list[int] = [g for i, _ in rows for g in where_g.get(i, ())]
    ratio = np.empty(len(orig))
    iterations = [0] * t
    solved = [False] * t
    start = np.zeros(t)
    converged = True
    row_scale = 1e-12 * float(np.abs(C).max(initial=0.0)) * n
    c_norm2 = np.einsum("ij,ij->i", cs, cs).tolist()
    c_inf = np.abs(cs).max(axis=1, initial=0.0).tolist()
    rs_l = np.asarray(rs, dtype=float).tolist()
    for j in range(t):
        k = len(rows)
        # ---- the previous task's row joins the working set for good
        if j and pins[j - 1]:
            c_prev = cs[j - 1]
            if k == n:
                w1 = q.T @ c_prev
                dependent = True
            elif k:
                w1 = q.T @ c_prev
                pc = c_prev - q @ w1
                dependent = float(pc @ pc) <= 1e-18 * c_norm2[j - 1]
            else:
                dependent = False
            if dependent:
                # Swap out the constraint row with the largest coefficient in c_prev's
                # expansion: the span (hence point and null space) stays the same.
                coef = lapack.dtrtrs(r, w1, lower=0)[0].tolist()
                best, best_val = -1, 0.0
                for kk, (_, side) in enumerate(rows):
                    if side and abs(coef[kk]) > best_val:
                        best, best_val = kk, abs(coef[kk])
                if best >= 0 and best_val > 1e-9 * max(map(abs, coef)):
                    i_out = rows.pop(best)[0]
                    for g in where_g.get(i_out, ()):
                        excluded.remove(g)
                    A[best : k - 1] = A[best + 1 : k]
                    k -= 1
                    dependent = False
            if not dependent:
                A[k] = c_prev
                rows.append((-1 - (j - 1), 0))
                k += 1
                q, r = _qr_of(A, k)
        c = cs[j]
        r_j = rs_l[j]
        res = float(c @ y) + r_j
        start[j] = res
        if not free[j] or abs(res) <= skip_tol or c_norm2[j] == 0.0:
            continue
        solved[j] = True
        zero_tol = 1e-18 * c_norm2[j]
        for it in range(max_iter):
            if k:
                w1 = q.T @ c
                pc = c - q @ w1
            else:
                pc = c
            pc2 = float(pc @ pc)
            if pc2 <= zero_tol:
                if not k:
                    break
                # c is pinned by the working rows: multipliers 2 res c + A^T mu = 0.
                mu = lapack.dtrtrs(r, (-2.0 * res) * w1, lower=0)[0].tolist()
                worst, worst_val = -1, -1e-10 * (1.0 + 2.0 * abs(res) * c_inf[j])
                for kk, (_, side) in enumerate(rows):
                    if side and side * mu[kk] < worst_val:
                        worst, worst_val = kk, side * mu[kk]
                if worst < 0:
                    break
                i_out = rows.pop(worst)[0]
                for g in where_g.get(i_out, ()):
                    excluded.remove(g)
                A[worst : k - 1] = A[worst + 1 : k]
                k -= 1
                if k:
                    q, r = _qr_of(A, k)
                continue
            # Step to the zero of the residual on the face, unless a bound blocks it first.
            p = pc * (-res / pc2)
            Gp = G @ p
            if excluded:
                Gp[excluded] = 0.0
            ratio.fill(np.inf)
            np.divide(slack, Gp, out=ratio, where=Gp > row_scale * abs(res) / math.sqrt(pc2))
            g_block = int(ratio.argmin()) if ratio.size else -1
            alpha = 1.0
            if g_block >= 0 and ratio[g_block] < 1.0:
                alpha = max(float(ratio[g_block]), 0.0)
            else:
                g_block = -1
            y += alpha * p
            slack -= alpha * Gp
            res = float(c @ y) + r_j
            if g_block < 0:
                iterations[j] = it + 1
                break
            i_in = orig[g_block]
            A[k] = C[i_in]
            rows.append((i_in, 1 if g_block < nu else -1))
            excluded.extend(where_g[i_in])
            k += 1
            q, r = _qr_of(A, k)
        else:
            converged = False
            iterations[j] = max_iter
            continue
        if not iterations[j]:
            iterations[j] = it + 1
    W_final = [(i, side) for i, side in rows if i >= 0]
    return ChainResult(y, W_final, iterations, solved, start, converged)


def _qr_of(A: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Q1 (n x k) and R (upper part of the k x k block) of A[:k]^T = Q1 R."""
    qr, tau, _, _ = lapack.dgeqrf(A[:k].T)
    q, _, _ = lapack.dorgqr(qr, tau)
    return q, qr

