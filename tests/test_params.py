"""BusParams carries the paper's constants and rejects nonsense."""

import dataclasses

import pytest

from lexbus.bus_env.params import BusParams


def test_defaults_are_the_papers_constants() -> None:
    p = BusParams()
    assert (p.T, p.N) == (1.0, 12)
    assert p.comfort_accel == 1.23 and p.safety_accel == 3.70
    assert p.max_speed == p.nominal_speed == 11.11
    assert (p.alpha, p.beta, p.gamma) == (5.0e7, 5.0e7, 1.5)
    assert (p.actuator_delay, p.actuator_offset) == (0.2, 0.42)
    assert p.horizon == 12.0
    # Sec. II: feet tilt beyond s*g/h ~ 1.2 m/s^2
    assert p.ankle_accel_limit == pytest.approx(1.176)


def test_is_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        BusParams().T = 2.0  # type: ignore[misc]


@pytest.mark.parametrize(
    "field, value",
    [("T", 0.0), ("N", 1), ("N", 3.5), ("comfort_accel", float("nan")), ("max_speed", -1.0),
     ("actuator_delay", -0.1), ("gamma", float("inf"))],
)
def test_bad_values_raise_naming_the_field(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        BusParams(**{field: value})


def test_comfort_limit_above_safety_limit_is_rejected() -> None:
    with pytest.raises(ValueError, match="comfort_accel"):
        BusParams(comfort_accel=4.0)
