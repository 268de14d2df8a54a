"""Learning agents (issue 5): seed sets, features, SB3 training smoke runs for every algorithm and
shield mode, the executed-action replay, save/load and resume, the imitation net, the
pretrained agents."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

import lexbus  # noqa: F401  (registers BusDecel-v0)
from lexbus.controllers.shield import MPCShield
from lexbus.training import PRETRAINED, load_agent, load_pretrained, pretrained_dir
from lexbus.training.agents import ShieldSAC, algo_class
from lexbus.training.features import FEATURE_NAMES, FeatureConfig, FeatureMap
from lexbus.training.imitation import ImitationConfig, NumpyMLP, fit, train_imitation
from lexbus.training.seeds import (
    TRAIN_SEED_LIMIT,
    FixedSeeds,
    TrainSeeds,
    is_training_seed,
    test_seeds,
    validation_seeds,
)
from lexbus.training.train import load_config, main, train

#: Tiny worlds so that every smoke run takes about a second.
TINY_ENV = {"route_length": 60.0, "time_limit": 8.0, "passengers": None,
            "obstacles": {"rate": 0.2, "distance": [15.0, 40.0]}}


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    """One torch thread, as training.train's CLI uses: tiny nets on a shared 2-core machine are
    several times slower with two."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _tiny(algo: str, shield: str = "none") -> dict:
    cfg = load_config(algo)
    cfg["env_config"] = copy.deepcopy(TINY_ENV)
    cfg["eval_env_config"] = copy.deepcopy(TINY_ENV)
    cfg["shield"]["mode"] = shield
    cfg["shield"]["store_executed_action"] = algo != "ppo" and shield != "none"
    cfg["eval"] = {"freq": 48, "episodes": 1, "final_episodes": 0}
    cfg["checkpoint"] = {"freq": 64, "save_replay_buffer": algo != "ppo"}
    cfg["n_envs"] = 1
    cfg["policy_kwargs"] = ({"net_arch": {"pi": [16], "vf": [16]}} if algo == "ppo"
                            else {"net_arch": [16]})
    if algo == "ppo":
        cfg.update(n_steps=32, batch_size=16, n_epochs=1, normalize=True)
    else:
        cfg.update(learning_starts=16, batch_size=16, buffer_size=1000)
    return cfg


# ------------------------------------------------------------------ seeds
def test_seed_sets_are_disjoint_ranges() -> None:
    val, test = validation_seeds(50), test_seeds(50)
    assert val[0] == 1_000_000 and test[0] == 2_000_000
    assert not set(val) & set(test)
    assert not any(is_training_seed(s) for s in val + test)
    assert is_training_seed(0) and is_training_seed(TRAIN_SEED_LIMIT - 1)
    with pytest.raises(ValueError, match="seeds"):
        validation_seeds(-1)


def test_training_resets_use_training_seeds_and_refuse_reserved_ones() -> None:
    env = TrainSeeds(gym.make("lexbus:BusDecel-v0", config=TINY_ENV))
    seen = []
    env.reset(seed=3)
    for _ in range(5):
        seen.append(env.unwrapped.np_random_seed)
        env.reset()
    assert all(is_training_seed(s) for s in seen) and len(set(seen)) == 5
    env2 = TrainSeeds(gym.make("lexbus:BusDecel-v0", config=TINY_ENV))
    env2.reset(seed=3)
    assert env2.unwrapped.np_random_seed == seen[0]  # reproducible from the first seed
    with pytest.raises(ValueError, match="reserved"):
        env.reset(seed=validation_seeds(1)[0])


def test_fixed_seeds_rewind_replays_the_same_episodes() -> None:
    env = FixedSeeds(gym.make("lexbus:BusDecel-v0", config=TINY_ENV), [1_000_000, 1_000_001])
    first = [env.reset()[0] for _ in range(3)]
    env.rewind()
    again = env.reset()[0]
    np.testing.assert_array_equal(first[0], again)
    np.testing.assert_array_equal(first[0], first[2])  # cyclic
    assert env.unwrapped.np_random_seed == 1_000_000


# ------------------------------------------------------------------ features
_ENV = gym.make("lexbus:BusDecel-v0")
_FMAP = FeatureMap(FeatureConfig.from_env(_ENV))
_LOW, _HIGH = _ENV.observation_space.low, _ENV.observation_space.high


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=len(_LOW), max_size=len(_LOW)))
def test_feature_map_single_path_equals_batch_path(u: list[float]) -> None:
    obs = (_LOW + np.array(u, dtype=np.float32) * (_HIGH - _LOW)).astype(np.float32)
    single = _FMAP(obs)
    batch = _FMAP(np.stack([obs, obs]))
    np.testing.assert_allclose(single, batch[0], rtol=1e-6, atol=1e-6)
    assert single.shape == (len(FEATURE_NAMES),) and np.all(np.isfinite(single))


def test_feature_map_phase_and_braking_demand() -> None:
    view = _ENV.unwrapped.observation_view
    obs, _ = _ENV.reset(seed=0)
    d = view.decode(obs)
    d.update(time=12.25, speed=10.0, obstacle_present=1.0, obstacle_distance=40.0,
             obstacle_is_vehicle=0.0, stop_present=1.0, stop_distance=60.0)
    f = dict(zip(FEATURE_NAMES, _FMAP(view.encode(d)), strict=True))
    assert f["phase"] == pytest.approx(0.25)
    assert f["phase_sin"] == pytest.approx(1.0, abs=1e-6)
    # v^2 / (2 d a_c) towards the nearer bound, the obstacle at 40 m
    assert f["brake_demand"] == pytest.approx(100.0 / (2 * 40.0 * 1.23), rel=1e-6)
    assert f["speed"] == pytest.approx(10.0 / 11.11, rel=1e-6)
    with pytest.raises(ValueError, match="values"):
        _FMAP(np.zeros(3))


# ------------------------------------------------------------------ configuration
def test_config_errors_name_the_key(tmp_path: Path) -> None:
    bad = {"BusDecel-v0": {"n_timesteps": 10, "shield": {"penalty": 1.0}}}
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(bad))
    with pytest.raises(ValueError, match="penalty"):
        load_config("sac", path)
    path.write_text(yaml.safe_dump({"CartPole-v1": {}}))
    with pytest.raises(ValueError, match="BusDecel-v0"):
        load_config("sac", path)
    with pytest.raises(ValueError, match="unknown algo"):
        algo_class("a2c")
    with pytest.raises(ValueError, match="off-policy"):
        algo_class("ppo", store_executed_action=True)


def test_packaged_configs_have_the_zoo_shape() -> None:
    for algo in ("ppo", "sac", "td3"):
        cfg = load_config(algo)
        assert cfg["n_timesteps"] > 0 and cfg["policy"] == "MlpPolicy"
        assert cfg["env_wrapper"] == ["lexbus.training.features.BusFeatures"]
        assert "net_arch" in cfg["policy_kwargs"]
        gym.make("lexbus:BusDecel-v0", config=cfg["env_config"])  # a valid env config


# ------------------------------------------------------------------ training smoke runs
@pytest.mark.parametrize("algo", ["ppo", "sac", "td3"])
@pytest.mark.parametrize("shield", ["none", "project", "override"])
def test_training_smoke(tmp_path: Path, algo: str, shield: str) -> None:
    run = train(algo, _tiny(algo, shield), seed=1, timesteps=96, run_dir=tmp_path / "run",
                progress=False)
    for name in ("model.zip", "agent.json", "config.yaml", "meta.json", "metrics.json"):
        assert (run / name).is_file(), name
    meta = json.loads((run / "meta.json").read_text())
    assert meta["seed"] == 1 and meta["timesteps"] >= 96 and meta["shield"] == shield
    assert "git_commit" in meta
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["training"]["steps"] >= 96
    if shield != "none":
        assert metrics["training"]["shield_interventions"] > 0  # random actions get corrected
    assert (run / "eval" / "evaluations.npz").is_file()
    assert any((run / "checkpoints").glob("model_*_steps.zip"))
    agent = load_agent(run, trust=True)
    assert agent.shield_mode == (None if shield == "none" else shield)
    env = agent.wrap(gym.make("lexbus:BusDecel-v0", config=TINY_ENV))
    assert isinstance(env, MPCShield) == (shield != "none")
    obs, _ = env.reset(seed=validation_seeds(1)[0])
    action, _ = agent.predict(obs)
    assert action.shape == (1,) and np.all(np.abs(action) <= 1.0)
    # the numpy copy of the deterministic actor acts as the SB3 model does
    policy = agent.policy
    assert policy.fast is not None
    feats = policy.features(np.stack([obs, obs * 0.5]))
    ref, _ = policy.model.predict(feats, deterministic=True)
    np.testing.assert_allclose(policy.fast.predict(feats)[0], np.clip(ref, -1, 1), atol=1e-5)


def test_executed_action_replaces_the_policy_action_in_the_replay_buffer() -> None:
    env = MPCShield(gym.make("lexbus:BusDecel-v0", config=TINY_ENV), mode="project")
    model = ShieldSAC("MlpPolicy", env, learning_starts=1000, buffer_size=100,
                      policy_kwargs={"net_arch": [8]}, device="cpu")
    model._last_obs = np.zeros((1,) + env.observation_space.shape, dtype=np.float32)
    new_obs = np.ones_like(model._last_obs)
    info = {"executed_action": np.array([-0.25], dtype=np.float32)}
    model._store_transition(model.replay_buffer, np.array([[0.9]]), new_obs, np.array([0.0]),
                            np.array([False]), [info])
    assert model.replay_buffer.actions[0, 0, 0] == pytest.approx(-0.25)
    model.store_executed_action = False
    model._store_transition(model.replay_buffer, np.array([[0.9]]), new_obs, np.array([0.0]),
                            np.array([False]), [info])
    assert model.replay_buffer.actions[1, 0, 0] == pytest.approx(0.9)


def test_save_load_round_trip_gives_identical_actions(tmp_path: Path) -> None:
    cfg = _tiny("sac")
    cfg["normalize"] = True  # the policy must carry VecNormalize's statistics
    run = train("sac", cfg, seed=2, timesteps=64, run_dir=tmp_path / "run", progress=False)
    a, b = load_agent(run, trust=True), load_agent(run / "agent.json", trust=True)
    assert a.spec["normalize"] is not None
    env = gym.make("lexbus:BusDecel-v0", config=TINY_ENV)
    obs, _ = env.reset(seed=1_000_003)
    batch = [obs]
    for _ in range(20):
        obs, *_ = env.step(np.array([-0.3], dtype=np.float32))
        batch.append(obs)
    batch = np.array(batch)
    act_a, _ = a.predict(batch)
    act_b, _ = b.predict(batch)
    np.testing.assert_array_equal(act_a, act_b)
    assert act_a.shape == (len(batch), 1)
    single = np.array([a.predict(o)[0] for o in batch])
    np.testing.assert_allclose(single, act_a, atol=1e-6)
    # against the SB3 model on VecNormalize's own normalisation
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from lexbus.training.features import BusFeatures

    vn = VecNormalize.load(str(run / "vecnormalize.pkl"), DummyVecEnv(
        [lambda: BusFeatures(gym.make("lexbus:BusDecel-v0", config=TINY_ENV))]))
    feats = vn.normalize_obs(_FMAP(batch))
    ref, _ = a.policy.model.predict(feats, deterministic=True)
    np.testing.assert_allclose(act_a, np.clip(ref, -1, 1), atol=1e-5)


def test_resume_from_checkpoint_continues_the_step_count(tmp_path: Path) -> None:
    cfg = _tiny("sac")
    cfg["checkpoint"] = {"freq": 32, "save_replay_buffer": True}
    run = train("sac", cfg, seed=0, timesteps=64, run_dir=tmp_path / "a", progress=False)
    ckpt = run / "checkpoints" / "model_32_steps.zip"
    assert ckpt.is_file() and (run / "checkpoints" / "model_replay_buffer_32_steps.pkl").is_file()
    run2 = train("sac", cfg, seed=0, timesteps=96, run_dir=tmp_path / "b", resume=ckpt, trust=True,
                 progress=False)
    meta = json.loads((run2 / "meta.json").read_text())
    assert meta["timesteps"] == 96 and meta["resumed_from"] == str(ckpt)


def test_cli_trains_from_a_yaml_config(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    cfg = _tiny("td3", "project")
    cfg["eval"]["final_episodes"] = 1  # the agent vs LexMPC report, on one tiny episode
    path = tmp_path / "td3.yaml"
    path.write_text(yaml.safe_dump({"BusDecel-v0": cfg}))
    assert main(["--algo", "td3", "--config", str(path), "--timesteps", "48",
                 "--run-dir", str(tmp_path / "run"), "--no-progress", "--seed", "4"]) == 0
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    targets = metrics["validation"]["targets"]
    assert targets["safety_excess_steps"] == 0  # the shield keeps |a| <= a_max
    assert "run folder" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["--algo", "dqn"])


# ------------------------------------------------------------------ imitation
def test_imitation_net_learns_a_tiny_problem() -> None:
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, size=(2000, 3)).astype(np.float32)
    y = 0.6 * np.tanh(2 * x[:, 0]) - 0.3 * x[:, 1] * x[:, 2]
    cfg = ImitationConfig(hidden=(32, 32), epochs=60, batch_size=128, learning_rate=3e-3)
    model, stats = fit(x, y, cfg)
    baseline = float(np.mean((y - y.mean()) ** 2))
    assert stats["train_mse"] < 0.02 * baseline
    xt = rng.uniform(-1, 1, size=(500, 3))
    yt = 0.6 * np.tanh(2 * xt[:, 0]) - 0.3 * xt[:, 1] * xt[:, 2]
    pred, _ = model.predict(xt)
    assert pred.shape == (500, 1)
    assert float(np.mean((pred[:, 0] - yt) ** 2)) < 0.03 * baseline  # generalises
    single, _ = model.predict(xt[7])
    assert single.shape == (1,) and single[0] == pytest.approx(pred[7, 0], abs=1e-6)


def test_numpy_mlp_save_load(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    m = NumpyMLP([rng.normal(size=(4, 3)), rng.normal(size=(1, 4))],
                 [rng.normal(size=4), rng.normal(size=1)], "relu")
    m.save(tmp_path / "m.npz")
    m2 = NumpyMLP.load(tmp_path / "m.npz")
    x = rng.normal(size=(10, 3))
    np.testing.assert_array_equal(m.predict(x)[0], m2.predict(x)[0])
    with pytest.raises(ValueError, match="activation"):
        NumpyMLP([np.zeros((1, 1))], [np.zeros(1)], "sigmoid")


def test_imitation_pipeline_end_to_end(tmp_path: Path) -> None:
    cfg = ImitationConfig(hidden=(16,), epochs=3, bc_episodes=2, dagger_iters=1,
                          dagger_episodes=1, heldout_episodes=1, timing_repeats=20,
                          env_config={**TINY_ENV, "obstacles": {"rate": 0.0}},
                          heldout_env_config=TINY_ENV)
    _, metrics = train_imitation(cfg, tmp_path, log=lambda *_: None)
    assert metrics["history"][1]["learner_steps"] > 0  # DAgger let the net drive
    assert math.isfinite(metrics["heldout_expert_states"]["mae"])
    assert metrics["decision_time"]["policy_single_obs"]["median_us"] > 0
    agent = load_agent(tmp_path, trust=True)
    obs, _ = _ENV.reset(seed=1_000_000)
    assert agent.predict(obs)[0].shape == (1,)


# ------------------------------------------------------------------ pretrained agents
@pytest.mark.parametrize("name", sorted(PRETRAINED))
def test_pretrained_agents_load_and_act(name: str) -> None:
    agent = load_pretrained(name)
    env = agent.wrap(gym.make("lexbus:BusDecel-v0"))
    shielded = name.endswith("shield") or name.startswith("agent")
    assert (agent.shield_mode is not None) == shielded
    obs, _ = env.reset(seed=validation_seeds(2)[1])
    space = env.action_space
    for _ in range(30):
        action, _ = agent.predict(obs)
        assert action.shape == space.shape and space.contains(action)
        obs, *_ = env.step(action)
    with pytest.raises(ValueError, match="unknown pretrained"):
        load_pretrained("dqn")


def test_pretrained_agent_reads_bus_traffic_observations_by_field_name() -> None:
    """BusTraffic-v0 appends a curvature preview to BusDecel-v0's fields: an agent trained on
    BusDecel-v0 reads its features there by name (the benchmark's traffic suite)."""
    agent = load_pretrained("imitation")
    env = gym.make("BusTraffic-v0")
    wrapped = agent.wrap(env)
    obs, _ = wrapped.reset(seed=3)
    fields = env.unwrapped.observation_fields
    decel = gym.make("BusDecel-v0").unwrapped.observation_fields
    assert len(fields) > len(decel)
    action, _ = agent.predict(obs)
    assert action.shape == (1,) and np.all(np.isfinite(action))
    # The same features as from the BusDecel-v0 fields alone, picked by name.
    sub = np.array([obs[list(fields).index(f)] for f in decel], dtype=np.float32)
    base = agent.policy.feature_map.for_fields(decel)
    np.testing.assert_array_equal(base(sub), agent.policy.feature_map(obs))
    env.close()


@pytest.mark.parametrize("name", ["sac", "sac-shield", "ppo-shield"])
def test_shipped_zip_is_a_plain_sb3_model_of_the_bus_features(name: str) -> None:
    """The shipped .zip loads with plain SB3 and acts on BusFeatures observations exactly as
    load_pretrained's policy acts on the raw ones; on raw observations SB3 refuses (documented:
    load_pretrained applies the feature map, and the shipped agents use no VecNormalize)."""
    from lexbus.training.agents import ALGOS
    from lexbus.training.features import BusFeatures

    agent = load_pretrained(name)
    assert agent.spec["normalize"] is None
    model = ALGOS[agent.spec["algo"]][0].load(str(pretrained_dir() / agent.spec["model"]),
                                              device="cpu")
    assert model.observation_space.shape == (len(FEATURE_NAMES),)
    raw_env = agent.wrap(gym.make("lexbus:BusDecel-v0"))
    assert raw_env.observation_space.shape != model.observation_space.shape
    feat_env = BusFeatures(agent.wrap(gym.make("lexbus:BusDecel-v0")))
    raw, _ = raw_env.reset(seed=validation_seeds(1)[0])
    feats, _ = feat_env.reset(seed=validation_seeds(1)[0])
    with pytest.raises(ValueError, match="Unexpected observation shape"):
        model.predict(raw, deterministic=True)
    for _ in range(25):
        ours, _ = agent.predict(raw)
        plain, _ = model.predict(feats, deterministic=True)
        np.testing.assert_allclose(ours, np.clip(plain, -1.0, 1.0), atol=1e-5)
        raw, *_ = raw_env.step(ours)
        feats, *_ = feat_env.step(ours)
        np.testing.assert_allclose(feats, _FMAP(raw), atol=1e-6)
