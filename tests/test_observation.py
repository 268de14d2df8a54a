"""Observation fields, readings and the packer that writes them (``bus_env.observation``)."""

from __future__ import annotations

import numpy as np
import pytest

from lexbus.bus_env.observation import (
    OBSERVATION_FIELDS,
    READING_FIELDS,
    BusReading,
    ObservationPacker,
    ObservationView,
    WorldReading,
    new_reading,
)


def readings() -> tuple[BusReading, WorldReading]:
    """Readings whose every field holds its own value: 1, 2, ... in READING_FIELDS order."""
    values = [float(i + 1) for i in range(len(READING_FIELDS))]
    n = len(BusReading._fields)
    return BusReading(*values[:n]), WorldReading(*values[n:])


def test_readings_name_every_observation_field_once() -> None:
    assert sorted(READING_FIELDS) == sorted(OBSERVATION_FIELDS)
    assert len(set(READING_FIELDS)) == len(READING_FIELDS)
    bus, world = readings()
    assert new_reading(WorldReading, tuple(world)) == world
    assert type(new_reading(WorldReading, tuple(world))) is WorldReading


def test_packer_puts_every_reading_at_its_field() -> None:
    """(By keyword too: the generated pack's parameters are the bus's fields.)"""
    bus, world = readings()
    obs = ObservationPacker(OBSERVATION_FIELDS).pack(*bus, world)
    assert obs.dtype == np.float32 and obs.shape == (len(OBSERVATION_FIELDS),)
    got = ObservationView(OBSERVATION_FIELDS).decode(obs)
    want = {**bus._asdict(), **world._asdict()}
    assert got == want
    by_name = ObservationPacker(OBSERVATION_FIELDS).pack(world=world, **bus._asdict())
    assert np.array_equal(by_name, obs)


def test_packer_with_extra_fields_in_any_order() -> None:
    bus, world = readings()
    fields = ("curvature_2.5m", *reversed(OBSERVATION_FIELDS), "curvature_0m")
    packer = ObservationPacker(fields, extra=("curvature_0m", "curvature_2.5m"))
    first = packer.pack(*bus, world, (-1.0, -2.0))
    got = ObservationView(fields).decode(first)
    assert got == {**bus._asdict(), **world._asdict(), "curvature_0m": -1.0,
                   "curvature_2.5m": -2.0}
    second = packer.pack(*bus, world, extra=(-3.0, -4.0))  # a new vector each time
    assert first[0] == -2.0 and second[0] == -4.0
    assert "def pack(time, speed," in packer.source


@pytest.mark.parametrize("fields, extra", [
    (OBSERVATION_FIELDS[:-1], ()),                      # one missing
    (OBSERVATION_FIELDS + ("speed",), ()),              # one twice
    (OBSERVATION_FIELDS + ("curvature_0m",), ()),       # not a reading, not an extra
    (OBSERVATION_FIELDS, ("curvature_0m",)),            # an extra not in the fields
])
def test_packer_rejects_fields_that_are_not_the_readings(fields: tuple, extra: tuple) -> None:
    with pytest.raises(ValueError, match="observation fields"):
        ObservationPacker(fields, extra)
