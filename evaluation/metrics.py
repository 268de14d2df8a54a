"""Per-episode metrics from an env's step stream, and their aggregates over episodes.

:class:`EpisodeRecorder` is fed every step's ``info`` dict (BusDecel-v0's keys, see
``bus_env.env``) and observation, plus the controller's compute time per decision, and returns
an :class:`EpisodeMetrics`. Everything is read from ``info`` except two quantities that need what
the bus *saw*: the avoidability of a collision (the state when the obstacle first appeared) and
the time in Fig. 8's region V (the pedestrians on the sidewalk), both read from the observation
by field name.

Definitions (units in brackets):

* ``collision`` (0/1) and ``impact_speed`` [m/s] (relative to a lead vehicle);
* ``avoidable_collision`` (0/1): the strict LexMPC (10), planning from the state of the first
  observation that showed the obstacle it hit (on the 1 s grid aligned to absolute time, as in
  closed loop), finds a plan with collision slack w = 0; for a lead vehicle, under the MPC's
  worst-case braking assumption (so "avoidable" means *certainly* avoidable by the strict MPC);
  :class:`AvoidabilityJudge` says which obstacle was hit and decides;
* ``comfort_excess_time`` [s] and ``comfort_excess_area`` [m/s]: time with |a| > a_c and the
  integral of |a| - a_c over it, exact over each step; ``safety_excess_time`` [s],
  ``safety_excess_area`` [m/s] the same above a_max;
* ``passenger_steps``, ``passenger_falls``: recovery steps and falls of standing passengers;
  ``falls_by_cause``, ``steps_by_cause``: the same split by the cause the env attributes to
  each loss of balance (``info["passenger_event_cause"]``, :mod:`lexbus.bus_env.fall_cause`);
* ``jerk_rms``, ``jerk_peak`` [m/s^3] of the applied jerk;
* ``stop_jolt`` [m/s^2]: the largest |a| just before the bus came to rest (the sudden drop of
  deceleration at a stop, Sec. VI);
* ``speed_ratio``: mean speed (distance / time) over the desired speed;
* ``travel_time`` [s]: episode duration; ``arrived`` (0/1): reached the terminal;
* ``stop_error`` [m]: mean |distance to the stop line| when the bus first comes to rest within
  5 m of a stop line it must stop at (red or amber light, bus stop, terminal; NaN if none);
* ``red_light_violations``: red stop lines crossed;
* ``region_v_time`` [s]: time with a pedestrian (the next or the one after) in region V of
  Fig. 8 (too close to stop, too early to have passed; ``controllers.defensive.step_in_region``);
* ``shield_interventions``: steps where a shield changed the policy's action;
* ``decision_ms`` [ms]: the controller's compute time per decision (its ``predict`` plus a
  shield's decision), summarised as median and 99th percentile.

Aggregates (:func:`aggregate`) are means over episodes with a 95 % confidence half-width
(normal approximation, 1.96 s / sqrt(n)); rates are means of 0/1 values. Mean impact speed is
over the episodes with a collision; stop error over the episodes with a served stop.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from lexbus.bus_env.fall_cause import CAUSES
from lexbus.bus_env.params import BusParams
from lexbus.controllers.closed_loop import LeadVehicle
from lexbus.controllers.defensive import step_in_region
from lexbus.controllers.motion import time_to_grid_point

#: Speed (m/s) at or below which the bus is at rest (the env's standstill hold is 1 mm/s).
STANDSTILL_SPEED = 1e-3
#: A bus coming to rest within this distance (m) of a stop line has stopped *at* it.
STOP_LINE_RANGE = 5.0

#: Metrics averaged by :func:`aggregate` (per episode), in table order.
EPISODE_METRICS: tuple[str, ...] = (
    "collision", "avoidable_collision", "impact_speed", "comfort_excess_time",
    "comfort_excess_area", "safety_excess_time", "safety_excess_area", "passenger_steps",
    "passenger_falls", "jerk_rms", "jerk_peak", "stop_jolt", "speed_ratio", "travel_time",
    "arrived", "stop_error", "red_light_violations", "region_v_time", "shield_interventions",
)


@dataclass
class EpisodeMetrics:
    """The metrics of one episode (see the module docstring for definitions and units)."""

    controller: str
    suite: str
    seed: int
    scenario: str
    steps: int
    collision: float
    avoidable_collision: float
    impact_speed: float
    comfort_excess_time: float
    comfort_excess_area: float
    safety_excess_time: float
    safety_excess_area: float
    passenger_steps: float
    passenger_falls: float
    jerk_rms: float
    jerk_peak: float
    stop_jolt: float
    speed_ratio: float
    travel_time: float
    arrived: float
    stop_error: float
    red_light_violations: float
    region_v_time: float
    shield_interventions: float
    decision_ms: list[float] = field(default_factory=list, repr=False)
    falls_by_cause: dict[str, float] = field(default_factory=lambda: dict.fromkeys(CAUSES, 0.0))
    steps_by_cause: dict[str, float] = field(default_factory=lambda: dict.fromkeys(CAUSES, 0.0))

    def as_dict(self, with_decisions: bool = False) -> dict[str, Any]:
        """Flat: the per-cause counts as ``falls_by_cause.<cause>`` / ``steps_by_cause.<cause>``."""
        d = asdict(self)
        for key in ("falls_by_cause", "steps_by_cause"):
            for cause, value in d.pop(key).items():
                d[f"{key}.{cause}"] = value
        if not with_decisions:
            d.pop("decision_ms")
            ms = np.asarray(self.decision_ms)
            d["decision_ms_median"] = float(np.median(ms)) if ms.size else math.nan
            d["decision_ms_p99"] = float(np.percentile(ms, 99)) if ms.size else math.nan
        return d


#: the observation's pedestrian field prefixes (the next one and the one behind it)
_PEDESTRIANS = ("pedestrian", "pedestrian2")

#: Static obstacles whose near sides are observed closer than this (m) are one obstacle: the
#: observation's float32 distance resolves ~1e-5 m, and a bus standing a hair (< 1 mm, the env's
#: contact tolerance) past an obstacle observes it at distance 0.
SAME_OBSTACLE = 1e-2


@dataclass(frozen=True)
class Sighting:
    """The first observation of an obstacle: the bus state then, and the obstacle.

    Attributes:
        time: time of the observation (s).
        speed: bus speed (m/s), accel: bus acceleration (m/s^2), desired_speed: v_des (m/s).
        position: absolute position of a static obstacle's near side (m); None for a lead
            vehicle.
        world: the obstacle as keyword arguments of the MPCs' ``plan()``: ``{"obstacle":
            distance m}`` or ``{"lead": LeadVehicle}``.
    """

    time: float
    speed: float
    accel: float
    desired_speed: float
    position: float | None
    world: dict[str, Any]


class AvoidabilityJudge:
    """Could the strict LexMPC have avoided a collision, planning from the bus state at the
    moment the obstacle it hit appeared?

    Fed the observation and info of ``reset`` (:meth:`start`) and of every step without a
    collision (:meth:`note`), it keeps the first sighting of each obstacle (the world's
    obstacles appear at the end of a control period, so the first observation showing one is
    the first moment a controller could react) and which static obstacles are still present:
    the observation shows the nearest obstacle, so one seen nearer than it has left the lane.
    At a collision (:meth:`verdict`) the obstacle hit is the lead vehicle for a collision of
    kind ``"vehicle"`` (judged from its first sighting), else the static obstacle nearest to
    the bus among those present in the last observation (the first one the bus reaches in the
    next period, the only one it can hit), if the bus front passed its position.

    Args:
        observation_fields: the env's ``observation_fields`` (observations are read by name).
        params: bus parameters of the strict LexMPC (10).
        env: the env judged; its physical limits (jerk, traction, braking) bind the planner, as
            they bind every controller (without them the planner may ramp the deceleration
            faster than the bus can).
    """

    def __init__(self, observation_fields: Sequence[str], params: BusParams,
                 env: Any = None) -> None:
        from lexbus.controllers.mpc import LexMPC

        self.index = {name: i for i, name in enumerate(observation_fields)}
        self.params = params
        self.planner = LexMPC("strict", params=params,
                              env=None if env is None else env.unwrapped)
        # the closed loop's float32 tolerance, as the controllers have with an env
        self.planner.feasibility_tolerance = 1e-3
        self._forget()

    def _forget(self) -> None:
        #: every obstacle first seen this episode, in order
        self.sightings: list[Sighting] = []
        self._present: dict[float, Sighting] = {}  # static obstacles by near-side position
        self._vehicle: Sighting | None = None

    def _f(self, obs: Any, name: str) -> float:
        i = self.index.get(name)
        return 0.0 if i is None else float(obs[i])

    @property
    def static_obstacles_seen(self) -> int:
        """The static obstacles (objects, persons, pedestrians in the lane) seen this episode."""
        return sum(1 for s in self.sightings if s.position is not None)

    def start(self, obs: Any, info: Mapping[str, Any]) -> None:
        """Begin an episode at the observation and info of ``reset``."""
        self._forget()
        self.note(obs, info)

    def note(self, obs: Any, info: Mapping[str, Any]) -> None:
        """Record what an observation (and the info returned with it) shows."""
        present = self._present
        if self._f(obs, "obstacle_present") < 0.5:
            present.clear()  # every obstacle seen was in sensor range: all have left
            return
        x = float(info.get("position", self._f(obs, "position")))
        d = max(self._f(obs, "obstacle_distance"), 0.0)
        nearest = x + d
        for key in [k for k in present if k < nearest - SAME_OBSTACLE]:
            del present[key]  # nearer than the nearest obstacle: it has left
        vehicle = self._f(obs, "obstacle_is_vehicle") > 0.5
        if vehicle:
            if self._vehicle is not None:
                return
            world: dict[str, Any] = {"lead": LeadVehicle(d, self._f(obs, "obstacle_speed"),
                                                         self._f(obs, "obstacle_accel"))}
        else:
            if any(abs(k - nearest) < SAME_OBSTACLE for k in present):
                return
            world = {"obstacle": d}
        sighting = Sighting(float(info.get("time", self._f(obs, "time"))),
                            float(info.get("speed", self._f(obs, "speed"))),
                            float(info.get("accel", self._f(obs, "accel"))),
                            self._f(obs, "desired_speed"), None if vehicle else nearest, world)
        self.sightings.append(sighting)
        if vehicle:
            self._vehicle = sighting
        else:
            present[nearest] = sighting

    def hit(self, info: Mapping[str, Any]) -> Sighting | None:
        """The sighting of the obstacle the collision reported in ``info`` hit (None: nothing
        seen matches it)."""
        if info.get("collision_kind") == "vehicle":
            return self._vehicle
        if not self._present:
            return None
        nearest = min(self._present)
        if nearest > float(info["position"]) + SAME_OBSTACLE:
            return None  # the bus front did not reach it
        return self._present[nearest]

    def avoidable_from(self, sighting: Sighting) -> bool:
        """Whether the strict LexMPC, planning from ``sighting``'s state on the 1 s grid aligned
        to absolute time, finds a plan with collision slack w = 0."""
        first = time_to_grid_point(sighting.time, self.params.T)
        plan = self.planner.plan(sighting.speed, sighting.accel, sighting.desired_speed,
                                 first_interval=first, **sighting.world)
        return bool(plan.collision_free)

    def verdict(self, info: Mapping[str, Any]) -> float:
        """1.0 if the collision reported in ``info`` was avoidable, else 0.0 (also when what
        was hit had never been observed: nothing could react to it)."""
        sighting = self.hit(info)
        return 0.0 if sighting is None else float(self.avoidable_from(sighting))


class EpisodeRecorder:
    """Accumulates one episode's metrics from ``reset`` / ``step`` outputs.

    Args:
        observation_fields: the env's ``observation_fields`` (observations are read by name).
        params: bus parameters (limits, for region V and the avoidability planner).
        dt: control period (s).
        avoidability: judge each collision with an :class:`AvoidabilityJudge` (one strict
            LexMPC plan per collision); False leaves ``avoidable_collision`` = NaN.
        env: the env recorded, whose physical limits bind the judge's planner (a shielded
            agent's collision from 18 m at 11.1 m/s is not avoidable with the bus's 10 m/s^3
            of jerk, though it is with 16).
    """

    def __init__(self, observation_fields: Sequence[str], params: BusParams, dt: float,
                 avoidability: bool = True, env: Any = None) -> None:
        self.index = {name: i for i, name in enumerate(observation_fields)}
        self.params = params
        self.dt = float(dt)
        self.judge = (AvoidabilityJudge(observation_fields, params, env) if avoidability
                      else None)

    def _f(self, obs: Any, name: str, default: float = 0.0) -> float:
        i = self.index.get(name)
        return default if i is None else float(obs[i])

    def start(self, obs: np.ndarray, info: Mapping[str, Any], controller: str = "",
              suite: str = "", seed: int = 0, scenario: str = "") -> None:
        """Begin an episode at the observation and info of ``reset``."""
        self.meta = (controller, suite, int(seed), scenario)
        self.steps = 0
        self.time = 0.0
        self.position0 = float(info.get("position", self._f(obs, "position")))
        self.position = self.position0
        self.desired_speed = self._f(obs, "desired_speed")
        self.sums = dict.fromkeys(("comfort_excess_time", "comfort_excess_area",
                                   "safety_excess_time", "safety_excess_area",
                                   "passenger_steps", "passenger_falls", "shield_interventions",
                                   "red_light_violations",
                                   "region_v_time", "jerk_sq"), 0.0)
        self.jerk_peak = 0.0
        self.stop_jolt = 0.0
        self.stop_errors: list[float] = []
        self._lines_stopped_at: set[float] = set()
        self._moving = float(info.get("speed", self._f(obs, "speed"))) > STANDSTILL_SPEED
        self.collision = False
        self.avoidable = math.nan
        self.impact_speed = math.nan
        self.arrived = False
        self.decisions: list[float] = []
        self.by_cause = {"falls": dict.fromkeys(CAUSES, 0.0), "steps": dict.fromkeys(CAUSES, 0.0)}
        self._last_obs = np.asarray(obs).tolist()
        if self.judge is not None:
            self.judge.start(self._last_obs, info)

    def _note_stop(self, obs: np.ndarray, info: Mapping[str, Any]) -> None:
        """The bus came to rest: if it is at a stop line (red light, bus stop, terminal), the
        first rest in front of that line gives its stop error."""
        if self._f(obs, "stop_present") < 0.5:
            return
        d = self._f(obs, "stop_distance")
        if abs(d) > STOP_LINE_RANGE:
            return
        line = round(float(info.get("position", self._f(obs, "position"))) + d, 0)
        if line not in self._lines_stopped_at:
            self._lines_stopped_at.add(line)
            self.stop_errors.append(abs(d))

    def _region_v(self, obs: np.ndarray) -> bool:
        for prefix in _PEDESTRIANS:
            if self._f(obs, prefix + "_present") > 0.5 and step_in_region(
                    self._f(obs, prefix + "_time_to_step_in"), self._f(obs, prefix + "_distance"),
                    self._f(obs, "speed"), self.params, self._f(obs, "accel")) == 5:
                return True
        return False

    def step(self, obs: np.ndarray, info: Mapping[str, Any],
             decision_seconds: float | None = None) -> None:
        """Record one step (the observation and info it returned, and the decision time)."""
        prev_obs = self._last_obs
        obs = np.asarray(obs).tolist()  # plain floats: cheap field reads
        self.steps += 1
        s = self.sums
        for key in ("comfort_excess_time", "comfort_excess_area", "safety_excess_time",
                    "safety_excess_area", "passenger_steps", "passenger_falls"):
            s[key] += float(info.get(key, 0.0))
        cause = info.get("passenger_event_cause")
        if cause:
            self.by_cause["falls"][cause] += float(info.get("passenger_falls", 0.0))
            self.by_cause["steps"][cause] += float(info.get("passenger_steps", 0.0))
        s["shield_interventions"] += float(bool(info.get("shield_active", False)))
        s["red_light_violations"] += float(bool(info.get("red_light_violation", False)))
        jerk = float(info.get("jerk", 0.0))
        s["jerk_sq"] += jerk * jerk
        self.jerk_peak = max(self.jerk_peak, abs(jerk))
        self.stop_jolt = max(self.stop_jolt, float(info.get("stop_jolt", 0.0)))
        speed = float(info.get("speed", self._f(obs, "speed")))
        if self._moving and speed <= STANDSTILL_SPEED:
            self._note_stop(obs, info)
        self._moving = speed > STANDSTILL_SPEED
        if self._region_v(prev_obs):
            s["region_v_time"] += self.dt
        self.time = float(info.get("time", self.time + self.dt))
        self.position = float(info.get("position", self.position))
        if decision_seconds is not None:
            self.decisions.append(1e3 * decision_seconds)
        if info.get("collision"):
            self.collision = True
            self.impact_speed = float(info.get("impact_speed", math.nan))
            self.avoidable = math.nan if self.judge is None else self.judge.verdict(info)
        elif self.judge is not None:
            self.judge.note(obs, info)
        self.arrived = self.arrived or bool(info.get("arrived", False))
        self._last_obs = obs

    def finish(self) -> EpisodeMetrics:
        """The episode's metrics."""
        s = self.sums
        n = max(self.steps, 1)
        distance = self.position - self.position0
        ratio = (distance / self.time / self.desired_speed
                 if self.time > 0 and self.desired_speed > 0 else math.nan)
        controller, suite, seed, scenario = self.meta
        return EpisodeMetrics(
            controller=controller, suite=suite, seed=seed, scenario=scenario, steps=self.steps,
            collision=float(self.collision),
            avoidable_collision=(self.avoidable if self.collision else
                                 (0.0 if self.judge is not None else math.nan)),
            impact_speed=self.impact_speed,
            comfort_excess_time=s["comfort_excess_time"],
            comfort_excess_area=s["comfort_excess_area"],
            safety_excess_time=s["safety_excess_time"],
            safety_excess_area=s["safety_excess_area"],
            passenger_steps=s["passenger_steps"], passenger_falls=s["passenger_falls"],
            jerk_rms=math.sqrt(s["jerk_sq"] / n), jerk_peak=self.jerk_peak,
            stop_jolt=self.stop_jolt, speed_ratio=ratio, travel_time=self.time,
            arrived=float(self.arrived),
            stop_error=float(np.mean(self.stop_errors)) if self.stop_errors else math.nan,
            red_light_violations=s["red_light_violations"],
            region_v_time=s["region_v_time"],
            shield_interventions=s["shield_interventions"],
            decision_ms=self.decisions,
            falls_by_cause=dict(self.by_cause["falls"]),
            steps_by_cause=dict(self.by_cause["steps"]),
        )


def mean_ci(values: Sequence[float]) -> tuple[float, float, int]:
    """Mean, 95 % half-width (normal approximation) and count of the finite values."""
    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if x.size == 0:
        return math.nan, math.nan, 0
    half = 1.96 * float(np.std(x, ddof=1)) / math.sqrt(x.size) if x.size > 1 else math.nan
    return float(np.mean(x)), half, int(x.size)


def aggregate(episodes: Sequence[EpisodeMetrics]) -> dict[str, Any]:
    """One benchmark row from a (controller, suite)'s episodes.

    Keys of docs/design.md "Benchmark output" (``collision_rate``, ``avoidable_collision_rate``,
    ``impact_speed_mean``, ``comfort_excess_time``, ..., ``decision_ms_median``,
    ``decision_ms_p99``) plus ``<metric>_ci`` half-widths and the extra metrics.
    """
    if not episodes:
        raise ValueError("aggregate() needs at least one episode")
    row: dict[str, Any] = {"controller": episodes[0].controller, "suite": episodes[0].suite,
                           "episodes": len(episodes)}
    rename = {"collision": "collision_rate", "avoidable_collision": "avoidable_collision_rate",
              "impact_speed": "impact_speed_mean", "arrived": "arrival_rate"}
    for metric in EPISODE_METRICS:
        mean, half, _ = mean_ci([getattr(e, metric) for e in episodes])
        key = rename.get(metric, metric)
        row[key] = mean
        row[f"{key}_ci"] = half
    ms = np.concatenate([np.asarray(e.decision_ms, dtype=float) for e in episodes])
    row["decisions"] = int(ms.size)
    row["decision_ms_median"] = float(np.median(ms)) if ms.size else math.nan
    row["decision_ms_p99"] = float(np.percentile(ms, 99)) if ms.size else math.nan
    for key in ("falls_by_cause", "steps_by_cause"):  # cause -> mean per episode
        row[key] = {c: float(np.mean([getattr(e, key).get(c, 0.0) for e in episodes]))
                    for c in CAUSES}
    return row
