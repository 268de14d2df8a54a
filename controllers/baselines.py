"""Non-MPC baselines a practitioner would use instead of the paper's controller.

* :class:`IDMPolicy` – the Intelligent Driver Model longitudinal law, computed by highway-env's
  own :class:`highway_env.vehicle.behavior.IDMVehicle` (not re-typed here), with bus parameters:
  it follows the desired speed, a lead vehicle, and treats static obstacles and stop lines as a
  standing vehicle.
* :class:`TTCBrakePolicy` – a cruise control with a constant-deceleration stop at stop lines and
  an automatic emergency brake staged on time-to-collision (TTC), as in production AEB systems.
* :class:`RandomPolicy` – uniform random jerk actions (the policy the shield is tested around).

Each is a policy with stable-baselines3's ``predict`` signature, driving from the env's
observation fields (read by name), like the MPC controllers. The first two compute a desired
acceleration; :class:`AccelerationTracker` turns it into the env's normalised jerk action, at
most the physical jerk limit, so that the acceleration reaches the command one control period
later.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from lexbus.bus_env.checks import NONNEGATIVE, POSITIVE, Checked, spec_field
from lexbus.bus_env.params import BusParams
from lexbus.controllers.policy import SB3Policy

#: Length (m) assumed for a lead vehicle, whose rear the observation gives (a car).
LEAD_VEHICLE_LENGTH = 4.5


class AccelerationTracker(SB3Policy):
    """Observation decoding and acceleration -> normalised jerk, shared by the baselines.

    Subclasses implement :meth:`desired_accel` (m/s^2) from a ``field(name)`` reader; the jerk
    (m/s^3) that reaches it one control period later, within the physical jerk limit, is the
    action (``predict``: :class:`lexbus.controllers.policy.SB3Policy`).
    """

    def __init__(self, env: Any, params: BusParams | None = None) -> None:
        if env is None:
            raise ValueError(f"{type(self).__name__} needs an env (it reads the observation "
                             "fields, control period and action scale from it)")
        base = env.unwrapped
        self.env = env
        self.params = params if params is not None else getattr(base, "params", BusParams())
        self._index = {name: i for i, name in enumerate(base.observation_fields)}
        self.dt = float(base.config["dt"])
        self.action_scale = float(base.config["max_jerk"])
        limits = getattr(base, "limits", None)
        self.max_jerk = float(limits.max_jerk) if limits is not None else self.action_scale
        self.max_brake = float(limits.max_brake_decel) if limits is not None else 6.5
        self.max_traction = float(limits.max_traction_accel) if limits is not None else 1.5

    def desired_accel(self, field: Any) -> float:
        """The acceleration (m/s^2) to reach, from ``field(name)`` (observation fields by name)."""
        raise NotImplementedError

    def _act(self, obs: np.ndarray) -> np.ndarray:
        index = self._index

        def field(name: str) -> float:
            return float(obs[index[name]])

        target = min(max(self.desired_accel(field), -self.max_brake), self.max_traction)
        jerk = (target - field("accel")) / self.dt
        jerk = min(max(jerk, -self.max_jerk), self.max_jerk)
        return np.array([np.clip(jerk / self.action_scale, -1.0, 1.0)], dtype=np.float32)


def _front(field: Any) -> tuple[float, float, float, bool] | None:
    """(bumper gap m, speed m/s, length m, is a stop line) of what the bus must not run into:
    the obstacle ahead or the stop line, whichever is nearer (a stop line is a standing object
    of length 0)."""
    best: tuple[float, float, float, bool] | None = None
    if field("obstacle_present") > 0.5:
        is_vehicle = field("obstacle_is_vehicle") > 0.5
        best = (max(field("obstacle_distance"), 0.0),
                field("obstacle_speed") if is_vehicle else 0.0,
                LEAD_VEHICLE_LENGTH if is_vehicle else 0.0, False)
    if field("stop_present") > 0.5:
        d = max(field("stop_distance"), 0.0)
        if best is None or d < best[0]:
            best = (d, 0.0, 0.0, True)
    return best


@dataclass(frozen=True)
class IDMParameters(Checked):
    """IDM parameters for a city bus (Treiber & Kesting's urban-bus values, rounded).

    Attributes:
        max_accel: IDM's a (m/s^2, > 0), the comfortable acceleration.
        comfort_decel: IDM's b (m/s^2, > 0), the comfortable deceleration; default a_c.
        jam_distance: s0 (m, >= 0), the standstill gap to a vehicle or an obstacle.
        stop_line_distance: s0 (m, >= 0) in front of a stop line.
        time_headway: T (s, > 0).
        delta: the acceleration exponent (> 0).
    """

    max_accel: float = spec_field(1.0, POSITIVE)
    comfort_decel: float = spec_field(1.23, POSITIVE)
    jam_distance: float = spec_field(2.0, NONNEGATIVE)
    stop_line_distance: float = spec_field(0.5, NONNEGATIVE)
    time_headway: float = spec_field(1.5, POSITIVE)
    delta: float = spec_field(4.0, POSITIVE)


class IDMPolicy(AccelerationTracker):
    """highway-env's IDM (:meth:`IDMVehicle.acceleration`) driving the bus.

    A one-lane highway-env road holds an ego IDM vehicle and a "front" vehicle standing for the
    observed obstacle or stop line; their positions and speeds are updated from each observation
    and highway-env computes the IDM acceleration. highway-env divides the desired gap by the
    distance between the two vehicles' *reference points* (``lane_distance_to``), with the car
    length folded into ``DISTANCE_WANTED = 5 m + LENGTH``: placed at their true centres, the
    interaction term a (s*/d)^2 stays finite as the bumper gap closes (d -> half lengths) and the
    bus rolls through stop lines. So the front vehicle is placed at the *bumper gap* from the
    ego's reference point and ``DISTANCE_WANTED`` is the jam distance s0: exactly Treiber's IDM
    on the gap.
    """

    def __init__(self, env: Any, params: BusParams | None = None,
                 idm: IDMParameters | None = None) -> None:
        super().__init__(env, params)
        from highway_env.road.road import Road, RoadNetwork
        from highway_env.vehicle.behavior import IDMVehicle
        from highway_env.vehicle.kinematics import Vehicle

        self.idm = idm if idm is not None else IDMParameters()
        road = Road(network=RoadNetwork.straight_road_network(lanes=1, length=1e6),
                    np_random=np.random.default_rng(0))
        ego = IDMVehicle(road, [0.0, 0.0], speed=0.0, enable_lane_change=False)
        ego.COMFORT_ACC_MAX = self.idm.max_accel
        ego.COMFORT_ACC_MIN = -self.idm.comfort_decel
        ego.TIME_WANTED = self.idm.time_headway
        ego.DELTA = self.idm.delta
        front = Vehicle(road, [10.0, 0.0], speed=0.0)
        self._ego, self._front_vehicle = ego, front

    def desired_accel(self, field: Any) -> float:
        ego = self._ego
        ego.speed = field("speed")
        ego.target_speed = field("desired_speed")
        front = _front(field)
        if front is None:
            return float(ego.acceleration(ego, None))
        gap, speed, _, stop_line = front
        ego.DISTANCE_WANTED = self.idm.stop_line_distance if stop_line else self.idm.jam_distance
        other = self._front_vehicle
        other.position = np.array([max(gap, 1e-3), 0.0])
        other.speed = speed
        return float(ego.acceleration(ego, other))


@dataclass(frozen=True)
class TTCParameters(Checked):
    """Cruise control, stop-line braking and a two-stage emergency brake.

    Attributes:
        cruise_gain: speed error to acceleration (1/s) of the cruise control.
        cruise_accel: acceleration limit of the cruise control (m/s^2).
        stop_trigger: start braking for a stop line once the constant deceleration that stops
            exactly on it exceeds this (m/s^2); then brake at that deceleration.
        stop_margin: stop this far before a stop line (m).
        warning_ttc: below this TTC (s) brake at ``warning_decel``.
        warning_decel: partial emergency braking (m/s^2); default a_max.
        emergency_ttc: below this TTC (s) brake at the physical limit.
        min_gap: closer than this to an obstacle (m), brake and hold (no creeping into it
            once stopped: at standstill the TTC is infinite).
    """

    cruise_gain: float = spec_field(0.5, POSITIVE)
    cruise_accel: float = spec_field(1.0, POSITIVE)
    stop_trigger: float = spec_field(1.0, POSITIVE)
    stop_margin: float = spec_field(0.5, NONNEGATIVE)
    warning_ttc: float = spec_field(3.0, POSITIVE)
    warning_decel: float = spec_field(3.7, POSITIVE)
    emergency_ttc: float = spec_field(1.5, POSITIVE)
    min_gap: float = spec_field(2.0, POSITIVE)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.emergency_ttc > self.warning_ttc:
            raise ValueError("TTCParameters.emergency_ttc must be <= warning_ttc")


class TTCBrakePolicy(AccelerationTracker):
    """Cruise control + constant-deceleration stops + a TTC-staged automatic emergency brake.

    * cruise: a = clip(k (v_des - v), -a_c, ``cruise_accel``);
    * stop lines (red lights, bus stops, terminal): once the constant deceleration
      v^2 / (2 (d - margin)) that stops on the line exceeds ``stop_trigger``, brake with it;
    * obstacles (objects, people, the rear of a lead vehicle): TTC = gap / closing speed;
      below ``warning_ttc`` brake at ``warning_decel``, below ``emergency_ttc`` at the
      physical braking limit; closer than ``min_gap`` brake and hold. The lowest command
      wins.
    """

    def __init__(self, env: Any, params: BusParams | None = None,
                 ttc: TTCParameters | None = None) -> None:
        super().__init__(env, params)
        self.ttc = ttc if ttc is not None else TTCParameters()

    def desired_accel(self, field: Any) -> float:
        p, c = self.params, self.ttc
        v = field("speed")
        accel = min(max(c.cruise_gain * (field("desired_speed") - v), -p.comfort_accel),
                    c.cruise_accel)
        if field("stop_present") > 0.5:
            room = field("stop_distance") - c.stop_margin
            need = v * v / (2.0 * room) if room > 1e-3 else math.inf
            if need >= c.stop_trigger:
                accel = min(accel, -min(need, self.max_brake))
        if field("obstacle_present") > 0.5:
            gap = max(field("obstacle_distance"), 0.0)
            closing = v - (field("obstacle_speed") if field("obstacle_is_vehicle") > 0.5 else 0.0)
            if gap < c.min_gap:
                accel = min(accel, -c.warning_decel)
            elif closing > 1e-6:
                ttc = gap / closing
                if ttc < c.emergency_ttc:
                    accel = -self.max_brake
                elif ttc < c.warning_ttc:
                    accel = min(accel, -c.warning_decel)
        return accel


class RandomPolicy(SB3Policy):
    """Uniformly random normalised jerk, reseeded per episode for reproducible benchmarks.

    One uniform action per observation, drawn in order. ``episode_start`` does not reseed the
    stream: the caller starts each episode's stream with ``reset(seed)``.
    """

    resets_on_episode_start = False

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode's action stream (``seed`` makes it reproducible)."""
        self.rng = np.random.default_rng(seed)

    def _act(self, obs: np.ndarray) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, size=(1,)).astype(np.float32)
