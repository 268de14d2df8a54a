"""The closed loop shared by the MPC controllers: observation in, normalised jerk out.

:class:`ClosedLoopMPC` is the base of :class:`lexbus.controllers.mpc.LexMPC` and
:class:`lexbus.controllers.weighted.WeightedMPC`. It turns an env observation (fields by name) into
the world a plan is made for (desired speed, static obstacle, stop line, lead vehicle), decides
whether the previous plan is still the one to follow, re-plans on the absolute 1 s grid with a
shorter first interval (``controllers.motion.interval_grid``) when it is not, and turns the
plan into the jerk that makes the acceleration follow the plan's piecewise-linear profile. A
subclass provides :meth:`plan` (the formulation) and :meth:`_plan_policy` (the ``policy`` name
its plans carry for a given world).

Obstacles: a static obstacle and a stop line bound every x_k by their distance; a lead vehicle
bounds x_k by its predicted rear position under a *worst-case braking assumption*: from now on
it brakes at ``lead_brake_decel`` until it stands still, so that no braking of the lead vehicle
can surprise the plan; ``gap`` metres are kept to it in addition (:meth:`obstacle_bounds`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from lexbus.controllers.compensation import (
    START_DISTANCE,
    ActuatorPredictor,
    make_predictor,
    resolve_compensation,
)
from lexbus.controllers.curvature import add_curve_limits
from lexbus.controllers.motion import interval_grid, time_to_grid_point
from lexbus.controllers.plan import Plan
from lexbus.controllers.policy import SB3Policy


@dataclass(frozen=True)
class LeadVehicle:
    """A vehicle ahead: distance from the bus front to its rear (m), speed (m/s), accel (m/s^2)."""

    distance: float
    speed: float
    accel: float = 0.0


def lead_vehicle_bound(
    lead: LeadVehicle, times: np.ndarray, brake_decel: float, gap: float
) -> np.ndarray:
    """Worst-case rear position of a lead vehicle at ``times`` minus ``gap`` (m).

    The lead vehicle is assumed to brake at ``brake_decel`` from t = 0 until it stops and then
    stay: x_L(t) = d + v t - b t^2 / 2 for t <= v / b, d + v^2 / (2 b) afterwards.
    """
    v = max(lead.speed, 0.0)
    t_stop = v / brake_decel
    t = np.minimum(times, t_stop)
    return lead.distance + v * t - 0.5 * brake_decel * t * t - gap


def _finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return value


def plan_state(speed: float, accel: float, desired_speed: float) -> tuple[float, float, float]:
    """(v_0, a_0, v_des) of a plan request as floats; ValueError naming one that is not
    finite."""
    return (_finite("speed", speed), _finite("accel", accel),
            _finite("desired_speed", desired_speed))


#: In closed loop, hard constraints met within this (m, m/s, m/s^2) count as met: float32
#: observations resolve ~1e-5 m at 100 m, a bus standing at a stop line re-plans from states a
#: hair past it, and the env counts a contact closer than 1 mm as no crossing (its
#: ``contact_tolerance``). Plans made without an env use 1e-6 (``feasibility_tolerance``).
CLOSED_LOOP_FEASIBILITY_TOLERANCE = 1e-3

#: A commanded jerk below this (m/s^3) is the solver's round-off and is sent as 0: a bus at rest
#: (dwelling at a bus stop, waiting at a red light) that received +1e-10 m/s^3 would leave rest
#: and creep at 1e-11 m/s, so the dwell never completed (bus_env.scenario counts it at rest only).
ROUND_OFF_JERK = 1e-6

#: Below this speed (m/s) a bus whose plan only creeps is brought to rest (:func:`creep_guard`).
CREEP_SPEED = 0.1


def creep_guard(action: np.ndarray, speed: float, accel: float, plan: Plan, offset: float,
                dt: float, action_scale: float) -> np.ndarray:
    """Bring to rest, and keep there, a slow bus whose plan travels less than
    ``START_DISTANCE`` (m) over the rest of its horizon: the acceleration is then kept <= 0.

    Such a plan only creeps up to the obstacle or stop line ahead. The plans stop on it at a
    grid point with a small positive acceleration left (the speed levels count grid points
    only), and the 1 s grid cannot undo that in time: measured, the strict LexMPC stopped on a
    person in ``mixed`` seed 2000003 and DefensiveMPC on 10 of 100 pedestrian episodes crept
    3-6 mm into them at a few mm/s, collisions all. A jerk above -a / dt is then lowered to it.
    """
    if speed < CREEP_SPEED:
        travel = float(plan.position[-1] - plan.state_at(offset)[0])
        if travel < START_DISTANCE:
            cap = -accel / (dt * action_scale)
            if action[0] > cap:
                return np.array([max(cap, -1.0)], dtype=np.float32)
    return action


def plan_following_action(
    obs: np.ndarray,
    predictor: ActuatorPredictor | None,
    decide: Callable[[np.ndarray], tuple[Plan, float]],
    jerk_action: Callable[[Plan, float, float], np.ndarray],
    speed: float,
    accel: float,
    dt: float,
    action_scale: float,
) -> np.ndarray:
    """The normalised jerk action of a controller that follows plans, for one observation.

    ``decide(obs)`` gives the plan to follow and the offset (s) into it of the current instant;
    ``jerk_action(plan, accel, offset)`` the action that brings the acceleration ``accel``
    (m/s^2) onto the plan one control period ``dt`` (s) later. Without actuator compensation
    the plan is made from ``obs``, the jerk starts from the measured ``accel`` and
    :func:`creep_guard` brings a creeping bus (``speed`` m/s) to rest. With it (Sec. VI) the
    plan is made, and followed, from the observation ``predictor`` predicts ``delay`` s ahead,
    and the jerk starts from the command that makes the delayed acceleration follow it
    (:mod:`lexbus.controllers.compensation`).
    """
    if predictor is None:
        plan, offset = decide(obs)
        action = jerk_action(plan, accel, offset)
        return creep_guard(action, speed, accel, plan, offset, dt, action_scale)
    plan, offset = decide(predictor.predict(obs))
    a_next = float(plan.accel_at(offset + dt))
    travel = float(plan.position[-1] - plan.state_at(offset)[0])
    return jerk_action(plan, predictor.command_accel(a_next, travel), offset)


def world_from_observation(field: Callable[[str], float],
                           stop_margin: float = 0.0) -> dict[str, Any]:
    """Desired speed and obstacles read from observation fields (``field(name)``), as keyword
    arguments of the MPCs' ``plan()``: a static obstacle or stop line at its distance minus
    ``stop_margin`` (m), a lead vehicle with its motion, and whether the obstacle is a person.
    Distances below 0 (a bus standing a hair past an obstacle or stop line) read as 0."""
    obstacle = stop = None
    lead = None
    is_person = False
    if field("obstacle_present") > 0.5:
        d = max(field("obstacle_distance"), 0.0)
        if field("obstacle_is_vehicle") > 0.5:
            lead = LeadVehicle(d, field("obstacle_speed"), field("obstacle_accel"))
        else:
            obstacle = d - stop_margin
            is_person = field("obstacle_is_person") > 0.5
    if field("stop_present") > 0.5:
        stop = max(field("stop_distance"), 0.0) - stop_margin
    return {"desired_speed": field("desired_speed"), "obstacle": obstacle, "stop_line": stop,
            "lead": lead, "obstacle_is_person": is_person}


class ClosedLoopMPC(SB3Policy):
    """Observation decoding, plan following and action computation of an MPC policy.

    Subclasses call :meth:`_init_closed_loop` from their ``__init__`` (after setting
    ``self.params``) and implement ``plan(speed, accel, desired_speed, obstacle, *, stop_line,
    lead, obstacle_is_person, first_interval, initial_guess) -> Plan`` and
    :meth:`_plan_policy`. ``predict`` (:class:`lexbus.controllers.policy.SB3Policy`) drives one
    env; with actuator compensation the plan is made, and followed, from the observation
    predicted ``delay`` s ahead, and the jerk leads it by the offset
    (:func:`plan_following_action`).
    """

    _env_hint = "Controller(..., env=env)"
    one_env = True

    def _init_closed_loop(
        self,
        env: Any,
        lead_brake_decel: float,
        gap: float,
        stop_margin: float,
        replan_tolerance: float,
        compensation: Any = "auto",
    ) -> None:
        self.lead_brake_decel = _finite("lead_brake_decel", lead_brake_decel)
        if self.lead_brake_decel <= 0:
            raise ValueError("lead_brake_decel must be > 0")
        self.gap = _finite("gap", gap)
        self.stop_margin = _finite("stop_margin", stop_margin)
        # a negative gap or margin would let the "optimal" plan end inside the lead vehicle or
        # past the stop line
        for name, value in (("gap", self.gap), ("stop_margin", self.stop_margin)):
            if value < 0:
                raise ValueError(f"{name} must be >= 0 m, got {value}")
        self._accel_bounds: tuple[float, float] | None = None
        self._max_jerk: float | None = None
        self.env = None
        self._last_plan: Plan | None = None
        self._last_time: float | None = None
        self._last_desired_speed = math.nan
        self._last_static: tuple[float | None, float | None] | None = None
        self._offset = 0.0
        self.replans = 0  # plans solved by plan_from_observation (the others were followed)
        self.replan_tolerance = _finite("replan_tolerance", replan_tolerance)
        self.feasibility_tolerance = 1e-6
        # actuator delay / offset pre-compensation (Sec. VI), controllers.compensation
        resolve_compensation(compensation)  # a bad option fails here, also without an env
        self.compensation = compensation
        self._predictor: ActuatorPredictor | None = None
        if env is not None:
            self._bind(env)

    @property
    def actuator_limits(self) -> tuple[tuple[float, float] | None, float | None]:
        """``(accel_bounds, max_jerk)`` the plans respect: the bound env's actuator limits
        ((min, max) m/s^2 and m/s^3), or ``(None, None)`` for the paper's problem alone."""
        return self._accel_bounds, self._max_jerk

    def set_actuator_limits(self, accel_bounds: tuple[float, float] | None,
                            max_jerk: float | None) -> None:
        """Plan within these actuator limits (as :meth:`actuator_limits` returns them): used by a
        controller that delegates to another one (a fallback, the defensive pair)."""
        if accel_bounds is not None:
            lo, hi = (_finite("accel_bounds", b) for b in accel_bounds)
            if not lo < 0 < hi:
                raise ValueError(f"accel_bounds must be (min < 0, max > 0), got {accel_bounds}")
            accel_bounds = (lo, hi)
        if max_jerk is not None and not _finite("max_jerk", max_jerk) > 0:
            raise ValueError(f"max_jerk must be > 0, got {max_jerk}")
        self._accel_bounds = accel_bounds
        self._max_jerk = None if max_jerk is None else float(max_jerk)

    def _plan_policy(self, obstacle_is_person: bool) -> str:
        """The ``policy`` of the plan :meth:`plan` makes for this world."""
        raise NotImplementedError

    def plan(self, *args: Any, **kwargs: Any) -> Plan:
        """A plan from the current state (the subclass's formulation).

        Args (those of every subclass; :func:`plan_state` checks the first three):
            speed: v_0 (m/s); accel: a_0 (m/s^2); desired_speed: v_des (m/s).
            obstacle: distance (m) from the bus front to a static obstacle ahead, or None.
            stop_line: distance (m) to a stop line (red light, bus stop), or None.
            lead: a lead vehicle, constrained under the worst-case braking assumption.
            obstacle_is_person: whether the obstacle is a person.
            first_interval: time to the next grid point (s) in (0, T]; None for the paper's grid.
            initial_guess: accelerations a_1..a_{K-1} to warm-start from.
        """
        raise NotImplementedError

    # ------------------------------------------------------------------ world
    def obstacle_bounds(
        self,
        times: np.ndarray,
        obstacle: float | None = None,
        stop_line: float | None = None,
        lead: LeadVehicle | None = None,
    ) -> np.ndarray:
        """Per-boundary bound x_obs,k on the bus front position at times t_1..t_K (m)."""
        bound = np.full(len(times) - 1, math.inf)
        for name, value in (("obstacle", obstacle), ("stop_line", stop_line)):
            if value is not None:
                bound = np.minimum(bound, _finite(name, value))
        if lead is not None:
            for name in ("distance", "speed", "accel"):
                _finite(f"lead.{name}", getattr(lead, name))
            bound = np.minimum(
                bound, lead_vehicle_bound(lead, times[1:], self.lead_brake_decel, self.gap)
            )
        return bound

    # ------------------------------------------------------------------ policy
    def _bind(self, env: Any) -> None:
        base = env.unwrapped
        fields = tuple(base.observation_fields)
        self.env = env
        self._index = {name: i for i, name in enumerate(fields)}
        cfg = base.config
        self.feasibility_tolerance = max(self.feasibility_tolerance,
                                         CLOSED_LOOP_FEASIBILITY_TOLERANCE)
        self.dt = float(cfg["dt"])
        self.action_scale = float(cfg["max_jerk"])
        limits = getattr(base, "limits", None)
        if limits is not None:
            self._accel_bounds = (-float(limits.max_brake_decel), float(limits.max_traction_accel))
            self._max_jerk = float(limits.max_jerk)
        else:
            self._max_jerk = self.action_scale
        self._predictor = make_predictor(self.compensation, env, self.dt, fields,
                                         self._accel_bounds, self.lead_brake_decel)

    def _field(self, obs: np.ndarray, name: str, default: float = 0.0) -> float:
        i = self._index.get(name)
        return default if i is None else float(obs[i])

    def _world_from_observation(self, obs: np.ndarray) -> dict[str, Any]:
        """Desired speed and obstacles of one observation, as keyword arguments of plan();
        with curve speed limits when the observation previews the lane's curvature
        (:func:`lexbus.controllers.curvature.add_curve_limits`, nothing otherwise)."""
        def field(name: str) -> float:
            return self._field(obs, name)

        world = world_from_observation(field, self.stop_margin)
        add_curve_limits(self, field, world)
        return world

    def _still_valid(
        self, plan: Plan, elapsed: float, obs: np.ndarray, world: dict[str, Any]
    ) -> bool:
        """Whether the previous plan, ``elapsed`` s into it, is still the plan to follow.

        True while its first interval is not over, the measured speed and acceleration are on
        the plan, and the world (desired speed, obstacle bounds seen from the planned position)
        is the one it was made for. Then re-planning would only add the freedom of a kink at
        the current instant, which the lexicographic objective (it counts the boundary values
        only) rewards by braking later and weaker than planned: the executed profile would
        become a first-order lag of the plan instead of the plan.
        """
        if not 0.0 < elapsed < plan.times[1] - 1e-6:
            return False
        if abs(world["desired_speed"] - self._last_desired_speed) > 1e-6:
            return False
        x, v, a = plan.state_at(elapsed)
        tol = self.replan_tolerance
        if abs(self._field(obs, "speed") - v) > tol or abs(self._field(obs, "accel") - a) > tol:
            return False
        if self._plan_policy(world["obstacle_is_person"]) != plan.policy:
            return False
        curve = world.get("curvature")
        if curve is not None and not curve.admits(plan, elapsed, tol):
            return False
        if world["lead"] is None:
            # Static bounds only (the common case): the same checks in Python floats.
            static = [(n, world[n]) for n in ("obstacle", "stop_line") if world[n] is not None]
            planned = plan.obstacle.tolist()
            if not static:
                return all(math.isinf(o) for o in planned)
            b = min(_finite(n, v) for n, v in static) + x
            return all(abs(b - o) <= 100 * tol for o in planned)
        times = np.concatenate([[0.0], plan.times[1:] - elapsed])
        bound = (
            self.obstacle_bounds(times, world["obstacle"], world["stop_line"], world["lead"]) + x
        )
        same_inf = np.isinf(bound) == np.isinf(plan.obstacle)
        if not np.all(same_inf):
            return False
        finite = np.isfinite(bound)
        if np.all(np.abs(bound[finite] - plan.obstacle[finite]) <= 100 * tol):
            return True
        # A lead vehicle that behaves better than the worst case assumed for it loosens its
        # bound at every period. The plan then stays feasible, and safe under the same
        # assumption: follow it to its grid point (<= T) instead of re-planning every period,
        # as long as the static obstacle and the stop line are the ones it was made for.
        if world["lead"] is None or self._last_static is None:
            return False
        for now, then in zip((world["obstacle"], world["stop_line"]), self._last_static,
                             strict=True):
            if (now is None) != (then is None) or (
                    now is not None and abs(now + x - then) > 100 * tol):
                return False
        return bool(np.all(bound[finite] >= plan.obstacle[finite] - 100 * tol))

    @property
    def last_plan(self) -> Plan | None:
        """The plan the last :meth:`predict` followed."""
        return self._last_plan

    @property
    def plan_offset(self) -> float:
        """How far (s) into :attr:`last_plan` the last observation was."""
        return self._offset

    def plan_from_observation(self, obs: np.ndarray) -> Plan:
        """The plan to follow at this observation (fields by name): the previous one while it
        is still valid (:meth:`_still_valid`), else a new one on the absolute 1 s grid."""
        t = self._field(obs, "time")
        world = self._world_from_observation(obs)
        plan = self._last_plan
        if plan is not None and self._last_time is not None:
            elapsed = t - self._last_time
            if self._still_valid(plan, elapsed, obs, world):
                self._offset = elapsed
                return plan
        T = self.params.T
        first = time_to_grid_point(t, T)
        guess = None
        intervals = interval_grid(T, self.params.N, first)
        if plan is not None and self._last_time is not None:
            times = np.cumsum(intervals)[:-1] + (t - self._last_time)
            guess = plan.shifted_guess(times)
        plan = self.plan(
            self._field(obs, "speed"),
            self._field(obs, "accel"),
            first_interval=first,
            initial_guess=guess,
            **world,
        )
        self._last_plan, self._last_time, self._offset = plan, t, 0.0
        self._last_desired_speed = world["desired_speed"]
        self._last_static = ((world["obstacle"], world["stop_line"])
                             if world["lead"] is not None else None)
        self.replans += 1
        return plan

    def action_from_plan(self, plan: Plan, accel: float | None = None) -> np.ndarray:
        """Normalised jerk that brings the acceleration onto the plan one period later.

        ``accel`` is the measured acceleration (default: the plan's at the current offset).
        """
        start = self._offset
        a_now = float(plan.accel_at(start)) if accel is None else accel
        jerk = (float(plan.accel_at(start + self.dt)) - a_now) / self.dt
        if abs(jerk) <= ROUND_OFF_JERK:
            jerk = 0.0
        u = jerk / self.action_scale
        return np.array([-1.0 if u < -1.0 else (1.0 if u > 1.0 else u)], dtype=np.float32)

    def _act(self, obs: np.ndarray) -> np.ndarray:
        """The action of :meth:`predict` for one observation (:func:`plan_following_action`)."""
        def decide(o: np.ndarray) -> tuple[Plan, float]:
            return self.plan_from_observation(o), self._offset

        return plan_following_action(
            obs, self._predictor, decide, lambda plan, accel, _: self.action_from_plan(plan, accel),
            self._field(obs, "speed"), self._field(obs, "accel"), self.dt, self.action_scale)

    def reset(self) -> None:
        """Forget the previous plan and the solvers' warm starts (call at episode start):
        an episode then replays alike whatever ran before it."""
        self._last_plan = None
        self._last_time = None
        self._last_static = None
        self._offset = 0.0
        if self._predictor is not None:
            self._predictor.reset()
        self._forget_warm_starts()

    def _forget_warm_starts(self) -> None:
        """Reset the warm starts the planner's solvers keep between plans
        (:meth:`lexbus.controllers.lexqp.LexQP.reset_warm_start`); nothing by default."""
