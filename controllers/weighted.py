"""The paper's single weighted QP (11) (Sec. V) as a planner and a policy: :class:`WeightedMPC`.

Each plan is one solve of (11), rescaled (:mod:`lexbus.controllers.weighted_qp`: the penalty
weights alpha, beta divided by a common factor, which keeps the minimiser above the exact-penalty
threshold), by a warm-started DAQP model of the plan's interval grid
(:mod:`lexbus.controllers.daqp_qp`; ``WeightedSettings.backend = "proxsuite"`` for reference).
The result is then

1. checked: the KKT conditions of the rescaled QP from the problem's own data (every row's
   bounds, stationarity, the multipliers' signs and complementarity:
   :meth:`~lexbus.controllers.weighted_qp.WeightedQP.kkt_ok`); a result that fails is solved
   again from an empty working set;
2. certified for (11) itself (:class:`~lexbus.controllers.weighted_qp.PenaltyCertificate`: the
   KKT point of its active set does not move as the penalty scale grows to the paper's, and the
   multipliers keep their signs there): status ``"optimal"``, otherwise ``"inaccurate"`` (the
   rescaled QP's minimiser, which meets the hard constraints).

If no attempt gives a checked result, a finite one that meets the hard constraints (|a| <=
a_max, speed bounds, v_K = 0) within ``feasibility_tol`` is returned as ``"inaccurate"``; else
the plan is :class:`lexbus.controllers.mpc.LexMPC` ``"strict"``'s (10), which has the same hard
set and returns the least-violating plan when it is infeasible: status ``"infeasible"`` (hard set
infeasible, e.g. an initial deceleration the bound v >= 0 cannot absorb) or ``"fallback"``.
``plan.policy`` is ``"weighted"`` in every case.

Memory is bounded: the per-grid objects (QP data, solver, certificate cache; one per distinct
first interval and actuator limits; ~0.3 MB each, and at most ~0.4 MB more with a full
certificate cache) live in a least-recently-used cache of at most
``WeightedSettings.max_grids`` grids.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np

from lexbus.bus_env.checks import require_choice, require_finite, require_int
from lexbus.bus_env.params import BusParams
from lexbus.controllers.closed_loop import ClosedLoopMPC, LeadVehicle, plan_state
from lexbus.controllers.daqp_qp import INFEASIBLE, SOLVED, DaqpSolver, ProxsuiteSolver
from lexbus.controllers.motion import interval_grid
from lexbus.controllers.plan import Plan
from lexbus.controllers.weighted_qp import PenaltyCertificate, WeightedQP

BACKENDS = ("daqp", "proxsuite")


@dataclass(frozen=True)
class WeightedSettings:
    """Numerical settings of :class:`WeightedMPC`.

    Attributes:
        backend: ``"daqp"`` (default) or ``"proxsuite"`` (reference).
        penalty: alpha' of the solved QP; beta' = penalty * beta / alpha (the common factor keeps
            the minimiser above the exact-penalty threshold, ~1e4; each plan is certified).
        max_grids: interval grids (first interval, actuator limits) whose QP, solver and
            certificate cache are kept, least recently used dropped (>= 1; 64 grids hold at
            most ~45 MB).
        primal_tol: the check's tolerance on every row's bounds (m, m/s, m/s^2), also DAQP's
            own primal tolerance / 10.
        dual_tol: the check's tolerance on the stationarity residual, relative to
            1 + max |f| (~2 alpha').
        feasibility_tol: an unchecked result meeting the hard constraints within this (m/s,
            m/s^2) is returned as ``"inaccurate"`` instead of the fallback's plan.
        iter_limit: DAQP's bound on active-set changes per solve.
        eps_abs, max_iter: proxsuite's absolute accuracy and iteration bound.
        certificate_capacity: active sets whose certificate test is remembered per grid
            (<= 1.5 kB each).
    """

    backend: str = "daqp"
    penalty: float = 1.0e5
    max_grids: int = 64
    primal_tol: float = 1e-8
    dual_tol: float = 1e-9
    feasibility_tol: float = 1e-5
    iter_limit: int = 1000
    eps_abs: float = 1e-9
    max_iter: int = 1000
    certificate_capacity: int = 256

    def __post_init__(self) -> None:
        require_choice(self, "backend", BACKENDS)
        require_finite(self, ("penalty", "primal_tol", "dual_tol", "feasibility_tol", "eps_abs"))
        require_int(self, ("max_grids", "iter_limit", "max_iter", "certificate_capacity"), low=1)


class _Grid:
    """One interval grid's QP (11), its solver and its certificate cache."""

    def __init__(self, intervals: np.ndarray, params: BusParams,
                 accel_bounds: tuple[float, float] | None, max_jerk: float | None,
                 settings: WeightedSettings) -> None:
        self.settings = s = settings
        self.qp = qp = WeightedQP(intervals, params, accel_bounds, max_jerk, s.penalty)
        if s.backend == "daqp":
            self.solver: DaqpSolver | ProxsuiteSolver = DaqpSolver(
                qp, {"primal_tol": 0.1 * s.primal_tol, "iter_limit": s.iter_limit,
                     "eps_prox": 0.0})
        else:
            self.solver = ProxsuiteSolver(qp, s.eps_abs, s.max_iter)
        self.certificate = PenaltyCertificate(qp, s.certificate_capacity,
                                              active_tol=s.primal_tol)

    def solve(self, th: np.ndarray) -> tuple[np.ndarray | None, str, str]:
        """(z or None, status, source) at theta: status ``"optimal"`` / ``"inaccurate"`` (z
        given) or ``"failed"``; source ``"warm"`` (the first attempt: from the previous plan's
        working set on this grid, if any), ``"cold"`` (solved again from scratch) or
        ``"unchecked"``."""
        qp, s, solver = self.qp, self.settings, self.solver
        data = solver.data
        qp.fill(th, data)
        best: np.ndarray | None = None
        for source in ("warm", "cold"):
            z, lam, status = solver.solve(cold=source == "cold")
            if status == SOLVED and qp.kkt_ok(z, lam, data, s.primal_tol, s.dual_tol):
                certified = self.certificate.certified(lam, z, data)
                return z, ("optimal" if certified else "inaccurate"), source
            if (status != INFEASIBLE and best is None and np.all(np.isfinite(z))
                    and qp.hard_ok(z, data, s.feasibility_tol)):
                best = z.copy()
        if best is not None:
            return best, "inaccurate", "unchecked"
        return None, "failed", "cold"


class WeightedMPC(ClosedLoopMPC):
    """The paper's weighted QP (11) (Sec. V) as a planner and as a policy.

    Args:
        params: the bus constants (alpha, beta, gamma of (11) among them).
        env: an env to drive (:meth:`predict`), as for :class:`lexbus.controllers.mpc.LexMPC`.
        lead_brake_decel: worst-case braking of a lead vehicle (m/s^2).
        gap: distance kept to a lead vehicle (m).
        stop_margin: distance kept to static obstacles and stop lines in closed loop (m).
        replan_tolerance: in closed loop the previous plan is followed while the measured speed
            (m/s) and acceleration (m/s^2) stay this close to it and the world is unchanged.
        settings: numerical settings (:class:`WeightedSettings`).
        compensation: actuator delay / offset pre-compensation (Sec. VI,
            :mod:`lexbus.controllers.compensation`): ``"auto"`` (default: the env's actuator model,
            nothing for an ideal one), ``None`` / ``"off"``, or an ``ActuatorModel``-like
            object (``delay`` s, ``offset`` m/s^2; e.g. an identified ``ActuatorEstimate``),
            a dict or a ``(delay, offset)`` pair.

    Attributes:
        stats: counts of plans by how they were obtained (``"warm"``: the first solve, from
            the previous plan's working set on the grid, passed the check; ``"cold"``: the
            solve from scratch did; ``"unchecked"``: neither, a result meeting the hard
            constraints; ``"fallback"``: the strict LexMPC's plan; ``"inaccurate"``: not
            certified for (11)).
    """

    _env_hint = "WeightedMPC(env=env)"

    def __init__(
        self,
        params: BusParams | None = None,
        env: Any = None,
        *,
        lead_brake_decel: float = 6.0,
        gap: float = 2.0,
        stop_margin: float = 0.0,
        replan_tolerance: float = 1e-3,
        settings: WeightedSettings | None = None,
        compensation: Any = "auto",
    ) -> None:
        self.policy = "weighted"
        self.params = params or BusParams()
        self.settings = settings or WeightedSettings()
        self._grids: OrderedDict[tuple, _Grid] = OrderedDict()
        self._fallback: Any = None
        self.stats = {"warm": 0, "cold": 0, "unchecked": 0, "fallback": 0, "inaccurate": 0}
        self._init_closed_loop(env, lead_brake_decel, gap, stop_margin, replan_tolerance,
                               compensation)

    def _plan_policy(self, obstacle_is_person: bool) -> str:
        return "weighted"

    def _forget_warm_starts(self) -> None:
        for grid in self._grids.values():
            grid.solver.reset_warm_start()
        if self._fallback is not None:
            self._fallback.reset()

    @property
    def cached_grids(self) -> int:
        """Number of interval grids whose QP and solver are kept (<= ``max_grids``)."""
        return len(self._grids)

    def _grid(self, first_interval: float | None) -> _Grid:
        """The grid of this first interval and the current actuator limits (LRU cache; first
        intervals equal to 1e-9 s share one)."""
        T = self.params.T
        first = None if first_interval is None or abs(first_interval - T) <= 1e-9 * T else (
            round(float(first_interval), 9))
        key = (first, self._accel_bounds, self._max_jerk)
        grid = self._grids.get(key)
        if grid is not None:
            self._grids.move_to_end(key)
            return grid
        intervals = interval_grid(T, self.params.N, first_interval)
        grid = _Grid(intervals, self.params, self._accel_bounds, self._max_jerk, self.settings)
        self._grids[key] = grid
        while len(self._grids) > self.settings.max_grids:
            self._grids.popitem(last=False)
        return grid

    def _fallback_plan(self, *args: Any, **kwargs: Any) -> Plan:
        if self._fallback is None:
            from lexbus.controllers.mpc import LexMPC  # only when needed

            self._fallback = LexMPC("strict", params=self.params,
                                    lead_brake_decel=self.lead_brake_decel, gap=self.gap)
        self._fallback.set_actuator_limits(*self.actuator_limits)
        return self._fallback.plan(*args, **kwargs)

    def plan(
        self,
        speed: float,
        accel: float,
        desired_speed: float,
        obstacle: float | None = None,
        *,
        stop_line: float | None = None,
        lead: LeadVehicle | None = None,
        obstacle_is_person: bool = False,
        first_interval: float | None = None,
        initial_guess: np.ndarray | None = None,
    ) -> Plan:
        """Solve QP (11) from the current state.

        The arguments are those of :meth:`lexbus.controllers.closed_loop.ClosedLoopMPC.plan`;
        ``obstacle_is_person`` is ignored ((11) weighs every obstacle alike) and so is
        ``initial_guess`` (the solver starts from the previous plan's working set): both are
        accepted for the shared closed loop and the API.
        """
        t0 = time.perf_counter()
        v0, a0, vdes = plan_state(speed, accel, desired_speed)
        grid = self._grid(first_interval)
        q = grid.qp
        x_obs = self.obstacle_bounds(q.motion.times, obstacle, stop_line, lead)
        z, status, source = grid.solve(q.theta(v0, a0, vdes, x_obs))
        if z is not None:
            self.stats[source] += 1
            if status != "optimal":
                self.stats["inaccurate"] += 1
            return q.to_plan(z, v0, a0, x_obs, status, t0)
        self.stats["fallback"] += 1
        fb = self._fallback_plan(v0, a0, vdes, obstacle, stop_line=stop_line, lead=lead,
                                 first_interval=first_interval)
        fb.status = "infeasible" if fb.status == "infeasible" else "fallback"
        fb.policy = "weighted"
        fb.levels = {}
        fb.solve_time = time.perf_counter() - t0
        return fb
