"""The cause attribution of recovery steps and falls (bus_env/fall_cause.py)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lexbus.bus_env.fall_cause import CAUSES, CauseTracker, FallCauseRules
from lexbus.bus_env.params import BusParams

RULES = FallCauseRules.from_params(BusParams())
DT = 0.1
T = np.arange(0.0, 2.0, DT)


def motion(accel: np.ndarray, v0: float = 8.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(accel, jerk, speed) of a bus following ``accel`` from speed v0 (clipped at rest)."""
    jerk = np.diff(accel, prepend=accel[0]) / DT
    speed = np.maximum(v0 + np.cumsum(accel) * DT, 0.0)
    return accel, jerk, speed


@pytest.mark.parametrize(("accel", "v0", "cause"), [
    (np.full(T.size, -3.9), 11.0, "braking_above_a_max"),
    (np.full(T.size, -2.0), 11.0, "braking_above_a_c"),
    (np.full(T.size, -1.23), 11.0, "braking_within_a_c"),  # exactly at a_c: comfortable
    (np.full(T.size, -0.1), 11.0, "other"),
    (np.concatenate([np.zeros(10), np.full(10, -1.0)]), 11.0, "braking_onset"),
    (np.linspace(0.0, -1.0, T.size), 11.0, "braking_within_a_c"),  # a gentle ramp
    (0.8 * np.sign(np.sin(2 * np.pi * T / 0.8)), 6.0, "oscillation"),
    (np.full(T.size, 1.0), 0.0, "launch"),
    (np.full(T.size, -1.0), 1.0, "stop_jolt"),
])
def test_typical_motions_get_their_cause(accel: np.ndarray, v0: float, cause: str) -> None:
    assert RULES.classify(*motion(accel, v0)) == cause


def test_the_limits_come_from_the_params() -> None:
    rules = FallCauseRules.from_params(BusParams(comfort_accel=2.5, safety_accel=4.0))
    assert rules.classify(*motion(np.full(T.size, -2.0), 11.0)) == "braking_within_a_c"
    assert RULES.classify(*motion(np.full(T.size, -2.0), 11.0)) == "braking_above_a_c"


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-5.0, 2.0), min_size=1, max_size=30), st.floats(0.0, 11.11))
def test_every_motion_has_exactly_one_known_cause(accel: list[float], v0: float) -> None:
    cause = RULES.classify(*motion(np.array(accel), v0))
    assert cause in CAUSES


@settings(max_examples=200, deadline=None)
@given(st.floats(0.0, 6.0), st.floats(3.0, 11.11))
def test_constant_braking_is_judged_against_the_limits(brake: float, v0: float) -> None:
    a = np.full(T.size, -brake)
    a[0] = 0.0  # from cruising
    acc, jerk, speed = motion(a, v0)
    cause = RULES.classify(acc, jerk, speed)
    if speed[-1] <= RULES.rest_speed:
        assert cause == "stop_jolt"
    elif brake > RULES.safety_accel + RULES.tolerance:
        assert cause == "braking_above_a_max"
    elif brake > RULES.comfort_accel + RULES.tolerance:
        assert cause == "braking_above_a_c"
    else:
        assert cause in ("braking_onset", "braking_within_a_c", "other", "launch")


def test_tracker_classifies_only_steps_with_events_from_its_window() -> None:
    tracker = CauseTracker(RULES, DT)
    tracker.reset(0.0, 11.0)
    for _ in range(25):  # hard braking long ago: out of the 2 s window
        assert tracker.update(-3.9, 0.0, 11.0, 0) == ""
    for _ in range(25):
        tracker.update(-1.0, 0.0, 11.0, 0)
    assert tracker.update(-1.0, 0.0, 10.9, 1) == "braking_within_a_c"
    assert tracker.update(-3.9, -50.0, 10.5, 2) == "braking_above_a_max"
    tracker.reset(0.0, 0.0)
    assert tracker.update(1.0, 5.0, 0.1, 1) == "launch"


def test_bad_rules_are_rejected() -> None:
    with pytest.raises(ValueError, match="window"):
        FallCauseRules(window=0.0)
    with pytest.raises(ValueError, match="safety_accel"):
        FallCauseRules(comfort_accel=4.0, safety_accel=3.0)


@pytest.mark.parametrize("env_id", ["lexbus:BusDecel-v0", "lexbus:BusTraffic-v0"])
def test_every_loss_of_balance_in_an_episode_has_a_cause(env_id: str) -> None:
    import gymnasium as gym

    from lexbus.bus_env.params import BusParams as _P
    from lexbus.evaluation.metrics import EpisodeRecorder

    env = gym.make(env_id, config={"time_limit": 40.0})
    obs, info = env.reset(seed=3)
    rec = EpisodeRecorder(env.unwrapped.observation_fields, _P(), env.unwrapped.dt,
                          avoidability=False)
    rec.start(obs, info)
    rng = np.random.default_rng(0)
    events = 0
    done = False
    while not done:  # harsh random jerks: braking, launches and oscillation
        obs, _, term, trunc, info = env.step(rng.uniform(-1, 1, size=1).astype(np.float32))
        done = term or trunc
        n = info["passenger_steps"] + info["passenger_falls"]
        cause = info["passenger_event_cause"]
        assert (cause in CAUSES) if n else cause == ""
        events += n
        rec.step(obs, info)
    m = rec.finish()
    assert events > 0
    assert sum(m.falls_by_cause.values()) == pytest.approx(m.passenger_falls)
    assert sum(m.steps_by_cause.values()) == pytest.approx(m.passenger_steps)
    from lexbus.evaluation.metrics import aggregate

    row = aggregate([m, m])  # the benchmark's JSON key: cause -> falls per episode
    assert set(row["falls_by_cause"]) == set(CAUSES)
    assert sum(row["falls_by_cause"].values()) == pytest.approx(row["passenger_falls"])
