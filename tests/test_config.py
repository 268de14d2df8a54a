"""The config validator (``bus_env.config``) and the tables both envs build on it."""

from __future__ import annotations

import os
from typing import Any

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from lexbus.bus_env import config as c  # noqa: E402
from lexbus.bus_env.bus_config import BUS_KEYS, BUS_OPEN_KEYS  # noqa: E402
from lexbus.bus_env.env import DECEL_KEYS, BusDecelEnv  # noqa: E402
from lexbus.bus_env.params import BusParams  # noqa: E402
from lexbus.bus_env.reward import RewardWeights  # noqa: E402
from lexbus.bus_env.scenario import SPAWN_MODELS, ObstacleSpawn  # noqa: E402
from lexbus.bus_env.traffic import TRAFFIC_KEYS, BusTrafficEnv, TrafficSpawn  # noqa: E402

DT = c.Real(0.0, 1.0, "s", open_low=True)


# ------------------------------------------------------------------ specs
def test_real_names_the_key_and_the_range() -> None:
    assert DT.check("dt", 0.1) == 0.1
    assert DT.check("dt", np.float32(0.5)) == 0.5 and isinstance(DT.check("dt", 1), float)
    for bad in (0.0, -0.1, 1.5, float("nan"), float("inf"), "0.1", True, None):
        with pytest.raises(ValueError, match=r"config\['dt'\].*\(0, 1\] s"):
            DT.check("dt", bad)
    stay = c.Real(0.0, 10.0, "s", inf_ok=True)
    assert stay.check("t", float("inf")) == float("inf")
    with pytest.raises(ValueError, match=r"\[0, 10\] s or inf"):
        stay.check("t", -float("inf"))
    with pytest.raises(ValueError, match="whole"):
        c.Real(0.0, 10.0, whole=True).check("n", 1.5)
    assert c.PROBABILITY.check("p", 1) == 1.0


def test_pairs_vectors_and_other_specs() -> None:
    pair = c.Pair(c.Real(0.0, 2.0))
    assert pair.check("r", 0.5) == (0.5, 0.5) and pair.check("r", [0, 1]) == (0.0, 1.0)
    with pytest.raises(ValueError, match=r"config\['r'\] must have low <= high"):
        pair.check("r", [1.0, 0.5])
    with pytest.raises(ValueError, match=r"config\['r\[1\]'\] must be in \[0, 2\]"):
        pair.check("r", [1.0, 5.0])
    with pytest.raises(ValueError, match="pair"):
        pair.check("r", [1.0])
    rising = c.Vector(c.Real(0.0, 100.0, "m"), min_length=2, increasing=True)
    assert rising.check("d", (0, 10)) == [0.0, 10.0]
    for bad in ([0.0], [0.0, 20.0, 10.0], "0,10", [0.0, 200.0]):
        with pytest.raises(ValueError, match=r"config\['d"):
            rising.check("d", bad)
    assert c.Vector(c.Real(0.0, 1.0), length=2).check("c", [0.5, 0.5]) == [0.5, 0.5]
    with pytest.raises(ValueError, match=r"\[16, 64\] px"):
        c.Integer(16, 64, "px").check("w", 8)
    with pytest.raises(ValueError, match="int"):
        c.Integer(16, 64).check("w", 32.0)
    assert c.Flag(none_ok=True).check("f", None) is None
    with pytest.raises(ValueError, match="bool"):
        c.Flag().check("f", 1)
    with pytest.raises(ValueError, match="'c'.*valid: a, b"):
        c.Choice(("a", "b")).check("c", "z")
    assert c.Optional(DT).check("dt", None) is None and c.Optional(DT).check("dt", 0.2) == 0.2


def test_check_table_reaches_into_nested_dicts() -> None:
    table = {"dt": DT, "render.width": c.Integer(16, 64, "px")}
    assert c.check_table({"dt": 0.5, "render": {"width": 20}}, table) == {
        "dt": 0.5, "render.width": 20}
    with pytest.raises(ValueError, match=r"config\['render.width'\]"):
        c.check_table({"dt": 0.5, "render": {"width": 2}}, table)


def test_merge_names_unknown_keys_and_keeps_the_defaults() -> None:
    base = {"a": 1.0, "nested": {"x": 1, "y": 2}, "open": {"k": 1}}
    out = c.merge(base, {"nested": {"y": 3}, "open": {"z": 4}}, open_keys=("open",))
    assert out == {"a": 1.0, "nested": {"x": 1, "y": 3}, "open": {"k": 1, "z": 4}}
    assert base["nested"]["y"] == 2
    with pytest.raises(ValueError, match="unknown config key 'nested.q'; valid: x, y"):
        c.merge(base, {"nested": {"q": 1}})
    with pytest.raises(ValueError, match=r"config\['nested'\] must be a dict"):
        c.merge(base, {"nested": 3})


def test_dataclasses_from_dicts() -> None:
    p = BusParams()
    assert c.build_dataclass("params", p, BusParams) is p
    assert c.build_dataclass("params", {"mass": 12000.0}, BusParams).mass == 12000.0
    with pytest.raises(ValueError, match="unknown config key 'params.mas'"):
        c.build_dataclass("params", {"mas": 1.0}, BusParams)
    with pytest.raises(ValueError, match=r"config\['params'\]: BusParams.mass"):
        c.build_dataclass("params", {"mass": -1.0}, BusParams)


def test_sections_check_their_fields_and_round_trip() -> None:
    assert ObstacleSpawn.from_dict(ObstacleSpawn().as_dict()) == ObstacleSpawn()
    spawn = ObstacleSpawn(distance=[10, 20])  # type: ignore[arg-type]
    assert spawn.distance == (10.0, 20.0)
    with pytest.raises(ValueError, match=r"config\['obstacles.rate'\] must be in \[0, 10\] 1/s"):
        ObstacleSpawn(rate=-1.0)
    with pytest.raises(ValueError, match=r"traffic.lane_followers\[0\]'\] must be a whole"):
        TrafficSpawn(lane_followers=(0.5, 1.0))
    with pytest.raises(ValueError, match=r"reward.jerk"):
        RewardWeights(jerk=-1.0)


# ------------------------------------------------------------------ the envs' tables
def _covered(key: str, table: dict[str, Any], sections: set[str]) -> bool:
    return key in table or key in sections or any(k.startswith(f"{key}.") for k in table)


@pytest.mark.parametrize("env, own, sections", [
    (BusDecelEnv, DECEL_KEYS, {*BUS_OPEN_KEYS, "limits", "reward", *SPAWN_MODELS}),
    (BusTrafficEnv, TRAFFIC_KEYS, {*BUS_OPEN_KEYS, "limits", "reward", "lateral_passengers",
                                   "traffic", "obstacles", "pedestrians", "road"}),
])
def test_every_config_key_has_a_spec(env: type, own: dict, sections: set[str]) -> None:
    table = {**BUS_KEYS, **own}
    missing = [k for k in env.default_config() if not _covered(k, table, sections)]
    assert missing == []
    for key, spec in table.items():  # the defaults pass their specs
        value: Any = env.default_config()
        for part in key.split("."):
            value = value[part]
        spec.check(key, value)
    assert not set(BUS_KEYS) & set(own)  # the shared keys are checked once


@pytest.mark.parametrize("env", [BusDecelEnv, BusTrafficEnv])
@pytest.mark.parametrize("config, match", [
    ({"dt": 2.0}, r"config\['dt'\] must be in \[0.001, 1\] s"),
    ({"sensor_range": 5000.0}, r"sensor_range.*\[1, 1000\] m"),
    ({"initial_speed_ratio": [0.5, 3.0]}, r"initial_speed_ratio\[1\]"),
    ({"reward": {"arrival": -1.0}}, r"reward.arrival"),
    ({"reward": {"arival": 1.0}}, r"unknown config key 'reward.arival'"),
    ({"obstacles": {"distance": [10.0, 5000.0]}}, r"obstacles.distance\[1\].*\[0, 1000\] m"),
    ({"passengers": 3}, r"passengers"),
    ({"limits": {"top_speed": 0.0}}, r"config\['limits'\].*top_speed"),
])
def test_both_envs_share_the_bus_keys(env: type, config: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        env(config=config)


def test_each_env_adds_only_its_own_keys() -> None:
    with pytest.raises(ValueError, match="unknown config key 'lanes'"):
        BusDecelEnv(config={"lanes": 2})
    with pytest.raises(ValueError, match="unknown config key 'route_length'"):
        BusTrafficEnv(config={"route_length": 300.0})
    assert issubclass(TrafficSpawn, c.Section)


# ------------------------------------------------------------------ parameter dataclasses
def test_specs_label_their_messages_with_the_key_function() -> None:
    def label(name: str) -> str:
        return f"Thing.{name}"

    with pytest.raises(ValueError, match=r"^Thing.dt must be in \(0, 1\] s, got 2"):
        DT.check("dt", 2, label)
    with pytest.raises(ValueError, match=r"^Thing.n must be an int in \[1, 3\], got 5"):
        c.Integer(1, 3).check("n", 5, label)
    pair = c.Pair(c.Real(0.0, 2.0, "m"), single=False)
    with pytest.raises(ValueError, match=r"^Thing.r\[1\] must be in \[0, 2\] m, got 3"):
        pair.check("r", (1.0, 3.0), label)
    with pytest.raises(ValueError, match=r"^Thing.r must be a \[low, high\] pair"):
        pair.check("r", 1.0, label)  # not single: one number is not a pair
    assert pair.check("r", [0, 1], label) == (0.0, 1.0)
    with pytest.raises(ValueError, match=r"^Thing.o must be a bool"):
        c.Optional(c.Flag()).check("o", 1, label)


def test_field_specs_and_checked_fields() -> None:
    specs = c.field_specs(ObstacleSpawn)
    assert list(specs) == [f for f in ObstacleSpawn.__dataclass_fields__]
    rows = c.checked_fields(ObstacleSpawn(), "obstacles.")
    assert [(name, spec) for name, spec, _ in rows] == list(specs.items())
    assert dict((name, v) for name, _, v in rows)["distance"] == (20.0, 90.0)


def test_parameter_dataclasses_carry_their_ranges() -> None:
    from lexbus.bus_env.dynamics import ACTUATOR_RANGES, LIMIT_RANGES, PhysicalLimits
    from lexbus.bus_env.params import PARAM_RANGES
    from lexbus.bus_env.passengers import PASSENGER_RANGES, PassengerConfig

    assert PARAM_RANGES["mass"] == c.Real(100.0, 1e6, "kg")
    assert PARAM_RANGES["N"] == c.Integer(2, 1000)
    assert LIMIT_RANGES["standstill_speed"] == c.Real(1e-6, 0.1, "m/s")
    assert set(ACTUATOR_RANGES) == {"delay", "offset", "noise_std"}
    assert PASSENGER_RANGES["max_lean_range"] == c.Pair(c.Real(0.0, 1.0, "m"), single=False)
    with pytest.raises(ValueError, match=r"^BusParams.mass must be in \[100, 1e\+06\] kg"):
        BusParams(mass=0.0)
    with pytest.raises(ValueError, match=r"^PhysicalLimits.top_speed must be in \[0.1, 50\]"):
        PhysicalLimits(top_speed=60.0)
    with pytest.raises(ValueError, match=r"^PassengerConfig.com_height_range\[1\] must be"):
        PassengerConfig(com_height_range=(1.0, 4.0))
    with pytest.raises(ValueError, match="PassengerConfig.com_height_range must be a"):
        PassengerConfig(com_height_range=1.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="PhysicalLimits.max_jerk must be in"):
        PhysicalLimits(max_jerk=10**400)  # beyond the floats: a ValueError too
    # both ends of a pair, an int or a float: stored as given
    assert PassengerConfig(com_height_range=[1, 2]).com_height_range == [1, 2]  # type: ignore
    assert BusParams(mass=20000).mass == 20000 and isinstance(BusParams(mass=20000).mass, int)
