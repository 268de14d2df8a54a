"""Exact longitudinal dynamics of the bus under piecewise-constant jerk.

The bus is the triple integrator of the paper's appendix, eq. (13): position ``x`` (m), speed
``v`` (m/s), acceleration ``a`` (m/s^2) and a jerk ``j`` (m/s^3) held constant over each control
period. One control period is integrated *in closed form*, not with Euler steps:

    x(t) = x + v t + a t^2/2 + j t^3/6,   v(t) = v + a t + j t^2/2,   a(t) = a + j t.

Within a period the motion is split into constant-jerk *segments* at the exact instants where

* the acceleration reaches a physical limit (traction or emergency braking) and saturates there;
* the speed reaches 0: the bus never rolls backwards. It stops at that instant (root of the
  quadratic v(t) = 0, stable formula) and the acceleration jumps to 0. That jump is the sudden
  removal of the braking load the paper's Sec. VI sees shake the bus body when it stops, so it is
  a segment boundary the passengers feel (the next segment starts at a different acceleration);
* the speed reaches the governed top speed: the drive torque is cut (acceleration jumps to 0).

While at rest with a non-positive command the bus stays at rest with a = 0; a positive jerk starts
it again. :meth:`LongitudinalDynamics.step` returns the list of segments
``(duration_s, accel_start, jerk)`` covering the period, which is what
:class:`lexbus.bus_env.passengers.PassengerPopulation` integrates.

Actuator realism (Sec. VI), off by default (:class:`ActuatorModel`): a pure delay on the commanded
motion (jerk commands are applied ``delay`` s late, exactly, for any delay, multiple of the
period or not), a constant extra deceleration ``offset`` while moving (the drivetrain friction
the paper measured: the bus decelerates 0.42 m/s^2 more than commanded), and an optional
acceleration noise. The plant integrates the *drive* acceleration (the commanded acceleration,
delayed); the bus's actual acceleration is the drive minus the offset while moving. At rest the
offset acts as static friction: the bus starts only once the drive exceeds it. The preset
``"paper"`` is the measured bus: 0.2 s, 0.42 m/s^2.

The scalar path uses plain Python floats and :mod:`math` only (no numpy per step): the env calls
it at every control period.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from lexbus.bus_env.checks import Checked
from lexbus.bus_env.config import Real, Spec, field_specs, spec_field
from lexbus.bus_env.params import BusParams

Segment = tuple[float, float, float]
"""One constant-jerk piece of motion: (duration_s, accel_start m/s^2, jerk m/s^3)."""

_INF = math.inf


@dataclass(frozen=True)
class PhysicalLimits(Checked):
    """What a 12 m, 19 t city bus can physically do (SI units; each field in its physically
    meaningful range, Python numbers only, :class:`~lexbus.bus_env.checks.Checked`).

    Attributes:
        max_jerk: largest |jerk| the drive and brakes can produce (m/s^3). Pneumatic brakes must
            reach 75 % of full pressure within 0.6 s (UNECE R13, Annex 4, response time), i.e. full
            emergency braking (~6.5 m/s^2) builds up in ~0.6 s: ~10 m/s^3.
        max_traction_accel: largest acceleration of the loaded bus (m/s^2). A 19 t bus with a
            ~220 kW engine reaches 30 km/h in roughly 6-8 s: ~1.0-1.5 m/s^2; 1.5 is the upper end.
        max_brake_decel: largest emergency deceleration (m/s^2), positive number. UNECE R13
            requires >= 5.0 m/s^2 mean fully developed deceleration for category M3 (Annex 4,
            type-0 test); ABS-equipped buses on dry asphalt reach ~6.5-7 m/s^2. Deliberately well
            above the passenger-safety limit a_max = 3.7 m/s^2 (Sec. IV), so that "avoid collision
            at all cost" (LexP (8)) has room to do something a strict controller (10) will not.
        top_speed: governed top speed (m/s), 50 km/h. The paper's bus is limited to 40 km/h by
            its software (v_max, Sec. I); the physical governor sits above so that a learning
            policy can overshoot v_max and be penalised for it.
        standstill_speed: below this speed (m/s), when neither the acceleration nor the
            commanded jerk is positive, the brakes hold the bus at rest (a real bus's standstill
            detection works around 0.1 km/h; 1 mm/s here; an acceleration below 1 mm/s per second
            counts as none). A plan that ends with v and a both
            reaching 0 (the terminal constraint (6)) touches v = 0 as a double root, which
            floating point can miss by ~1e-5 m/s, leaving the bus creeping forever.
    """

    max_jerk: float = spec_field(10.0, Real(0.01, 100.0, "m/s^3"))
    max_traction_accel: float = spec_field(1.5, Real(0.01, 20.0, "m/s^2"))
    max_brake_decel: float = spec_field(6.5, Real(0.01, 20.0, "m/s^2"))
    top_speed: float = spec_field(13.89, Real(0.1, 50.0, "m/s"))
    standstill_speed: float = spec_field(1e-3, Real(1e-6, 0.1, "m/s"))
    numpy_numbers = False


#: Physically meaningful ranges of the :class:`PhysicalLimits` fields.
LIMIT_RANGES: dict[str, Spec] = field_specs(PhysicalLimits)


@dataclass(frozen=True)
class ActuatorModel(Checked):
    """Deviations of the real actuators from the commanded jerk (Sec. VI), all off by default.

    Attributes:
        delay: pure time delay (s) between a jerk command and its effect; any value >= 0, also
            non-multiples of the control period (the paper measured 0.2 s, eq. (12)).
        offset: constant extra deceleration while moving (m/s^2, >= 0): the actual acceleration
            is the commanded one minus ``offset`` (the paper measured 0.42 m/s^2). At rest it acts
            as static friction.
        noise_std: standard deviation (m/s^2) of a stationary disturbance on the acceleration
            while moving, drawn at every control period and interpolated linearly in between
            (it enters as a jerk, so the acceleration stays continuous).
    """

    delay: float = spec_field(0.0, Real(0.0, 5.0, "s"))
    offset: float = spec_field(0.0, Real(0.0, 5.0, "m/s^2"))
    noise_std: float = spec_field(0.0, Real(0.0, 5.0, "m/s^2"))
    numpy_numbers = False

    @property
    def is_ideal(self) -> bool:
        return self.delay == 0.0 and self.offset == 0.0 and self.noise_std == 0.0


#: Physically meaningful ranges of the :class:`ActuatorModel` fields (the paper's bus: 0.2 s,
#: 0.42 m/s^2).
ACTUATOR_RANGES: dict[str, Spec] = field_specs(ActuatorModel)

ACTUATOR_PRESETS: tuple[str, ...] = ("ideal", "paper")


def actuator_preset(name: str, params: BusParams | None = None) -> ActuatorModel:
    """Named actuator models: ``"ideal"`` (exact tracking) and ``"paper"`` (Sec. VI's bus)."""
    if name == "ideal":
        return ActuatorModel()
    if name == "paper":
        p = params if params is not None else BusParams()
        return ActuatorModel(delay=p.actuator_delay, offset=p.actuator_offset)
    raise ValueError(f"unknown actuator preset {name!r}; valid: {', '.join(ACTUATOR_PRESETS)}")


def make_actuator(spec: str | Mapping[str, Any] | ActuatorModel | None,
                  params: BusParams | None = None) -> ActuatorModel:
    """An :class:`ActuatorModel` from a preset name, a dict of its fields, or itself."""
    if spec is None:
        return ActuatorModel()
    if isinstance(spec, ActuatorModel):
        return spec
    if isinstance(spec, str):
        return actuator_preset(spec, params)
    if isinstance(spec, Mapping):
        known = {f.name for f in fields(ActuatorModel)}
        for key in spec:
            if key not in known:
                raise ValueError(f"unknown actuator key {key!r}; valid: {', '.join(sorted(known))}")
        return ActuatorModel(**spec)
    raise ValueError(f"actuator must be a preset name or a dict, got {spec!r}")


def first_zero(v: float, a: float, j: float, h: float) -> float:
    """Smallest t in [0, h] where v + a t + j t^2/2 reaches 0, for v >= 0; ``inf`` if none.

    Uses the cancellation-free root 2v / (-a + sqrt(a^2 - 2 j v)), which is the smallest
    positive root for every sign combination that can reach zero.
    """
    if v <= 0.0:
        if a < 0.0 or (a == 0.0 and j < 0.0):
            return 0.0
        if j < 0.0:  # a > 0: rises, comes back through 0 at -2a/j
            t = -2.0 * a / j
            return t if t <= h else _INF
        return _INF
    if j >= 0.0 and a >= 0.0:
        return _INF
    if j > 0.0:  # a < 0: convex, minimum at -a/j
        tm = -a / j
        if tm > h:
            tm = h
        if v + tm * (a + 0.5 * j * tm) > 0.0:
            return _INF
    elif v + h * (a + 0.5 * j * h) > 0.0:  # concave or linear: minimum at an end
        return _INF
    disc = a * a - 2.0 * j * v
    den = -a + math.sqrt(disc if disc > 0.0 else 0.0)
    if den <= 0.0:  # only through underflow (v, j subnormal): the bus is as good as stopped
        return 0.0
    t = 2.0 * v / den
    return t if t < h else h


def advance(x: float, v: float, a: float, j: float, t: float) -> tuple[float, float, float]:
    """Closed-form state after ``t`` s of constant jerk ``j`` (no limits, no stop)."""
    return (x + t * (v + t * (0.5 * a + t * j / 6.0)), v + t * (a + 0.5 * j * t), a + j * t)


def state_at(x: float, v: float, segments: Sequence[Segment], t: float) -> tuple[float, float]:
    """Position and speed ``t`` s into a sequence of segments starting at (x, v)."""
    for dur, a, j in segments:
        if t <= dur:
            x, v, _ = advance(x, v, a, j, t)
            return x, v
        x, v, _ = advance(x, v, a, j, dur)
        t -= dur
    return x, v


def time_at_position(x: float, v: float, segments: Sequence[Segment],
                     target: float) -> tuple[float, float] | None:
    """First instant (s from the start) the motion reaches ``target`` (m), with the speed then.

    The motion never goes backwards, so x(t) is non-decreasing and bisection on the segment that
    brackets the target is robust; ``None`` if the target is not reached.
    """
    if x >= target:
        return 0.0, v
    elapsed = 0.0
    for dur, a, j in segments:
        x1, v1, _ = advance(x, v, a, j, dur)
        if x1 >= target:
            lo, hi = 0.0, dur
            for _ in range(200):
                mid = 0.5 * (lo + hi)
                if mid <= lo or mid >= hi:
                    break
                if advance(x, v, a, j, mid)[0] >= target:
                    hi = mid
                else:
                    lo = mid
            return elapsed + hi, advance(x, v, a, j, hi)[1]
        x, v = x1, v1
        elapsed += dur
    return None


class LongitudinalDynamics:
    """The bus's motion along its lane, integrated exactly period by period.

    Attributes (read them, do not write them): ``position`` (m, bus front), ``speed`` (m/s),
    ``accel`` (actual acceleration, m/s^2), ``at_rest`` (bool), ``rest_time`` (s spent at rest
    during the last period), ``applied_jerk`` (the commanded jerk after the physical jerk limit,
    m/s^3), ``stop_jolt`` (|a| in m/s^2 just before the bus came to rest during the last period,
    0 if it did not: the sudden drop of deceleration passengers feel at a stop, Sec. VI).
    """

    def __init__(self, limits: PhysicalLimits, actuator: ActuatorModel, dt: float) -> None:
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a finite number > 0, got {dt!r}")
        self.limits = limits
        self.actuator = actuator
        self.dt = float(dt)
        self._a_lo = -limits.max_brake_decel
        self._a_hi = limits.max_traction_accel
        self._v_top = limits.top_speed
        self._v_still = limits.standstill_speed
        self._j_max = limits.max_jerk
        self._offset = actuator.offset
        # Delay d = m dt + r, 0 <= r < dt; the queue holds commands k-m-1 .. k-1.
        d = actuator.delay
        m = int(math.floor(d / self.dt + 1e-9))
        r = d - m * self.dt
        if r < 1e-12 * max(1.0, d):
            r = 0.0
        self._delay_steps = m
        self._delay_frac = r
        self._delayed = d > 0.0
        self._noise_std = actuator.noise_std
        self._noise_buffer: list[float] = []
        self._noise_rng: np.random.Generator | None = None
        # a placeholder state; reset() before use (with the episode's rng if noisy)
        self.reset(0.0, 0.0, rng=np.random.default_rng(0) if self._noise_std > 0.0 else None)

    # ------------------------------------------------------------------ state
    def reset(self, position: float, speed: float, accel_command: float = 0.0,
              rng: np.random.Generator | None = None) -> None:
        """Start at ``position`` (m), ``speed`` (m/s >= 0), commanded acceleration (m/s^2).

        The actual acceleration is the command minus the actuator offset while moving, clipped
        to the physical limits; at speed 0 the bus is at rest (a = 0). Jerk commands before the
        start are 0. ``rng`` seeds the acceleration noise (required if ``noise_std > 0``).
        """
        self.position = float(position)
        self.speed = max(0.0, min(float(speed), self._v_top))
        self.applied_jerk = 0.0
        self.rest_time = 0.0
        self.stop_jolt = 0.0  # |a| (m/s^2) just before the bus came to rest in the last step
        self._queue: deque[float] = deque([0.0] * (self._delay_steps + 1))
        self._noise = 0.0
        self._noise_buffer = []
        self._noise_rng = rng
        if self._noise_std > 0.0:
            if rng is None:
                raise ValueError("an rng is required for actuator noise")
            self._noise = self._draw_noise()
        if self.speed > 0.0:
            a = accel_command - self._offset + self._noise
            self.accel = max(self._a_lo, min(a, self._a_hi))
            self.at_rest = False
            self._rest_drive = 0.0
        else:
            self.accel = 0.0
            self.at_rest = True
            self._rest_drive = max(0.0, min(accel_command, self._offset))

    def _draw_noise(self) -> float:
        if not self._noise_buffer:
            assert self._noise_rng is not None
            self._noise_buffer = (self._noise_rng.standard_normal(256)
                                  * self._noise_std).tolist()[::-1]
        return self._noise_buffer.pop()

    @property
    def accel_command(self) -> float:
        """The acceleration currently commanded (m/s^2): the drive plus the jerk still in the
        delay line (equals ``accel`` for an ideal actuator)."""
        drive = self._rest_drive if self.at_rest else self.accel + self._offset
        if self._delayed:
            q = self._queue
            pending = self._delay_frac * q[0]
            for i in range(1, len(q)):
                pending += self.dt * q[i]
            drive += pending
        return drive

    # ------------------------------------------------------------------ step
    def step(self, jerk: float) -> list[Segment]:
        """Apply the jerk command ``jerk`` (m/s^3) for one period; return its segments."""
        jm = self._j_max
        if jerk > jm:
            jerk = jm
        elif jerk < -jm:
            jerk = -jm
        self.applied_jerk = jerk
        dt = self.dt
        segments: list[Segment] = []
        self.rest_time = 0.0
        self.stop_jolt = 0.0
        extra = 0.0
        if self._noise_std > 0.0 and not self.at_rest:
            new = self._draw_noise()
            extra = (new - self._noise) / dt
            self._noise = new
        if not self._delayed:
            self._run(dt, jerk + extra, segments)
            self._hold_at_standstill(jerk)
            return segments
        q = self._queue
        q.append(jerk)
        j_old = q.popleft()
        if self._delay_frac > 0.0:
            r = self._delay_frac
            self._run(r, j_old + extra, segments)
            self._run(dt - r, q[0] + extra, segments)
        else:
            self._run(dt, q[0] + extra, segments)
        self._hold_at_standstill(q[0])
        return segments

    def _hold_at_standstill(self, jerk: float) -> None:
        """Brakes hold a bus that is all but stopped and not asked to move (standstill_speed).

        Only a bus that would otherwise creep on for more than a period: a real deceleration
        stops it exactly in the integration. The acceleration drops to 0 here; the next
        step's segments start from 0, so the passengers feel that drop as the jolt it is.
        """
        v, a = self.speed, self.accel
        # "Not asked to move": no positive jerk and at most a round-off-sized positive
        # acceleration (below standstill_speed per second, e.g. a float32-rounded jerk that
        # ends a braking ramp at +5e-4 m/s^2 instead of 0).
        if (not self.at_rest and v <= self._v_still and a <= self._v_still / 1.0
                and jerk <= 0.0 and (a >= 0.0 or v > -a * self.dt)):  # would creep on
            self.stop_jolt = max(self.stop_jolt, abs(a))
            self.speed = 0.0
            self.accel = 0.0
            self.at_rest = True
            self._rest_drive = 0.0

    def _run(self, tau: float, j: float, segments: list[Segment]) -> None:
        """Integrate ``tau`` s of applied jerk ``j`` from the current state, splitting segments."""
        x, v, a = self.position, self.speed, self.accel
        a_lo, a_hi, v_top = self._a_lo, self._a_hi, self._v_top
        while tau > 0.0:
            if self.at_rest:
                r = self._rest_drive
                if j <= 0.0:
                    r += j * tau
                    self._rest_drive = r if r > 0.0 else 0.0
                    segments.append((tau, 0.0, 0.0))
                    self.rest_time += tau
                    break
                t_start = (self._offset - r) / j
                if t_start >= tau:
                    self._rest_drive = r + j * tau
                    segments.append((tau, 0.0, 0.0))
                    self.rest_time += tau
                    break
                if t_start > 0.0:
                    segments.append((t_start, 0.0, 0.0))
                    self.rest_time += t_start
                    tau -= t_start
                self.at_rest = False
                self._rest_drive = 0.0
                a = 0.0
                continue
            # moving: saturate the jerk at the acceleration limits and the top speed
            je = j
            if je > 0.0 and (a >= a_hi or (v >= v_top and a >= 0.0)):
                je = 0.0
            elif je < 0.0 and a <= a_lo:
                je = 0.0
            h = tau
            event = 0  # 0: none, 1: accel limit, 2: stop, 3: top speed
            if je > 0.0:
                t_lim = (a_hi - a) / je
                if t_lim < h:
                    h, event = t_lim, 1
            elif je < 0.0:
                t_lim = (a_lo - a) / je
                if t_lim < h:
                    h, event = t_lim, 1
            if a < 0.0 or je < 0.0 or v <= 0.0:
                ts = first_zero(v, a, je, h)
                if ts <= h:
                    h, event = ts, 2
            if event != 2 and (a > 0.0 or je > 0.0):
                tt = first_zero(v_top - v, -a, -je, h)
                if tt < h or (tt <= h and event == 0):
                    h, event = tt, 3
            if h > 0.0:
                segments.append((h, a, je))
                x += h * (v + h * (0.5 * a + h * je / 6.0))
                v += h * (a + 0.5 * je * h)
                a += je * h
                tau -= h
            if event == 1:
                a = a_hi if je > 0.0 else a_lo
            elif event == 2:
                self.stop_jolt = max(self.stop_jolt, abs(a))
                v = 0.0
                a = 0.0
                self.at_rest = True
                self._rest_drive = 0.0
            elif event == 3:
                v = v_top
                if a > 0.0:
                    a = 0.0
            elif v < 0.0:  # pragma: no cover - round-off guard; first_zero catches real stops
                v = 0.0
        self.position, self.speed, self.accel = x, v, a
