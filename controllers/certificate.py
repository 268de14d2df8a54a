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
entries clipped at 0) are checked for all tasks at once. A task whose candidate fails, and
every other level (slack levels, multi-row tasks), is decided by a non-negative least squares
(Lawson-Hanson NNLS) on the active rows that reach its coordinates; the NNLS is exact up to
round-off, so "not certified" means that no certificate was found at these tolerances (the
caller then solves exactly). The verdict is always the exact residual
|g + B^T lam| <= kkt_tol |g| of explicit multipliers (lam >= 0 on the sign-constrained rows),
however they were found.

**Polish.** A candidate from an inexact solver (DAQP's regularised levels, errors ~1e-7) is
first moved onto the face its active set defines: every row within ``classify_tol`` of a bound
and every equality task already met are imposed as equations (the lexicographic optimum z* lies
on that face, and the optimum over a subset containing z* is z* itself), by a minimum-norm
correction (a complete orthogonal factorisation of the face's rows: Householder QR with column
pivoting, then a QR of the leading rows' transpose, which also spans the face's null space); the
remaining freedom, if any, is spent level by level on the least squares of the violated rows (a
null-space cascade over the few levels that still have freedom, each step factorised the same
way).
If the classification was right, the result is z* up to round-off; either way the certificate
decides.

Everything that depends on the matrices alone (Q, the rows in Q's coordinates, the block
masks, the runs of tasks, and their flattening into integer tables) is computed once per
hierarchy (:class:`Blocks`); a call only reads the bounds. The checks themselves are compiled
by numba (:mod:`lexbus.controllers.certificate_kernels`: the LU, the triangular inverse's rows,
the NNLS and the polish's factorisations, one Householder QR shared by both, written out for
these small matrices); :func:`polish` and :func:`certify` only pass the arrays. Their
NumPy/LAPACK implementation is the test oracle tests/certificate_reference.py.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from lexbus.controllers.certificate_kernels import certify_kernel, polish_kernel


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
class _Tables:
    """A :class:`Blocks` flattened into the integer tables of the compiled checks
    (:mod:`lexbus.controllers.certificate_kernels`, whose docstring lists the columns).

    Attributes:
        rows: (m, 6) per row of A: reach, row_rank, eqlike, ineq, task, is_E.
        objt: per shift (0: C is no objective, 1: C first, relaxed), (blocks, 5) per objective
            block: start, stop, is_equality_task, rank and j of its NNLS check (the relaxed C:
            rank 0 and ``j_hard``; level l: rank l + 1 and ``level_j[l]``).
        spans: per shift, the objective blocks' (start, stop).
        runs: (runs, 4) per run of one-row tasks: first item, end item, rank, j0.
        items: (tasks in runs, 4) per task: its level, row, j, own (0/1).
        lead: (m,) each row's (unit) entry at its last coordinate in Q.
    """

    rows: np.ndarray
    objt: tuple[np.ndarray, np.ndarray]
    spans: tuple[tuple[tuple[int, int], ...], tuple[tuple[int, int], ...]]
    runs: np.ndarray
    items: np.ndarray
    lead: np.ndarray

    @staticmethod
    def build(b: Blocks) -> _Tables:
        """The tables of ``b`` (its derived fields must be set)."""
        m = b.A.shape[0]
        rows = np.zeros((m, 6), dtype=np.int64)
        rows[:, 0] = b.reach
        rows[:, 1] = b.row_rank
        rows[:, 2] = b.eqlike
        rows[:, 3] = b.ineq
        rows[:, 4] = b.task
        rows[:, 5] = b.is_E
        objt, spans = [], []
        for shift in (0, 1):
            objs = b.objectives(bool(shift and b.mC))
            sh = 1 if shift and b.mC else 0
            t = np.zeros((len(objs), 5), dtype=np.int64)
            for idx, (start, stop, is_eq) in enumerate(objs):
                if sh and idx == 0:
                    rank, j = 0, b.j_hard
                else:
                    rank, j = idx - sh + 1, b.level_j[idx - sh]
                t[idx] = (start, stop, int(is_eq), rank, j)
            objt.append(t)
            spans.append(tuple((start, stop) for start, stop, _ in objs))
        runs = np.zeros((len(b.runs), 4), dtype=np.int64)
        items = []
        for r, run in enumerate(b.runs):
            runs[r] = (len(items), len(items) + run.rows.size, run.rank, run.j0)
            items += [(int(o), int(row), int(j), int(own)) for o, row, j, own
                      in zip(run.objectives, run.rows, run.j, run.own, strict=True)]
        return _Tables(rows, (objt[0], objt[1]), (spans[0], spans[1]), runs,
                       np.array(items, dtype=np.int64).reshape(-1, 4),
                       np.ascontiguousarray(b.lead[:m]))


def level_spans(first: int, level_matrices: Sequence[np.ndarray], equality: Sequence[bool]
                ) -> tuple[tuple[int, int, bool], ...]:
    """Each level's rows (start, stop, is_equality_task) in the stacked rows E, C, the levels,
    the levels starting at row ``first`` (the number of rows of E and C)."""
    spans = []
    for M, eq in zip(level_matrices, equality, strict=True):
        spans.append((first, first + M.shape[0], bool(eq)))
        first += M.shape[0]
    return tuple(spans)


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
    #: the structure flattened for the compiled checks (:class:`_Tables`)
    tables: _Tables = field(init=False, repr=False, compare=False)

    @staticmethod
    def build(E: np.ndarray, C: np.ndarray, level_matrices: Sequence[np.ndarray],
              equality: Sequence[bool]) -> Blocks:
        """Stack E, C and the level matrices."""
        spans = level_spans(E.shape[0] + C.shape[0], level_matrices, equality)
        A = np.vstack([E, C, *level_matrices]).astype(float)
        return Blocks(A, E.shape[0], C.shape[0], spans)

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
        put(self, "tables", _Tables.build(self))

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


def _f64(a: np.ndarray) -> np.ndarray:
    """``a`` as a writeable C-contiguous float64 array (one kernel signature for all callers)."""
    if (isinstance(a, np.ndarray) and a.dtype == np.float64 and a.flags.c_contiguous
            and a.flags.writeable):
        return a
    return np.array(a, dtype=np.float64, order="C")


def polish(blocks: Blocks, z: np.ndarray, lower: np.ndarray, upper: np.ndarray, relaxed: bool,
           settings: CertificateSettings, scale: np.ndarray | None = None) -> np.ndarray | None:
    """The candidate ``z`` moved onto the face of its active set and re-solved there exactly
    (module docstring; :func:`~lexbus.controllers.certificate_kernels.polish_kernel`).
    ``lower``/``upper`` stack the bounds of all rows of ``blocks.A`` (E's rows with
    lower = upper = e, equality tasks with lower = upper = b); ``scale`` is :func:`bound_scale`
    of them (computed if not given). None when the face's equations are inconsistent (the
    classification was wrong)."""
    st = settings
    if scale is None:
        scale = bound_scale(lower, upper)
    t = blocks.tables
    out = np.array(z, dtype=np.float64)  # the kernel polishes it in place
    ok = polish_kernel(blocks.A, t.rows, t.objt[1 if relaxed and blocks.mC else 0], out,
                       _f64(lower), _f64(upper), _f64(scale), st.classify_tol, st.feas_tol,
                       st.rank_tol)
    return out if ok else None


def certify(blocks: Blocks, z: np.ndarray, lower: np.ndarray, upper: np.ndarray, relaxed: bool,
            settings: CertificateSettings, scale: np.ndarray | None = None) -> Certificate:
    """KKT of every level at ``z`` (module docstring;
    :func:`~lexbus.controllers.certificate_kernels.certify_kernel`); bounds stacked as in
    :func:`polish`."""
    st = settings
    if scale is None:
        scale = bound_scale(lower, upper)
    t = blocks.tables
    p, mC = blocks.p, blocks.mC
    shift = 1 if relaxed and mC else 0
    objt = t.objt[shift]
    out = np.empty(blocks.A.shape[0])
    values = np.empty(objt.shape[0])
    failed, nnls = certify_kernel(
        blocks.A, blocks.AQ, blocks.AQn, t.lead, blocks.row_norm, t.rows, objt, shift, t.runs,
        t.items, p if relaxed else p + mC, _f64(z), _f64(lower), _f64(upper), _f64(scale),
        st.feas_tol, st.active_tol, st.zero_tol, st.kkt_tol, out, values)
    viols = [out[a:b] for a, b in t.spans[shift]]
    return Certificate(failed == -1, values.tolist(), viols, failed=failed, nnls=nnls,
                       hard_violation=out[p:p + mC])
