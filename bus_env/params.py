"""Physical and controller constants of the paper's bus, in one frozen dataclass.

Every module takes a :class:`BusParams` instead of repeating constants. Defaults are the values
of Mifsud, Ciocca & Wieber, "Comfortable and Safe Decelerations for a Self-Driving Transit Bus",
ICRA 2021 (sections cited per field). SI units throughout.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

from lexbus.bus_env.config import Real, check_ranges

#: Physically meaningful ranges of the :class:`BusParams` fields (SI units); ``N`` is an int
#: in [2, 1000].
PARAM_RANGES: dict[str, Real] = {
    "T": Real(0.01, 10.0, "s"),
    "comfort_accel": Real(0.01, 20.0, "m/s^2"),
    "safety_accel": Real(0.01, 20.0, "m/s^2"),
    "max_speed": Real(0.1, 50.0, "m/s"),
    "nominal_speed": Real(0.1, 50.0, "m/s"),
    "foot_half_length": Real(0.01, 0.5, "m"),
    "com_height": Real(0.1, 3.0, "m"),
    "gravity": Real(1.0, 30.0, "m/s^2"),
    "alpha": Real(1e-9, 1e12),
    "beta": Real(1e-9, 1e12),
    "gamma": Real(1e-9, 1e6),
    "actuator_delay": Real(0.0, 5.0, "s"),
    "actuator_offset": Real(0.0, 5.0, "m/s^2"),
    "length": Real(1.0, 30.0, "m"),
    "width": Real(0.5, 5.0, "m"),
    "mass": Real(100.0, 1e6, "kg"),
}
_MAX_N = 1000


@dataclass(frozen=True)
class BusParams:
    """Constants of the bus, its passengers and the MPC of the paper.

    Attributes:
        T: MPC interval (s); jerk is constant on each interval, eq. (2).
        N: number of intervals in the horizon (-), Sec. II (12 s).
        comfort_accel: comfort limit a_c on |a| (m/s^2), eq. (4).
        safety_accel: passenger-safety limit a_max on |a| (m/s^2), Sec. IV.
        max_speed: speed bound v_max of constraint (5) (m/s), 40 km/h.
        nominal_speed: nominal desired speed v_nom (m/s), 40 km/h.
        foot_half_length: sole half-length s of a standing passenger (m), Sec. II.
        com_height: height h of a passenger's centre of mass (m), Sec. II.
        gravity: g (m/s^2).
        alpha, beta, gamma: weights of the QP approximation (11), Sec. V.
        actuator_delay: measured lag of the real bus's deceleration (s), Sec. VI.
        actuator_offset: measured extra deceleration of the real bus while moving (m/s^2), Sec. VI.
        length, width: bus dimensions (m); mass (kg). Fig. 1.
    """

    T: float = 1.0
    N: int = 12
    comfort_accel: float = 1.23
    safety_accel: float = 3.70
    max_speed: float = 11.11
    nominal_speed: float = 11.11
    foot_half_length: float = 0.12
    com_height: float = 1.0
    gravity: float = 9.8
    alpha: float = 5.0e7
    beta: float = 5.0e7
    gamma: float = 1.5
    actuator_delay: float = 0.2
    actuator_offset: float = 0.42
    length: float = 12.0
    width: float = 2.55
    mass: float = 19000.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "N":
                if not isinstance(value, int) or isinstance(value, bool) or value < 2 \
                        or value > _MAX_N:
                    raise ValueError(f"BusParams.N must be an int in [2, {_MAX_N}], "
                                     f"got {value!r}")
                continue
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise ValueError(f"BusParams.{f.name} must be a number, got {value!r}")
            if not value == value or value in (float("inf"), float("-inf")):
                raise ValueError(f"BusParams.{f.name} must be finite, got {value!r}")
            if f.name not in ("actuator_delay", "actuator_offset") and value <= 0:
                raise ValueError(f"BusParams.{f.name} must be > 0, got {value!r}")
            if f.name in ("actuator_delay", "actuator_offset") and value < 0:
                raise ValueError(f"BusParams.{f.name} must be >= 0, got {value!r}")
        check_ranges(self, PARAM_RANGES)
        if self.comfort_accel > self.safety_accel:
            raise ValueError(
                f"BusParams.comfort_accel ({self.comfort_accel}) must not exceed "
                f"safety_accel ({self.safety_accel})"
            )

    @property
    def horizon(self) -> float:
        """Length N*T of the prediction horizon (s)."""
        return self.N * self.T

    @property
    def ankle_accel_limit(self) -> float:
        """Steady |a| a passenger holds with the ankles alone, s*g/h (m/s^2), Sec. II."""
        return self.foot_half_length * self.gravity / self.com_height

    def with_changes(self, **changes: Any) -> BusParams:
        """A copy with some fields replaced (validated like the constructor)."""
        return replace(self, **changes)
