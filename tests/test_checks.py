"""``bus_env.checks``: the settings dataclasses' checks, one rule for every part."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from lexbus.bus_env.checks import (
    NONNEGATIVE,
    POSITIVE,
    Checked,
    require_finite,
    require_int,
    spec_field,
)
from lexbus.bus_env.config import Real
from lexbus.bus_env.dynamics import ActuatorModel, PhysicalLimits
from lexbus.bus_env.fall_cause import FallCauseRules
from lexbus.bus_env.params import BusParams
from lexbus.bus_env.passengers import PassengerConfig
from lexbus.controllers.baselines import IDMParameters, TTCParameters
from lexbus.controllers.curvature import CurveSettings
from lexbus.evaluation.study import StudySettings


@dataclass(frozen=True)
class _Probe(Checked):
    strict: float = spec_field(1.0, POSITIVE)
    loose: float = spec_field(1.0, NONNEGATIVE)
    free: object = None


@dataclass
class _Plain:
    strict: object = 1.0
    loose: object = 1.0


VALUES = [0, 0.0, 1e-300, 1, 2.5, -1e-300, -1, math.nan, math.inf, -math.inf, True, False, None,
          "1", np.float32(0.5), np.float64(0.0), np.int64(2), np.bool_(True), 10**400, (1.0,)]


def _outcome(make: object) -> tuple[str, str]:
    try:
        make()  # type: ignore[operator]
    except Exception as err:  # noqa: BLE001
        return type(err).__name__, str(err)
    return "ok", ""


@pytest.mark.parametrize("value", VALUES, ids=repr)
def test_positive_and_nonnegative_fields_are_require_finite(value: object) -> None:
    """A ``spec_field(x, POSITIVE)`` accepts and rejects exactly what ``require_finite``
    does (``NONNEGATIVE``: ``strict=False``), with the same message."""

    def old_strict() -> None:
        require_finite(_Plain(strict=value), ("strict",))

    def old_loose() -> None:
        require_finite(_Plain(loose=value), ("loose",), strict=False)

    def rename(outcome: tuple[str, str]) -> tuple[str, str]:
        return outcome[0], outcome[1].replace("_Plain.", "_Probe.")

    assert _outcome(lambda: _Probe(strict=value)) == rename(_outcome(old_strict))
    assert _outcome(lambda: _Probe(loose=value)) == rename(_outcome(old_loose))


def test_fields_without_a_spec_are_left_alone() -> None:
    assert _Probe(free="anything").free == "anything"


def test_first_bad_field_in_field_order_is_named() -> None:
    with pytest.raises(ValueError, match=r"^_Probe.strict must be in \(0, inf\), got 0"):
        _Probe(strict=0.0, loose=-1.0)


@pytest.mark.parametrize("cls, name, value", [
    (BusParams, "T", np.float32(1.0)), (BusParams, "N", np.int64(12)),
    (PhysicalLimits, "max_jerk", np.float32(10.0)), (ActuatorModel, "delay", np.float16(0.1)),
    (PassengerConfig, "count", np.int64(3)),
    (PassengerConfig, "com_height_range", (np.float32(1.0), 1.1)),
])
def test_the_bus_dataclasses_take_python_numbers_only(cls: type, name: str,
                                                      value: object) -> None:
    with pytest.raises(ValueError, match=rf"^{cls.__name__}.{name} must be a Python number"):
        cls(**{name: value})


def test_float64_is_a_python_number() -> None:
    assert BusParams(T=np.float64(0.5)).T == 0.5
    assert PassengerConfig(com_height_range=(np.float64(1.0), 1.1)).com_height_range[0] == 1.0


@pytest.mark.parametrize("cls, name", [
    (FallCauseRules, "window"), (IDMParameters, "delta"), (TTCParameters, "cruise_gain"),
    (CurveSettings, "relax_ratio"), (StudySettings, "speed"),
])
def test_the_other_settings_take_numpy_numbers(cls: type, name: str) -> None:
    value = np.float32(0.25)
    assert getattr(cls(**{name: value}), name) is value


@pytest.mark.parametrize("cls, changes, match", [
    (BusParams, {"comfort_accel": 4.0}, "must not exceed safety_accel"),
    (PassengerConfig, {"swing_time": 2.0}, "must be shorter than"),
    (FallCauseRules, {"comfort_accel": 3.7}, "FallCauseRules.safety_accel must exceed"),
    (FallCauseRules, {"oscillation_reversals": 0}, "FallCauseRules.oscillation_reversals"),
    (TTCParameters, {"emergency_ttc": 5.0}, "emergency_ttc must be <= warning_ttc"),
    (StudySettings, {"populations": 1}, "StudySettings needs populations"),
])
def test_rules_between_fields_and_unspecified_fields(cls: type, changes: dict,
                                                     match: str) -> None:
    with pytest.raises(ValueError, match=match):
        cls(**changes)


def test_require_int_and_the_spec_constants() -> None:
    assert POSITIVE == Real(0.0, math.inf, open_low=True)
    assert NONNEGATIVE == Real(0.0, math.inf)
    with pytest.raises(ValueError, match=r"_Plain.strict must be an int >= 1, got 0"):
        require_int(_Plain(strict=0), ("strict",), low=1)
