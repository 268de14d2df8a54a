"""Solvers of one grid's rescaled QP (11) (:class:`lexbus.controllers.weighted_qp.WeightedQP`).

Both solve with the vectors (f, bupper, blower) of a plan, written into their ``data`` by
``WeightedQP.fill`` in the QP's layout (a simple bound on every variable first, then the
general rows, the equality v_K = 0 among them), and return (z, lambda, status), the
multipliers in that layout with the sign convention H z + f + [I; A]' lambda = 0,
lambda_i >= 0 on an upper bound and <= 0 on a lower one.

* :class:`DaqpSolver` (the default): one ``daqp.Model`` per grid, set up once with the
  explicit positive definite H; per plan only the vectors are updated, and the dual
  active-set method starts from the previous plan's working set (``cold=True``: from the
  equality alone).
* :class:`ProxsuiteSolver`: proxsuite's dense QP (every bound a general row), for reference.
"""

from __future__ import annotations

from typing import Any

import daqp
import numpy as np

from lexbus.controllers.weighted_qp import NO_BOUND, WeightedQP

#: statuses of :meth:`DaqpSolver.solve` / :meth:`ProxsuiteSolver.solve`
SOLVED, INFEASIBLE, FAILED = "solved", "infeasible", "failed"

#: DAQP's exit flags: 1 optimal, 2 soft optimal (no soft rows here), -1 primal infeasible
_DAQP_OK = (1, 2)
_DAQP_INFEASIBLE = -1


class DaqpSolver:
    """A warm-started DAQP model of one grid's QP.

    Args:
        qp: the grid's QP.
        settings: DAQP settings (``primal_tol``, ``iter_limit``, ...), applied at setup.

    Attributes:
        data: the vectors of the next solve, written by ``qp.fill`` (owned here: DAQP reads
            f, bupper, blower from this same memory at every call).
    """

    def __init__(self, qp: WeightedQP, settings: dict[str, Any]) -> None:
        self.qp = qp
        self.settings = dict(settings)
        self.model = daqp.Model()
        self.data = np.zeros(qp.n_data)
        self._f, self._bu, self._bl = qp.split(self.data)
        self._set_up = False

    def reset_warm_start(self) -> None:
        """Solve next as a new model does (set up anew, from the equality alone): an episode
        then replays bit for bit whatever ran before it."""
        self.model = daqp.Model()
        self._set_up = False

    def solve(self, cold: bool = False) -> tuple[np.ndarray, np.ndarray, str]:
        """(z, lambda, status) of the QP with the vectors in :attr:`data`; status ``SOLVED``,
        ``INFEASIBLE`` (DAQP proved the hard set empty) or ``FAILED``. Warm-started from the
        previous solve's working set unless cold (from the equality alone)."""
        model, qp = self.model, self.qp
        if not self._set_up:
            if model.setup(qp.H, self._f, qp.A, self._bu, self._bl, qp.sense)[0] < 0:
                return np.full(qp.nz, np.nan), np.zeros(qp.m), FAILED
            model.settings = self.settings
            self._set_up = True
        elif cold:
            model.update(f=self._f, bupper=self._bu, blower=self._bl, sense=qp.sense)
        else:
            model.update(f=self._f, bupper=self._bu, blower=self._bl)
        z, _, flag, info = model.solve()
        if flag in _DAQP_OK:
            return z, info["lam"], SOLVED
        return z, info["lam"], INFEASIBLE if flag == _DAQP_INFEASIBLE else FAILED


class ProxsuiteSolver:
    """proxsuite's dense QP on one grid's QP (reference backend; bounds as general rows).

    Args:
        qp: the grid's QP.
        eps_abs: proxsuite's absolute KKT accuracy.
        max_iter: its bound on (outer) iterations.
    """

    def __init__(self, qp: WeightedQP, eps_abs: float, max_iter: int) -> None:
        import proxsuite

        pqp = proxsuite.proxqp
        self.qp = qp
        self.data = np.zeros(qp.n_data)
        self._rows = r = np.flatnonzero(np.arange(qp.m) != qp.eq_row)
        # owned, contiguous copies (proxsuite's bindings crashed on views)
        self._A_eq = qp.A_all[qp.eq_row : qp.eq_row + 1].copy()
        self._C = qp.A_all[r].copy()
        self._pqp = pqp
        self.solver = s = pqp.dense.QP(qp.nz, 1, qp.m - 1, False, pqp.dense.HessianType.Dense,
                                       pqp.dense.DenseBackend.PrimalDualLDLT)
        s.settings.eps_abs = eps_abs
        s.settings.eps_rel = 0.0
        s.settings.max_iter = max_iter
        s.settings.verbose = False
        # proxsuite's infeasibility detection flags feasible problems of this family: off.
        s.settings.eps_primal_inf = 1e-300
        s.settings.eps_dual_inf = 1e-300
        self._set_up = False

    def reset_warm_start(self) -> None:
        """As :meth:`DaqpSolver.reset_warm_start` (initialised anew)."""
        self._set_up = False

    def solve(self, cold: bool = False) -> tuple[np.ndarray, np.ndarray, str]:
        """As :meth:`DaqpSolver.solve` (``INFEASIBLE`` is never reported: proxsuite's flag is
        unreliable here; a failed check leaves it to the fallback)."""
        qp, s, r = self.qp, self.solver, self._rows
        f, bu, bl = (v.copy() for v in qp.split(self.data))
        b = bu[qp.eq_row : qp.eq_row + 1].copy()
        u = np.where(bu[r] >= NO_BOUND, np.inf, bu[r])
        lo = np.where(bl[r] <= -NO_BOUND, -np.inf, bl[r])
        guess = self._pqp.InitialGuess
        if not self._set_up:
            s.init(qp.H, f, self._A_eq, b, self._C, lo, u)
            self._set_up = cold = True  # (a warm start without a previous result crashes)
        else:
            s.update(g=f, b=b, l=lo, u=u, update_preconditioner=False)
        s.settings.initial_guess = (guess.NO_INITIAL_GUESS if cold
                                    else guess.WARM_START_WITH_PREVIOUS_RESULT)
        s.solve()
        res = s.results
        lam = np.empty(qp.m)
        lam[r] = res.z
        lam[qp.eq_row] = res.y[0]
        return res.x.copy(), lam, SOLVED
