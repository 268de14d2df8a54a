"""rl-baselines3-zoo with training/zoo/*.yml: every entry builds through rl-zoo3's own
ExperimentManager, and its real CLI (``python -m rl_zoo3.train`` / ``rl_zoo3.enjoy``, in a
subprocess) trains each algorithm for a few hundred steps with tiny networks."""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

rl_zoo3 = pytest.importorskip("rl_zoo3")

from rl_zoo3.exp_manager import ExperimentManager  # noqa: E402

import lexbus.training.zoo as zoo  # noqa: E402
from lexbus.controllers.shield import MPCShield  # noqa: E402
from lexbus.training.features import FEATURE_NAMES, BusFeatures  # noqa: E402
from lexbus.training.seeds import is_training_seed  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TINY = {"ppo": {"n_steps": 64, "batch_size": 32, "n_epochs": 1,
                "policy_kwargs": "dict(net_arch=dict(pi=[16], vf=[16]))"},
        "sac": {"learning_starts": 50, "batch_size": 16, "buffer_size": 1000,
                "policy_kwargs": "dict(net_arch=[16])"},
        "td3": {"learning_starts": 50, "batch_size": 16, "buffer_size": 1000,
                "policy_kwargs": "dict(net_arch=[16])"}}
#: a world whose episodes end within a hundred steps (8 s at dt 0.1 s)
TINY_WORLD = "config:dict(route_length=60.0,time_limit=8.0)"


def _params(algo: str) -> list[str]:
    return [f"{k}:{v!r}" if not isinstance(v, str) else f"{k}:{v}"
            for k, v in TINY[algo].items()]


def test_zoo_files_are_package_data_with_both_env_ids() -> None:
    import importlib

    for algo in zoo.ALGOS:
        path = zoo.config_path(algo)
        assert path.is_file() and path.parent.name == "zoo"
        data = yaml.safe_load(path.read_text())
        assert tuple(data) == zoo.ENV_IDS
        # `-conf lexbus.training.zoo.ALGO` (rl-zoo3's python-package config) is the same file
        assert importlib.import_module(f"lexbus.training.zoo.{algo}").hyperparams == data
        for entry in data.values():
            assert entry["env_wrapper"][-1] == "lexbus.training.features.BusFeatures"
            assert "config" in entry["env_kwargs"]
        assert data[zoo.SHIELDED_ENV_ID]["env_kwargs"]["shield"]["mode"] == "project"
    with pytest.raises(ValueError, match="a2c"):
        zoo.config_path("a2c")


@pytest.mark.parametrize("env_id", zoo.ENV_IDS)
@pytest.mark.parametrize("algo", zoo.ALGOS)
def test_every_entry_builds_through_rl_zoo3(tmp_path: Path, algo: str, env_id: str) -> None:
    """rl-zoo3's ExperimentManager reads the entry, builds the wrapped envs and the SB3 model
    (every key is one rl-zoo3 or the algorithm knows)."""
    manager = ExperimentManager(argparse.Namespace(), algo, env_id, str(tmp_path), n_timesteps=1,
                                eval_freq=-1, hyperparams=dict(TINY[algo]), seed=5,
                                verbose=0, device="cpu", config=str(zoo.config_path(algo)))
    model, _ = manager.setup_experiment()
    assert model.observation_space.shape == (len(FEATURE_NAMES),)
    assert any(isinstance(cb, zoo.BusStatsCallback) for cb in manager.callbacks)
    venv = model.get_env()
    while hasattr(venv, "venv"):  # VecNormalize (PPO)
        venv = venv.venv
    env = venv.envs[0]
    assert isinstance(env, BusFeatures)
    chain, inner = [], env
    while hasattr(inner, "env"):
        chain.append(inner)
        inner = inner.env
    assert any(isinstance(w, MPCShield) for w in chain) == (env_id == zoo.SHIELDED_ENV_ID)
    obs = venv.reset()
    assert obs.shape == (venv.num_envs, len(FEATURE_NAMES))
    assert is_training_seed(env.unwrapped.np_random_seed)
    venv.step(np.zeros((venv.num_envs, 1), dtype=np.float32))
    venv.close()


def test_zoo_train_seeds_draw_training_scenarios_from_any_seed() -> None:
    import gymnasium as gym

    env = zoo.ZooTrainSeeds(gym.make("BusDecel-v0"))
    first = []
    for seed in (3_000_000_000, 1_000_000):  # above 2**31; a validation seed
        env.reset(seed=seed)
        first.append(env.unwrapped.np_random_seed)
        env.reset()
        assert is_training_seed(env.unwrapped.np_random_seed)
    assert all(is_training_seed(s) for s in first) and first[1] != 1_000_000
    env.reset(seed=3_000_000_000)
    assert env.unwrapped.np_random_seed == first[0]  # reproducible


def test_shielded_env_id_is_shielded_wherever_it_is_made() -> None:
    import gymnasium as gym

    env = gym.make(zoo.SHIELDED_ENV_ID, config={"route_length": 60.0},
                   shield={"mode": "override", "intervention_penalty": 0.5})
    shield = env.env.env  # OrderEnforcing(PassiveEnvChecker(MPCShield(...)))
    assert isinstance(shield, MPCShield) and shield.config.mode == "override"
    assert shield.config.intervention_penalty == 0.5
    _, info = env.reset(seed=1)
    _, _, _, _, info = env.step(np.ones(1, dtype=np.float32))
    assert "shield_active" in info
    assert isinstance(gym.make(zoo.SHIELDED_ENV_ID).env.env, MPCShield)  # default: project


def _zoo(tmp_path: Path, module: str, *args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy"}
    out = subprocess.run([sys.executable, "-m", f"rl_zoo3.{module}", *args], cwd=tmp_path,
                         capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out


def test_rl_zoo3_cli_trains_shielded_sac_and_enjoys_it(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    out = _zoo(tmp_path, "train", "--algo", "sac", "--env", zoo.SHIELDED_ENV_ID,
               "--gym-packages", "lexbus.training.zoo", "-conf", str(ROOT / "training/zoo/sac.yml"),
               "-n", "300", "--seed", "3000000000", "-f", str(logs), "--num-threads", "1",
               "--device", "cpu", "--eval-freq", "200", "--eval-episodes", "1",
               "--eval-env-kwargs", TINY_WORLD, "-params", *_params("sac"))
    run = logs / "sac" / f"{zoo.SHIELDED_ENV_ID}_1"
    assert (run / f"{zoo.SHIELDED_ENV_ID}.zip").is_file()
    assert (run / zoo.SHIELDED_ENV_ID / "config.yml").is_file()
    rate = re.search(r"shield_intervention_rate\s*\|\s*([0-9.e-]+)", out.stdout)
    assert rate is not None and float(rate.group(1)) > 0, out.stdout[-2000:]  # shielded
    enjoy = _zoo(tmp_path, "enjoy", "--algo", "sac", "--env", zoo.SHIELDED_ENV_ID,
                 "--gym-packages", "lexbus.training.zoo", "-f", str(logs), "--exp-id", "1",
                 "-n", "100", "--no-render", "--deterministic", "--num-threads", "1",
                 "--device", "cpu", "--env-kwargs", TINY_WORLD)
    assert "Episode Reward" in enjoy.stdout, enjoy.stdout[-2000:]


@pytest.mark.parametrize(("algo", "env_id", "conf", "package"), [
    ("ppo", "BusDecel-v0", "training/zoo/ppo.yml", "lexbus"),
    ("td3", zoo.SHIELDED_ENV_ID, "lexbus.training.zoo.td3", "lexbus.training.zoo"),
])
def test_rl_zoo3_cli_trains(tmp_path: Path, algo: str, env_id: str, conf: str,
                            package: str) -> None:
    conf = str(ROOT / conf) if conf.endswith(".yml") else conf
    _zoo(tmp_path, "train", "--algo", algo, "--env", env_id, "--gym-packages", package,
         "-conf", conf, "-n", "300", "--seed", "0", "-f", str(tmp_path / "logs"),
         "--num-threads", "1", "--device", "cpu", "--eval-freq", "-1", "-params",
         *_params(algo))
    run = tmp_path / "logs" / algo / f"{env_id}_1"
    assert (run / f"{env_id}.zip").is_file()
    if algo == "ppo":  # normalize: VecNormalize of the reward, saved for enjoy
        assert (run / env_id / "vecnormalize.pkl").is_file()


def test_mpc_shield_composes_as_an_env_wrapper_entry() -> None:
    """The documented alternative: MPCShield with kwargs in rl-zoo3's env_wrapper list, before
    BusFeatures, through rl-zoo3's own wrapper loader and SB3's make_vec_env."""
    import gymnasium as gym
    from rl_zoo3.utils import get_wrapper_class
    from stable_baselines3.common.env_util import make_vec_env

    wrap = get_wrapper_class(yaml.safe_load("""
env_wrapper:
  - lexbus.training.zoo.ZooTrainSeeds
  - lexbus.controllers.shield.MPCShield: {mode: override, intervention_penalty: 0.2}
  - lexbus.training.features.BusFeatures
"""))
    spec = gym.spec("BusDecel-v0")
    venv = make_vec_env(lambda **kw: spec.make(**kw), n_envs=1, seed=3_000_000_000,
                        wrapper_class=wrap, env_kwargs={"config": {"route_length": 60.0}})
    assert venv.reset().shape == (1, len(FEATURE_NAMES))
    shield = venv.envs[0].env
    assert isinstance(shield, MPCShield) and shield.config.mode == "override"
    active = []
    for _ in range(30):
        _, _, _, infos = venv.step(np.ones((1, 1), dtype=np.float32))
        active.append(infos[0]["shield_active"])
    assert any(active)  # full throttle towards the route's end gets corrected
    venv.close()
