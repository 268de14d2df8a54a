"""A small lexicographic QP solver: DAQP's hierarchy, certified (default), exact active-set levels
(its fallback) or proxsuite's dense QP.

A lexicographic program (LexP) ranks objectives: level 1 is minimised first, level 2 is then
minimised without degrading level 1, and so on (the paper's eq. (1), after Hoang & Wieber's
hierarchical solvers). This module solves such hierarchies over one set of linear constraints:

    variables       z in R^n
    hard            E z = e                        (always satisfied exactly)
                    l <= C z <= u                  (relaxed only if infeasible, see below)
    level i         either  lo_i <= M_i z <= hi_i  ("inequality" level: minimise the squared norm
                                                    of the violation, i.e. of slack variables)
                    or      M_i z = b_i            ("equality" task: minimise ||M_i z - b_i||^2)

How each solved level is fixed (so that later levels cannot degrade it):

* **Equality tasks** are fixed exactly by *elimination*: the optimal residual r* = M_i z* - b_i is
  unique (the objective is strictly convex in r), so every later level keeps M_i z = b_i + r*
  by moving only in the null space of M_i (restricted to the previous free space). The null
  spaces depend on the matrices alone and are computed once, at construction. Levels never
  shrink a feasible set to a point by stacking equality constraints with round-off, which is
  what makes generic "residual as equality" chains fail on degenerate hierarchies.
* **Inequality levels** are fixed by *fixed slacks*: the optimal violation vector s* is unique
  (strictly convex in s), so the set of level-optimal points is exactly
  {z : lo_i - s* <= M_i z <= hi_i + s*}. Later levels keep these rows with their bounds widened by
  s* plus a tolerance ``band`` (default 1e-9), which absorbs the solver's round-off without
  changing the optimum by more than that tolerance.
* **Hard inequalities** are a level 0 of their own: if the initial point violates them, the
  least-violating point is found first and the bounds are widened by its violation, so an
  infeasible hard set still yields the least-violating solution (``status == "infeasible"``)
  instead of a failure. Feasibility is decided from the computed violation, never from the QP
  solver's infeasibility flag (which is unreliable on these degenerate families).

Backends. The default, ``"daqp"``, solves the whole hierarchy in one DAQP call
(:mod:`lexbus.controllers.daqp_hierarchy`), moves DAQP's regularised point onto the face of its
active set and certifies it level by level (exact KKT checks, compiled:
:mod:`lexbus.controllers.certificate`); a point that is not certified (a few in a thousand
random states of the paper's LexPs) is solved again by the exact path below, so no result is
worse than the exact path's. DAQP's working set carries over from solve to solve
(``reset_warm_start`` forgets it), so results depend on the history at round-off (~1e-14).

Speed of the exact path: each level owns one QP object, created at its first use with the
level's matrices (they depend on the structure alone) and afterwards given new vectors only. The
exact backend, ``"active_set"``, is the primal active-set method of
:mod:`lexbus.controllers.active_set`, started at the current point
(y = 0 in the level's null-space coordinates, slacks at the current violation: always feasible)
with the working set of its previous solve and of the previous equality level. Why not proxsuite
by default: on these degenerate levels it needed 1e4-1e5 iterations (0.2-10 s per plan of the
paper's figures), flagged feasible levels infeasible and stopped up to 4e-2 m/s^2 away from the
optimum (see :mod:`lexbus.controllers.active_set`); ``LexSettings(backend="proxsuite")`` keeps it
available, warm-started with each level's previous duals and bounded in iterations. A level is
skipped without any QP when it is trivially satisfied: zero violation at the current point, no
remaining freedom, or (equality tasks) when the minimum-norm unconstrained correction is already
feasible. Every QP result is checked here (feasibility of the fixed bands, no degradation of its
own objective) and rejected if it fails, keeping the previous, feasible point
(``status == "inaccurate"``).

Three things make the paper's hierarchies fast on the exact path
(``python -m lexbus.evaluation.perf mpc``):

* **Runs of one-row equality tasks** (the N speed levels) are one active set,
  :func:`lexbus.controllers.active_set.solve_rank_one_chain`: each task's QP has rank-one curvature,
  so its step is closed-form, and the working set and its factorisation carry over from task
  to task (a solved task's row joins the working set for good, swapping out a constraint row
  that pinned it), instead of one QP per level in its own null space. The run's result is
  checked as a whole (finite, fixed bands met, no task worse than when it started); if it
  fails, the tasks are solved one by one (single rank-one QPs, ``LexSettings(rank_one=False)``
  for the general QP). docs/design.md's "level k only chooses a_k, clipped to the interval that
  admits a completion" is what this computes, without solving that interval's two LPs.
* **Slack levels start with every slack pinned** (its row at its bound or s_i >= 0), so the
  first step is already the least-squares step of the violated rows.
* **Candidate starts**: ``initial_guess`` may hold several rows; the solver starts from the
  lexicographically least violating of them and its default point (:meth:`LexQP._best_start`),
  so a candidate without violation lets the hard set and the slack levels be skipped without
  any QP (LexMPC passes stopping profiles, :mod:`lexbus.controllers.warm_start`). Each level's
  optimal value is unique and fixed before the next, so the start changes the path, not the result.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
import proxsuite

from lexbus.controllers.active_set import solve_active_set, solve_rank_one, solve_rank_one_chain
from lexbus.controllers.certificate import (
    Blocks,
    Certificate,
    CertificateSettings,
    bound_scale,
    certify,
    level_spans,
    polish,
)
from lexbus.controllers.daqp_hierarchy import DaqpHierarchy, DaqpSettings

_PQP = proxsuite.proxqp
_INF = np.inf


@dataclass(frozen=True)
class Level:
    """One priority level of a lexicographic program.

    Attributes:
        name: label used in results (e.g. ``"collision"``, ``"v3"``).
        matrix: (m, n) rows M of the level.
        kind: ``"inequality"`` (minimise the violation of lo <= M z <= hi) or ``"equality"``
            (minimise the residual of M z = b).
    """

    name: str
    matrix: np.ndarray
    kind: Literal["inequality", "equality"]

    def __post_init__(self) -> None:
        if self.kind not in ("inequality", "equality"):
            raise ValueError(f"Level {self.name!r}: kind must be 'inequality' or 'equality'")
        m = np.atleast_2d(np.asarray(self.matrix, dtype=float))
        if not np.all(np.isfinite(m)):
            raise ValueError(f"Level {self.name!r}: matrix has non-finite entries")
        object.__setattr__(self, "matrix", m)


@dataclass(frozen=True)
class LexSettings:
    """Numerical settings of :class:`LexQP`.

    Attributes:
        backend: ``"daqp"`` (default: the whole hierarchy in one DAQP call,
            :mod:`lexbus.controllers.daqp_hierarchy`, polished and certified level by level by
            :mod:`lexbus.controllers.certificate`; a result that is not certified is solved
            again by the exact ``"active_set"`` path), ``"active_set"`` (the exact primal
            active set of :mod:`lexbus.controllers.active_set` per level, warm-started with
            each level's previous working set) or ``"proxsuite"`` (proxsuite's dense QP per
            level, bounded iterations, results checked).
        eps_abs: proxsuite's absolute KKT accuracy.
        max_iter: proxsuite iteration bound per level (a level that runs out is checked and
            either accepted, if feasible and not worse, or rejected).
        band: tolerance added to the bounds of fixed inequality levels and hard rows.
        accept_tol: largest violation of fixed bands accepted from a QP result.
        skip_tol: a level whose violation/residual at the current point is below this is
            trivially satisfied and skipped.
        rank_tol: relative singular-value threshold for null spaces.
        rank_one: solve one-row equality tasks (the speed levels of the paper's LexPs) with
            the closed-form rank-one active set :func:`lexbus.controllers.active_set.solve_rank_one`
            (active-set backend only); False uses the general QP path for them as well.
        daqp: DAQP's settings (``"daqp"`` backend).
        certificate: tolerances of the polish and the optimality certificate (``"daqp"``).
    """

    backend: Literal["active_set", "daqp", "proxsuite"] = "daqp"
    eps_abs: float = 1e-10
    max_iter: int = 200
    band: float = 1e-9
    accept_tol: float = 1e-7
    skip_tol: float = 1e-12
    rank_tol: float = 1e-10
    rank_one: bool = True
    daqp: DaqpSettings = field(default_factory=DaqpSettings)
    certificate: CertificateSettings = field(default_factory=CertificateSettings)


@dataclass
class LexStats:
    """Counts of the ``"daqp"`` backend's solves.

    Attributes:
        certified: solves whose DAQP result was certified optimal.
        fallback: solves settled by the exact active-set path (certificate failed or DAQP
            failed).
        daqp_failed: of the fallbacks, those where DAQP returned no result at all.
        nnls: levels whose multipliers needed the NNLS search (the others were certified
            by the candidate multipliers of :func:`lexbus.controllers.certificate.certify`).
    """

    certified: int = 0
    fallback: int = 0
    daqp_failed: int = 0
    nnls: int = 0


@dataclass
class LevelResult:
    """Outcome of one level: its optimal value and how it was obtained."""

    name: str
    value: float
    vector: np.ndarray
    solved_by: Literal["skip", "step", "qp", "rejected", "daqp"]
    iterations: int = 0


@dataclass
class LexSolution:
    """Solution of a lexicographic program.

    Attributes:
        z: the lexicographic optimum (or the least-violating point).
        status: ``"optimal"``; ``"infeasible"`` when the hard inequalities could not all be met
            (z is then least-violating); ``"inaccurate"`` when some level's QP result was
            rejected (z is still feasible for all fixed levels, only less optimal).
        hard_violation: violation vector of the hard inequality rows at the solution.
        levels: per-level results, in order.
        qp_solves: number of proxsuite solves performed.
        solve_time: wall time of :meth:`LexQP.solve` (s).
    """

    z: np.ndarray
    status: str
    hard_violation: np.ndarray
    levels: list[LevelResult] = field(default_factory=list)
    qp_solves: int = 0
    solve_time: float = 0.0

    def value(self, name: str) -> float:
        """Optimal value of the level called ``name``."""
        for level in self.levels:
            if level.name == name:
                return level.value
        raise KeyError(name)


def _null_space(matrix: np.ndarray, rank_tol: float) -> tuple[np.ndarray, int]:
    """Orthonormal basis of the null space of ``matrix`` and its rank."""
    n = matrix.shape[1]
    if matrix.shape[0] == 0 or n == 0:
        return np.eye(n), 0
    _, sv, vt = np.linalg.svd(matrix)
    scale = sv[0] if sv.size and sv[0] > 0 else 1.0
    rank = int(np.sum(sv > rank_tol * max(scale, 1.0)))
    return vt[rank:].T.copy(), rank


def _vector(name: str, value: object, size: int, finite: bool = False) -> np.ndarray:
    """``value`` as a float vector of length ``size``; NaN (or, if ``finite``, inf) rejected."""
    vec = np.asarray(value, dtype=float)
    if vec.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {vec.shape}")
    if np.isnan(vec).any() or (finite and not np.isfinite(vec).all()):
        raise ValueError(f"{name} must be {'finite' if finite else 'free of NaN'}")
    return vec


def _violation(values: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Componentwise violation of lower <= values <= upper (>= 0)."""
    return np.maximum(np.maximum(lower - values, values - upper), 0.0)


class _LevelQP:
    """The proxsuite QP of one level, built once and then only updated with vectors."""

    def __init__(self, H: np.ndarray, C: np.ndarray, settings: LexSettings) -> None:
        n, m = H.shape[0], C.shape[0]
        self.qp = _PQP.dense.QP(n, 0, m)
        s = self.qp.settings
        s.eps_abs = settings.eps_abs
        s.eps_rel = 0.0
        s.max_iter = settings.max_iter
        s.verbose = False
        s.initial_guess = _PQP.InitialGuess.WARM_START
        self.H = H
        self.C = C
        self.n, self.m = n, m
        self._initialised = False
        self._x0 = np.zeros(n)
        self._dual = np.zeros(m)
        self._empty = np.zeros(0)

    def solve(
        self,
        g: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        x0: np.ndarray | None = None,
        hint: list[tuple[int, int]] | None = None,
    ) -> tuple[np.ndarray, bool, int]:
        """Solve from the warm start ``x0`` (default 0); returns (x, converged, iterations)."""
        if not self._initialised:
            self.qp.init(self.H, g, None, None, self.C, lower, upper)
            self._initialised = True
        else:
            self.qp.update(g=g, l=lower, u=upper, update_preconditioner=False)
        self.qp.solve(self._x0 if x0 is None else x0, self._empty, self._dual)
        res = self.qp.results
        converged = res.info.status == _PQP.QPSolverOutput.PROXQP_SOLVED
        x = np.array(res.x)
        if converged and np.all(np.isfinite(res.z)):
            self._dual = np.array(res.z)
        else:
            self._dual = np.zeros(self.m)
        return x, converged, int(res.info.iter)


class _ActiveSetLevelQP:
    """A level's QP solved by the exact active-set method, warm-started with its working set."""

    def __init__(self, H: np.ndarray, C: np.ndarray, settings: LexSettings) -> None:
        self.H, self.C = H, C
        self.n, self.m = H.shape[0], C.shape[0]
        self.max_iter = max(settings.max_iter, 4 * (self.n + self.m))
        self.working_set: list[tuple[int, int]] = []
        self.cache: dict = {}

    def solve(
        self,
        g: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        x0: np.ndarray | None = None,
        hint: list[tuple[int, int]] | None = None,
    ) -> tuple[np.ndarray, bool, int]:
        """Solve from the feasible ``x0`` (default 0); returns (x, converged, iterations).

        The working set starts from ``hint`` (the previous level's, when it has the same rows)
        and this level's own final working set of the previous solve.
        """
        start = np.zeros(self.n) if x0 is None else x0
        ws = self.working_set if not hint else hint + self.working_set
        res = solve_active_set(self.H, g, self.C, lower, upper, start, ws, max_iter=self.max_iter,
                               cache=self.cache)
        self.working_set = res.working_set
        return res.x, res.converged, res.iterations


class _RankOneLevelQP:
    """A one-row equality task's QP, (c^T y + r0)^2 over its null space, by
    :func:`lexbus.controllers.active_set.solve_rank_one`, warm-started with its working set."""

    def __init__(self, c: np.ndarray, C: np.ndarray, settings: LexSettings) -> None:
        self.c, self.C = c, C
        self.n, self.m = C.shape[1], C.shape[0]
        self.max_iter = max(settings.max_iter, 4 * (self.n + self.m))
        self.working_set: list[tuple[int, int]] = []

    def solve(
        self,
        r0: float,
        lower: np.ndarray,
        upper: np.ndarray,
        hint: list[tuple[int, int]] | None = None,
    ) -> tuple[np.ndarray, bool, int]:
        """Solve from y = 0; returns (y, converged, iterations)."""
        ws = self.working_set if not hint else hint + self.working_set
        res = solve_rank_one(self.c, r0, self.C, lower, upper, ws, max_iter=self.max_iter)
        self.working_set = res.working_set
        return res.x, res.converged, res.iterations


def _is_rank_one(level: Level) -> bool:
    return level.kind == "equality" and level.matrix.shape[0] == 1


@dataclass
class _Chain:
    """A run of one-row equality tasks (levels start..stop-1), solved as one active set.

    Attributes:
        Z: the free space entering the run (null space of E and the tasks above).
        G: the fixed rows of the run in Z's coordinates.
        cs, M: the tasks' rows in Z's coordinates and in z.
        free, pins: per task, freedom left on entry / its row removes a dimension.
        working_set: the run's final working set of the previous solve (a warm start).
        cache: the solver's structures of G (``controllers.active_set._one_sided``).
    """

    start: int
    stop: int
    Z: np.ndarray
    G: np.ndarray
    cs: np.ndarray
    M: np.ndarray
    free: list[bool]
    pins: list[bool]
    max_iter: int
    working_set: list[tuple[int, int]] = field(default_factory=list)
    cache: dict = field(default_factory=dict)


class LexQP:
    """Lexicographic QP over one set of linear constraints (see the module docstring).

    Args:
        n: number of variables.
        eq_matrix: (p, n) hard equality rows E, or None.
        ineq_matrix: (m, n) hard inequality rows C, or None.
        levels: the priority levels, highest first.
        settings: numerical settings.

    The matrices are fixed at construction; :meth:`solve` takes only vectors.
    """

    def __init__(
        self,
        n: int,
        eq_matrix: np.ndarray | None = None,
        ineq_matrix: np.ndarray | None = None,
        levels: Sequence[Level] = (),
        settings: LexSettings | None = None,
    ) -> None:
        if n <= 0:
            raise ValueError(f"n must be positive, got {n}")
        self.n = n
        self.settings = settings or LexSettings()
        self.E = (
            np.zeros((0, n)) if eq_matrix is None else np.atleast_2d(np.asarray(eq_matrix, float))
        )
        self.C = (
            np.zeros((0, n))
            if ineq_matrix is None
            else np.atleast_2d(np.asarray(ineq_matrix, float))
        )
        for name, mat in (("eq_matrix", self.E), ("ineq_matrix", self.C)):
            if mat.ndim != 2 or mat.shape[1] != n:
                raise ValueError(f"{name} must have {n} columns, has shape {mat.shape}")
            if not np.isfinite(mat).all():
                raise ValueError(f"{name} has non-finite entries")
        self.levels = tuple(levels)
        for level in self.levels:
            if level.matrix.shape[1] != n:
                raise ValueError(f"Level {level.name!r} must have {n} columns")
        if self.settings.backend not in ("daqp", "active_set", "proxsuite"):
            raise ValueError(f"unknown backend {self.settings.backend!r}")
        self.stats = LexStats()
        self._exact: LexQP | None = None
        equality = [lv.kind == "equality" for lv in self.levels]
        mats = [lv.matrix for lv in self.levels]
        # the stacked rows of solve_stacked: E, C, then each level's (start, stop, equality)
        first = self.E.shape[0] + self.C.shape[0]
        self._spans = level_spans(first, mats, equality)
        self.n_rows = self._spans[-1][1] if self._spans else first
        if self.settings.backend == "daqp":
            self._blocks = Blocks.build(self.E, self.C, mats, equality)
            self._daqp = DaqpHierarchy(self.E, self.C, mats, equality, self.settings.daqp)
            if self.E.shape[0]:
                self._E_pinv = np.linalg.pinv(self.E)
            # E z = e is consistent for every e when E has full row rank (no check needed)
            self._E_full_rank = bool(
                np.linalg.matrix_rank(self.E) == self.E.shape[0]) if self.E.shape[0] else True
            return
        tol = self.settings.rank_tol
        # Hard equalities: particular solution via pseudo-inverse, free space Z0.
        self._E_pinv = np.linalg.pinv(self.E) if self.E.shape[0] else np.zeros((n, 0))
        Z, _ = _null_space(self.E, tol)
        # Free space entering each level, and the fixed inequality rows each level must keep.
        self._Z: list[np.ndarray] = []
        self._step_pinv: list[np.ndarray | None] = []
        self._fixed_rows: list[np.ndarray] = []  # stacked [C; M_j (ineq j < i)]
        self._Z_hard = Z
        fixed = self.C
        dims: list[int] = []
        for level in self.levels:
            dims.append(Z.shape[1])
            self._Z.append(Z)
            self._fixed_rows.append(fixed)
            if level.kind == "equality":
                MZ = level.matrix @ Z
                self._step_pinv.append(np.linalg.pinv(MZ, rcond=tol) if MZ.size else None)
                N, rank = _null_space(MZ, tol)
                Z = Z @ N
            else:
                self._step_pinv.append(None)
                fixed = np.vstack([fixed, level.matrix])
        dims.append(Z.shape[1])
        self._qps: dict[int, _LevelQP | _ActiveSetLevelQP] = {}
        self._lead_rows: tuple[np.ndarray, np.ndarray, int] | None = None  # _best_start's
        # Runs of one-row equality tasks, solved as one chain (solve_rank_one_chain).
        self._chains: dict[int, _Chain] = {}
        if self.settings.backend == "active_set" and self.settings.rank_one:
            i = 0
            while i < len(self.levels):
                j = i
                while j < len(self.levels) and _is_rank_one(self.levels[j]):
                    j += 1
                if j > i:
                    Z0 = self._Z[i]
                    M = np.vstack([lv.matrix for lv in self.levels[i:j]])
                    cs = M @ Z0
                    tiny = (np.linalg.norm(cs, axis=1)
                            <= self.settings.rank_tol * np.linalg.norm(M, axis=1))
                    cs[tiny] = 0.0  # round-off: no freedom in these tasks' directions
                    self._chains[i] = _Chain(
                        start=i,
                        stop=j,
                        Z=Z0,
                        G=self._fixed_rows[i] @ Z0,
                        cs=cs,
                        M=M,
                        free=[dims[k] > 0 for k in range(i, j)],
                        pins=[dims[k + 1] < dims[k] for k in range(i, j)],
                        max_iter=max(self.settings.max_iter, 4 * (self.n + M.shape[0])),
                    )
                i = max(j, i + 1)

    # ------------------------------------------------------------------ helpers
    def _qp(self, key: int, H_builder, C_builder) -> _LevelQP | _ActiveSetLevelQP:
        qp = self._qps.get(key)
        if qp is None:
            cls = _LevelQP if self.settings.backend == "proxsuite" else _ActiveSetLevelQP
            qp = cls(H_builder(), C_builder(), self.settings)
            self._qps[key] = qp
        return qp

    def _ineq_qp(self, key: int, Z: np.ndarray, fixed: np.ndarray, M: np.ndarray) -> _LevelQP:
        d, m = Z.shape[1], M.shape[0]

        def H() -> np.ndarray:
            h = np.zeros((d + m, d + m))
            h[d:, d:] = 2.0 * np.eye(m)
            return h

        def C() -> np.ndarray:
            MZ = M @ Z
            eye = np.eye(m)
            top = np.hstack([fixed @ Z, np.zeros((fixed.shape[0], m))])
            return np.vstack(
                [
                    top,
                    np.hstack([MZ, -eye]),  # M z - s <= hi
                    np.hstack([MZ, eye]),  # M z + s >= lo
                    np.hstack([np.zeros((m, d)), eye]),  # s >= 0
                ]
            )

        return self._qp(key, H, C)

    def _rank_one_qp(
        self, key: int, Z: np.ndarray, fixed: np.ndarray, M: np.ndarray
    ) -> _RankOneLevelQP:
        qp = self._qps.get(key)
        if qp is None:
            c = (M @ Z)[0]
            if np.linalg.norm(c) <= self.settings.rank_tol * np.linalg.norm(M):
                c = np.zeros_like(c)  # round-off: the level has no freedom left
            qp = _RankOneLevelQP(c, fixed @ Z, self.settings)
            self._qps[key] = qp
        return qp  # type: ignore[return-value]

    def _eq_qp(self, key: int, Z: np.ndarray, fixed: np.ndarray, M: np.ndarray) -> _LevelQP:
        return self._qp(key, lambda: 2.0 * (M @ Z).T @ (M @ Z), lambda: fixed @ Z)

    def reset_warm_start(self) -> None:
        """Forget what previous solves left as warm starts: the working sets of the
        active-set levels and chains, and proxsuite's duals.

        Every level's optimal *value* is unique, but its minimiser need not be: the
        minimisers can form a face (the shield's policy task fixes a_1 only; the later
        accelerations of its continuation are free within the bounds). Which point of the face
        a solve returns depends on the warm start, and in closed loop that point is the next
        step's guess, so an episode's trajectory would depend on the episodes solved before
        it (an ``MPCShield`` episode replayed after four others differed by up to 1.4 m/s^2
        in acceleration). Controllers call this at every episode start, so that an
        episode replays alike whatever ran before it.
        """
        if self.settings.backend == "daqp":
            self._daqp.reset_warm_start()
            if self._exact is not None:
                self._exact.reset_warm_start()
            return
        for chain in self._chains.values():
            chain.working_set = []
        for qp in self._qps.values():
            if isinstance(qp, _LevelQP):
                qp._dual = np.zeros(qp.m)
            else:
                qp.working_set = []

    # ------------------------------------------------------------------ solve
    def solve(
        self,
        eq_rhs: np.ndarray | None = None,
        ineq_lower: np.ndarray | None = None,
        ineq_upper: np.ndarray | None = None,
        level_data: Sequence[tuple[np.ndarray, np.ndarray] | np.ndarray] = (),
        initial_guess: np.ndarray | None = None,
        check: bool = True,
    ) -> LexSolution:
        """Solve the hierarchy for the given vectors.

        Args:
            eq_rhs: e of E z = e.
            ineq_lower, ineq_upper: l, u of l <= C z <= u (may hold +-inf).
            level_data: per level, ``(lo, hi)`` for an inequality level or ``b`` for an
                equality task.
            initial_guess: a starting point (projected onto E z = e); a feasible guess lets
                the hard level be skipped.
                Several candidates, as the rows of a 2-D array: the solver starts from the
                lexicographically least violating of them and its default point
                (:meth:`_best_start`). Also a callable returning either: the ``"daqp"``
                backend needs no start and evaluates it only when the exact path is used.
            check: validate every vector's shape and values (False: the caller builds them
                from this problem's own structure, as LexMPC and the shield do; only NaN is
                then rejected, by one test over all of them).
        """
        t0 = time.perf_counter()
        if not check:
            return self._solve(eq_rhs, ineq_lower, ineq_upper, level_data, initial_guess, t0)
        if len(level_data) != len(self.levels):
            raise ValueError(f"expected data for {len(self.levels)} levels, got {len(level_data)}")
        p_eq, mC = self.E.shape[0], self.C.shape[0]
        if eq_rhs is None and p_eq:
            raise ValueError(f"eq_rhs is required: there are {p_eq} hard equalities")
        e = np.zeros(0) if eq_rhs is None else _vector("eq_rhs", eq_rhs, p_eq, finite=True)
        lo_h = (np.full(mC, -_INF) if ineq_lower is None
                else _vector("ineq_lower", ineq_lower, mC))
        hi_h = np.full(mC, _INF) if ineq_upper is None else _vector("ineq_upper", ineq_upper, mC)
        checked: list[tuple[np.ndarray, np.ndarray] | np.ndarray] = []
        for level, data in zip(self.levels, level_data, strict=True):
            m_i = level.matrix.shape[0]
            if level.kind == "inequality":
                if not isinstance(data, (tuple, list)) or len(data) != 2:
                    raise ValueError(f"level {level.name!r}: data must be (lower, upper)")
                checked.append((_vector(f"{level.name}.lower", data[0], m_i),
                                _vector(f"{level.name}.upper", data[1], m_i)))
            else:
                # Shape here, finiteness of all targets at once below (one check, not one
                # per level: a LexP of the paper has N of them).
                vec = np.asarray(data, dtype=float)
                if vec.shape != (m_i,):
                    raise ValueError(f"{level.name}.target must have shape ({m_i},), "
                                     f"got {vec.shape}")
                checked.append(vec)
        targets = [v for lv, v in zip(self.levels, checked, strict=True)
                   if lv.kind == "equality"]
        if targets and not np.isfinite(np.concatenate(targets)).all():
            for lv, v in zip(self.levels, checked, strict=True):
                if lv.kind == "equality":
                    _vector(f"{lv.name}.target", v, v.size, finite=True)  # raises, naming it
        return self._solve(e, lo_h, hi_h, checked, initial_guess, t0)

    def solve_stacked(self, lower: np.ndarray, upper: np.ndarray,
                      initial_guess: Any = None) -> LexSolution:
        """:meth:`solve` with every row's bounds stacked in one pair of vectors (no checks
        but NaN): the rows of E (lower = upper = e), of C, then each level's (an equality
        task's lower = upper = b), :attr:`n_rows` in all. The fast path of callers that build
        the vectors from the problem's own structure (``LexMPC``); ``initial_guess`` as in
        :meth:`solve`."""
        t0 = time.perf_counter()
        if lower.shape != (self.n_rows,) or upper.shape != (self.n_rows,):
            raise ValueError(f"lower and upper must have shape ({self.n_rows},), got "
                             f"{lower.shape} and {upper.shape}")
        if self.settings.backend == "daqp":
            return self._solve_daqp_stacked(lower, upper, initial_guess, t0)
        return self._solve(*self._unstack(lower, upper), initial_guess, t0)

    def _unstack(self, lower: np.ndarray, upper: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[Any]]:
        """(e, ineq_lower, ineq_upper, level_data) of stacked bounds (:meth:`solve_stacked`)."""
        p, mC = self.E.shape[0], self.C.shape[0]
        data: list[Any] = [lower[a:b] if eq else (lower[a:b], upper[a:b])
                           for a, b, eq in self._spans]
        return lower[:p], lower[p:p + mC], upper[p:p + mC], data

    def _hard_vectors(self, e: np.ndarray | None, lo_h: np.ndarray | None,
                      hi_h: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """e, lo_h, hi_h with None as no rows of E z = e and no bound on the rows of C."""
        mC = self.C.shape[0]
        return (np.zeros(0) if e is None else e, np.full(mC, -_INF) if lo_h is None else lo_h,
                np.full(mC, _INF) if hi_h is None else hi_h)

    def _equality_point(self, e: np.ndarray) -> np.ndarray:
        """The least-norm z with E z = e (E has rows); ValueError when there is none (the hard
        equalities are inconsistent, beyond 1e-8 (1 + |e|_max))."""
        z = self._E_pinv @ e
        if np.max(np.abs(self.E @ z - e), initial=0.0) > 1e-8 * (1 + np.max(np.abs(e))):
            raise ValueError("hard equality constraints are inconsistent")
        return z

    def _solve(
        self,
        e: np.ndarray | None,
        lo_h: np.ndarray | None,
        hi_h: np.ndarray | None,
        level_data: Sequence[tuple[np.ndarray, np.ndarray] | np.ndarray],
        initial_guess: np.ndarray | None,
        t0: float,
    ) -> LexSolution:
        """:meth:`solve` after its input checks (vectors of the right shapes)."""
        e, lo_h, hi_h = self._hard_vectors(e, lo_h, hi_h)
        if self.settings.backend == "daqp":
            return self._solve_daqp(e, lo_h, hi_h, level_data, initial_guess, t0)
        if callable(initial_guess):
            initial_guess = initial_guess()
        st = self.settings
        mC = self.C.shape[0]
        if np.isnan(e).any() or np.isnan(lo_h).any() or np.isnan(hi_h).any():
            raise ValueError("eq_rhs, ineq_lower and ineq_upper must be free of NaN")
        # Particular point on E z = e, moved towards the initial guess within the free space.
        z = self._equality_point(e) if e.size else np.zeros(self.n)
        if initial_guess is not None:
            guess = np.asarray(initial_guess, float)
            if guess.ndim == 2 and guess.shape[0] and guess.shape[1] == self.n:
                if not np.all(np.isfinite(guess)):
                    raise ValueError("initial_guess candidates must be finite")
                z = self._best_start(z, guess, lo_h, hi_h, level_data)
            elif guess.shape != (self.n,) or not np.all(np.isfinite(guess)):
                raise ValueError(f"initial_guess must be a finite vector of length {self.n}")
            else:
                Zh = self._Z_hard
                z = z + Zh @ (Zh.T @ (guess - z))
        status = "optimal"
        qp_solves = 0
        results: list[LevelResult] = []

        # ---- level 0: hard inequalities (least violation if infeasible)
        band = st.band
        if mC:
            viol = _violation(self.C @ z, lo_h, hi_h)
            if np.max(viol) > st.skip_tol:
                qp = self._ineq_qp(-1, self._Z_hard, np.zeros((0, self.n)), self.C)
                z, viol, _, ok, _ = self._solve_ineq(
                    qp,
                    z,
                    self._Z_hard,
                    np.zeros((0, self.n)),
                    np.zeros(0),
                    np.zeros(0),
                    self.C,
                    lo_h,
                    hi_h,
                )
                qp_solves += 1
                if not ok:
                    status = "inaccurate"
            if np.max(viol, initial=0.0) > st.accept_tol:
                status = "infeasible"
            fixed_lo = [lo_h - viol - band]
            fixed_hi = [hi_h + viol + band]
            hard_violation = viol
        else:
            fixed_lo, fixed_hi, hard_violation = [np.zeros(0)], [np.zeros(0)], np.zeros(0)

        # ---- the levels
        hint: list[tuple[int, int]] | None = None  # working set of the last equality-level QP
        hint_rows: np.ndarray | None = None  # ... and the rows it refers to
        skip_until = 0
        for i, (level, data) in enumerate(zip(self.levels, level_data, strict=True)):
            if i < skip_until:
                continue
            chain = self._chains.get(i)
            if chain is not None:
                flo = np.concatenate(fixed_lo)
                fhi = np.concatenate(fixed_hi)
                done = self._solve_chain(chain, z, flo, fhi, level_data, hint, hint_rows)
                if done is not None:
                    z, chain_results, ok, solves = done
                    results.extend(chain_results)
                    qp_solves += solves
                    if solves:
                        hint, hint_rows = chain.working_set, self._fixed_rows[i]
                    if not ok and status == "optimal":
                        status = "inaccurate"
                    skip_until = chain.stop
                    continue
            Z = self._Z[i]
            d = Z.shape[1]
            fixed = self._fixed_rows[i]
            flo = np.concatenate(fixed_lo)
            fhi = np.concatenate(fixed_hi)
            M = level.matrix
            if level.kind == "inequality":
                lo, hi = data
                viol = _violation(M @ z, lo, hi)
                how: str = "skip"
                iters = 0
                if np.max(viol, initial=0.0) > st.skip_tol and d > 0:
                    qp = self._ineq_qp(i, Z, fixed, M)
                    z, viol, iters, ok, accepted = self._solve_ineq(
                        qp, z, Z, fixed, flo, fhi, M, lo, hi
                    )
                    qp_solves += 1
                    how = "qp" if accepted else "rejected"
                    if not ok and status == "optimal":
                        status = "inaccurate"
                fixed_lo.append(lo - viol - band)
                fixed_hi.append(hi + viol + band)
                results.append(LevelResult(level.name, float(viol @ viol), viol, how, iters))
            else:
                b = data
                r = M @ z - b
                how = "skip"
                iters = 0
                if (st.rank_one and st.backend == "active_set" and M.shape[0] == 1 and d > 0
                        and abs(r[0]) > st.skip_tol):
                    qp = self._rank_one_qp(i, Z, fixed, M)
                    Rz = fixed @ z
                    y, ok, iters = qp.solve(
                        float(r[0]), flo - Rz, fhi - Rz, hint=hint if hint_rows is fixed else None
                    )
                    hint, hint_rows = qp.working_set, fixed
                    qp_solves += 1
                    z_new = z + Z @ y
                    r_new = M @ z_new - b
                    feasible = (
                        np.max(_violation(fixed @ z_new, flo, fhi), initial=0.0) <= st.accept_tol
                    )
                    if feasible and np.all(np.isfinite(z_new)) and r_new @ r_new <= r @ r + 1e-12:
                        z, r, how = z_new, r_new, "qp"
                    else:
                        how = "rejected"
                    if not (ok and feasible) and status == "optimal":
                        status = "inaccurate"
                elif np.max(np.abs(r), initial=0.0) > st.skip_tol and d > 0:
                    pinv = self._step_pinv[i]
                    step = -(Z @ (pinv @ r))
                    z_try = z + step
                    r_try = M @ z_try - b
                    if (
                        np.max(_violation(fixed @ z_try, flo, fhi), initial=0.0) <= st.band
                        and r_try @ r_try <= r @ r
                    ):
                        z, r, how = z_try, r_try, "step"
                    else:
                        qp = self._eq_qp(i, Z, fixed, M)
                        MZ = M @ Z
                        g = 2.0 * MZ.T @ r
                        Rz = fixed @ z
                        y, ok, iters = qp.solve(
                            g, flo - Rz, fhi - Rz, hint=hint if hint_rows is fixed else None
                        )
                        hint, hint_rows = getattr(qp, "working_set", None), fixed
                        qp_solves += 1
                        z_new = z + Z @ y
                        r_new = M @ z_new - b
                        feasible = (
                            np.max(_violation(fixed @ z_new, flo, fhi), initial=0.0)
                            <= st.accept_tol
                        )
                        if (
                            feasible
                            and np.all(np.isfinite(z_new))
                            and r_new @ r_new <= r @ r + 1e-12
                        ):
                            z, r, how = z_new, r_new, "qp"
                        else:
                            how = "rejected"
                        if not (ok and feasible) and status == "optimal":
                            status = "inaccurate"
                results.append(LevelResult(level.name, float(r @ r), r, how, iters))

        if mC:
            hard_violation = _violation(self.C @ z, lo_h, hi_h)
        return LexSolution(
            z=z,
            status=status,
            hard_violation=hard_violation,
            levels=results,
            qp_solves=qp_solves,
            solve_time=time.perf_counter() - t0,
        )

    def _exact_solver(self) -> LexQP:
        """The exact active-set LexQP of the same hierarchy (built at its first use)."""
        if self._exact is None:
            exact = replace(self.settings, backend="active_set")
            self._exact = LexQP(self.n, self.E, self.C, self.levels, exact)
        return self._exact

    def _solve_daqp(self, e: np.ndarray, lo_h: np.ndarray, hi_h: np.ndarray,
                    level_data: Sequence[tuple[np.ndarray, np.ndarray] | np.ndarray],
                    initial_guess: np.ndarray | None, t0: float) -> LexSolution:
        """The ``"daqp"`` backend (:meth:`_solve`'s vectors, None replaced): DAQP's hierarchy,
        polished and certified; the exact path when the certificate fails
        (:mod:`lexbus.controllers.certificate`)."""
        lows, highs = [e, lo_h], [e, hi_h]
        for level, data in zip(self.levels, level_data, strict=True):
            if level.kind == "inequality":
                lows.append(data[0])
                highs.append(data[1])
            else:
                lows.append(data)
                highs.append(data)
        return self._solve_daqp_stacked(np.concatenate(lows), np.concatenate(highs),
                                        initial_guess, t0)

    def _solve_daqp_stacked(self, lower: np.ndarray, upper: np.ndarray, initial_guess: Any,
                            t0: float) -> LexSolution:
        """The ``"daqp"`` backend on stacked bounds (:meth:`solve_stacked`)."""
        if np.isnan(lower).any() or np.isnan(upper).any():
            raise ValueError("eq_rhs, ineq_lower, ineq_upper and level data must be free of NaN")
        p = self.E.shape[0]
        if p and not self._E_full_rank:
            self._equality_point(lower[:p])  # raises if E z = e has no solution
        if initial_guess is not None and not callable(initial_guess):
            guess = np.asarray(initial_guess, float)
            if not (guess.shape == (self.n,) or (guess.ndim == 2 and guess.shape[1] == self.n)) \
                    or not np.all(np.isfinite(guess)):
                raise ValueError(f"initial_guess must be a finite vector of length {self.n} "
                                 "or rows of candidates")
        res = self._daqp.solve(lower, upper)
        stats = self.stats
        if res.z is not None:
            cs = self.settings.certificate
            scale = bound_scale(lower, upper)
            z = polish(self._blocks, res.z, lower, upper, res.relaxed, cs, scale)
            if z is not None:
                cert = certify(self._blocks, z, lower, upper, res.relaxed, cs, scale)
                stats.nnls += cert.nnls
                if cert.ok:
                    stats.certified += 1
                    return self._daqp_solution(z, cert, res.relaxed, res.iterations, t0)
        else:
            stats.daqp_failed += 1
        stats.fallback += 1
        if callable(initial_guess):
            initial_guess = initial_guess()
        sol = self._exact_solver()._solve(*self._unstack(lower, upper), initial_guess, t0)
        sol.solve_time = time.perf_counter() - t0
        return sol

    def _daqp_solution(self, z: np.ndarray, cert: Certificate, relaxed: bool, iterations: int,
                       t0: float) -> LexSolution:
        """A certified DAQP result as a :class:`LexSolution`."""
        skip = 1 if relaxed and self.C.shape[0] else 0
        hard_violation = cert.hard_violation
        status = ("infeasible" if np.max(hard_violation, initial=0.0) > self.settings.accept_tol
                  else "optimal")
        values, viols = cert.values, cert.violations
        results = [LevelResult(level.name, values[i + skip], viols[i + skip], "daqp",
                               iterations)
                   for i, level in enumerate(self.levels)]
        return LexSolution(z=z, status=status, hard_violation=hard_violation, levels=results,
                           qp_solves=1, solve_time=time.perf_counter() - t0)

    def _best_start(
        self,
        z: np.ndarray,
        guesses: np.ndarray,
        lo_h: np.ndarray,
        hi_h: np.ndarray,
        level_data: Sequence[tuple[np.ndarray, np.ndarray] | np.ndarray],
    ) -> np.ndarray:
        """The start among the default point z and the guesses (projected onto E z = e) that
        is lexicographically least violating: hard inequalities first, then each inequality
        level up to the first equality task (sums of squared violations, a level met up to
        ``skip_tol`` counts as 0). Ties keep the earlier candidate (z first).

        A start without violation lets those levels be skipped without any QP; the solution
        does not depend on the start (each level's optimal violation is unique and fixed).
        """
        Zh = self._Z_hard
        cands = np.vstack([z, z + ((guesses - z) @ Zh) @ Zh.T])
        if self._lead_rows is None:
            # The hard rows and the inequality levels before the first equality task, stacked
            # once: one product and one violation for all of them and all candidates.
            mats, n_levels = [self.C], 0
            for level in self.levels:
                if level.kind != "inequality":
                    break
                mats.append(level.matrix)
                n_levels += 1
            sizes = np.array([mat.shape[0] for mat in mats])
            starts = (np.cumsum(sizes) - sizes)[sizes > 0]  # blocks without rows score 0
            self._lead_rows = (np.vstack(mats), starts.astype(np.intp), n_levels)
        rows, starts, n_levels = self._lead_rows
        if not starts.size:
            return z
        lo_parts, hi_parts = [lo_h], [hi_h]
        for data in level_data[:n_levels]:
            lo_parts.append(data[0])
            hi_parts.append(data[1])
        V = cands @ rows.T
        viol = np.maximum(np.maximum(np.concatenate(lo_parts) - V, V - np.concatenate(hi_parts)),
                          0.0)
        sq = np.add.reduceat(viol * viol, starts, axis=1)
        sq[np.maximum.reduceat(viol, starts, axis=1) <= self.settings.skip_tol] = 0.0
        best = int(np.lexsort(sq.T[::-1])[0])
        return cands[best]

    def _solve_chain(
        self,
        chain: _Chain,
        z: np.ndarray,
        flo: np.ndarray,
        fhi: np.ndarray,
        level_data: Sequence[np.ndarray],
        hint: list[tuple[int, int]] | None,
        hint_rows: np.ndarray | None,
    ) -> tuple[np.ndarray, list[LevelResult], bool, int] | None:
        """A run of one-row equality tasks as one active set (``solve_rank_one_chain``).

        The result is checked like every QP result (finite, fixed rows within their bands,
        no task degraded); None if it fails the check, and the caller then solves the tasks
        one by one.
        """
        st = self.settings
        i0, i1 = chain.start, chain.stop
        fixed = self._fixed_rows[i0]
        b = np.concatenate([level_data[k] for k in range(i0, i1)])
        r_start = chain.M @ z - b
        if not np.any(np.abs(r_start) > st.skip_tol):
            results = [
                LevelResult(self.levels[k].name, float(r_start[k - i0] ** 2),
                            r_start[k - i0 : k - i0 + 1], "skip", 0)
                for k in range(i0, i1)
            ]
            return z, results, True, 0
        Rz = fixed @ z
        ws = chain.working_set
        if hint and hint_rows is fixed:
            ws = hint + ws
        res = solve_rank_one_chain(
            chain.cs, r_start, chain.G, flo - Rz, fhi - Rz, chain.free, chain.pins, ws,
            skip_tol=st.skip_tol, max_iter=chain.max_iter, cache=chain.cache,
        )
        z_new = z + chain.Z @ res.y
        r_new = chain.M @ z_new - b
        if not (
            np.all(np.isfinite(z_new))
            and np.max(_violation(fixed @ z_new, flo, fhi), initial=0.0) <= st.accept_tol
        ):
            chain.working_set = []
            return None
        # No task may end worse than it started (after the tasks above): each one only
        # improves on its own residual.
        if np.any(r_new**2 > res.start_residuals**2 + 1e-12):
            chain.working_set = []
            return None
        chain.working_set = res.working_set
        results = [
            LevelResult(
                self.levels[k].name,
                float(r_new[k - i0] ** 2),
                r_new[k - i0 : k - i0 + 1],
                "qp" if res.solved[k - i0] else "skip",
                res.iterations[k - i0],
            )
            for k in range(i0, i1)
        ]
        return z_new, results, res.converged, sum(res.solved)

    def _solve_ineq(
        self,
        qp: _LevelQP,
        z: np.ndarray,
        Z: np.ndarray,
        fixed: np.ndarray,
        flo: np.ndarray,
        fhi: np.ndarray,
        M: np.ndarray,
        lo: np.ndarray,
        hi: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, int, bool, bool]:
        """One inequality level: minimise ||s||^2, lo - s <= M z <= hi + s, within the bands.

        Returns (z, violation at z, iterations, converged-and-feasible, accepted).
        """
        st = self.settings
        d, m = Z.shape[1], M.shape[0]
        Rz = fixed @ z
        Mz = M @ z
        viol0 = _violation(Mz, lo, hi)
        lower = np.concatenate([flo - Rz, np.full(m, -_INF), lo - Mz, np.zeros(m)])
        upper = np.concatenate([fhi - Rz, hi - Mz, np.full(m, _INF), np.full(m, _INF)])
        x0 = np.concatenate([np.zeros(d), viol0])
        # Start with every slack row pinned: s_i at its row's violation (the violated side's
        # row "M z -/+ s" at its bound) or s_i >= 0 at 0. These m rows are active at x0 and
        # independent (one per s_i), so the first step is already the least-squares step of
        # the violated rows over the free space instead of m single-row additions.
        nf = fixed.shape[0]
        upper_side = Mz - hi
        hint = [
            (nf + i, 1) if upper_side[i] > 0.0 and viol0[i] > 0.0
            else (nf + m + i, -1) if viol0[i] > 0.0
            else (nf + 2 * m + i, -1)
            for i in range(m)
        ]
        x, ok, iters = qp.solve(np.zeros(d + m), lower, upper, x0, hint)
        z_new = z + Z @ x[:d]
        viol_new = _violation(M @ z_new, lo, hi)
        feasible = (
            np.all(np.isfinite(z_new))
            and np.max(_violation(fixed @ z_new, flo, fhi), initial=0.0) <= st.accept_tol
        )
        if feasible and viol_new @ viol_new <= viol0 @ viol0 + 1e-12:
            return z_new, viol_new, iters, ok, True
        return z, viol0, iters, False, False
