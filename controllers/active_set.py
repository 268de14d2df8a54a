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
if the step is zero, drop the bound whose multiplier has the wrong sign, or stop.
"""

from __future__ import annotations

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
    LAPACK routines cost ~5 us.
    """
    n, k = AT.shape
    qr, tau, _, _ = lapack.dgeqrf(AT)
    full = np.zeros((n, n), order="F")
    full[:, :k] = qr
    q, _, _ = lapack.dorgqr(full, tau)
    return q, np.triu(qr[:k, :k])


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
    in_W = np.zeros(m, dtype=bool)
    for i, _ in W:
        in_W[i] = True
    mu_scale = 1e-10
    for it in range(max_iter):
        k = len(W)
        grad = H @ x + g
        if k:
            q, r = _qr_complete(C[[i for i, _ in W]].T)
            Z = q[:, k:]
            if Z.shape[1]:
                p = Z @ _psd_solve(Z.T @ H @ Z, -(Z.T @ grad))
            else:
                p = np.zeros(n)
        else:
            q = r = None
            p = _psd_solve(H, -grad)
        step_scale = 1.0 + np.abs(x).max(initial=0.0)
        if np.abs(p).max(initial=0.0) <= 1e-12 * step_scale:
            if not k:
                return ActiveSetResult(x, W, it, True)
            # Multipliers from the QR of A^T: grad + A^T mu = 0  ->  R mu = -Q1^T grad.
            mu = lapack.dtrtrs(r, -(q[:, :k].T @ grad), lower=0)[0]
            mu_tol = mu_scale * (1.0 + np.abs(grad).max(initial=0.0))
            worst, worst_val = -1, -mu_tol
            for j, (_, side) in enumerate(W):
                if side and side * mu[j] < worst_val:
                    worst, worst_val = j, side * mu[j]
            if worst < 0:
                return ActiveSetResult(x, W, it, True)
            in_W[W[worst][0]] = False
            del W[worst]
            continue
        Cp = C @ p
        thresh = 1e-14 * (1.0 + np.abs(Cp).max(initial=0.0))
        free = ~in_W
        up = free & (Cp > thresh) & fin_u
        lo = free & (Cp < -thresh) & fin_l
        alpha, block, block_side = 1.0, -1, 0
        if up.any():
            idx = np.flatnonzero(up)
            a = np.maximum((upper[idx] - Cx[idx]) / Cp[idx], 0.0)
            j = int(np.argmin(a))
            if a[j] < alpha:
                alpha, block, block_side = float(a[j]), int(idx[j]), 1
        if lo.any():
            idx = np.flatnonzero(lo)
            a = np.maximum((lower[idx] - Cx[idx]) / Cp[idx], 0.0)
            j = int(np.argmin(a))
            if a[j] < alpha:
                alpha, block, block_side = float(a[j]), int(idx[j]), -1
        x = x + alpha * p
        Cx = C @ x
        if block >= 0:
            W.append((block, block_side))
            in_W[block] = True
    return ActiveSetResult(x, W, max_iter, False)
