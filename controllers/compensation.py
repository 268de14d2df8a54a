"""Pre-compensation of the actuator's delay and offset (Sec. VI) for the MPC controllers.

The paper's bus tracks the commanded acceleration ``delay`` = 0.2 s late and ``offset`` =
0.42 m/s^2 too strong (identified with eq. (12), :mod:`lexbus.controllers.identification`), "so it
stops earlier than planned, before its deceleration had returned to zero". Sec. VI concludes
that both "should be easy to pre-compensate, so the bus would stop as planned". This module
does it for every controller that plans from the observation.

Actuator model (:class:`lexbus.bus_env.dynamics.ActuatorModel`): the action is a jerk; its integral
is the *commanded* acceleration c(t) (the observation's ``accel_command``). The plant's drive
acceleration is the command delayed, d(t) = c(t - delay), and the actual acceleration while
moving is a(t) = d(t) - offset. At rest the offset is static friction (the bus starts when the
drive exceeds it) and at the instant the bus stops its brakes take the load (the drive drops
to 0).

Compensation, two parts:

(a) **prediction over the delay**: at time t the jerks commanded during [t - delay, t) are
    still in the delay line and alone determine the motion over [t, t + delay].
    :class:`ActuatorPredictor` integrates it exactly (constant-jerk pieces, the stop and
    start events, the acceleration limits, the top speed, the standstill hold) from the
    measured state, with the jerks read from the observation's ``jerk`` field at every step
    (so it also holds when a wrapper such as the shield changes the actions), and rewrites
    the observation as the one at tau = t + delay: the predicted speed, acceleration and
    position, the time advanced by the delay (rounded to periods, see
    :meth:`ActuatorPredictor.predict`), obstacle,
    stop-line, light and pedestrian distances shortened by the predicted travel, times to
    change / step in shortened by the delay, a lead vehicle moved on under the controllers'
    worst-case braking assumption (so the bound it imposes is unchanged). The controller
    plans from that state, and follows its plan while the *predicted* state stays on it.
(b) **the offset in the command**: a jerk j over [t, t + dt) sets c(t + dt) = c(t) + j dt,
    and the actual acceleration at tau + dt is c(t + dt) - offset. So the jerk that makes the
    actual acceleration follow the plan a_p is j = (a_p(tau + dt) - (c(t) - offset)) / dt:
    the controllers' usual formula (a_p(tau + dt) - a(tau)) / dt with a(tau) = c(t) -
    offset, the predicted acceleration -- the command leads the plan by the offset. From
    rest, when the plan departs, the jerk also lifts the drive over the static friction
    (a(tau) := d(tau) - offset <= 0 there); while the plan stays at rest (or only creeps a
    few centimetres) nothing is added and the brakes hold the bus
    (:meth:`ActuatorPredictor.command_accel`).

The predictor ignores actuator noise.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from lexbus.bus_env.checks import require_finite
from lexbus.bus_env.dynamics import advance, first_zero

#: A plan leaving rest with less acceleration than this (m/s^2) one period later is not lifted
#: over the static friction: it only closes a round-off gap to the stop line it stands at (a
#: departure ramps to ~1 m/s^2 within 1 s, i.e. >= 0.1 m/s^2 after one 0.1 s period).
START_ACCEL = 0.01
#: Nor is a plan that travels less than this (m) over its horizon: releasing the brakes and
#: lifting the drive over the static friction to creep a few centimetres towards a stop line
#: (where a noisy actuator stopped the bus short of it) risks crossing the line for nothing.
START_DISTANCE = 0.05


@dataclass(frozen=True)
class ActuatorCompensation:
    """The delay (s, >= 0) and offset (m/s^2, >= 0, extra deceleration) to compensate."""

    delay: float
    offset: float

    def __post_init__(self) -> None:
        require_finite(self, ("delay", "offset"), strict=False, label="compensation {name}",
                       store=True)


def resolve_compensation(spec: Any, env: Any = None) -> ActuatorCompensation | None:
    """What a controller's ``compensation`` option means.

    ``None`` or ``"off"``: no compensation. ``"auto"``: the delay and offset of the env's
    actuator model (``env.unwrapped.actuator``), none without an env or with an ideal
    actuator. Otherwise an ``ActuatorModel``-like object with ``delay`` and ``offset``
    attributes (an ``ActuatorModel``, an identified ``ActuatorEstimate``), a dict with those
    keys or a ``(delay, offset)`` pair. A zero delay and offset mean no compensation.
    """
    if spec is None or (isinstance(spec, str) and spec == "off"):
        return None
    if isinstance(spec, str):
        if spec != "auto":
            raise ValueError(f"compensation must be None, 'off', 'auto', an ActuatorModel-like "
                             f"object, a dict or a (delay, offset) pair, got {spec!r}")
        if env is None:
            return None
        act = getattr(env.unwrapped, "actuator", None)
        if act is None:
            return None
        comp = ActuatorCompensation(float(act.delay), float(act.offset))
    elif isinstance(spec, ActuatorCompensation):
        comp = spec
    elif isinstance(spec, Mapping):
        for key in spec:
            if key not in ("delay", "offset"):
                raise ValueError(f"unknown compensation key {key!r}; valid: delay, offset")
        comp = ActuatorCompensation(spec.get("delay", 0.0), spec.get("offset", 0.0))
    elif isinstance(spec, (tuple, list)):
        if len(spec) != 2:
            raise ValueError(f"compensation pair must be (delay, offset), got {spec!r}")
        comp = ActuatorCompensation(spec[0], spec[1])
    elif hasattr(spec, "delay") and hasattr(spec, "offset"):
        comp = ActuatorCompensation(spec.delay, spec.offset)
    else:
        raise ValueError(f"compensation must be None, 'off', 'auto', an ActuatorModel-like "
                         f"object, a dict or a (delay, offset) pair, got {spec!r}")
    if comp.delay == 0.0 and comp.offset == 0.0:
        return None
    return comp


@dataclass
class MotionState:
    """Predicted state: travel ``x`` (m), ``v`` (m/s), actual ``a`` (m/s^2), ``drive`` (the
    delayed command, m/s^2), ``at_rest``; ``stopped`` is True if a stop happened on the way."""

    x: float
    v: float
    a: float
    drive: float
    at_rest: bool
    stopped: bool = False


def propagate(state: MotionState, pieces: Sequence[tuple[float, float]], offset: float,
              accel_bounds: tuple[float, float] = (-math.inf, math.inf),
              top_speed: float = math.inf) -> MotionState:
    """Integrate the plant exactly over constant-jerk ``pieces`` (duration s, jerk m/s^3).

    Moving: a = drive - offset, the jerk saturates at ``accel_bounds`` (m/s^2), the bus stops
    when v reaches 0 (a and the drive drop to 0), the drive is cut at ``top_speed`` (m/s). At
    rest: the drive integrates the jerk (>= 0) and the bus starts once it exceeds ``offset``.
    Mirrors ``bus_env.dynamics.LongitudinalDynamics`` without noise.
    """
    x, v, a, drive, rest = state.x, state.v, state.a, state.drive, state.at_rest
    stopped = state.stopped
    a_lo, a_hi = accel_bounds
    v_top = top_speed
    for tau, j in pieces:
        while tau > 0.0:
            if rest:
                if j <= 0.0:
                    drive = max(drive + j * tau, 0.0)
                    break
                t_start = (offset - drive) / j
                if t_start >= tau:
                    drive += j * tau
                    break
                tau -= max(t_start, 0.0)
                rest, a, drive = False, 0.0, offset
                continue
            je = j
            if (je > 0.0 and (a >= a_hi or (v >= v_top and a >= 0.0))) \
                    or (je < 0.0 and a <= a_lo):
                je = 0.0
            h, event = tau, 0
            if je > 0.0 and (a_hi - a) / je < h:
                h, event = (a_hi - a) / je, 1
            elif je < 0.0 and (a_lo - a) / je < h:
                h, event = (a_lo - a) / je, 1
            if a < 0.0 or je < 0.0 or v <= 0.0:
                ts = first_zero(v, a, je, h)
                if ts <= h:
                    h, event = ts, 2
            if event != 2 and (a > 0.0 or je > 0.0) and v_top < math.inf:
                tt = first_zero(v_top - v, -a, -je, h)
                if tt < h or (tt <= h and event == 0):
                    h, event = tt, 3
            x, v, a = advance(x, v, a, je, h)
            tau -= h
            if event == 1:
                a = a_hi if je > 0.0 else a_lo
            elif event == 2:
                v, a, drive, rest, stopped = 0.0, 0.0, 0.0, True, True
            elif event == 3:
                v = v_top
                a = min(a, 0.0)
            if not rest:
                drive = a + offset
    return MotionState(x, max(v, 0.0), a, drive, rest, stopped)


class ActuatorPredictor:
    """Rewrites an observation of ``BusDecel-v0`` as the one ``delay`` s later (see the module
    docstring); stateful: it remembers the jerks of the previous observations.

    Args:
        compensation: the delay and offset.
        dt: control period (s); fields: the observation's field names.
        accel_bounds: physical acceleration limits (m/s^2) of the plant, if known.
        lead_brake_decel: the controller's worst-case braking of a lead vehicle (m/s^2).
        top_speed: the plant's governed top speed (m/s), if known.
        standstill_speed: the plant's standstill hold (m/s, 0: none), if known.
    """

    def __init__(self, compensation: ActuatorCompensation, dt: float, fields: Sequence[str],
                 accel_bounds: tuple[float, float] | None = None,
                 lead_brake_decel: float = 6.0, top_speed: float = math.inf,
                 standstill_speed: float = 0.0) -> None:
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a finite number > 0, got {dt!r}")
        self.compensation = compensation
        self.delay = compensation.delay
        self.offset = compensation.offset
        self.dt = float(dt)
        self.index = {name: i for i, name in enumerate(fields)}
        for name in ("time", "speed", "accel", "accel_command", "jerk"):
            if name not in self.index:
                raise ValueError(f"actuator compensation needs the observation field {name!r}")
        self.accel_bounds = accel_bounds or (-math.inf, math.inf)
        self.lead_brake_decel = float(lead_brake_decel)
        self.top_speed = float(top_speed)
        self.standstill_speed = float(standstill_speed)
        d = self.delay
        m = int(math.floor(d / self.dt + 1e-9))
        r = d - m * self.dt
        if r < 1e-12 * max(1.0, d):
            r = 0.0
        self._m, self._r = m, r
        #: what :meth:`predict` adds to the ``time`` field (s): the delay rounded to periods
        self.time_shift = round(d / self.dt) * self.dt
        self.predicted: MotionState | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the jerk history (call at episode start)."""
        self._history: list[float] = []  # newest first
        self._last_time: float | None = None
        self.predicted = None

    def _remember(self, t: float, jerk: float) -> None:
        n_keep = self._m + 1
        last = self._last_time
        if last is None or t < last - 0.5 * self.dt:
            # a new episode: before its first command the delay line holds zeros (the env's
            # reset); joining one already running, the last jerk is the best guess
            fill = 0.0 if t < 0.5 * self.dt else jerk
            self._history = [fill] * n_keep
            self._last_time = t
            return
        steps = int(round((t - last) / self.dt))
        if steps <= 0:
            return  # the same observation again
        self._history = ([jerk] * min(steps, n_keep) + self._history)[:n_keep]
        self._last_time = t

    def pending_steps(self) -> list[list[tuple[float, float]]]:
        """The plant's jerk over [t, t + delay) as the env's control periods execute it: one
        list of (duration s, jerk m/s^3) pieces per period, oldest first; the last list is a
        partial period when the delay is not a multiple of the period."""
        h, m, r, dt = self._history, self._m, self._r, self.dt
        if r == 0.0:
            return [[(dt, h[k])] for k in range(m - 1, -1, -1)]
        steps = [[(r, h[k + 1]), (dt - r, h[k])] for k in range(m - 1, -1, -1)]
        steps.append([(r, h[0])])
        return steps

    def _hold(self, s: MotionState, jerk: float) -> MotionState:
        """The env's standstill hold at the end of a period (``PhysicalLimits.standstill_speed``):
        a bus creeping below it, not asked to move, is put at rest."""
        vs = self.standstill_speed
        if (not s.at_rest and s.v <= vs and s.a <= vs and jerk <= 0.0
                and (s.a >= 0.0 or s.v > -s.a * self.dt)):
            return MotionState(s.x, 0.0, 0.0, 0.0, True, True)
        return s

    def predict(self, obs: np.ndarray) -> np.ndarray:
        """The observation (float64 copy) as it will be ``delay`` s from now.

        Its ``time`` field advances by the delay rounded to a multiple of the control period
        (the grid phase, :attr:`time_shift`): the controllers align their plans' 1 s grid to
        that field, and a plan whose grid points (kinks of the acceleration) fall between
        the plant's control periods could not be followed with one constant jerk per period.
        """
        o = np.array(obs, dtype=np.float64)
        ix = self.index
        t = float(o[ix["time"]])
        self._remember(t, float(o[ix["jerk"]]))
        v, a, c = float(o[ix["speed"]]), float(o[ix["accel"]]), float(o[ix["accel_command"]])
        steps = self.pending_steps()
        rest = v <= 0.0
        if rest:
            pending = sum(d * j for step in steps for d, j in step)
            drive = min(max(c - pending, 0.0), self.offset)
        else:
            drive = a + self.offset
        s = MotionState(0.0, v, 0.0 if rest else a, drive, rest)
        for k, step in enumerate(steps):
            s = propagate(s, step, self.offset, self.accel_bounds, self.top_speed)
            if k < self._m:  # a full period: the env checks its standstill hold
                s = self._hold(s, step[-1][1])
        self.predicted = s
        d, dx = self.delay, s.x
        o[ix["time"]] = t + self.time_shift
        o[ix["speed"]] = s.v
        o[ix["accel"]] = s.a
        if "position" in ix:
            o[ix["position"]] += dx
        for name in ("stop_distance", "light_distance", "pedestrian_distance",
                     "pedestrian2_distance"):
            if name in ix and o[ix[name.replace("distance", "present")]] > 0.5:
                o[ix[name]] -= dx
        for name in ("light_time_to_change", "pedestrian_time_to_step_in",
                     "pedestrian2_time_to_step_in"):
            if name in ix:
                o[ix[name]] = max(o[ix[name]] - d, 0.0)
        if "obstacle_present" in ix and o[ix["obstacle_present"]] > 0.5:
            i_d = ix["obstacle_distance"]
            if "obstacle_is_vehicle" in ix and o[ix["obstacle_is_vehicle"]] > 0.5:
                # worst case from now: the lead brakes at b until it stands
                b = self.lead_brake_decel
                vl = max(float(o[ix["obstacle_speed"]]), 0.0)
                tb = min(d, vl / b)
                o[i_d] += vl * tb - 0.5 * b * tb * tb - dx
                o[ix["obstacle_speed"]] = vl - b * tb
                o[ix["obstacle_accel"]] = -b if vl - b * tb > 0.0 else 0.0
            else:
                o[i_d] -= dx
        return o

    def command_accel(self, next_accel: float, travel: float = math.inf) -> float:
        """The acceleration to put in the controllers' jerk formula (a_p(tau+dt) - a) / dt,
        given the plan's acceleration ``next_accel`` one period after tau (m/s^2) and the
        distance ``travel`` (m) the plan covers over its horizon.

        Moving, or at rest when the plan departs (``next_accel`` > :data:`START_ACCEL` and
        ``travel`` > :data:`START_DISTANCE`): the predicted drive minus the offset, so the
        command leads the plan by the offset (and lifts the drive over the static friction).
        At rest otherwise: the drive itself, so the drive follows the plan's (tiny)
        acceleration below the static friction and the bus stays at rest instead of
        releasing its brakes to creep towards the stop line it stands at.
        """
        s = self.predicted
        if s is None:
            raise RuntimeError("call predict() before command_accel()")
        if not s.at_rest or (next_accel > START_ACCEL and travel > START_DISTANCE):
            return s.drive - self.offset
        return s.drive


def make_predictor(spec: Any, env: Any, dt: float, fields: Sequence[str],
                   accel_bounds: tuple[float, float] | None = None,
                   lead_brake_decel: float = 6.0) -> ActuatorPredictor | None:
    """The predictor a controller bound to ``env`` uses for its ``compensation`` option
    (None when it compensates nothing, see :func:`resolve_compensation`)."""
    comp = resolve_compensation(spec, env)
    if comp is None:
        return None
    limits = getattr(env.unwrapped, "limits", None) if env is not None else None
    top = float(limits.top_speed) if limits is not None else math.inf
    still = float(limits.standstill_speed) if limits is not None else 0.0
    return ActuatorPredictor(comp, dt, fields, accel_bounds, lead_brake_decel, top, still)


__all__ = ["ActuatorCompensation", "ActuatorPredictor", "MotionState", "make_predictor",
           "propagate", "resolve_compensation"]
