"""The per-step reward and safety cost of BusDecel-v0 and BusTraffic-v0.

With v̄ = Δx / dt the mean speed over the step (m/s) and v_des the desired speed (LexP (3)), the
terms (:class:`RewardTerms`, signed: positive is good) are

- ``progress`` = dt * min(v̄, v_des) / v_des: 1 per second driven at the desired speed;
- ``overspeed`` = -dt * max(0, v̄ - v_des) / v_des;
- ``comfort`` = -∫ max(0, |a| - a_c) dt (m/s, eq. (4)) and ``safety`` = -∫ max(0, |a| - a_max) dt
  (Sec. IV), from :mod:`lexbus.bus_env.excess`;
- ``jerk`` = -dt * u², u the normalised jerk action;
- ``passenger_step`` = -(recovery steps), ``passenger_fall`` = -(falls) of the standing
  passengers (Sec. II);
- ``collision`` = -1 and ``collision_energy`` = -E on a collision, E = ½ m v² the impact energy
  (MJ, v the impact speed, relative to a lead vehicle);
- ``red_light`` = -1 for crossing a red stop line, ``missed_stop`` = -1 for passing a bus stop or
  the terminal without stopping, ``arrival`` = +1 on arriving at the terminal.

The reward is their sum weighted by :class:`RewardWeights` (``config["reward"]``).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import NamedTuple

from lexbus.bus_env.config import Real, Section, spec_field

#: A reward weight: a dimensionless multiplier >= 0.
WEIGHT = Real(0.0, 1e6)


@dataclass(frozen=True)
class RewardWeights(Section):
    """Weights of the :class:`RewardTerms` (dimensionless, >= 0; ``config["reward"]``)."""

    progress: float = spec_field(1.0, WEIGHT)
    overspeed: float = spec_field(1.0, WEIGHT)
    comfort: float = spec_field(1.0, WEIGHT)
    safety: float = spec_field(10.0, WEIGHT)
    jerk: float = spec_field(0.05, WEIGHT)
    passenger_step: float = spec_field(1.0, WEIGHT)
    passenger_fall: float = spec_field(20.0, WEIGHT)
    collision: float = spec_field(50.0, WEIGHT)
    collision_energy: float = spec_field(100.0, WEIGHT)
    red_light: float = spec_field(20.0, WEIGHT)
    missed_stop: float = spec_field(10.0, WEIGHT)
    arrival: float = spec_field(10.0, WEIGHT)
    prefix = "reward"


class RewardTerms(NamedTuple):
    """The unweighted reward terms of one step (see the module docstring; same names as the
    :class:`RewardWeights`)."""

    progress: float
    overspeed: float
    comfort: float
    safety: float
    jerk: float
    passenger_step: float
    passenger_fall: float
    collision: float
    collision_energy: float
    red_light: float
    missed_stop: float
    arrival: float


#: No step yet: every term 0.
NO_TERMS = RewardTerms(*(0.0 for _ in RewardTerms._fields))


class StepReward:
    """The reward of one step for fixed weights, control period ``dt`` (s) and bus ``mass``
    (kg).

    :meth:`terms` gives the unweighted terms, :meth:`weighted` their weighted sum and
    :meth:`total` the same sum in one expression (the env's per-step hot path); ``total`` and
    ``weighted(terms(...))`` agree to float rounding (the weights multiply before the
    divisions in ``total``).

    Arguments of :meth:`total` and :meth:`terms`: ``desired_speed`` v_des (m/s), ``distance``
    Δx driven in the step (m), ``action`` the normalised jerk u in [-1, 1], ``comfort_area`` and
    ``safety_area`` the excess integrals (m/s), ``passenger_steps`` and ``passenger_falls``
    (counts), ``collision`` and its ``impact_speed`` (m/s), ``red_light``, ``missed_stop`` (a bus
    stop or the terminal passed) and ``arrived`` (flags).
    """

    def __init__(self, weights: RewardWeights, dt: float, mass: float) -> None:
        self.weights = weights
        self.dt = float(dt)
        self.mass = float(mass)
        self._w = tuple(float(getattr(weights, f.name)) for f in fields(weights))
        (progress, overspeed, self._comfort, self._safety, jerk, self._step, self._fall,
         self._collision, self._energy, self._red, self._missed, self._arrival) = self._w
        # the products total() starts with (the same floats as when evaluated left to right)
        self._progress_dt = progress * self.dt
        self._overspeed_dt = overspeed * self.dt
        self._jerk_dt = jerk * self.dt
        self._half_mass = 0.5 * self.mass

    def total(self, desired_speed: float, distance: float, action: float, comfort_area: float,
              safety_area: float, passenger_steps: int, passenger_falls: int, collision: bool,
              impact_speed: float, red_light: bool, missed_stop: bool, arrived: bool) -> float:
        """The weighted reward of one step."""
        v_des = desired_speed
        vbar = distance / self.dt
        reward = self._progress_dt * (vbar if vbar < v_des else v_des) / v_des
        if vbar > v_des:
            reward -= self._overspeed_dt * (vbar - v_des) / v_des
        reward -= (self._comfort * comfort_area + self._safety * safety_area
                   + self._jerk_dt * action * action)
        if passenger_steps or passenger_falls:
            reward -= self._step * passenger_steps + self._fall * passenger_falls
        if collision:
            energy = self._half_mass * impact_speed * impact_speed * 1e-6
            reward -= self._collision + self._energy * energy
        if red_light:
            reward -= self._red
        if missed_stop:
            reward -= self._missed
        if arrived:
            reward += self._arrival
        return reward

    def terms(self, desired_speed: float, distance: float, action: float, comfort_area: float,
              safety_area: float, passenger_steps: int, passenger_falls: int, collision: bool,
              impact_speed: float, red_light: bool, missed_stop: bool, arrived: bool
              ) -> RewardTerms:
        """The unweighted reward terms of one step."""
        dt = self.dt
        v_des = desired_speed
        vbar = distance / dt
        energy = 0.0
        if collision:
            energy = 0.5 * self.mass * impact_speed ** 2 * 1e-6
        return RewardTerms(
            progress=dt * min(vbar, v_des) / v_des,
            overspeed=-dt * max(0.0, vbar - v_des) / v_des,
            comfort=-comfort_area,
            safety=-safety_area,
            jerk=-dt * action * action,
            passenger_step=-float(passenger_steps),
            passenger_fall=-float(passenger_falls),
            collision=-1.0 if collision else 0.0,
            collision_energy=-energy,
            red_light=-1.0 if red_light else 0.0,
            missed_stop=-1.0 if missed_stop else 0.0,
            arrival=1.0 if arrived else 0.0,
        )

    def weighted(self, terms: RewardTerms) -> float:
        """The weighted sum of ``terms``."""
        return float(sum(w * t for w, t in zip(self._w, terms, strict=True)))


def step_cost(passenger_falls: int, safety_time: float, collision: bool,
              red_light: bool = False) -> float:
    """Safety violations of one step (safety-gymnasium's ``info["cost"]``, >= 0): new passenger
    falls, + 1 if |a| exceeded a_max for ``safety_time`` > 0 s, + 1 for a collision, + 1 for a
    red-light violation."""
    cost = float(passenger_falls) + (1.0 if safety_time > 0.0 else 0.0)
    if collision:
        cost += 1.0
    if red_light:
        cost += 1.0
    return cost
