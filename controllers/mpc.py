"""The paper's lexicographic MPC of the bus: LexP (3)-(7), (8) and (10).

Each policy is a hierarchy of :class:`lexbus.controllers.lexqp.LexQP` levels over the accelerations
u = (a_1, ..., a_{K-1}) of the acceleration parameterisation (15)/(16)
(:mod:`lexbus.controllers.motion`):

=============== ==================================== ==========================================
policy          hard constraints (besides (5), (6))  levels, highest first
=============== ==================================== ==========================================
``comfort``     |a_k| <= a_c (4), x_k <= x_obs (7)   [cjerk], v_1 .. v_N  (3)
``at_all_cost`` x_k <= x_obs (9)                     [passenger], sum s^2, [cjerk], v_1 .. v_N
                                                     (8)
``strict``      |a_k| <= a_max                       sum w^2, [passenger], sum s^2, [cjerk],
                                                     v_1 .. v_N  (10)
``by_kind``     ``at_all_cost`` for people, ``strict`` for objects (Sec. IV leaves both to the
                operator)
=============== ==================================== ==========================================

The levels in brackets are ours, not the paper's, and only present when asked for
(``passenger_accel``, ``comfort_jerk``: "Beyond the paper: passenger levels" below); by default
the hierarchies are exactly the paper's. The level names of :attr:`Plan.levels` are
``collision`` (sum w^2), ``passenger``, ``comfort`` (sum s^2), ``cjerk`` and ``v1`` .. ``vN``.

Each speed level (v_k - v_des)^2 is its own level, as the paper writes it, not a weighted sum.

Beyond the paper, ``speed_levels="settling"``. The paper's levels see the speed at the grid
points only, and with the acceleration continuous each level k fixes a_k so that v_k hits v_des
exactly: a bus that reaches v_des while still accelerating (a_0 = A != 0 at a grid point)
gets a_k = (-1)^k A from then on, a ringing of the acceleration that never decays (and with
v_des = v_max the mid-interval bounds (5) turn it into a limit cycle: measured in closed loop
from 0.8 v_des, v alternating between 10.73 and 11.01 m/s and a between +-1.23 and +-0.67 m/s^2
for as long as the run lasts). The paper's figures start at v_des with a = 0, where this never
shows. The settling levels measure instead the speed the bus would reach if its acceleration
ramped to 0 over the next interval, v_k + T_{k+1} a_k / 2 (for k = N, a_N = 0: the same
level): once met, the next level's best a_{k+1} is 0, so the speed settles on v_des in two
intervals without ringing. The structure of the levels is unchanged (level k still depends on
a_0..a_k only). ``plan()`` defaults to the paper's levels, which the reference plans check.

Beyond the paper: passenger levels (ours, not the paper's; off by default). The paper protects
standing passengers with |a| <= a_c, but in our passenger model (:mod:`lexbus.bus_env.passengers`)
a passenger's balance capacity depends on how fast the acceleration arrives: a passenger who
has leaned into it holds ~1.96 m/s^2 after a slow ramp, upright only ~1.18 m/s^2, and leaning
lags the acceleration (a reaction delay, a bounded lean rate), so a fast onset is met upright.
The falls of the strict LexMPC come almost all from braking beyond a_c in emergencies (README,
"Why passengers fall", cause ``braking_above_a_c``), where (10) only asks for the least squared
excess over a_c: how hard and how abruptly it brakes within a_max is otherwise free. Two
optional soft levels shape that braking:

* ``passenger_accel`` = a_p (m/s^2) adds level ``passenger`` right below ``collision`` and above
  ``comfort``, in the policies ``strict`` and ``at_all_cost`` (hence ``by_kind``)::

      min  sum_{k=1}^{K-1} max(0, -a_k - a_p)^2        (rows a_k, bounds [-a_p, +inf))

  Braking beyond a_p (1.8 m/s^2 in the benchmark row ``lexmpc-passenger``: what a leaning
  passenger holds) is kept as small as the collision level allows before the comfort level
  trades it against time above a_c. In ``strict`` an a_p >= a_max leaves it always met; the
  ``comfort`` policy has no such level, its hard |a_k| <= a_c already bounds the braking.
* ``comfort_jerk`` = j_c (m/s^3) adds level ``cjerk`` right below ``comfort`` (first in the
  ``comfort`` policy, which has no slack level; above the speed levels in every policy)::

      min  sum_{k=0}^{K-1} max(0, |a_{k+1} - a_k| - j_c T_k)^2     (rows a_{k+1} - a_k)

  with a_0 the measured acceleration and a_K = 0: the excess of each interval's jerk over j_c,
  times the interval's length T_k, so that leaning can follow the onset of the braking and its
  release. It is not the hard jerk bound ``max_jerk`` (the env's physical limit, hard rows).

Both are soft objectives, not limits: a state that needs more (an emergency) still gets it,
with the excess only as small as the levels above allow. Both sit below ``collision`` (in
``at_all_cost`` the obstacle is hard), so the collision level's value, the plan's safety, is
that of the plain policy (lexicographic priority): they only choose among its collision-optimal
plans, at some cost in speed (the speed
levels come last). With both None (the default) the hierarchies, and the plans, are the paper's.

Hard constraints everywhere: 0 <= v_{k/2} <= v_max for k = 1..2K-1 (5), v_K = 0 (6), a_K = 0 (6,
eliminated). When a hard set is infeasible (an obstacle closer than any admissible stop, an
initial deceleration the bound cannot absorb), the solver returns the least-violating plan and
the plan's status says ``"infeasible"``; :meth:`LexMPC.plan` never raises on a finite state.

Obstacles: a static obstacle and a stop line (red light, bus stop) bound every x_k by their
distance; a lead vehicle bounds x_k by its predicted rear position under a *worst-case braking
assumption*: from now on it brakes at ``lead_brake_decel`` (default 6.0 m/s^2, a hard emergency
stop of a car) until it stands still, so that no braking of the lead vehicle can surprise the
plan. ``gap`` metres are kept to a lead vehicle in addition.

Closed loop (:meth:`LexMPC.predict`): re-planning every control period dt with a fresh 1 s grid
would turn the plan's linear ramps into a first-order lag (applying (a_1 - a_0)/T for dt and
re-planning). Instead the grid stays aligned to absolute time: the first interval is the time
left to the next grid point (``controllers.motion.interval_grid``), the executed jerk makes the
acceleration follow the plan's piecewise-linear profile exactly, and the previous plan, shifted
by dt, remains representable, so feasibility is never lost by re-planning (recursive
feasibility of the terminal constraint (6), Sec. II).
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from typing import Any

import numpy as np

from lexbus.bus_env.config import POSITIVE
from lexbus.bus_env.params import BusParams
from lexbus.controllers.closed_loop import ClosedLoopMPC, LeadVehicle, plan_state
from lexbus.controllers.closed_loop import lead_vehicle_bound as lead_vehicle_bound  # re-exported
from lexbus.controllers.curvature import CurvePreview
from lexbus.controllers.lexqp import Level, LexQP, LexSettings, LexSolution
from lexbus.controllers.motion import AffineMotion, interval_grid
from lexbus.controllers.plan import Plan
from lexbus.controllers.warm_start import stop_profiles

POLICIES = ("strict", "at_all_cost", "comfort", "by_kind")
#: ``"boundary"``: the paper's speed levels (v_k - v_des)^2 (3); ``"settling"``:
#: (v_k + T_{k+1} a_k / 2 - v_des)^2, see the module docstring.
SPEED_LEVELS = ("boundary", "settling")
#: The passenger levels of the benchmark row ``lexmpc-passenger`` and of the residual agent's
#: teacher (ours; module docstring): braking beyond 1.8 m/s^2, jerk beyond 1 m/s^3. Chosen on
#: the validation seeds of the benchmark suites (docs/performance.md, "Passenger levels").
PASSENGER_LEVELS: dict[str, float] = {"passenger_accel": 1.8, "comfort_jerk": 1.0}
#: The names of the levels that are not speed levels, highest first (module docstring's table).
_SLACK_LEVELS = ("collision", "passenger", "comfort", "cjerk")


class _Formulation:
    """One policy's LexQP on one interval grid (matrices built once, then reused)."""

    def __init__(
        self,
        policy: str,
        intervals: np.ndarray,
        params: BusParams,
        accel_bounds: tuple[float, float] | None,
        max_jerk: float | None,
        settings: LexSettings,
        speed_levels: str = "boundary",
        passenger_accel: float | None = None,
        comfort_jerk: float | None = None,
    ) -> None:
        self.policy = policy
        self.params = params
        self.motion = m = AffineMotion.build(intervals)
        K = m.K
        self.K = K
        n = K - 1
        self.n = n
        X, Xv, Xa = m.position
        V, Vv, Va = m.speed
        Vm, Vmv, Vma = m.mid_speed
        Aq, _, Aa = m.accel
        # Hard equality v_K = 0 (6).
        self.eq_row = V[K : K + 1]
        self.eq_const = (Vv[K], Va[K])
        # Hard inequalities: speed bounds (5) at the 2K-1 half-points, then policy rows.
        rows = [V[1:K], Vm]
        self.speed_const_v = np.concatenate([Vv[1:K], Vmv])
        self.speed_const_a = np.concatenate([Va[1:K], Vma])
        n_speed = 2 * K - 1
        parts = [("speed", n_speed)]
        self.hard_accel = policy in ("strict", "comfort") or accel_bounds is not None
        if self.hard_accel:
            rows.append(Aq[1:K])
            parts.append(("accel", n))
        # the interval jerks a_{k+1} - a_k, k = 0..K-1 (a_0's part is the constant), of the
        # hard jerk rows and of the soft level cjerk
        D = Aq[1:] - Aq[:-1]
        self.jerk_const_a = Aa[1:] - Aa[:-1]
        self.jerk_rows = max_jerk is not None
        if self.jerk_rows:
            rows.append(D)
            parts.append(("jerk", K))
        self.hard_obstacle = policy in ("comfort", "at_all_cost")
        if self.hard_obstacle:
            rows.append(X[1:])
            parts.append(("obstacle", K))
        C = np.vstack(rows)
        self.parts = parts
        # Bounds that do not depend on the state.
        a_c, a_max = params.comfort_accel, params.safety_accel
        lo_a, hi_a = -math.inf, math.inf
        if policy == "strict":
            lo_a, hi_a = -a_max, a_max
        elif policy == "comfort":
            lo_a, hi_a = -a_c, a_c
        if accel_bounds is not None:
            lo_a, hi_a = max(lo_a, accel_bounds[0]), min(hi_a, accel_bounds[1])
        self.accel_lo, self.accel_hi = lo_a, hi_a
        # Braking decelerations of the candidate starts (controllers.warm_start).
        self.stop_decels = (min(a_c, -lo_a), min(a_max, -lo_a))
        self.max_jerk = max_jerk
        self.X_const = (Xv[1:], Xa[1:])
        self.V_const = (Vv[1:], Va[1:])
        # The levels, highest first (module docstring's table; "passenger" and "cjerk" only
        # when asked for).
        levels: list[Level] = []
        if policy == "strict":
            levels.append(Level("collision", X[1:], "inequality"))
        if passenger_accel is not None and policy in ("strict", "at_all_cost"):
            levels.append(Level("passenger", Aq[1:K], "inequality"))
            self._passenger_bounds = (np.full(n, -passenger_accel), np.full(n, math.inf))
        if policy in ("strict", "at_all_cost"):
            levels.append(Level("comfort", Aq[1:K], "inequality"))
        if comfort_jerk is not None:
            levels.append(Level("cjerk", D, "inequality"))  # within +-j_c T_k
            self._cjerk_bound = comfort_jerk * m.intervals
        for k in range(1, K + 1):
            row = V[k : k + 1]
            if speed_levels == "settling" and k < K:
                # v_k + T_{k+1} a_k / 2: the speed reached if a ramps to 0 over the next
                # interval (a_0's coefficient in a_k, k >= 1, is 0: the constant is unchanged)
                row = row + 0.5 * m.intervals[k] * Aq[k : k + 1]
            levels.append(Level(f"v{k}", row, "equality"))
        self.levels = levels
        self._speed_index = {lv.name: int(lv.name[1:]) for lv in levels
                             if lv.name not in _SLACK_LEVELS}
        self._comfort_bound = np.full(n, params.comfort_accel)
        self.solver = LexQP(
            n, eq_matrix=self.eq_row, ineq_matrix=C, levels=levels, settings=settings
        )
        self._build_stacked()

    def _build_stacked(self) -> None:
        """The bound vectors of every row (E, C, the levels: :meth:`LexQP.solve_stacked`'s
        order) as ``P - (cv v0 + ca a0)``, with P a constant except on the rows that read the
        obstacle bound x_obs (the upper bounds of the hard obstacle rows and of the collision
        level) and the desired speed (the speed levels' targets). Built from the same constants,
        in the same arithmetic, as the rules they state: (5), (6), the policy's bounds and each
        level's (module docstring)."""
        p, m, K, n = self.params, self.motion, self.K, self.n
        lo: list[np.ndarray] = [np.zeros(1)]
        hi: list[np.ndarray] = [np.zeros(1)]
        cv: list[np.ndarray] = [np.atleast_1d(self.eq_const[0])]
        ca: list[np.ndarray] = [np.atleast_1d(self.eq_const[1])]
        rows: dict[str, list[np.ndarray]] = {"x_obs": [], "v_des": [], "speed": [],
                                             "comfort": []}
        count = [1]

        def block(name: str | None, b_lo: np.ndarray, b_hi: np.ndarray, b_cv: np.ndarray,
                  b_ca: np.ndarray) -> None:
            size = len(b_lo)
            if name is not None:
                rows[name].append(np.arange(count[0], count[0] + size))
            lo.append(np.asarray(b_lo, float))
            hi.append(np.asarray(b_hi, float))
            cv.append(np.asarray(b_cv, float))
            ca.append(np.asarray(b_ca, float))
            count[0] += size

        zeros_k, zeros_n = np.zeros(K), np.zeros(n)
        n_speed = 2 * K - 1
        block("speed", np.zeros(n_speed), np.full(n_speed, p.max_speed), self.speed_const_v,
              self.speed_const_a)
        if self.hard_accel:
            block(None, np.full(n, self.accel_lo), np.full(n, self.accel_hi), zeros_n, zeros_n)
        if self.jerk_rows:
            jh = self.max_jerk * m.intervals
            block(None, -jh, jh, zeros_k, self.jerk_const_a)
        if self.hard_obstacle:
            block("x_obs", np.full(K, -math.inf), zeros_k, *self.X_const)
        for level in self.levels:
            if level.name == "collision":
                block("x_obs", np.full(K, -math.inf), zeros_k, *self.X_const)
            elif level.name == "passenger":
                block(None, *self._passenger_bounds, zeros_n, zeros_n)
            elif level.name == "cjerk":
                block(None, -self._cjerk_bound, self._cjerk_bound, zeros_k, self.jerk_const_a)
            elif level.name == "comfort":
                block("comfort", -self._comfort_bound, self._comfort_bound, zeros_n, zeros_n)
            else:
                k = self._speed_index[level.name]
                block("v_des", np.zeros(1), np.zeros(1), self.V_const[0][k - 1 : k],
                      self.V_const[1][k - 1 : k])
        self._P_lo, self._P_hi = np.concatenate(lo), np.concatenate(hi)
        self._cv, self._ca = np.concatenate(cv), np.concatenate(ca)
        self._rows = {k: (np.concatenate(v) if v else np.zeros(0, dtype=np.intp))
                      for k, v in rows.items()}
        self._n_obs_blocks = len(rows["x_obs"])
        if self._P_lo.size != self.solver.n_rows:
            raise AssertionError("stacked bounds do not match the LexQP's rows")

    def solve(
        self, v0: float, a0: float, vdes: float, x_obs: np.ndarray, guess: np.ndarray | None,
        speed_bound: np.ndarray | None = None, comfort_bound: np.ndarray | None = None,
    ) -> LexSolution:
        shift = self._cv * v0 + self._ca * a0
        lo, hi = self._P_lo.copy(), self._P_hi.copy()
        rows = self._rows
        lo[rows["v_des"]] = vdes  # v_k = v_des, (3)
        hi[rows["v_des"]] = vdes
        if self._n_obs_blocks == 1:
            hi[rows["x_obs"]] = x_obs
        elif self._n_obs_blocks:
            hi[rows["x_obs"]] = np.concatenate([x_obs] * self._n_obs_blocks)
        if speed_bound is not None:  # per-point bounds (curve speed limits) below v_max
            hi[rows["speed"]] = np.minimum(self.params.max_speed, speed_bound)
        if comfort_bound is not None and rows["comfort"].size:  # per-point, on curves
            lo[rows["comfort"]] = -comfort_bound
            hi[rows["comfort"]] = comfort_bound

        def candidates() -> np.ndarray | None:
            # candidate starts for the slack levels of the exact path; the solver keeps the
            # best (the DAQP backend needs none and calls this only when it falls back)
            starts = stop_profiles(self.motion.intervals, v0, a0, self.stop_decels, x_obs)
            if starts:
                return np.vstack(([guess] if guess is not None else []) + starts)
            return guess

        return self.solver.solve_stacked(lo - shift, hi - shift, candidates)

    def to_plan(
        self,
        sol: LexSolution,
        v0: float,
        a0: float,
        x_obs: np.ndarray,
        policy: str,
        t0: float,
        feasibility_tolerance: float,
    ) -> Plan:
        m = self.motion
        return Plan.from_trajectory(
            m.times.copy(), *m.trajectory(sol.z, v0, a0), x_obs.copy(),
            self.params.comfort_accel, plan_status(sol, feasibility_tolerance), t0, policy,
            {lv.name: lv.value for lv in sol.levels})


def _positive_or_none(name: str, value: Any) -> float | None:
    """None, or ``value`` checked as a finite number > 0 (the config validator's rule)."""
    return None if value is None else POSITIVE.check_as(name, value)


def plan_status(sol: LexSolution, tolerance: float) -> str:
    """The plan's status: ``"infeasible"`` only for hard violations above ``tolerance``."""
    if sol.status == "infeasible" and np.max(sol.hard_violation, initial=0.0) <= tolerance:
        return "optimal"
    return sol.status


class LexMPC(ClosedLoopMPC):
    """The paper's lexicographic MPC (Secs. II-IV), as a planner and as a policy.

    Args:
        policy: ``"strict"`` (10), ``"at_all_cost"`` (8), ``"comfort"`` (3)-(7) or ``"by_kind"``
            (``at_all_cost`` when the obstacle is a person, else ``strict``).
        params: the bus constants.
        env: an env to drive (:meth:`predict` reads from it the observation fields, the control
            period, the action scaling and the physical limits). Not needed for :meth:`plan`.
        lead_brake_decel: worst-case braking of a lead vehicle (m/s^2).
        gap: distance kept to a lead vehicle (m).
        stop_margin: distance kept to static obstacles and stop lines in closed loop (m).
        replan_tolerance: in closed loop the previous plan is followed while the measured speed
            (m/s) and acceleration (m/s^2) stay this close to it and the world is unchanged.
        settings: numerical settings of the lexicographic solver.
        compensation: actuator delay / offset pre-compensation (Sec. VI,
            :mod:`lexbus.controllers.compensation`): ``"auto"`` (default: the env's actuator model,
            nothing for an ideal one), ``None`` / ``"off"``, or an ``ActuatorModel``-like
            object (``delay`` s, ``offset`` m/s^2; e.g. an identified ``ActuatorEstimate``),
            a dict or a ``(delay, offset)`` pair.
        speed_levels: ``"boundary"`` (the paper's (3), default) or ``"settling"`` (levels on
            v_k + T_{k+1} a_k / 2, no acceleration ringing in closed loop; module docstring).
        passenger_accel: a_p (m/s^2, finite, > 0), or None (default, the paper's levels): adds
            the soft level ``passenger`` (braking beyond a_p) right below ``collision`` in the
            policies ``strict`` and ``at_all_cost`` (so also ``by_kind``; ``comfort`` has none).
            Ours, not the paper's (module docstring, "Beyond the paper: passenger levels").
        comfort_jerk: j_c (m/s^3, finite, > 0), or None (default): adds the soft level
            ``cjerk`` (each interval's jerk beyond +-j_c) right below ``comfort``, above the
            speed levels, in every policy. Ours, not the paper's.

    Raises:
        ValueError: an unknown ``policy`` or ``speed_levels``, a ``passenger_accel`` or
            ``comfort_jerk`` that is not a finite positive number.
    """

    def __init__(
        self,
        policy: str = "strict",
        params: BusParams | None = None,
        env: Any = None,
        *,
        lead_brake_decel: float = 6.0,
        gap: float = 2.0,
        stop_margin: float = 0.0,
        replan_tolerance: float = 1e-3,
        settings: LexSettings | None = None,
        compensation: Any = "auto",
        speed_levels: str = "boundary",
        passenger_accel: float | None = None,
        comfort_jerk: float | None = None,
    ) -> None:
        if policy not in POLICIES:
            raise ValueError(f"unknown policy {policy!r}; choose from {POLICIES}")
        if speed_levels not in SPEED_LEVELS:
            raise ValueError(f"unknown speed_levels {speed_levels!r}; choose from "
                             f"{SPEED_LEVELS}")
        self.speed_levels = speed_levels
        #: a_p (m/s^2) of the ``passenger`` level and j_c (m/s^3) of the ``cjerk`` level, or None
        self.passenger_accel = _positive_or_none("passenger_accel", passenger_accel)
        self.comfort_jerk = _positive_or_none("comfort_jerk", comfort_jerk)
        self.policy = policy
        self.params = params or BusParams()
        self.settings = settings or LexSettings()
        self._formulations: OrderedDict[tuple, _Formulation] = OrderedDict()
        self._init_closed_loop(env, lead_brake_decel, gap, stop_margin, replan_tolerance,
                               compensation)

    _env_hint = "LexMPC(policy, env=env)"
    #: Formulations kept (an LRU cache keyed by policy, grid, i.e. the first interval, and the
    #: levels' options):
    #: each holds its matrices, its DAQP models and the exact path's structures (~100 kB);
    #: a closed loop visits 1 / dt first intervals per policy, so 64 covers dt >= 0.05 s
    #: with both of by_kind's policies.
    max_formulations: int = 64

    def _plan_policy(self, obstacle_is_person: bool) -> str:
        if self.policy == "by_kind":
            return "at_all_cost" if obstacle_is_person else "strict"
        return self.policy

    def _forget_warm_starts(self) -> None:
        for f in self._formulations.values():
            f.solver.reset_warm_start()

    # ------------------------------------------------------------------ planning
    def _formulation(self, policy: str, intervals: np.ndarray) -> _Formulation:
        # intervals come from interval_grid: all T after the first, so the count and the first
        # (rounded to 1e-9 s: from the float clock it varies in its last bits) identify them,
        # a cheaper key than all 13 rounded intervals; the levels' options complete it (constants
        # of the instance, but a changed attribute must not reuse a formulation built before)
        key = (policy, intervals.size, round(float(intervals[0]), 9), self._accel_bounds,
               self._max_jerk, self.speed_levels, self.passenger_accel, self.comfort_jerk)
        f = self._formulations.get(key)
        if f is None:
            f = _Formulation(
                policy, intervals, self.params, self._accel_bounds, self._max_jerk, self.settings,
                self.speed_levels, self.passenger_accel, self.comfort_jerk,
            )
            self._formulations[key] = f
            if len(self._formulations) > self.max_formulations:
                self._formulations.popitem(last=False)  # least recently used
        else:
            self._formulations.move_to_end(key)
        return f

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
        curvature: CurvePreview | None = None,
    ) -> Plan:
        """Solve the policy's LexP from the current state.

        The arguments are those of :meth:`lexbus.controllers.closed_loop.ClosedLoopMPC.plan`
        (``obstacle_is_person``: for ``by_kind``, treat the obstacle as a person), and

        Args:
            curvature: a preview of the lane's curvature ahead; its curve speed limits bound
                the speeds of (5) at every half point and the comfort level's |a_k| <= a_c
                shrinks where the bus may be on a curve (``controllers.curvature``).
        """
        t0 = time.perf_counter()
        v0, a0, vdes = plan_state(speed, accel, desired_speed)
        policy = self._plan_policy(obstacle_is_person)
        intervals = interval_grid(self.params.T, self.params.N, first_interval)
        f = self._formulation(policy, intervals)
        x_obs = self.obstacle_bounds(f.motion.times, obstacle, stop_line, lead)
        if initial_guess is not None and len(initial_guess) != f.n:
            initial_guess = None
        bound = comfort = None
        if curvature is not None:
            bound = curvature.point_bounds(f.motion.times, v0, a0, self.params)
            comfort = curvature.comfort_bounds(f.motion.times, v0, self.params)
        sol = f.solve(v0, a0, vdes, x_obs, initial_guess, bound, comfort)
        return f.to_plan(sol, v0, a0, x_obs, policy, t0, self.feasibility_tolerance)
