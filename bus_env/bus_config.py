"""The configuration keys of the bus that BusDecel-v0 and BusTraffic-v0 share.

Each env's config is this table's keys (:data:`BUS_KEYS`, plus the bus's dataclasses
``params``, ``limits``, ``actuator``, ``passengers`` and the ``reward`` weights) and its own; see
:func:`bus_defaults` and :class:`BusConfigured`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields
from typing import Any

from lexbus.bus_env.config import Pair, Real, Spec, build_dataclass, check_table
from lexbus.bus_env.dynamics import ActuatorModel, PhysicalLimits, make_actuator
from lexbus.bus_env.params import BusParams
from lexbus.bus_env.reward import RewardWeights
from lexbus.bus_env.scenario import PAPER_NOMINAL_SPEED

#: An episode's time limit (s): up to a day.
TIME_LIMIT = Real(0.0, 86400.0, "s", open_low=True)

#: The shared numeric keys and their ranges (SI units).
BUS_KEYS: dict[str, Spec] = {
    "dt": Real(1e-3, 1.0, "s"),
    "max_jerk": Real(0.01, 100.0, "m/s^3"),
    "desired_speed": Real(0.1, 50.0, "m/s"),
    "initial_speed_ratio": Pair(Real(0.0, 2.0)),
    "sensor_range": Real(1.0, 1000.0, "m"),
    "time_limit": TIME_LIMIT,
    "stop_tolerance": Real(1e-3, 10.0, "m"),
    "contact_tolerance": Real(0.0, 1.0, "m"),
}

#: Top-level keys whose dicts are checked by their own dataclasses, not by their defaults.
BUS_OPEN_KEYS: tuple[str, ...] = ("params", "passengers", "actuator")


def bus_defaults(time_limit: float) -> dict[str, Any]:
    """The shared keys' defaults, with the env's ``time_limit`` (s)."""
    return {
        "dt": 0.1,
        "max_jerk": 10.0,
        "desired_speed": PAPER_NOMINAL_SPEED,
        "initial_speed_ratio": [1.0, 1.0],
        "sensor_range": 100.0,
        "time_limit": time_limit,
        "stop_tolerance": 1.0,
        "contact_tolerance": 1e-3,
        "params": {},
        "limits": {f.name: f.default for f in fields(PhysicalLimits)},
        "actuator": "ideal",
        "passengers": {},
        "reward": RewardWeights().as_dict(),
    }


def passenger_config(name: str, value: Any) -> Any:
    """The :class:`~lexbus.bus_env.passengers.PassengerConfig` of ``config[name]`` (a dict of
    its fields, merged over its defaults), or None for no passengers."""
    if value is None:
        return None
    if not isinstance(value, Mapping):
        raise ValueError(f"config['{name}'] must be a dict or None, got {value!r}")
    from lexbus.bus_env.passengers import PassengerConfig

    return build_dataclass(name, value, PassengerConfig, lists_as_tuples=True)


class BusConfigured:
    """Mixin of both envs: the shared keys as attributes (SI units, see the envs' docstrings),
    set by :meth:`apply_bus_config`."""

    dt: float
    max_jerk: float
    desired_speed: float
    sensor_range: float
    time_limit: float
    stop_tolerance: float
    contact_tolerance: float
    params: BusParams
    limits: PhysicalLimits
    actuator: ActuatorModel
    reward_weights: RewardWeights

    def apply_bus_config(self, cfg: Mapping[str, Any]) -> None:
        """Validate the shared keys of the merged config ``cfg`` (a ``ValueError`` names a bad
        one) and set them as attributes: those above, the initial speed ratio as ``_ratio``
        and the passengers' config (None: no passengers) as ``_passenger_config``."""
        v = check_table(cfg, BUS_KEYS)
        params = build_dataclass("params", cfg["params"], BusParams)
        limits = build_dataclass("limits", cfg["limits"], PhysicalLimits)
        try:
            actuator = make_actuator(cfg["actuator"], params)
        except ValueError as err:
            raise ValueError(f"config['actuator']: {err}") from None
        passengers = passenger_config("passengers", cfg["passengers"])
        reward = RewardWeights.from_dict(cfg["reward"])
        self.dt = v["dt"]
        self.max_jerk = v["max_jerk"]
        self.desired_speed = v["desired_speed"]
        self.sensor_range = v["sensor_range"]
        self.time_limit = v["time_limit"]
        self.stop_tolerance = v["stop_tolerance"]
        self.contact_tolerance = v["contact_tolerance"]
        self.params = params
        self.limits = limits
        self.actuator = actuator
        self.reward_weights = reward
        self._ratio: tuple[float, float] = v["initial_speed_ratio"]
        self._passenger_config: Any = passengers
