"""RL fine-tuning of the residual agent (training/finetune.py): its MDP, reward and warm start."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lexbus.evaluation.suites import load_suites
from lexbus.training import load_agent, pretrained_dir
from lexbus.training.features import FeatureConfig
from lexbus.training.finetune import (
    CorrectionEnv,
    FinetuneConfig,
    PassengerReward,
    finetune,
)
from lexbus.training.imitation import NumpyMLP


def _agent_spec() -> dict:
    return json.loads((pretrained_dir() / "agent.json").read_text())


def _env(seed: int = 0, reward: PassengerReward | None = None) -> CorrectionEnv:
    spec = _agent_spec()
    return CorrectionEnv([load_suites()["red-light"]],
                         FeatureConfig.from_dict(spec["feature_config"]), float(spec["bound"]),
                         "override", reward, seed=seed)


def test_reward_is_the_weighted_passenger_cost() -> None:
    r = PassengerReward(fall=2.0, step=0.5, comfort=3.0, time=4.0)
    info = {"passenger_falls": 1, "passenger_steps": 2, "comfort_excess_time": 0.05}
    # 0.1 s at half the desired speed loses 0.05 s
    assert r(info, 0.1, 0.5, 10.0) == pytest.approx(-(2.0 + 1.0 + 0.15 + 0.2))
    assert r({"passenger_falls": 0, "passenger_steps": 0, "comfort_excess_time": 0.0},
             0.1, 1.0, 10.0) == pytest.approx(0.0)
    shaped = PassengerReward(fall=0.0, step=0.0, comfort=0.0, time=0.0, margin=2.0,
                             margin_threshold=0.5)
    margins = np.array([1.0, 0.3, -1.0, 0.5, -0.2])  # the fallen (-1) are left out
    assert shaped(info, 0.1, 1.0, 10.0, margins) == pytest.approx(-2.0 * 0.1 * (0.2 + 0.7))
    assert r(info, 0.1, 0.5, 10.0, margins) == r(info, 0.1, 0.5, 10.0)  # weight 0: unused
    with pytest.raises(ValueError, match="PassengerReward.fall"):
        PassengerReward(fall=-1.0)


def test_correction_env_executes_the_guarded_residual_action() -> None:
    env = _env()
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert info["suite"] == "red-light"
    policy = env._policies[0]
    inner = env._envs[0]
    i_cmd = list(inner.unwrapped.observation_fields).index("accel_command")
    jerk_step = float(inner.unwrapped.config["max_jerk"]) * float(inner.unwrapped.config["dt"])
    i_vdes = list(inner.unwrapped.observation_fields).index("desired_speed")
    dt = float(inner.unwrapped.config["dt"])
    rng = np.random.default_rng(0)
    total = 0.0
    for _ in range(60):
        raw = float(rng.uniform(-4.0, 4.0))
        before = env._obs.copy()
        x0 = inner.unwrapped.dynamics.position
        want = policy.guarded(before, env._b, raw)
        obs, reward, terminated, truncated, info = env.step(np.array([raw], np.float32))
        lost = dt - (info["position"] - x0) / float(before[i_vdes])
        assert reward == pytest.approx(-(info["passenger_falls"] + 0.05 * info["passenger_steps"]
                                         + info["comfort_excess_time"] + lost), abs=1e-12)
        # the executed jerk moved the command by want * jerk_step (the shield let it pass
        # or replaced it; either way the command is the executed one)
        got_cmd = float(inner.unwrapped.true_state()[0][i_cmd])
        if not info["shield_active"]:
            assert got_cmd == pytest.approx(before[i_cmd] + want * jerk_step, abs=1e-5)
        assert math.isfinite(reward)
        total += reward
        if terminated or truncated:
            break
    assert total < 0.0
    env.reset(seed=1)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan], np.float32))
    env.close()


def test_suite_draws_and_seeds_are_reproducible() -> None:
    a, b = _env(seed=4), _env(seed=4)
    seeds_a = [a.reset()[1]["seed"] for _ in range(3)]
    seeds_b = [b.reset()[1]["seed"] for _ in range(3)]
    assert seeds_a == seeds_b and len(set(seeds_a)) == 3  # fresh train seeds each episode
    a.close()
    b.close()


def test_frozen_actor_exports_the_initial_net_exactly(tmp_path) -> None:
    config = FinetuneConfig(suites=("red-light",), timesteps=128, n_envs=1, n_steps=64,
                            batch_size=32, n_epochs=1, value_warmup=10_000)
    net, metrics = finetune(config, tmp_path, log=lambda *_: None)
    init = NumpyMLP.load(pretrained_dir() / _agent_spec()["model"])
    for w, w0 in zip(net.weights + net.biases, init.weights + init.biases, strict=True):
        np.testing.assert_array_equal(w, w0)
    assert metrics["config"]["timesteps"] == 128
    agent = load_agent(tmp_path, trust=True)  # the run folder is a residual agent again
    assert agent.shield_mode == "override"
    spec = json.loads((tmp_path / "agent.json").read_text())
    assert spec["kind"] == "residual" and spec["finetune"]["from"] == "agent"


def test_learning_curve_windows_the_episodes(tmp_path) -> None:
    from lexbus.training.finetune import plot_learning_curve

    rows = [{"timesteps": 1000.0 * i, "episodes": 2.0, "falls": float(i), "comfort_s": 1.0,
             "speed_ratio": 0.6, "steps": 1.0, "collision": 0.0} for i in range(1, 8)]
    path = plot_learning_curve(rows, tmp_path / "curve.png", window=4,
                               reference={"falls": 3.0})
    assert path.stat().st_size > 10_000


def test_training_changes_the_actor(tmp_path) -> None:
    config = FinetuneConfig(suites=("red-light",), timesteps=256, n_envs=1, n_steps=128,
                            batch_size=64, n_epochs=2, value_warmup=0, learning_rate=1e-3)
    net, _ = finetune(config, tmp_path, log=lambda *_: None)
    init = NumpyMLP.load(pretrained_dir() / _agent_spec()["model"])
    assert any(not np.array_equal(w, w0) for w, w0 in zip(net.weights, init.weights,
                                                          strict=True))


def test_bad_configs_are_refused() -> None:
    with pytest.raises(ValueError, match="suites"):
        FinetuneConfig(suites=())
    with pytest.raises(ValueError, match="PassengerReward"):
        FinetuneConfig(reward={"fall": -1.0})
    with pytest.raises(ValueError, match="no residual agent"):
        finetune(FinetuneConfig(init="no-such-agent", timesteps=1))
