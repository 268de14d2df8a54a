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
to :class:`lexbus.controllers.lexqp.LexQP` as ``backend="proxsuite"``.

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

Implementation: the iterations of :func:`solve_active_set` and :func:`solve_rank_one_chain`
run compiled (:mod:`lexbus.controllers.active_set_kernels`, numba), with the factorisation of the
working rows updated per change (a Householder reflection per added row, Givens rotations per
removed one); the functions here prepare the working set and the one-sided rows and check
the input (their cost: docs/performance.md, "Solvers"). :func:`solve_rank_one` stays in
NumPy (LAPACK per step): it is the reference the tests compare the chain with.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import lapack

from lexbus.controllers.active_set_kernels import active_set_kernel, chain_kernel


@dataclass
class ActiveSetResult:
    """Solution x, final working set (row, side), iterations and whether KKT was reached."""

    x: np.ndarray
    working_set: list[tuple[int, int]]
    iterations: int
    converged: bool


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


#: From this many initial working-set candidates on, :func:`solve_active_set` selects and
#: factors them with one pivoted LAPACK QR instead of a rank test plus one Householder update
#: per row in the kernel (the QR is the cheaper of the two for many rows): a slack level
#: starts with every slack row pinned.
_LAPACK_FACTOR_ROWS = 16
_NO_FACTORS = np.zeros((0, 0))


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
    m = C.shape[0]
    # Initial working set: equalities, then hinted rows active at x0, independent of the others.
    candidates = _start_candidates(lower, upper, working_set, tol, C @ x)
    W, q0, r0 = _memo(cache, ("initial", tuple(candidates)),
                      lambda: _initial_rows(C, candidates))
    # One-sided form of the finite bounds for the ratio test: G x <= h (see
    # solve_rank_one_chain); slack = h - G x is updated with every step.
    G, slack, orig, nu, where_g = _one_sided(C, lower, upper, cache)
    slack -= G @ x
    orig_a, g_up, g_lo = _one_sided_index(m, orig, where_g, nu, cache)
    row_scale = _row_scale(C, cache)
    x, rows, sides, k, iterations, converged = active_set_kernel(
        np.ascontiguousarray(H, dtype=float), np.asarray(g, dtype=float),
        np.ascontiguousarray(C, dtype=float), G, slack, orig_a, nu, g_up, g_lo, x,
        np.array([i for i, _ in W], dtype=np.int64), np.array([s for _, s in W], dtype=np.int64),
        int(max_iter), row_scale, 1e-10, q0, r0,
    )
    return ActiveSetResult(x, _working_rows(rows, sides, k), int(iterations), bool(converged))


def _start_candidates(lower: np.ndarray, upper: np.ndarray,
                      working_set: list[tuple[int, int]] | None, tol: float,
                      at: np.ndarray | None = None) -> list[tuple[int, int]]:
    """The initial working set's candidates (index, side): the equalities (side 0), then the
    hinted rows of ``working_set`` that are active at the start, C x = ``at`` (None: y = 0).

    A hinted bound counts as active only when the start is at it up to round-off, 1e-3 ``tol``
    times the row's bound scale (at x0: 1 + its finite |upper| + |lower|; at y = 0: 1 + the
    hinted |bound|): a looser test would hold rows at their current value instead of at their
    bound, and LexQP's bands are of the order of 1e-9, far above round-off.
    """
    candidates: list[tuple[int, int]] = [(int(i), 0) for i in np.flatnonzero(lower == upper)]
    if not working_set:
        return candidates
    m = lower.size
    seen = {i for i, _ in candidates}
    lo_l, up_l = lower.tolist(), upper.tolist()
    if at is not None:
        at_l = at.tolist()
        fin_u, fin_l = np.isfinite(upper), np.isfinite(lower)
        act_tol = (1e-3 * tol * (1.0 + np.abs(np.where(fin_u, upper, 0.0))
                                 + np.abs(np.where(fin_l, lower, 0.0)))).tolist()
    for i, side in working_set:
        if side and i < m and i not in seen:
            bound = up_l[i] if side > 0 else lo_l[i]
            if (abs(at_l[i] - bound) <= act_tol[i] if at is not None
                    else abs(bound) <= 1e-3 * tol * (1.0 + abs(bound))):
                candidates.append((i, side))
                seen.add(i)
    return candidates


def _initial_rows(
    C: np.ndarray, candidates: list[tuple[int, int]]
) -> tuple[list[tuple[int, int]], np.ndarray, np.ndarray]:
    """:func:`solve_active_set`'s initial working set from its candidates: a maximal
    independent subset and, from ``_LAPACK_FACTOR_ROWS`` candidates on, its factors (full Q
    and R of one pivoted LAPACK QR; else empty: the kernel factors the rows itself)."""
    if len(candidates) >= _LAPACK_FACTOR_ROWS:
        W, q0, r0 = _factor_independent(C, candidates, full=True)
        if q0 is None or r0 is None:
            return W, _NO_FACTORS, _NO_FACTORS
        return W, q0, r0
    return _independent_rows(C, candidates), _NO_FACTORS, _NO_FACTORS


def _memo(cache: dict | None, key: tuple, compute: Callable[[], Any]) -> Any:
    """``compute()``, memoised in the caller's ``cache`` (for one C) under ``key``.

    For the initial working sets: consecutive solves warm-started with the previous working
    set present the same candidates most of the time, and the selection (and factors) depend
    on C and the candidates only, so a lookup replaces a pivoted QR of ~60 rows.
    """
    if cache is None:
        return compute()
    memo = cache.setdefault("memo", {})
    hit = memo.get(key)
    if hit is None:
        if len(memo) >= 512:
            memo.clear()
        hit = memo[key] = compute()
    return hit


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
    C: np.ndarray, candidates: list[tuple[int, int]], full: bool = False
) -> tuple[list[tuple[int, int]], np.ndarray | None, np.ndarray | None]:
    """A maximal independent subset of the candidate rows, in the order of its factors.

    One QR with column pivoting (``dgeqp3``) of the candidates' transpose: its first ``rank``
    pivots are independent rows, and Q1 of their factorisation follows from the same
    reflectors (``dorgqr``); R is the leading ``rank x rank`` block. ``full``: the whole
    orthogonal Q (n x n, C order, as the compiled kernels take it) instead of Q1.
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
    if full:
        n = qr.shape[0]
        padded = np.zeros((n, n), order="F")
        padded[:, :rank] = qr[:, :rank]
        q, _, _ = lapack.dorgqr(padded, tau[:rank])
        return W, np.ascontiguousarray(q), np.ascontiguousarray(qr[:rank, :rank])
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
    candidates = _start_candidates(lower, upper, working_set, tol)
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
    candidates = _start_candidates(lower, upper, working_set, tol)
    W = _memo(cache, ("chain", tuple(candidates)),
              lambda: _factor_independent(C, candidates)[0])
    G, slack, orig, nu, where_g = _one_sided(C, lower, upper, cache)
    orig_a, g_up, g_lo = _one_sided_index(m, orig, where_g, nu, cache)
    row_scale = _row_scale(C, cache)
    y, rows, sides, k, iterations, solved, start, converged = chain_kernel(
        np.ascontiguousarray(cs, dtype=float), np.asarray(rs, dtype=float),
        np.ascontiguousarray(C, dtype=float), G, slack, orig_a, nu, g_up, g_lo,
        np.asarray(free, dtype=np.bool_), np.asarray(pins, dtype=np.bool_),
        np.array([i for i, _ in W], dtype=np.int64), np.array([s for _, s in W], dtype=np.int64),
        float(skip_tol), int(max_iter), row_scale,
    )
    return ChainResult(y, _working_rows(rows, sides, k), iterations.tolist(), solved.tolist(),
                       start, bool(converged))


def _row_scale(C: np.ndarray, cache: dict | None) -> float:
    """1e-12 |C|_max n: the ratio test's round-off threshold per unit step (cached per C)."""
    entry = None if cache is None else cache.get("row_scale")
    if entry is not None and entry[0] is C:
        return entry[1]
    scale = 1e-12 * float(np.abs(C).max(initial=0.0)) * C.shape[1]
    if cache is not None:
        cache["row_scale"] = (C, scale)
    return scale


def _working_rows(rows: np.ndarray, sides: np.ndarray, k: int) -> list[tuple[int, int]]:
    """A kernel's working set as (constraint row, side) pairs (task rows, < 0, left out)."""
    return [(i, side) for i, side in zip(rows[:k].tolist(), sides[:k].tolist(), strict=True)
            if i >= 0]


def _one_sided_index(
    m: int, orig: list[int], where: dict[int, list[int]], nu: int, cache: dict | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``orig`` as an array and, per row of C, its upper-bound and lower-bound row of G
    (-1 if that bound is infinite): the index form of :func:`_one_sided`'s ``where`` that
    :func:`lexbus.controllers.active_set_kernels.chain_kernel` takes (cached with it)."""
    key = ("index", id(where))
    entry = None if cache is None else cache.get(key)
    if entry is None or entry[0] is not where:
        g_up = np.full(m, -1, dtype=np.int64)
        g_lo = np.full(m, -1, dtype=np.int64)
        for i, gs in where.items():
            for g in gs:
                if g < nu:
                    g_up[i] = g
                else:
                    g_lo[i] = g
        entry = (where, np.array(orig, dtype=np.int64), g_up, g_lo)
        if cache is not None:
            cache[key] = entry
    return entry[1], entry[2], entry[3]
