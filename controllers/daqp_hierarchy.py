"""A lexicographic QP hierarchy as one DAQP call (the fast path of :class:`LexQP`).

DAQP (Arnström, Bemporad, Axehill: a dual active-set QP solver in C) solves a prioritised
hierarchy of soft constraints in one call: the rows of its constraint matrix are grouped by
``break_points``; the first group is hard, and each following group is a level whose squared
violation is minimised and then fixed before the next group is considered. A
:class:`~lexbus.controllers.lexqp.LexQP` maps onto it directly:

    group 0 (hard)    E z = e  (DAQP equality rows), l <= C z <= u
    group i (level i) lo_i <= M_i z <= hi_i  (soft)   or   M_i z = b_i  (soft equality)

DAQP needs a positive definite Hessian: the identity is the regulariser (each level's QP is
min 1/2 |z|^2 + violation^2 / (2 rho_soft); with ``rho_soft`` = 1e-6 the regularisation moves
the result by ~1e-6, which :func:`lexbus.controllers.certificate.polish` removes). The soft
weights are set uniform (rho_l = rho_u = rho_soft on every row) before the first vector
update, so that every row's violation counts in the problem's own units, as in (3), (8), (10).

When the hard rows are inconsistent (an obstacle closer than any admissible stop), DAQP
reports the hard group infeasible (any exit flag other than 1 or 2 is treated alike);
:class:`DaqpHierarchy` then solves a second model in which
C's rows form a soft level 0 of their own (least violation first, as ``LexQP`` defines an
infeasible hard set). Both models are built once, from the matrices only; a solve passes new
bound vectors (``update``), and DAQP starts from the working set of its previous solve.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import daqp
import numpy as np

#: DAQP's flags: a row's kind in ``sense`` and the solver's infinity.
_EQUALITY, _SOFT = 5, 8
_DAQP_INF = 1e30
#: DAQP exit flags: 1 optimal, 2 optimal with violated soft rows (any other: not solved).
_OK_FLAGS = (1, 2)


@dataclass(frozen=True)
class DaqpSettings:
    """DAQP settings of the hierarchy.

    Attributes:
        rho_soft: reciprocal weight of a soft row's squared violation against the identity
            regulariser (smaller values were measured to give wrong plans).
        iter_limit: DAQP's iteration bound per call.
    """

    rho_soft: float = 1e-6
    iter_limit: int = 2000


@dataclass
class DaqpResult:
    """Outcome of one hierarchy solve.

    Attributes:
        z: DAQP's point (None when DAQP failed).
        relaxed: True when the hard inequality rows had to be relaxed (infeasible hard set).
        flag: DAQP's exit flag of the last call.
        iterations: DAQP's iterations of the last call.
    """

    z: np.ndarray | None
    relaxed: bool
    flag: int
    iterations: int


class _Model:
    """One DAQP model of the hierarchy (hard C rows either hard or a soft level 0)."""

    def __init__(self, A: np.ndarray, sense: np.ndarray, break_points: np.ndarray,
                 settings: DaqpSettings) -> None:
        n, m = A.shape[1], A.shape[0]
        self.A, self.sense, self.break_points = A, sense, break_points
        self.settings = settings
        self.n, self.m = n, m
        self.model: daqp.Model | None = None
        self._H = np.eye(n)
        self._f = np.zeros(n)

    def solve(self, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray | None, int, int]:
        """DAQP's point for these bounds, its exit flag and iterations (None: setup failed)."""
        if self.model is None:
            model = daqp.Model()
            flag, _ = model.setup(self._H, self._f, self.A, upper, lower, self.sense.copy(),
                                  self.break_points)
            if flag < 0:
                return None, int(flag), 0
            model.settings = {"rho_soft": self.settings.rho_soft,
                              "iter_limit": self.settings.iter_limit}
            rho = np.full(self.m, self.settings.rho_soft)
            model.soft_weights(rho_l=rho, rho_u=rho)
            self.model = model
            model.update(bupper=upper, blower=lower, sense=self.sense.copy())
        else:
            self.model.update(bupper=upper, blower=lower)
        x, _, flag, info = self.model.solve()
        return np.asarray(x, dtype=float), int(flag), int(info["iterations"])

    def reset(self) -> None:
        """Forget the working set (the next solve starts from scratch)."""
        if self.model is not None:
            self.model.update(sense=self.sense.copy())

    def __getstate__(self) -> dict:
        """Copies and pickles leave DAQP's model out (it cannot be copied): the copy sets up
        its own at its first solve, from an empty working set (the results are certified and
        polished, so they agree with the original's to round-off)."""
        state = self.__dict__.copy()
        state["model"] = None
        return state


class DaqpHierarchy:
    """The hierarchy E z = e, l <= C z <= u, then ``levels`` as DAQP models (built lazily).

    Args:
        E: (p, n) hard equality rows.
        C: (mC, n) hard inequality rows.
        level_matrices: each level's rows, highest priority first.
        equality: per level, True for an equality task (M z = b), False for an inequality
            level (lo <= M z <= hi).
        settings: DAQP settings.
    """

    def __init__(self, E: np.ndarray, C: np.ndarray, level_matrices: Sequence[np.ndarray],
                 equality: Sequence[bool], settings: DaqpSettings | None = None) -> None:
        self.settings = settings or DaqpSettings()
        p, mC = E.shape[0], C.shape[0]
        sizes = [M.shape[0] for M in level_matrices]
        self.A = np.ascontiguousarray(np.vstack([E, C, *level_matrices]), dtype=float)
        level_sense = np.concatenate(
            [np.full(s, _SOFT + (_EQUALITY if eq else 0), dtype=np.int32)
             for s, eq in zip(sizes, equality, strict=True)] or [np.zeros(0, np.int32)])
        ends = np.cumsum(sizes).astype(np.int32)
        hard_sense = np.concatenate([np.full(p, _EQUALITY, np.int32), np.zeros(mC, np.int32)])
        self._hard = _Model(self.A, np.concatenate([hard_sense, level_sense]),
                            np.concatenate([[p + mC], p + mC + ends]).astype(np.int32),
                            self.settings)
        relaxed_sense = np.concatenate([np.full(p, _EQUALITY, np.int32),
                                        np.full(mC, _SOFT, np.int32), level_sense])
        bps = np.concatenate([[p], [p + mC], p + mC + ends]) if mC else \
            np.concatenate([[p], p + ends])
        self._relaxed = _Model(self.A, relaxed_sense, bps.astype(np.int32), self.settings)
        self.mC = mC

    def solve(self, lower: np.ndarray, upper: np.ndarray) -> DaqpResult:
        """Solve for the stacked bounds of all rows (E's rows with lower = upper = e).

        Infinite bounds are allowed (mapped to DAQP's 1e30).
        """
        lo = np.maximum(lower, -_DAQP_INF)
        hi = np.minimum(upper, _DAQP_INF)
        x, flag, iters = self._hard.solve(lo, hi)
        if x is None:
            return DaqpResult(None, False, flag, iters)
        if flag in _OK_FLAGS:
            return DaqpResult(x, False, flag, iters)
        if self.mC:  # -1 (or 3 in a hierarchy): the hard rows are inconsistent
            x, flag, iters = self._relaxed.solve(lo, hi)
            if x is not None and flag in _OK_FLAGS:
                return DaqpResult(x, True, flag, iters)
        self._hard.reset()
        return DaqpResult(None, False, flag, iters)

    def reset_warm_start(self) -> None:
        """Forget DAQP's working sets."""
        self._hard.reset()
        self._relaxed.reset()
