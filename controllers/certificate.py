"""Polish and certify a lexicographic solution level by level (exact, cheap checks).

The problem (:mod:`lexbus.controllers.lexqp`, the paper's LexPs (3), (8), (10)): rows of one
stacked matrix A in blocks, highest priority first,

    E z = e (hard equalities),  l <= C z <= u (hard),  then per level i either
    lo_i <= M_i z <= hi_i  (minimise |s_i|^2, s_i the violation)  or  M_i z = b_i (|r_i|^2).

**Certificate.** Let z be a candidate and read every level's violation w_j from z itself. With
w_1..w_{l-1} fixed, level l's problem is

    min f_l(z) = |viol_l(z)|^2   s.t.  E z = e,  hard rows,  lo_j - w_j <= M_j z <= hi_j + w_j,
                                     M_j z = b_j + r_j   (j < l),

a convex problem with a C^1 objective; z solves it iff (KKT) the gradient
g_l = 2 M_l^T sv_l (sv_l the signed violation, or the residual of an equality task) satisfies

    g_l + sum_{active upper} lam_i a_i - sum_{active lower} lam_i a_i + F^T mu = 0,  lam >= 0,

with F the rows fixed as equalities (E, the earlier equality tasks, rows with lo = hi) and
"active" the rows of the hard set and of the earlier inequality levels at their (widened)
bounds at z. A level with sv_l = 0 is trivially optimal (its minimum is 0). Since z satisfies
KKT of level 1, it attains level 1's optimal violation; given that, of level 2; and so on: by
induction KKT at every level certifies the whole lexicographic solution. When the hard set is
infeasible, C's rows are a level 0 of their own (least violation first).

The multipliers are found by a least-squares solve on the normal equations of the active
columns (the multipliers of a non-degenerate face are unique), with a non-negative least
squares (``scipy.optimize.nnls``) when that does not give non-negative ones; the check itself
is exact arithmetic on the found multipliers (clipped at 0): |g + B lam| <= kkt_tol |g|. The
search for multipliers may fail on a degenerate face where a certificate exists; the verdict
is then "not certified" (conservative: the caller solves exactly).

**Polish.** A candidate from an inexact solver (DAQP's regularised levels, errors ~1e-7) is
first moved onto the face its active set defines: every row within ``classify_tol`` of a bound
and every equality task already met are imposed as equations (the lexicographic optimum z* lies
on that face, and the optimum over a subset containing z* is z* itself), and the remaining
freedom is spent level by level on the least squares of the violated rows (a null-space
cascade over the few levels that still have freedom). If the classification was right, the
result is z* up to round-off; either way the certificate decides.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import nnls


@dataclass(frozen=True)
class CertificateSettings:
    """Tolerances of :func:`polish` and :func:`certify` (relative to 1 + |bound|).

    Attributes:
        classify_tol: a row this close to a bound (or a task residual this small) is imposed as
            an equation by the polish.
        feas_tol: largest violation of E and (feasible) hard rows accepted.
        active_tol: a row this close to its (widened) bound is active in the KKT check.
        zero_tol: a level whose largest violation is below this is trivially optimal.
        kkt_tol: largest stationarity residual accepted, relative to the gradient's norm.
        rank_tol: relative singular-value threshold of the polish's null spaces.
    """

    classify_tol: float = 1e-6
    feas_tol: float = 1e-9
    active_tol: float = 1e-9
    zero_tol: float = 1e-10
    kkt_tol: float = 1e-7
    rank_tol: float = 1e-10


@dataclass(frozen=True)
class Blocks:
    """The stacked rows of a hierarchy and their grouping.

    Attributes:
        A: (m, n) all rows: E, C, then every level's rows.
        p, mC: numbers of E and C rows.
        levels: per level (start, stop, is_equality_task) into A's rows.
    """

    A: np.ndarray
    p: int
    mC: int
    levels: tuple[tuple[int, int, bool], ...]

    @staticmethod
    def build(E: np.ndarray, C: np.ndarray, level_matrices: Sequence[np.ndarray],
              equality: Sequence[bool]) -> Blocks:
        """Stack E, C and the level matrices."""
        start = E.shape[0] + C.shape[0]
        spans = []
        for M, eq in zip(level_matrices, equality, strict=True):
            spans.append((start, start + M.shape[0], bool(eq)))
            start += M.shape[0]
        A = np.vstack([E, C, *level_matrices]).astype(float)
        return Blocks(A, E.shape[0], C.shape[0], tuple(spans))

    def objectives(self, relaxed: bool) -> list[tuple[int, int, bool]]:
        """The objective blocks in priority order (C first when the hard set is relaxed)."""
        lead = [(self.p, self.p + self.mC, False)] if relaxed and self.mC else []
        return lead + list(self.levels)


@dataclass
class Certificate:
    """Verdict of :func:`certify`.

    Attributes:
        ok: every level's KKT conditions hold (z is the lexicographic optimum).
        values: per objective block (C first when relaxed), its value |viol|^2 at z.
        violations: per objective block, the violation (or residual) vector at z.
        failed: index of the first objective block that failed (-1: none, -2: hard rows).
        nnls: number of levels that needed the NNLS search.
    """

    ok: bool
    values: list[float]
    violations: list[np.ndarray]
    failed: int = -1
    nnls: int = 0


def _signed_violation(v: np.ndarray, lo: np.ndarray, hi: np.ndarray, eq: bool) -> np.ndarray:
    """Residual v - b of an equality task (lo = hi = b), else the signed violation."""
    if eq:
        return v - hi
    return np.maximum(v - hi, 0.0) - np.maximum(lo - v, 0.0)


def _null_space(M: np.ndarray, rank_tol: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """SVD pieces of M: (U_r, sv_r, Vt, rank)."""
    U, sv, Vt = np.linalg.svd(M)
    if sv.size == 0 or sv[0] == 0.0:
        return U[:, :0], sv[:0], Vt, 0
    r = int(np.sum(sv > rank_tol * sv[0]))
    return U[:, :r], sv[:r], Vt, r


def polish(blocks: Blocks, z: np.ndarray, lower: np.ndarray, upper: np.ndarray, relaxed: bool,
           settings: CertificateSettings) -> np.ndarray | None:
    """The candidate ``z`` moved onto the face of its active set and re-solved there exactly
    (module docstring). ``lower``/``upper`` stack the bounds of all rows of ``blocks.A`` (E's
    rows with lower = upper = e, equality tasks with lower = upper = b). None when the face's
    equations are inconsistent (the classification was wrong)."""
    A = blocks.A
    st = settings
    v = A @ z
    scale = 1.0 + np.minimum(np.abs(np.where(np.isfinite(upper), upper, 0.0)),
                             np.abs(np.where(np.isfinite(lower), lower, 0.0)))
    tol = st.classify_tol * scale
    p = blocks.p
    eq_mask = np.zeros(A.shape[0], dtype=bool)
    eq_mask[:p] = True
    at_hi = np.abs(v - upper) <= tol
    at_lo = np.abs(v - lower) <= tol
    target = np.where(at_hi, upper, lower)
    ineq = np.ones(A.shape[0], dtype=bool)
    ineq[:p] = False
    for start, stop, is_eq in blocks.levels:
        if is_eq:
            ineq[start:stop] = False
    face = ineq & (at_hi | at_lo)
    # equality tasks already met (all rows of the task), as equations
    for start, stop, is_eq in blocks.levels:
        if is_eq and np.all(np.abs(v[start:stop] - upper[start:stop]) <= tol[start:stop]):
            eq_mask[start:stop] = True
    rows = eq_mask | face
    S = A[rows]
    t = np.where(eq_mask, upper, target)[rows]
    U, sv, Vt, r = _null_space(S, st.rank_tol)
    z = z + Vt[:r].T @ ((U.T @ (t - S @ z)) / sv)
    if np.max(np.abs(S @ z - t) / scale[rows], initial=0.0) > 1e3 * st.feas_tol:
        return None
    Z = Vt[r:].T
    for start, stop, is_eq in blocks.objectives(relaxed):
        if Z.shape[1] == 0:
            break
        sl = slice(start, stop)
        if is_eq:
            if eq_mask[start]:
                continue
            O, tgt = A[sl], upper[sl]
        else:
            vv = v[sl]
            hi_v = vv > upper[sl] + tol[sl]
            lo_v = vv < lower[sl] - tol[sl]
            sel = hi_v | lo_v
            if not sel.any():
                continue
            O = A[sl][sel]
            tgt = np.where(hi_v, upper[sl], lower[sl])[sel]
        OZ = O @ Z
        if np.max(np.abs(OZ), initial=0.0) <= st.rank_tol * max(np.max(np.abs(O)), 1.0):
            continue
        U2, sv2, Vt2, r2 = _null_space(OZ, st.rank_tol)
        z = z + Z @ (Vt2[:r2].T @ ((U2.T @ (tgt - O @ z)) / sv2))
        Z = Z @ Vt2[r2:].T
    return z


def certify(blocks: Blocks, z: np.ndarray, lower: np.ndarray, upper: np.ndarray, relaxed: bool,
            settings: CertificateSettings) -> Certificate:
    """KKT of every level at ``z`` (module docstring); bounds stacked as in :func:`polish`."""
    A = blocks.A
    st = settings
    v = A @ z
    p, mC = blocks.p, blocks.mC
    fin_hi, fin_lo = np.isfinite(upper), np.isfinite(lower)
    scale = 1.0 + np.minimum(np.abs(np.where(fin_hi, upper, 0.0)),
                             np.abs(np.where(fin_lo, lower, 0.0)))
    objectives = blocks.objectives(relaxed)
    values: list[float] = []
    viols: list[np.ndarray] = []
    sviols: list[np.ndarray] = []
    for start, stop, is_eq in objectives:
        sl = slice(start, stop)
        sv_ = _signed_violation(v[sl], lower[sl], upper[sl], is_eq)
        sviols.append(sv_)
        viols.append(sv_ if is_eq else np.abs(sv_))
        values.append(float(sv_ @ sv_))
    # hard feasibility: E exactly, C unless relaxed
    bad = np.abs(v[:p] - upper[:p]) > st.feas_tol * scale[:p]
    if not relaxed and mC:
        c = slice(p, p + mC)
        cv = np.maximum(np.maximum(lower[c] - v[c], v[c] - upper[c]), 0.0)
        bad = np.concatenate([bad, cv > st.feas_tol * scale[c]])
    if bad.any() or not np.all(np.isfinite(z)):
        return Certificate(False, values, viols, failed=-2)
    # active rows at their bounds, widened by the violation read from z
    atol = st.active_tol * scale
    up = v >= upper - atol
    dn = v <= lower + atol
    free = np.zeros(A.shape[0], dtype=bool)
    free[:p] = True
    for start, stop, is_eq in blocks.levels:
        if is_eq:
            up[start:stop] = dn[start:stop] = False
    free |= up & dn
    up &= ~free
    dn &= ~free
    # constraint rows available to an objective block: the rows before it (E always)
    n_nnls = 0
    level_eq_free = np.zeros(A.shape[0], dtype=bool)
    for idx, (start, stop, is_eq) in enumerate(objectives):
        sv_ = sviols[idx]
        sl = slice(start, stop)
        before = np.zeros(A.shape[0], dtype=bool)
        before[:start] = True
        if relaxed and idx == 0:
            before[p:] = False  # level 0 (relaxed C): only E constrains it
        elif relaxed:
            before[p:p + mC] = True
        if np.max(np.abs(sv_), initial=0.0) > st.zero_tol * np.max(scale[sl]):
            g = 2.0 * (A[sl].T @ sv_)
            gn = float(np.linalg.norm(g))
            F = A[before & (free | level_eq_free)]
            P = np.vstack([A[before & up], -A[before & dn]])
            if not _kkt(g, gn, F, P, st.kkt_tol):
                n_nnls += 1
                if not _kkt_nnls(g, gn, F, P, st.kkt_tol):
                    return Certificate(False, values, viols, failed=idx, nnls=n_nnls)
        if is_eq:
            level_eq_free[sl] = True
    return Certificate(True, values, viols, nnls=n_nnls)


def _kkt(g: np.ndarray, gn: float, F: np.ndarray, P: np.ndarray, tol: float) -> bool:
    """Multipliers by least squares: the free rows F projected out (QR), then the normal
    equations of the active rows P (ridge-regularised), dropping rows with negative
    multipliers for a few rounds; the verdict is the exact residual of the result."""
    if F.shape[0]:
        Q, R = np.linalg.qr(F.T)
        d = np.abs(np.diag(R))
        Q = Q[:, d > 1e-12 * max(float(d.max(initial=0.0)), 1.0)]
        gp = g - Q @ (Q.T @ g)
        Pp = P - (P @ Q) @ Q.T
    else:
        gp, Pp = g, P
    if P.shape[0] == 0:
        return float(np.linalg.norm(gp)) <= tol * gn
    keep = np.ones(P.shape[0], dtype=bool)
    lam = np.zeros(P.shape[0])
    for _ in range(4):
        B = Pp[keep]
        N = B @ B.T
        N.flat[:: N.shape[0] + 1] += 1e-14 * (1.0 + float(np.trace(N)))
        try:
            x = np.linalg.solve(N, -(B @ gp))
        except np.linalg.LinAlgError:
            return False
        lam[:] = 0.0
        lam[keep] = np.maximum(x, 0.0)
        if float(np.linalg.norm(gp + Pp.T @ lam)) <= tol * gn:
            return True
        if np.all(x >= 0.0):
            return False
        keep[np.flatnonzero(keep)[x < 0.0]] = False
        if not keep.any():
            return False
    return False


def _kkt_nnls(g: np.ndarray, gn: float, F: np.ndarray, P: np.ndarray, tol: float) -> bool:
    """Multipliers by NNLS on [F; -F; P] (free multipliers as differences of two)."""
    B = np.vstack([F, -F, P])
    if B.shape[0] == 0:
        return gn == 0.0
    x, _ = nnls(B.T, -g, maxiter=50 * B.shape[0])
    return float(np.linalg.norm(g + B.T @ x)) <= tol * gn
