"""The residual agent (training/residual.py): base MPC plus a bounded, guarded correction."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

import lexbus  # noqa: F401
from lexbus.training import _from_spec
from lexbus.training.features import FeatureConfig, FeatureMap
from lexbus.training.imitation import NumpyMLP
from lexbus.training.residual import (
    BASE_MPC,
    ResidualConfig,
    ResidualPolicy,
    make_mpc,
    train_residual,
)

CONFIG = {"route_length": 150.0, "time_limit": 25.0,
          "obstacles": {"rate": 0.0}, "lead_vehicles": {"probability": 0.0},
          "lights": {"per_km": 12.0, "min_distance": 40.0}, "pedestrians": {"per_km": 0.0},
          "bus_stops": {"per_km": 0.0}}


def _env() -> gym.Env:
    return gym.make("lexbus:BusDecel-v0", config=CONFIG)


def _constant_net(fmap: FeatureMap, value: float) -> NumpyMLP:
    """A net whose raw output is ``value`` everywhere (zero weights, bias ``value``)."""
    return NumpyMLP([np.zeros((1, fmap.size + 1))], [np.array([value])])


def _run(env: gym.Env, policy, seed: int) -> tuple[list[float], list[float]]:
    obs, _ = env.reset(seed=seed)
    policy.reset()
    actions, commands = [], []
    i = list(env.unwrapped.observation_fields).index("accel_command")
    done = False
    while not done:
        action, _ = policy.predict(obs)
        actions.append(float(action[0]))
        obs, _, terminated, truncated, _ = env.step(action)
        commands.append(float(obs[i]))
        done = terminated or truncated
    return actions, commands


def test_correction_off_is_the_base_mpc_exactly() -> None:
    env = _env()
    fmap = FeatureMap(FeatureConfig.from_env(env))
    policy = ResidualPolicy(_constant_net(fmap, 3.0), fmap, 1.0, env=env, correction=False)
    base = make_mpc(env, BASE_MPC)
    got, _ = _run(env, policy, 5)
    want, _ = _run(env, base, 5)
    assert got == want
    assert policy.correction_stats["decisions"] == 0


def test_a_correction_towards_more_acceleration_is_never_applied() -> None:
    """The guard lets the correction only brake more than the MPC: a net asking for the
    largest positive correction everywhere drives exactly as the base."""
    env = _env()
    fmap = FeatureMap(FeatureConfig.from_env(env))
    policy = ResidualPolicy(_constant_net(fmap, 5.0), fmap, 1.0, env=env)
    got, _ = _run(env, policy, 3)
    want, _ = _run(env, make_mpc(env, BASE_MPC), 3)
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert policy.correction_stats["max_abs_m_s3"] <= 1e-5


def test_braking_corrections_stay_within_the_comfort_band_unless_the_base_leaves_it() -> None:
    """A net asking for the hardest braking everywhere: the command never goes below -a_c on
    these red-light episodes (the base stays inside), and the corrections are applied."""
    env = _env()
    fmap = FeatureMap(FeatureConfig.from_env(env))
    policy = ResidualPolicy(_constant_net(fmap, -5.0), fmap, 1.0, env=env)
    a_c = env.unwrapped.params.comfort_accel
    _, commands = _run(env, policy, 3)
    # 1e-6: the float32 observation and action (the env's own accel-limit tolerance)
    assert min(commands) >= -a_c - 1e-6
    stats = policy.correction_stats
    assert stats["decisions"] == len(commands)
    assert 0.0 < stats["mean_abs_m_s3"] <= stats["max_abs_m_s3"] <= 2.0 * 10.0 + 1e-9


def test_bad_arguments_are_refused() -> None:
    env = _env()
    fmap = FeatureMap(FeatureConfig.from_env(env))
    with pytest.raises(ValueError, match="bound"):
        ResidualPolicy(_constant_net(fmap, 0.0), fmap, 0.0)
    with pytest.raises(ValueError, match="needs a net"):
        ResidualPolicy(None, fmap, 1.0)
    with pytest.raises(ValueError, match="inputs"):
        ResidualPolicy(NumpyMLP([np.zeros((1, 3))], [np.zeros(1)]), fmap, 1.0)
    with pytest.raises(ValueError, match="needs an env"):
        ResidualPolicy(_constant_net(fmap, 0.0), fmap, 1.0).predict(env.reset(seed=0)[0])
    with pytest.raises(ValueError, match="bound"):
        ResidualConfig(bound=3.0)
    with pytest.raises(ValueError, match="suites"):
        ResidualConfig(suites=())


def test_tiny_training_run_writes_a_loadable_shielded_agent(tmp_path) -> None:
    config = ResidualConfig(suites=("red-light",), bc_episodes=1, dagger_iters=1,
                            dagger_episodes=1, heldout_episodes=0, epochs=1, hidden=(8,))
    _, metrics = train_residual(config, tmp_path, log=lambda *_: None)
    assert [h["iteration"] for h in metrics["history"]] == [0, 1]
    assert metrics["history"][1]["student_steps"] > 0
    spec = json.loads((tmp_path / "agent.json").read_text())
    assert spec["kind"] == "residual" and spec["shield"]["mode"] == "override"
    agent = _from_spec(tmp_path / "agent.json", "tiny")
    env = agent.wrap(_env())
    assert type(env).__name__ == "MPCShield"
    assert agent.policy.env is env
    obs, _ = env.reset(seed=0)
    agent.reset()
    action, _ = agent.predict(obs)
    assert action.shape == (1,) and -1.0 <= float(action[0]) <= 1.0
    off = _from_spec(tmp_path / "agent.json", "tiny-off", correction=False)
    assert off.policy.correction is False


def test_shipped_agent_and_its_switched_off_twin() -> None:
    from lexbus.training import load_pretrained

    on, off = load_pretrained("agent"), load_pretrained("agent-no-correction")
    assert on.policy.correction and not off.policy.correction
    assert on.shield_mode == off.shield_mode == "override"
    assert on.spec["teacher"]["comfort_jerk"] > 0


def test_correction_report_counts_every_decision_of_the_shipped_agent() -> None:
    from lexbus.training.residual import correction_report

    report = correction_report("agent", episodes=1, suites=("red-light",), progress=False)
    assert set(report) == {"red-light", "all"}
    stats = report["all"]
    assert stats["decisions"] == report["red-light"]["decisions"] > 100
    assert 0.0 <= stats["mean_abs_m_s3"] <= stats["max_abs_m_s3"] <= 20.0


def test_override_shield_does_not_creep_into_an_obstacle() -> None:
    """Regression (test episode 43 of sudden-obstacle): the fine-tuned agent stops 8 cm before
    the obstacle; the override shield used to execute the reference LexMPC's action there,
    which crept on into the obstacle at 0.13 m/s (an avoidable collision). The reference's
    action is now executed only where it is certified."""
    from lexbus.evaluation.suites import load_suites
    from lexbus.training import load_pretrained

    suite = load_suites()["sudden-obstacle"]
    episode = suite.episode(43, "test")
    agent = load_pretrained("agent")
    env = agent.wrap(suite.make_env())
    obs, _ = env.reset(seed=episode.seed, options=suite.reset_options(episode))
    agent.reset()
    done, closest = False, float("inf")
    fields = list(env.unwrapped.observation_fields)
    i_d, i_p = fields.index("obstacle_distance"), fields.index("obstacle_present")
    while not done:
        action, _ = agent.predict(obs)
        obs, _, terminated, truncated, info = env.step(action)
        assert not info["collision"]
        if obs[i_p] > 0.5:
            closest = min(closest, float(obs[i_d]))
        done = terminated or truncated
    assert closest < 0.5  # the episode still reaches the situation it guards against
