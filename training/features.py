"""Scaled features of a ``BusDecel-v0`` observation, shared by the RL agents and the imitation net.

The raw observation mixes metres (up to the 100 m sensor range), seconds (up to 180 s) and 0/1
flags; an MLP learns far better from inputs of order one. :class:`FeatureMap` maps an observation
(or a batch) to a fixed-size float32 vector, reading fields by name (never by index):

- every distance divided by the sensor range R, speeds by v_max (11.11 m/s), accelerations by
  a_max (3.7 m/s^2), jerk by the action scale ``max_jerk`` (m/s^3), times to step in by 3 s, the
  light's time to change by 30 s (clipped at 4) and the dwell by 15 s; flags as they are;
- the **phase** within the MPC's absolute 1 s grid, phi = (t mod T) / T, as (phi, sin 2 pi phi,
  cos 2 pi phi): the lexicographic MPC re-plans at grid points and follows a constant jerk in
  between (``controllers.closed_loop``), so its action depends on the phase, which an MLP cannot
  extract from the raw time;
- the comfortable **braking demand** v^2 / (2 d a_c) towards the nearest static bound (obstacle or
  stop line, d the distance, clipped at 0.5 m; the value clipped at 5): 1 means "brake at a_c
  now" (Sec. III); and the same towards a lead vehicle's worst-case stopping point.

The absolute time and position are left out (the stop line fields carry the terminal). The map is
a pure function of its :class:`FeatureConfig`, which pretrained agents store.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lexbus.bus_env.checks import require_finite
from lexbus.bus_env.observation import OBSERVATION_FIELDS

#: (field, scale): feature = obs[field] / scale.
_SCALED: tuple[tuple[str, str], ...] = (
    ("speed", "v"), ("accel", "a"), ("desired_speed", "v"),
    ("obstacle_present", "1"), ("obstacle_distance", "R"), ("obstacle_speed", "v"),
    ("obstacle_accel", "a"), ("obstacle_is_person", "1"), ("obstacle_is_vehicle", "1"),
    ("stop_present", "1"), ("stop_distance", "R"), ("light_present", "1"),
    ("light_distance", "R"), ("light_is_red", "1"), ("light_time_to_change", "ttc"),
    ("pedestrian_present", "1"), ("pedestrian_distance", "R"),
    ("pedestrian_time_to_step_in", "step"), ("light_is_amber", "1"), ("stop_is_terminal", "1"),
    ("dwell_remaining", "dwell"), ("accel_command", "a"), ("jerk", "j"),
    ("pedestrian2_present", "1"), ("pedestrian2_distance", "R"),
    ("pedestrian2_time_to_step_in", "step"),
)
_EXTRA = ("phase", "phase_sin", "phase_cos", "brake_demand", "lead_brake_demand")
FEATURE_NAMES: tuple[str, ...] = tuple(f for f, _ in _SCALED) + _EXTRA


@dataclass(frozen=True)
class FeatureConfig:
    """Scales of :class:`FeatureMap` (SI units).

    Attributes:
        sensor_range: R (m); max_speed: v_max (m/s); safety_accel: a_max (m/s^2);
        comfort_accel: a_c (m/s^2); max_jerk: the action scale (m/s^3); T: the MPC grid (s);
        lead_brake_decel: worst-case braking of a lead vehicle (m/s^2), as LexMPC's;
        fields: the env's observation field names, in order.
    """

    sensor_range: float = 100.0
    max_speed: float = 11.11
    safety_accel: float = 3.7
    comfort_accel: float = 1.23
    max_jerk: float = 10.0
    T: float = 1.0
    lead_brake_decel: float = 6.0
    fields: tuple[str, ...] = OBSERVATION_FIELDS

    def __post_init__(self) -> None:
        require_finite(self, ("sensor_range", "max_speed", "safety_accel", "comfort_accel",
                              "max_jerk", "T", "lead_brake_decel"),
                       label="feature config '{name}'", store=True)
        object.__setattr__(self, "fields", tuple(self.fields))
        missing = [f for f, _ in _SCALED if f not in self.fields] + \
            [f for f in ("time",) if f not in self.fields]
        if missing:
            raise ValueError(f"feature config 'fields' lacks {', '.join(missing)}")

    @classmethod
    def from_env(cls, env: gym.Env) -> FeatureConfig:
        """The scales of a ``BusDecel-v0`` env (possibly wrapped)."""
        base = env.unwrapped
        p = base.params
        return cls(sensor_range=float(base.config["sensor_range"]), max_speed=p.max_speed,
                   safety_accel=p.safety_accel, comfort_accel=p.comfort_accel,
                   max_jerk=float(base.config["max_jerk"]), T=p.T,
                   fields=tuple(base.observation_fields))

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["fields"] = list(self.fields)
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FeatureConfig:
        return cls(**{**data, "fields": tuple(data.get("fields", OBSERVATION_FIELDS))})


class FeatureMap:
    """Observation(s) -> features (float32), vectorised over leading batch dimensions."""

    def __init__(self, config: FeatureConfig | None = None) -> None:
        self.config = c = config or FeatureConfig()
        idx = {name: i for i, name in enumerate(c.fields)}
        self._n_obs = len(c.fields)
        scale = {"1": 1.0, "R": c.sensor_range, "v": c.max_speed, "a": c.safety_accel,
                 "j": c.max_jerk, "ttc": 30.0, "step": 3.0, "dwell": 15.0}
        self._cols = np.array([idx[f] for f, _ in _SCALED])
        self._scale = np.array([scale[s] for _, s in _SCALED])
        self._cols_list = self._cols.tolist()
        self._scale_list = self._scale.tolist()
        self._i = idx
        self.size = len(FEATURE_NAMES)
        self.names = FEATURE_NAMES

    def for_fields(self, fields: Sequence[str]) -> FeatureMap:
        """The same features read from observations with these fields (by name, in this order):
        e.g. BusTraffic-v0's, which appends a curvature preview to BusDecel-v0's fields.
        ValueError if a field the features need is missing."""
        if tuple(fields) == self.config.fields:
            return self
        return FeatureMap(replace(self.config, fields=tuple(fields)))

    def __call__(self, obs: np.ndarray | Sequence[float]) -> np.ndarray:
        o = np.asarray(obs, dtype=np.float64)
        if o.shape[-1] != self._n_obs:
            raise ValueError(f"observation has {o.shape[-1]} values, expected {self._n_obs}")
        if o.ndim == 1:
            return self._single(o.tolist())
        return self._batch(o)

    def _single(self, o: list[float]) -> np.ndarray:
        """One observation in plain Python floats (~10 us instead of ~50 us of numpy calls);
        the same arithmetic as :meth:`_batch`."""
        c, i = self.config, self._i
        out = [o[j] / s for j, s in zip(self._cols_list, self._scale_list, strict=True)]
        if out[14] > 4.0:
            out[14] = 4.0
        phase = math.fmod(o[i["time"]], c.T) / c.T
        if phase > 1.0 - 1e-6:
            phase = 0.0
        v = o[i["speed"]]
        R = c.sensor_range
        static = R
        present = o[i["obstacle_present"]] > 0.5
        vehicle = o[i["obstacle_is_vehicle"]] > 0.5
        dist = o[i["obstacle_distance"]]
        if present and not vehicle:
            static = min(static, dist)
        if o[i["stop_present"]] > 0.5:
            static = min(static, o[i["stop_distance"]])
        demand = min(v * v / (2.0 * max(static, 0.5) * c.comfort_accel), 5.0)
        lead = 0.0
        if present and vehicle:
            vl = max(o[i["obstacle_speed"]], 0.0)
            lead_stop = dist + vl * vl / (2.0 * c.lead_brake_decel)
            lead = min(v * v / (2.0 * max(lead_stop, 0.5) * c.comfort_accel), 5.0)
        out += [phase, math.sin(2.0 * math.pi * phase), math.cos(2.0 * math.pi * phase),
                demand, lead]
        return np.array(out, dtype=np.float32)

    def _batch(self, o: np.ndarray) -> np.ndarray:
        c, i = self.config, self._i
        out = np.empty(o.shape[:-1] + (self.size,))
        k = len(self._cols)
        out[..., :k] = o[..., self._cols] / self._scale
        np.minimum(out[..., 14], 4.0, out=out[..., 14])  # light_time_to_change
        phase = np.fmod(o[..., i["time"]], c.T) / c.T
        phase = np.where(phase > 1.0 - 1e-6, 0.0, phase)  # float32 time a hair below a grid point
        out[..., k] = phase
        out[..., k + 1] = np.sin(2.0 * np.pi * phase)
        out[..., k + 2] = np.cos(2.0 * np.pi * phase)
        v = o[..., i["speed"]]
        R = c.sensor_range
        static = np.full(v.shape, R)
        present = o[..., i["obstacle_present"]] > 0.5
        vehicle = o[..., i["obstacle_is_vehicle"]] > 0.5
        dist = o[..., i["obstacle_distance"]]
        static = np.where(present & ~vehicle, np.minimum(static, dist), static)
        stop = o[..., i["stop_present"]] > 0.5
        static = np.where(stop, np.minimum(static, o[..., i["stop_distance"]]), static)
        demand = v * v / (2.0 * np.maximum(static, 0.5) * c.comfort_accel)
        out[..., k + 3] = np.minimum(demand, 5.0)
        vl = np.maximum(o[..., i["obstacle_speed"]], 0.0)
        lead_stop = dist + vl * vl / (2.0 * c.lead_brake_decel)
        lead_demand = v * v / (2.0 * np.maximum(lead_stop, 0.5) * c.comfort_accel)
        out[..., k + 4] = np.where(present & vehicle, np.minimum(lead_demand, 5.0), 0.0)
        return out.astype(np.float32)


class BusFeatures(gym.ObservationWrapper):
    """``BusDecel-v0`` with :class:`FeatureMap` observations (an rl-zoo ``env_wrapper``)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.feature_config = FeatureConfig.from_env(env)
        self.feature_map = FeatureMap(self.feature_config)
        n = self.feature_map.size
        self.observation_space = spaces.Box(-10.0, 10.0, shape=(n,), dtype=np.float32)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return self.feature_map(observation)
