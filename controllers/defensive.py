"""Defensive driving for the pedestrians on the sidewalk (Sec. VII, Figs. 8-9).

The dual optimistic/pessimistic scheme of Sec. VII:

* the **optimistic** MPC (a :class:`lexbus.controllers.mpc.LexMPC` with the user's policy) assumes
  the next pedestrian stays on the sidewalk; if its plan has the bus front beyond the pedestrian's
  position by the time the pedestrian could be in the lane (``pedestrian_time_to_step_in``), the
  pedestrian can only step in behind the bus (regions II-IV of Fig. 8) and the plan is taken;
* otherwise the **pessimistic** MPC assumes the pedestrian steps in: the pedestrian is an
  obstacle at ``pedestrian_distance`` for every grid time t_k >= time_to_step_in, and only the
  passenger-safety limit a_max bounds |a| (not the comfort limit a_c). That is LexP (3)-(7)
  with a_c := a_max (``LexMPC("comfort", params=params.with_changes(comfort_accel=a_max))``)
  fed with a time-varying obstacle bound, built here on :class:`lexbus.controllers.lexqp.LexQP` and
  :class:`lexbus.controllers.motion.AffineMotion` since the bound differs per boundary. Keeping that
  plan feasible keeps one option to avoid the collision (regions I-II).

Beyond the paper, which considers the next pedestrian only, the pedestrian behind it
(observation fields ``pedestrian2_*``) is treated the same way and both enter the pessimistic
plan when the optimistic one passes neither in time: with the next pedestrian alone, one hidden
behind it could already be walking when it became "next", in region V on first sight.

If the pessimistic problem is infeasible (region V: no option is left) the optimistic plan is
driven (braking would not avoid the collision, and the pedestrian may not step in); the choice
is reported in :attr:`DefensiveMPC.last_choice`.

:func:`step_in_region` classifies a possible step-in into Fig. 8's regions I-V.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from lexbus.bus_env.checks import require_choice, require_finite
from lexbus.bus_env.params import BusParams
from lexbus.controllers.closed_loop import plan_following_action, world_from_observation
from lexbus.controllers.compensation import ActuatorPredictor, make_predictor
from lexbus.controllers.lexqp import Level, LexQP, LexSettings
from lexbus.controllers.motion import AffineMotion, interval_grid, time_to_grid_point
from lexbus.controllers.mpc import POLICIES, LeadVehicle, LexMPC, lead_vehicle_bound, plan_status
from lexbus.controllers.plan import Plan
from lexbus.controllers.policy import SB3Policy

REGIONS = ("I", "II", "III", "IV", "V")


# ---------------------------------------------------------------------------- Fig. 8
def stopping_motion(speed: float, params: BusParams | None = None, accel: float = 0.0
                    ) -> tuple[float, float, float, float]:
    """The fastest stop under the safety limit, like Fig. 5 (the blue curve of Fig. 8).

    The deceleration ramps from ``accel`` to -a_max at the jerk a_max / T (Fig. 5 reaches -a_max
    after its first 1 s interval), then stays at -a_max until the bus stands still (if the speed
    runs out during the ramp, it stops there). Returns (t_ramp, t_stop, jerk, stop distance):
    ramp duration (s), time of the stop (s), ramp jerk (m/s^3, < 0), distance to the stop (m).
    """
    p = params or BusParams()
    v0 = max(float(speed), 0.0)
    a_max = p.safety_accel
    j = -a_max / p.T
    a0 = min(max(float(accel), -a_max), a_max)
    t_ramp = (a0 + a_max) / a_max * p.T
    # stop during the ramp? v0 + a0 t + j t^2 / 2 = 0
    disc = a0 * a0 - 2.0 * j * v0
    t_root = (-a0 - math.sqrt(disc)) / j if disc >= 0.0 else math.inf
    if t_root <= t_ramp:
        t = t_root
        return t_ramp, t, j, v0 * t + 0.5 * a0 * t * t + j * t ** 3 / 6.0
    v1 = v0 + a0 * t_ramp + 0.5 * j * t_ramp ** 2
    x1 = v0 * t_ramp + 0.5 * a0 * t_ramp ** 2 + j * t_ramp ** 3 / 6.0
    t_hold = v1 / a_max
    return t_ramp, t_ramp + t_hold, j, x1 + v1 * v1 / (2.0 * a_max)


def stopping_distance_at(t: float | np.ndarray, speed: float, params: BusParams | None = None,
                         accel: float = 0.0) -> np.ndarray:
    """Distance (m) travelled by time ``t`` (s) under :func:`stopping_motion` (Fig. 8, blue)."""
    p = params or BusParams()
    t = np.asarray(t, dtype=float)
    t_ramp, t_stop, j, dist = stopping_motion(speed, p, accel)
    v0 = max(float(speed), 0.0)
    a0 = min(max(float(accel), -p.safety_accel), p.safety_accel)
    tr = np.minimum(t, min(t_ramp, t_stop))
    x = v0 * tr + 0.5 * a0 * tr ** 2 + j * tr ** 3 / 6.0
    if t_stop > t_ramp:
        v1 = v0 + a0 * t_ramp + 0.5 * j * t_ramp ** 2
        th = np.clip(t - t_ramp, 0.0, t_stop - t_ramp)
        x = x + v1 * th - 0.5 * p.safety_accel * th ** 2
    return np.where(t >= t_stop, dist, x)


def step_in_region(time: float, distance: float, speed: float,
                   params: BusParams | None = None, accel: float = 0.0) -> int:
    """Region (1..5 for I..V) of Fig. 8 of a pedestrian who could step in ``time`` s from now,
    ``distance`` m ahead of the bus front, for a bus at ``speed`` m/s (and ``accel`` m/s^2).

    Exact definitions, with D the distance of the fastest stop under a_max
    (:func:`stopping_motion`, the plateau of the blue curve), x_s(t) the distance travelled by
    time t while so stopping (the blue curve) and v t the distance at constant speed (the black
    line):

    * "beyond the stopping distance": ``distance >= D`` (braking now stops short of it);
    * "after the bus has passed": ``distance <= v * time`` (at constant speed the front is past
      the pedestrian's position when they reach the lane);
    * I: beyond the stopping distance only; II: both; III: passed only, and a bus braking now
      would reach the position after the step-in (``x_s(time) < distance < D``); IV: passed,
      and even the braking bus passes first (``distance <= x_s(time)``); V: neither (too close
      to stop safely, too early to clear the area).
    """
    p = params or BusParams()
    d = float(distance)
    t = max(float(time), 0.0)
    D = stopping_motion(speed, p, accel)[3]
    beyond = d >= D
    passed = d <= max(float(speed), 0.0) * t
    if beyond:
        return 2 if passed else 1
    if not passed:
        return 5
    return 4 if d <= float(stopping_distance_at(t, speed, p, accel)) else 3


# ---------------------------------------------------------------------------- the planners
@dataclass(frozen=True)
class DefensiveConfig:
    """Settings of :class:`DefensiveMPC`.

    Attributes:
        policy: the optimistic LexMPC's policy (``"strict"`` (10), ``"at_all_cost"`` (8), ...).
        pass_margin: how far (m) beyond the pedestrian's position the optimistic plan's front
            must be at the step-in time for the pedestrian to count as passed (default 0.25 m,
            about half the depth of a person's body: the front is clear of the body).
        stop_margin: distance (m) the pessimistic plan keeps to the pedestrian.
        lead_brake_decel: worst-case braking of a lead vehicle (m/s^2); gap: kept to it (m).
    """

    policy: str = "strict"
    pass_margin: float = 0.25
    stop_margin: float = 0.0
    lead_brake_decel: float = 6.0
    gap: float = 2.0

    def __post_init__(self) -> None:
        label = "DefensiveConfig '{name}'"
        require_choice(self, "policy", POLICIES, label=label)
        require_finite(self, ("pass_margin", "stop_margin", "gap"), strict=False, label=label)
        require_finite(self, ("lead_brake_decel",), label=label)


class PessimisticPlanner:
    """LexP (3)-(7) with a_c := a_max and a per-boundary obstacle bound x_k <= x_obs,k (Sec. VII).

    Hard: the speed bounds (5), v_K = a_K = 0 (6), |a_k| <= a_max, |jerk| <= ``max_jerk`` (if
    given), x_k <= x_obs,k; levels: (v_1 - v_des)^2, ..., (v_K - v_des)^2, each its own level.
    An infeasible hard set gives the least-violating plan with status ``"infeasible"``; a
    violation below ``feasibility_tol`` (m, m/s, m/s^2; the float32 rounding of what the
    controller observes) still counts as feasible.
    """

    def __init__(self, params: BusParams | None = None, max_jerk: float | None = None,
                 settings: LexSettings | None = None, feasibility_tol: float = 1e-4) -> None:
        self.params = params or BusParams()
        self.feasibility_tol = feasibility_tol
        self.max_jerk = max_jerk
        self.settings = settings or LexSettings()
        self._cache: dict[tuple[float, ...], tuple[AffineMotion, LexQP, np.ndarray]] = {}

    def reset_warm_starts(self) -> None:
        """Forget the solvers' warm starts
        (:meth:`lexbus.controllers.lexqp.LexQP.reset_warm_start`)."""
        for _, solver, _ in self._cache.values():
            solver.reset_warm_start()

    def _problem(self, intervals: np.ndarray) -> tuple[AffineMotion, LexQP, np.ndarray]:
        key = tuple(np.round(intervals, 9))
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        m = AffineMotion.build(intervals)
        K, n = m.K, m.K - 1
        X = m.position[0]
        V = m.speed[0]
        Vm = m.mid_speed[0]
        Aq = m.accel[0]
        rows = [V[1:K], Vm, Aq[1:K]]
        if self.max_jerk is not None:
            rows.append(Aq[1:] - Aq[:-1])
        rows.append(X[1:])
        levels = [Level(f"v{k}", V[k:k + 1], "equality") for k in range(1, K + 1)]
        solver = LexQP(n, eq_matrix=V[K:K + 1], ineq_matrix=np.vstack(rows), levels=levels,
                       settings=self.settings)
        hit = (m, solver, np.zeros(0))
        self._cache[key] = hit
        del n
        return hit

    def plan(self, speed: float, accel: float, desired_speed: float, bound: np.ndarray,
             first_interval: float | None = None, initial_guess: np.ndarray | None = None
             ) -> Plan:
        """Plan from (v_0, a_0) (m/s, m/s^2) with per-boundary bounds ``bound`` on x_1..x_K (m);
        ``bound`` may be a callable of the boundary times t_1..t_K (s)."""
        t0 = time.perf_counter()
        p = self.params
        intervals = interval_grid(p.T, p.N, first_interval)
        m, solver, _ = self._problem(intervals)
        K, n = m.K, m.K - 1
        if callable(bound):
            bound = bound(m.times[1:])
        x_obs = np.asarray(bound, dtype=float)
        v0, a0 = float(speed), float(accel)
        V, Vv, Va = m.speed
        Vm, Vmv, Vma = m.mid_speed
        X, Xv, Xa = m.position
        Aq, Av, Aa = m.accel
        sc = np.concatenate([Vv[1:K], Vmv]) * v0 + np.concatenate([Va[1:K], Vma]) * a0
        lo = [-sc]
        hi = [p.max_speed - sc]
        lo.append(np.full(n, -p.safety_accel))
        hi.append(np.full(n, p.safety_accel))
        if self.max_jerk is not None:
            jh = self.max_jerk * m.intervals
            jc = (Aa[1:] - Aa[:-1]) * a0
            lo.append(-jh - jc)
            hi.append(jh - jc)
        xc = Xv[1:] * v0 + Xa[1:] * a0
        lo.append(np.full(K, -math.inf))
        hi.append(x_obs - xc)
        e = np.array([-(Vv[K] * v0 + Va[K] * a0)])
        data = [np.array([desired_speed - (Vv[k] * v0 + Va[k] * a0)]) for k in range(1, K + 1)]
        guess = initial_guess if initial_guess is not None and len(initial_guess) == n else None
        sol = solver.solve(e, np.concatenate(lo), np.concatenate(hi), data, guess)
        # a hard violation within feasibility_tol (the float32 rounding of the observation)
        # counts as none (plan_status)
        return Plan.from_trajectory(
            m.times.copy(), *m.trajectory(sol.z, v0, a0), x_obs.copy(), p.comfort_accel,
            plan_status(sol, self.feasibility_tol), t0, "pessimistic",
            {lv.name: lv.value for lv in sol.levels})


class DefensiveMPC(SB3Policy):
    """Sec. VII's dual optimistic/pessimistic controller, with stable-baselines3's ``predict``
    (:class:`lexbus.controllers.policy.SB3Policy`, one env at a time).

    Args:
        env: the env to drive (observation fields by name, control period, action scale).
        policy: the optimistic LexMPC's policy.
        params: the bus constants.
        config: a :class:`DefensiveConfig` (its ``policy`` is replaced by ``policy``).
        compensation: actuator delay / offset pre-compensation as for
            :class:`lexbus.controllers.mpc.LexMPC` (``"auto"``: the env's actuator model; both plans
            are made from the observation predicted ``delay`` s ahead,
            :mod:`lexbus.controllers.compensation`).
        speed_levels: the optimistic LexMPC's speed levels (``controllers.mpc``). Default
            ``"settling"``: the optimistic plan is followed between grid points (as LexMPC's
            closed loop does; re-planning every period would add a lag), and
            with the paper's ``"boundary"`` levels a followed plan that reaches v_des while
            still accelerating rings at +-a_c (the end of Fig. 9: measured |a| = a_c + 3e-6
            alternating every second). The paper's Fig. 9 result is the same with both.

    Attributes after each :meth:`predict`: ``last_choice`` (``"optimistic"`` when the optimistic
    plan is taken because no pedestrian is seen or it passes the pedestrian in time,
    ``"pessimistic"``, or ``"none"`` when no option is left, region V), ``last_plan``,
    ``last_optimistic`` and ``last_pessimistic`` (or None).
    """

    _env_hint = "DefensiveMPC(env=env)"
    one_env = True

    def __init__(self, env: Any = None, policy: str = "strict", params: BusParams | None = None,
                 config: DefensiveConfig | None = None, compensation: Any = "auto",
                 speed_levels: str = "settling") -> None:
        cfg = config or DefensiveConfig()
        if cfg.policy != policy:
            cfg = DefensiveConfig(policy, cfg.pass_margin, cfg.stop_margin,
                                  cfg.lead_brake_decel, cfg.gap)
        self.config = cfg
        self.params = params or BusParams()
        self.optimistic = LexMPC(cfg.policy, params=self.params,
                                 lead_brake_decel=cfg.lead_brake_decel, gap=cfg.gap,
                                 speed_levels=speed_levels)
        self.env = None
        self.dt = 0.1
        self.action_scale = 10.0
        self._index: dict[str, int] = {}
        if env is not None:
            base = env.unwrapped
            self.env = env
            self._index = {name: i for i, name in enumerate(base.observation_fields)}
            self.dt = float(base.config["dt"])
            self.action_scale = float(base.config["max_jerk"])
        self.pessimistic = PessimisticPlanner(self.params, max_jerk=self.action_scale)
        # the optimistic LexMPC with the same jerk rows as the pessimistic one
        self.optimistic_env = LexMPC(cfg.policy, params=self.params, env=env,
                                     lead_brake_decel=cfg.lead_brake_decel,
                                     gap=cfg.gap, compensation=None,
                                     speed_levels=speed_levels) if env is not None \
            else self.optimistic
        self.compensation = compensation
        self._predictor: ActuatorPredictor | None = None
        if env is not None:
            self._predictor = make_predictor(
                compensation, env, self.dt, tuple(self._index),
                self.optimistic_env.actuator_limits[0], cfg.lead_brake_decel)
        self.reset()

    def reset(self) -> None:
        """Forget the previous plans (call at episode start)."""
        self.last_choice = "optimistic"
        self.last_plan: Plan | None = None
        self.last_optimistic: Plan | None = None
        self.last_pessimistic: Plan | None = None
        self._prev: dict[str, tuple[float, Plan]] = {}
        self._plan_offset = 0.0
        self.optimistic_env.reset()
        self.optimistic.reset()
        self.pessimistic.reset_warm_starts()
        if self._predictor is not None:
            self._predictor.reset()

    def _guess(self, key: str, t: float, first: float) -> np.ndarray | None:
        prev = self._prev.get(key)
        if prev is None:
            return None
        t_prev, plan = prev
        times = np.cumsum(interval_grid(self.params.T, self.params.N, first))[:-1]
        return plan.shifted_guess(times + (t - t_prev))

    def decide(self, obs: np.ndarray) -> Plan:
        """Plan from one observation (fields by name); sets ``last_choice``."""
        idx = self._index

        def f(name: str) -> float:
            return float(obs[idx[name]])

        t = f("time")
        first = time_to_grid_point(t, self.params.T)
        world = world_from_observation(f)
        obstacle, stop, lead = world["obstacle"], world["stop_line"], world["lead"]
        v, a, vdes = f("speed"), f("accel"), world["desired_speed"]
        # the optimistic plan is followed while it stays valid, as LexMPC's closed loop does
        # (controllers.closed_loop: re-planning each period would turn it into a lag)
        if self.env is not None:
            opt = self.optimistic_env.plan_from_observation(obs)
            offset = float(self.optimistic_env.plan_offset)
        else:
            opt = self.optimistic.plan(v, a, vdes, obstacle, stop_line=stop, lead=lead,
                                       obstacle_is_person=world["obstacle_is_person"],
                                       first_interval=first)
            offset = 0.0
        self.last_optimistic = opt
        self.last_pessimistic = None
        plan, choice = opt, "optimistic"
        x_now = float(opt.state_at(offset)[0]) if offset > 0.0 else 0.0
        # Pedestrians the optimistic plan does not pass before they could be in the lane: the
        # next one (Sec. VII) and, beyond the paper's heuristic, the one behind it, who may
        # already be walking when the first is passed (then in region V on first sight).
        threats = []
        for prefix in ("pedestrian", "pedestrian2"):
            if prefix + "_present" in idx and f(prefix + "_present") > 0.5:
                d_ped = f(prefix + "_distance")
                t_in = f(prefix + "_time_to_step_in")
                if float(opt.state_at(offset + t_in)[0]) - x_now < d_ped + self.config.pass_margin:
                    threats.append((d_ped, t_in))
        if threats:
            pess = self._pessimistic(v, a, vdes, obstacle, stop, lead, threats, first, t)
            self.last_pessimistic = pess
            if pess.status != "infeasible" and bool(np.all(pess.collision_slack <= 1e-4)):
                plan, choice, offset = pess, "pessimistic", 0.0
            else:
                choice = "none"
        self.last_choice = choice
        self.last_plan = plan
        self._plan_offset = offset
        return plan

    def _pessimistic(self, v: float, a: float, vdes: float, obstacle: float | None,
                     stop: float | None, lead: LeadVehicle | None,
                     pedestrians: Sequence[tuple[float, float]], first: float,
                     t: float) -> Plan:
        """The pessimistic plan: every pedestrian (distance m, time to step in s) of
        ``pedestrians`` is in the lane from its time to step in on; |a| <= a_max only."""
        cfg = self.config

        def bound(times: np.ndarray) -> np.ndarray:
            b = np.full(len(times), math.inf)
            for value in (obstacle, stop):
                if value is not None:
                    b = np.minimum(b, value)
            if lead is not None:
                b = np.minimum(b, lead_vehicle_bound(lead, times, cfg.lead_brake_decel,
                                                     cfg.gap))
            for d_ped, t_in in pedestrians:
                later = times >= t_in - 1e-9
                b[later] = np.minimum(b[later], d_ped - cfg.stop_margin)
            return b

        plan = self.pessimistic.plan(v, a, vdes, bound, first_interval=first,
                                     initial_guess=self._guess("pess", t, first))
        self._prev["pess"] = (t, plan)
        return plan

    def action_from_plan(self, plan: Plan, accel: float, offset: float = 0.0) -> np.ndarray:
        """Normalised jerk making the acceleration follow the plan over one control period,
        ``offset`` s into it, from the acceleration ``accel`` (m/s^2)."""
        jerk = (float(plan.accel_at(offset + self.dt)) - accel) / self.dt
        return np.array([np.clip(jerk / self.action_scale, -1.0, 1.0)], dtype=np.float32)

    def _act(self, obs: np.ndarray) -> np.ndarray:
        """The action of :meth:`predict` for one observation: the chosen plan followed
        (:func:`lexbus.controllers.closed_loop.plan_following_action`)."""
        def decide(o: np.ndarray) -> tuple[Plan, float]:
            return self.decide(o), self._plan_offset

        index = self._index
        return plan_following_action(obs, self._predictor, decide, self.action_from_plan,
                                     float(obs[index["speed"]]), float(obs[index["accel"]]),
                                     self.dt, self.action_scale)
