"""Physical and controller constants of the paper's bus, in one frozen dataclass.

Every module takes a :class:`BusParams` instead of repeating constants. Defaults are the values
of Mifsud, Ciocca & Wieber, "Comfortable and Safe Decelerations for a Self-Driving Transit Bus",
ICRA 2021 (sections cited per field). SI units throughout.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from lexbus.bus_env.checks import Checked
from lexbus.bus_env.config import Integer, Real, Spec, field_specs, spec_field


@dataclass(frozen=True)
class BusParams(Checked):
    """Constants of the bus, its passengers and the MPC of the paper.

    Every field carries its physically meaningful range (SI units), checked when an instance is
    made (:class:`~lexbus.bus_env.checks.Checked`; Python numbers only), and ``comfort_accel``
    must not exceed ``safety_accel``.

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

    T: float = spec_field(1.0, Real(0.01, 10.0, "s"))
    N: int = spec_field(12, Integer(2, 1000))
    comfort_accel: float = spec_field(1.23, Real(0.01, 20.0, "m/s^2"))
    safety_accel: float = spec_field(3.70, Real(0.01, 20.0, "m/s^2"))
    max_speed: float = spec_field(11.11, Real(0.1, 50.0, "m/s"))
    nominal_speed: float = spec_field(11.11, Real(0.1, 50.0, "m/s"))
    foot_half_length: float = spec_field(0.12, Real(0.01, 0.5, "m"))
    com_height: float = spec_field(1.0, Real(0.1, 3.0, "m"))
    gravity: float = spec_field(9.8, Real(1.0, 30.0, "m/s^2"))
    alpha: float = spec_field(5.0e7, Real(1e-9, 1e12))
    beta: float = spec_field(5.0e7, Real(1e-9, 1e12))
    gamma: float = spec_field(1.5, Real(1e-9, 1e6))
    actuator_delay: float = spec_field(0.2, Real(0.0, 5.0, "s"))
    actuator_offset: float = spec_field(0.42, Real(0.0, 5.0, "m/s^2"))
    length: float = spec_field(12.0, Real(1.0, 30.0, "m"))
    width: float = spec_field(2.55, Real(0.5, 5.0, "m"))
    mass: float = spec_field(19000.0, Real(100.0, 1e6, "kg"))
    numpy_numbers = False

    def __post_init__(self) -> None:
        super().__post_init__()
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


#: The :class:`BusParams` fields' ranges (SI units; ``N`` an int in [2, 1000]).
PARAM_RANGES: dict[str, Spec] = field_specs(BusParams)
