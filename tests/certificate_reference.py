"""The NumPy implementation of the DAQP backend's polish and certificate, kept as the test oracle
of the compiled kernels (:mod:`lexbus.controllers.certificate_kernels`).

This is the code that :mod:`lexbus.controllers.certificate` ran before its checks were compiled,
unchanged except that the objective blocks' layout is computed here (:func:`_obj_layout`) instead
of on :class:`~lexbus.controllers.certificate.Blocks`. The rules are the module docstring of
:mod:`lexbus.controllers.certificate`; the linear algebra here is LAPACK's (dgelsy for the
polish's minimum-norm correction, dgetrf + dtrtri for the candidate multipliers) and scipy's C
NNLS, so an agreement test compares two independent implementations of the same rules.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import lapack

from lexbus.controllers.certificate import (
    Blocks,
    Certificate,
    CertificateSettings,
    _Run,
    bound_scale,
)

try:  # scipy's C NNLS without the input checks of scipy.optimize.nnls (private: guarded)
    from scipy.optimize._nnls import _nnls as _nnls_c
except ImportError:  # pragma: no cover - other scipy versions
    from scipy.optimize import nnls as _nnls_public

    def _nnls_c(A: np.ndarray, b: np.ndarray, maxiter: int) -> tuple[np.ndarray, float, int]:
        try:
            x, r = _nnls_public(A, b, maxiter=maxiter)
        except RuntimeError:
            return np.zeros(A.shape[1]), 0.0, 3
        return x, r, 1


_LAYOUTS: dict[int, tuple] = {}


def _obj_layout(blocks: Blocks, relaxed: bool):
    """(first row of the objective blocks, their offsets from it, their slices, the ineq rows of
    objective blocks: implied equalities when violated), None when a block is empty; cached per
    Blocks object and ``relaxed``."""
    key = (id(blocks), bool(relaxed))
    hit = _LAYOUTS.get(key)
    if hit is not None and hit[0] is blocks:
        return hit[1]
    objs = blocks.objectives(relaxed)
    if not objs or any(b <= a for a, b, _ in objs):
        layout = None
    else:
        o0 = objs[0][0]
        offs = np.array([a - o0 for a, _, _ in objs], dtype=np.intp)
        slices = tuple(slice(a - o0, b - o0) for a, b, _ in objs)
        layout = (o0, offs, slices, blocks.ineq & (blocks.row_rank >= (0 if relaxed else 1)))
    _LAYOUTS[key] = (blocks, layout)
    return layout


def _null_space(M: np.ndarray, rank_tol: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """SVD pieces of M: (U_r, sv_r, Vt, rank)."""
    U, sv, Vt = np.linalg.svd(M)
    if sv.size == 0 or sv[0] == 0.0:
        return U[:, :0], sv[:0], Vt, 0
    r = int(np.sum(sv > rank_tol * sv[0]))
    return U[:, :r], sv[:r], Vt, r


def _min_norm_step(S: np.ndarray, r: np.ndarray, rank_tol: float
                   ) -> tuple[np.ndarray, np.ndarray | None]:
    """The minimum-norm least-squares d of S d = r (LAPACK's dgelsy: complete orthogonal
    factorisation with column pivoting) and, when S is rank deficient, an orthonormal basis
    of its null space (else None)."""
    ms, n = S.shape
    if ms == 0:
        return np.zeros(n), np.eye(n)
    b = r if ms >= n else np.concatenate([r, np.zeros(n - ms)])
    _, x, _, rank, _ = lapack.dgelsy(S, b, np.zeros(n, dtype=np.int32), rank_tol,
                                     4 * (ms + n) + 64)
    if rank == n:
        return x[:n], None
    _, _, vt = np.linalg.svd(S)
    return x[:n], vt[rank:].T


def polish(blocks: Blocks, z: np.ndarray, lower: np.ndarray, upper: np.ndarray, relaxed: bool,
           settings: CertificateSettings, scale: np.ndarray | None = None) -> np.ndarray | None:
    """The candidate ``z`` moved onto the face of its active set and re-solved there exactly
    (module docstring). ``lower``/``upper`` stack the bounds of all rows of ``blocks.A`` (E's
    rows with lower = upper = e, equality tasks with lower = upper = b); ``scale`` is
    :func:`bound_scale` of them (computed if not given). None when the face's equations are
    inconsistent (the classification was wrong)."""
    A = blocks.A
    st = settings
    v = A @ z
    if scale is None:
        scale = bound_scale(lower, upper)
    tol = st.classify_tol * scale
    at_hi = np.abs(v - upper) <= tol
    at_lo = np.abs(v - lower) <= tol
    met = blocks.task & at_hi  # equality tasks already met (all rows of the task)
    for start, stop in blocks.multi_tasks:
        if not met[start:stop].all():
            met[start:stop] = False
    eq_mask = met | blocks.is_E
    rows = eq_mask | (blocks.ineq & (at_hi | at_lo))
    S = A[rows]
    t = np.where(at_hi, upper, lower)[rows]  # E and the tasks: lower = upper
    step, Z = _min_norm_step(S, t - v[rows], st.rank_tol)
    z = z + step
    if np.any(np.abs(S @ z - t) > 1e3 * st.feas_tol * scale[rows]):
        return None
    if Z is None:
        return z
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
            settings: CertificateSettings, scale: np.ndarray | None = None) -> Certificate:
    """KKT of every level at ``z`` (module docstring); bounds stacked as in :func:`polish`."""
    st = settings
    p, mC = blocks.p, blocks.mC
    v = blocks.A @ z
    if scale is None:
        scale = bound_scale(lower, upper)
    d_hi = v - upper
    d_lo = lower - v
    sv = np.where(blocks.eqlike, d_hi, np.maximum(d_hi, 0.0) - np.maximum(d_lo, 0.0))
    asv = np.abs(sv)
    layout = _obj_layout(blocks, bool(relaxed and mC))
    if layout is None:  # an empty block: one at a time
        values, viols, need = [], [], []
        for start, stop, is_eq in blocks.objectives(relaxed):
            a = asv[start:stop]
            values.append(float(a @ a))
            viols.append(sv[start:stop] if is_eq else a)
            need.append(stop > start and float(a.max()) > st.zero_tol * float(
                scale[start:stop].max()))
        need_arr = np.array(need, dtype=bool)
        obj_row = blocks.ineq & (blocks.row_rank >= (0 if relaxed else 1))
    else:
        o0, offs, slices, obj_row = layout
        values = np.add.reduceat((asv * asv)[o0:], offs).tolist()
        out = np.where(blocks.eqlike, sv, asv)[o0:]
        viols = [out[sl] for sl in slices]
        need_arr = (np.maximum.reduceat(asv[o0:], offs)
                    > st.zero_tol * np.maximum.reduceat(scale[o0:], offs))
    hard = asv[p:p + mC]
    # hard feasibility: E exactly, C unless relaxed (and z finite: NaN would pass the tests)
    lim = p if relaxed else p + mC
    if (lim and np.any(asv[:lim] > st.feas_tol * scale[:lim])) or not math.isfinite(
            float(asv.sum())):
        return Certificate(False, values, viols, failed=-2, hard_violation=hard)
    if not need_arr.any():
        return Certificate(True, values, viols, hard_violation=hard)
    # active rows at their bounds, widened by the violation read from z
    atol = st.active_tol * scale
    ineq = blocks.ineq
    act_up = ineq & (d_hi >= -atol)
    act_dn = ineq & (d_lo >= -atol)
    # Implied equalities, free multipliers: rows with lo = hi, and the violated rows of
    # objective blocks: a level's optimal violation vector is unique, so every point that
    # keeps the level optimal has exactly that violation, and a violated row sits on its
    # widened bound at all of them (module docstring).
    free = (act_up & act_dn) | (obj_row & (asv > atol))
    # one list of active rows, oriented (a row at its lower bound negated: rows m.. of AQ2)
    act = np.flatnonzero(act_up | act_dn)
    signed = ~free[act]
    idx = act + (blocks.A.shape[0] * (signed & ~act_up[act]))
    PQ = blocks.AQ2[idx]  # unit rows: multipliers of like size
    lead = blocks.lead[idx]  # entry at the row's last coordinate (oriented)
    first = blocks.reach[act]  # the row's last coordinate
    prank = blocks.row_rank[act]
    AQ = blocks.AQ
    shift = 1 if relaxed and mC else 0
    done = np.zeros(need_arr.size, dtype=bool)
    n_nnls = 0
    n = blocks.A.shape[1]
    for run in blocks.runs:
        obj = run.objectives + shift
        sel = np.flatnonzero(need_arr[obj])
        if not sel.size:
            continue
        avail = prank < run.rank
        B, sgn = PQ[avail], signed[avail]
        ok, gq, lim2 = _run_kkt(run, sel, sv, B, sgn, lead[avail], first[avail], AQ,
                                blocks.row_norm, st.kkt_tol, n)
        done[obj[sel[ok]]] = True
        if ok.all():
            continue
        # the others: NNLS on the active rows, one task at a time, each on the rows that
        # reach its coordinates (the others are zero there)
        BT = _nnls_columns(B, sgn)
        reach = (BT.shape[0] - 1) - np.argmax(np.abs(BT[::-1]) > 1e-12, axis=0)
        for i in np.flatnonzero(~ok).tolist():
            j = int(run.j[sel[i]])
            n_nnls += 1
            if not _kkt_nnls(gq[j:, i], float(np.sqrt(lim2[i])), BT[j:, reach >= j], 1.0):
                return Certificate(False, values, viols, failed=int(obj[sel[i]]), nnls=n_nnls,
                                   hard_violation=hard)
            done[obj[sel[i]]] = True
    objectives = blocks.objectives(relaxed)
    for idx in np.flatnonzero(need_arr & ~done):
        start, stop, _ = objectives[idx]
        if shift and idx == 0:
            rank, j = 0, blocks.j_hard  # level 0 (relaxed C): only E constrains it
        else:
            lev = idx - shift
            rank, j = lev + 1, blocks.level_j[lev]
        gq = 2.0 * (sv[start:stop] @ AQ[start:stop])
        gn = float(np.linalg.norm(gq))
        n_nnls += 1
        avail = prank < rank
        if not _kkt_nnls(gq[j:], gn, _nnls_columns(PQ[avail], signed[avail])[j:],
                         st.kkt_tol):
            return Certificate(False, values, viols, failed=int(idx), nnls=n_nnls,
                               hard_violation=hard)
    return Certificate(True, values, viols, nnls=n_nnls, hard_violation=hard)


def _nnls_columns(B: np.ndarray, sgn: np.ndarray) -> np.ndarray:
    """The NNLS matrix of active rows B: free rows (not ``sgn``) as two opposite columns."""
    F = B[~sgn]
    return np.ascontiguousarray(np.vstack([F, -F, B[sgn]]).T)


def _run_kkt(run: _Run, sel: np.ndarray, sv: np.ndarray, B: np.ndarray, sgn: np.ndarray,
             lead: np.ndarray, reach: np.ndarray, AQ: np.ndarray, row_norm: np.ndarray,
             tol: float, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """KKT of the tasks ``sel`` of a run against the active rows B (in Q's coordinates;
    ``sgn``: sign-constrained, else free; ``reach``, ``lead``: each row's last coordinate
    and its entry there), with candidate multipliers of all of them from one LU (module
    docstring).

    Returns per selected task whether its multipliers certify it, the tasks' gradients in
    Q's coordinates (columns) and their squared residual limits."""
    rows = run.rows[sel]
    s2 = 2.0 * sv[rows]
    gq = AQ[rows].T * s2  # (n, L): each task's gradient in Q's coordinates
    lim2 = (tol * row_norm[rows] * s2) ** 2
    mask = run.mask[:, sel]
    ma = B.shape[0]
    if ma == 0:
        return (gq * gq * mask).sum(axis=0) <= lim2, gq, lim2
    d = n - run.j0
    Brev = B[:, ::-1][:, :d]  # columns n-1 .. j0: each task's coordinates are a leading block
    pos = run.pos[sel]
    # B[:, j:]^T lam = -gq[j:], nonzero at j only (a task without its own coordinate: 0)
    target = -gq[run.jc[sel], run.cols[:sel.size]]
    sgn_c = sgn[:, None]
    # Basic multipliers of every task from one LU of the reversed rows (partial pivoting
    # chooses each task's rows, :func:`_lu_multipliers`). A row that opposes the task of
    # its own first coordinate (a bound on a_k at the wrong side for task k) is useless
    # there, but partial pivoting would pick it: such rows are scaled down (by a power of
    # two, which leaves the elimination's rounding unchanged) so that any other row wins.
    own = run.own[sel]
    at = np.zeros(n + 1)  # per coordinate: the target of the task it belongs to (or 0)
    at[run.jc[sel][own]] = target[own]
    bad = sgn & (lead * at[reach] < 0.0)  # reach -1 reads at[-1] = 0
    w = np.where(bad, 2.0 ** -10, 1.0)
    lam = _lu_multipliers(Brev * w[:, None], pos, own, target) * w[:, None]
    return _check(lam, sgn_c, gq, B, mask, lim2), gq, lim2


def _lu_multipliers(Brev: np.ndarray, pos: np.ndarray, own: np.ndarray, target: np.ndarray
                    ) -> np.ndarray:
    """Basic multipliers of the tasks whose equations are Brev[:, :p]^T lam = target e_{p-1}
    (p = pos + 1), all from one LU with partial pivoting (which chooses the rows):
    P Brev = L U, and row p-1 of inv(L[:p, :p]) P combines the first p pivot rows into
    (0, .., 0, U[p-1, p-1]) on the p leading columns. Columns: tasks (0 where none)."""
    ma, d = Brev.shape
    k = min(ma, d)
    lu, piv, _ = lapack.dgetrf(Brev)
    linv, _ = lapack.dtrtri(lu[:k, :k], lower=1, unitdiag=1)
    lower, eye = _triangles(k)  # dtrtri leaves U's entries on and above the diagonal
    pc = np.minimum(pos, k - 1)
    udiag = lu.diagonal()[:k]
    dp = udiag[pc]
    good = own & (pos < k) & (np.abs(dp) > 1e-12 * np.abs(udiag).max())
    coef = np.divide(target, dp, out=np.zeros(pos.size), where=good)
    perm = list(range(ma))
    for i, q in enumerate(piv.tolist()):
        perm[i], perm[q] = perm[q], perm[i]
    lam = np.zeros((ma, pos.size))
    lam[perm[:k]] = ((linv[pc] * lower[pc] + eye[pc]) * coef[:, None]).T
    return lam


_TRIANGLES: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _triangles(k: int) -> tuple[np.ndarray, np.ndarray]:
    """The strictly lower triangle (ones) and the identity of size k (cached)."""
    t = _TRIANGLES.get(k)
    if t is None:
        t = _TRIANGLES[k] = (np.tri(k, k, -1), np.eye(k))
    return t


def _check(lam: np.ndarray, sgn_c: np.ndarray, gq: np.ndarray, B: np.ndarray, mask: np.ndarray,
           lim2: np.ndarray) -> np.ndarray:
    """Per column: the multipliers (sign-constrained rows clipped at 0) balance the gradient
    on the coordinates ``mask`` within sqrt(``lim2``) (exact evaluation)."""
    res = (gq + B.T @ np.where(sgn_c, np.maximum(lam, 0.0), lam)) * mask
    return (res * res).sum(axis=0) <= lim2


def _kkt_nnls(gq: np.ndarray, gn: float, PT: np.ndarray, tol: float) -> bool:
    """Multipliers lam >= 0 of the active rows (PT: their transposes, coordinates >= j of Q)
    by NNLS; the verdict is |gq + PT lam| <= tol |g|."""
    if PT.shape[1] == 0:
        return float(np.linalg.norm(gq)) <= tol * gn
    x, _, info = _nnls_c(np.ascontiguousarray(PT), -gq, 50 * PT.shape[1])
    if info == 3:  # iteration limit: no verdict, not certified
        return False
    r = gq + PT @ x
    return float(np.sqrt(r @ r)) <= tol * gn
