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

    g_l + sum_{active upper} lam_i a_i - sum_{active lower} lam_i a_i + F_l^T mu = 0,  lam >= 0,

with F_l the rows fixed as equalities and "active" the rows of the hard set and of the earlier
inequality levels at their (widened) bounds at z. F_l holds E, the earlier equality tasks and
the *implied equalities*: a row with lo = hi, and every violated row of an earlier objective
block. The latter is exact, not a relaxation: a level's optimal violation vector w* is unique
(the objective is strictly convex in it), so every point that keeps level j optimal has
violation exactly w*, and a violated row sits on its widened bound at all of them; the set
{lo_j - w* <= M_j z <= hi_j + w*} (within the higher levels) equals the same set with those
rows as equations, and so do their normal cones. A level with sv_l = 0 is trivially optimal
(its minimum is 0). Since z satisfies KKT of level 1, it attains level 1's optimal violation;
given that, of level 2; and so on: by induction KKT at every level certifies the whole
lexicographic solution. When the hard set is infeasible, C's rows are a level 0 of their own
(least violation first).

**How the multipliers are found (cheaply).** F_l depends on the matrices only, and grows level
by level: E, then each equality task's rows. One orthonormal basis Q, computed once, has F_l's
span as its first j_l columns (a sequential QR of [E; task rows in level order]); in Q's
coordinates "modulo span(F_l)" is "the coordinates >= j_l", so no level needs a projection.
A run of one-row equality tasks (the speed levels v_1..v_N) adds no active rows, and task k's
gradient, in those coordinates, is a multiple of the single coordinate j_k that its own row
adds: level k's condition is "sigma_k e_{j_k} in the cone of the active rows restricted to the
coordinates >= j_k" (for the speed levels: a_k is at its target, or the active rows block the
direction that improves it, with a_1..a_{k-1} fixed). With the coordinates reversed, these are
leading column blocks of one matrix B_rev, so **one** LU with partial pivoting,
P B_rev = L U, gives every task a basic candidate: row p_k - 1 of inv(L) P combines the first
p_k pivot rows into (0, .., 0, U[p_k-1, p_k-1]) on task k's p_k leading columns. Partial
pivoting chooses the rows; a row that opposes the task of its own first coordinate (the bound
on a_k at the wrong side for task k: useless there, by a scaling argument) is scaled down by a
power of two so that it is not chosen at that column. The candidates (sign-constrained
entries clipped at 0) are checked for all tasks at once, by one product. A task whose
candidate fails, and every other level (slack levels, multi-row tasks), is decided by a
non-negative least squares (scipy's NNLS) on the active rows that reach its coordinates; the
NNLS is exact up to round-off, so "not certified" means that no certificate was found at
these tolerances (the caller then solves exactly). The verdict is always the exact residual
|g + B^T lam| <= kkt_tol |g| of explicit multipliers (lam >= 0 on the sign-constrained rows),
however they were found.

**Polish.** A candidate from an inexact solver (DAQP's regularised levels, errors ~1e-7) is
first moved onto the face its active set defines: every row within ``classify_tol`` of a bound
and every equality task already met are imposed as equations (the lexicographic optimum z* lies
on that face, and the optimum over a subset containing z* is z* itself), by a minimum-norm
correction (one LAPACK dgelsy: complete orthogonal factorisation); the remaining freedom, if
any, is spent level by level on the least squares of the violated rows (a null-space cascade
over the few levels that still have freedom).
If the classification was right, the result is z* up to round-off; either way the certificate
decides.

Everything that depends on the matrices alone (Q, the rows in Q's coordinates, the block
masks, the runs of tasks) is computed once per hierarchy (:class:`Blocks`); a call only
reads the bounds. LAPACK is called directly (``scipy.linalg.lapack``): numpy's wrappers cost
more than the factorisations of these small matrices. No compilation (no numba).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import lapack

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
class _Run:
    """A run of one-row equality tasks (consecutive levels), certified together.

    Attributes:
        objectives: the tasks' indices in the objective list (not relaxed; +1 when relaxed).
        rows: each task's row in A.
        j: each task's first free coordinate in Q (rank of E and the tasks above it).
        own: True when the task's row adds coordinate j (its gradient lives there); False
            when the row depends on the rows above it (its gradient is 0 modulo F).
        rank: the tasks' priority rank: the active rows of lower rank constrain them.
        j0: the smallest j of the run.
        mask: (n, len) coordinates >= j per task (1.0, else 0.0).
        pos: each task's coordinate j in the reversed order (n - 1 - j; 0 when j = n).
        jc: j clipped to n - 1; cols: 0, 1, ... (index helpers).
    """

    objectives: np.ndarray
    rows: np.ndarray
    j: np.ndarray
    own: np.ndarray
    rank: int
    j0: int
    mask: np.ndarray
    pos: np.ndarray
    jc: np.ndarray
    cols: np.ndarray


@dataclass(frozen=True)
class Blocks:
    """The stacked rows of a hierarchy, their grouping and what the checks precompute.

    Attributes:
        A: (m, n) all rows: E, C, then every level's rows.
        p, mC: numbers of E and C rows.
        levels: per level (start, stop, is_equality_task) into A's rows.

    The remaining fields are derived from these at construction (``__post_init__``).
    """

    A: np.ndarray
    p: int
    mC: int
    levels: tuple[tuple[int, int, bool], ...]
    # ---- derived (matrices only)
    Q: np.ndarray = field(init=False, repr=False, compare=False)
    AQ: np.ndarray = field(init=False, repr=False, compare=False)
    AQn: np.ndarray = field(init=False, repr=False, compare=False)
    AQ2: np.ndarray = field(init=False, repr=False, compare=False)
    reach: np.ndarray = field(init=False, repr=False, compare=False)
    lead: np.ndarray = field(init=False, repr=False, compare=False)
    row_norm: np.ndarray = field(init=False, repr=False, compare=False)
    eqlike: np.ndarray = field(init=False, repr=False, compare=False)
    ineq: np.ndarray = field(init=False, repr=False, compare=False)
    task: np.ndarray = field(init=False, repr=False, compare=False)
    row_rank: np.ndarray = field(init=False, repr=False, compare=False)
    level_j: tuple[int, ...] = field(init=False, repr=False, compare=False)
    j_hard: int = field(init=False, repr=False, compare=False)
    runs: tuple[_Run, ...] = field(init=False, repr=False, compare=False)
    multi_tasks: tuple[tuple[int, int], ...] = field(init=False, repr=False, compare=False)
    is_E: np.ndarray = field(init=False, repr=False, compare=False)
    #: per ``relaxed`` (False, True): (first row of the objective blocks, their offsets from
    #: it, their slices, the ineq rows of objective blocks: implied equalities when
    #: violated), None when a block is empty
    obj_layout: tuple = field(init=False, repr=False, compare=False)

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

    def __post_init__(self) -> None:
        self._derive(1e-10)

    def _derive(self, rank_tol: float) -> None:
        """Q, the rows in its coordinates (normalised), the masks and the task runs."""
        A, p, mC = self.A, self.p, self.mC
        m, n = A.shape
        put = object.__setattr__
        # One orthonormal basis whose leading columns span E, then E + task 1, ...: the
        # structural F of every level is a leading block of its columns.
        basis = np.zeros((n, 0))
        level_j: list[int] = []
        own_row: dict[int, bool] = {}

        def add(rows: np.ndarray) -> None:
            nonlocal basis
            if rows.shape[0] == 0:
                return
            proj = rows - (rows @ basis) @ basis.T
            proj -= (proj @ basis) @ basis.T  # re-orthogonalised
            _, sv, vt = np.linalg.svd(proj)
            ref = max(float(np.max(np.linalg.norm(rows, axis=1))), 1e-300)
            r = int(np.sum(sv > rank_tol * ref))
            basis = np.hstack([basis, vt[:r].T])

        add(A[:p])
        j_hard = basis.shape[1]
        for start, stop, is_eq in self.levels:
            level_j.append(basis.shape[1])
            if is_eq:
                before = basis.shape[1]
                add(A[start:stop])
                own_row[start] = basis.shape[1] > before
        if basis.shape[1] < n:  # complete with the directions no task fixes
            _, _, vt = np.linalg.svd(basis.T) if basis.shape[1] else (None, None, np.eye(n))
            basis = np.hstack([basis, vt[basis.shape[1]:].T])
        Q = np.ascontiguousarray(basis)
        AQ = A @ Q
        row_norm = np.linalg.norm(A, axis=1)
        AQn = AQ / np.where(row_norm > 0.0, row_norm, 1.0)[:, None]
        # each row's last coordinate in Q (-1: none) and its entry there (unit rows)
        nz = np.abs(AQn) > 1e-12
        reach = np.where(nz.any(axis=1), n - 1 - np.argmax(nz[:, ::-1], axis=1), -1)
        lead = AQn[np.arange(m), np.maximum(reach, 0)] * (reach >= 0)
        task = np.zeros(m, dtype=bool)
        row_rank = np.full(m, -1, dtype=np.intp)
        row_rank[p:p + mC] = 0
        for i, (start, stop, is_eq) in enumerate(self.levels):
            row_rank[start:stop] = i + 1
            if is_eq:
                task[start:stop] = True
        eqlike = task.copy()
        eqlike[:p] = True
        ineq = ~eqlike
        # runs of one-row tasks
        runs: list[_Run] = []
        multi: list[tuple[int, int]] = []
        i, L = 0, len(self.levels)
        while i < L:
            start, stop, is_eq = self.levels[i]
            if not is_eq:
                i += 1
                continue
            if stop - start != 1:
                multi.append((start, stop))
                i += 1
                continue
            k = i
            while k < L and self.levels[k][2] and self.levels[k][1] - self.levels[k][0] == 1:
                k += 1
            idx = np.arange(i, k)
            rows = np.array([self.levels[t][0] for t in idx], dtype=np.intp)
            js = np.array([level_j[t] for t in idx], dtype=np.intp)
            own = np.array([own_row[r] for r in rows], dtype=bool)
            mask = (np.arange(n)[:, None] >= js[None, :]).astype(float)
            runs.append(_Run(idx, rows, js, own, i + 1, int(js.min()), mask,
                             np.maximum(n - 1 - js, 0).astype(np.intp),
                             np.minimum(js, n - 1), np.arange(len(idx))))
            i = k
        put(self, "Q", Q)
        put(self, "AQ", AQ)
        put(self, "AQn", AQn)
        put(self, "AQ2", np.vstack([AQn, -AQn]))
        put(self, "reach", reach.astype(np.intp))
        put(self, "lead", np.concatenate([lead, -lead]))
        put(self, "row_norm", row_norm)
        put(self, "eqlike", eqlike)
        put(self, "ineq", ineq)
        put(self, "task", task)
        put(self, "row_rank", row_rank)
        put(self, "level_j", tuple(level_j))
        put(self, "j_hard", j_hard)
        put(self, "runs", tuple(runs))
        put(self, "multi_tasks", tuple(multi))
        is_E = np.zeros(m, dtype=bool)
        is_E[:p] = True
        put(self, "is_E", is_E)
        layout = []
        for relaxed in (False, True):
            objs = self.objectives(relaxed)
            if not objs or any(b <= a for a, b, _ in objs):
                layout.append(None)
                continue
            o0 = objs[0][0]
            offs = np.array([a - o0 for a, _, _ in objs], dtype=np.intp)
            slices = tuple(slice(a - o0, b - o0) for a, b, _ in objs)
            layout.append((o0, offs, slices, ineq & (row_rank >= (0 if relaxed else 1))))
        put(self, "obj_layout", tuple(layout))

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
        hard_violation: the violation of C's rows at z (both hard and relaxed).
    """

    ok: bool
    values: list[float]
    violations: list[np.ndarray]
    failed: int = -1
    nnls: int = 0
    hard_violation: np.ndarray = field(default_factory=lambda: np.zeros(0))


def bound_scale(lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The rows' tolerance scale 1 + min(|upper|, |lower|), infinite bounds counting as 0."""
    return 1.0 + np.minimum(np.abs(np.where(np.isfinite(upper), upper, 0.0)),
                            np.abs(np.where(np.isfinite(lower), lower, 0.0)))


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
    layout = blocks.obj_layout[1 if relaxed and mC else 0]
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
