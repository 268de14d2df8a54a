"""Train a stable-baselines3 agent (PPO, SAC, TD3) on ``BusDecel-v0``, with or without the shield.

    python -m lexbus.training.train --algo sac --shield project --timesteps 100000 --seed 0
    lexbus train --algo ppo --n-envs 2 --config my_ppo.yaml --run-dir runs/ppo
    lexbus train --algo sac --resume runs/sac/checkpoints/model_50000_steps.zip --trust \
        --timesteps 200000

Hyperparameters come from ``training/configs/{algo}.yaml`` (or ``--config FILE``, read with
``yaml.safe_load``), modelled on rl-baselines3-zoo's files but not files rl-zoo3 itself reads (the
lexbus keys below are not SB3 arguments; rl-zoo3's own files are ``training/zoo/{algo}.yml``, see
:mod:`lexbus.training.zoo`): one section per env id (``BusDecel-v0``) with ``n_timesteps``,
``policy``, ``n_envs``, ``normalize`` (VecNormalize: bool or a dict of its arguments),
``env_wrapper`` (dotted class names, applied in order), ``policy_kwargs``, ``noise_type`` /
``noise_std`` and the algorithm's own arguments; plus lexbus' keys:

- ``env_config``: the training env's config (merged over ``BusDecelEnv.default_config()``);
  ``eval_env_config``: the validation env's (default ``{}``: the default config the agents must
  drive);
- ``shield``: ``mode`` (``none``, ``project``, ``override``; ``--shield`` overrides),
  ``intervention_penalty`` (subtracted from the reward whenever the shield acts),
  ``store_executed_action`` (off-policy algorithms: the replay buffer gets the shield's executed
  action instead of the policy's), ``config`` (more :class:`lexbus.controllers.shield.ShieldConfig`
  fields);
- ``eval``: ``freq`` (steps per env between evaluations), ``episodes`` (validation seeds
  1_000_000 + i, the same at every evaluation), ``final_episodes`` (the agent vs LexMPC report
  of :mod:`lexbus.training.evaluate` written to ``metrics.json``; 0 = skip);
- ``checkpoint``: ``freq`` (steps per env), ``save_replay_buffer``.

Training resets draw their scenario seeds from 0..999_999
(:class:`lexbus.training.seeds.TrainSeeds`). The run folder holds ``model.zip`` (and
``vecnormalize.pkl``), ``agent.json`` (what ``training.load_agent`` needs), ``config.yaml`` (the
exact resolved config), ``meta.json`` (seed, git commit, command, versions, wall time),
``metrics.json`` (training statistics and the validation report), ``checkpoints/``, ``eval/`` (best
model, evaluations.npz) and ``tb/`` (TensorBoard, only if tensorboard is installed).

``--resume`` unpickles the checkpoint (and its VecNormalize / replay buffer), and unpickling runs
code: it needs ``--trust`` (``train(..., trust=True)``). Bad input (a missing config, one that is
not plain YAML such as a ``!!python`` tag, an unknown key, a missing checkpoint) prints one line
and exits with status 2 before anything is written.
"""

from __future__ import annotations

import argparse
import copy
import importlib
import importlib.util
import json
import math
import platform
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import yaml
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    CheckpointCallback,
    EvalCallback,
)
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecNormalize

import lexbus  # noqa: F401  (registers BusDecel-v0)
from lexbus.controllers.shield import MODES, MPCShield
from lexbus.training import PICKLE_WARNING, UntrustedFileError, read_yaml
from lexbus.training.agents import algo_class
from lexbus.training.features import FeatureConfig
from lexbus.training.seeds import FixedSeeds, TrainSeeds, validation_seeds

ENV_ID = "BusDecel-v0"
SHIELD_CHOICES = ("none", *MODES)
#: keys of a config section that are not arguments of the SB3 algorithm
_OWN_KEYS = ("n_timesteps", "policy", "n_envs", "normalize", "env_wrapper", "policy_kwargs",
             "noise_type", "noise_std", "env_config", "eval_env_config", "shield", "eval",
             "checkpoint")
_SHIELD_DEFAULTS = {"mode": "none", "intervention_penalty": 0.0, "store_executed_action": False,
                    "config": {}}
_EVAL_DEFAULTS = {"freq": 10_000, "episodes": 5, "final_episodes": 10}
_CHECKPOINT_DEFAULTS = {"freq": 50_000, "save_replay_buffer": False}


# ---------------------------------------------------------------------------- configuration
def default_config_path(algo: str) -> Path:
    """The packaged YAML of ``algo`` (``training/configs/{algo}.yaml``)."""
    path = resources.files("lexbus.training") / "configs" / f"{algo}.yaml"
    if not path.is_file():
        raise ValueError(f"no packaged config for algo {algo!r}")
    return Path(str(path))


def _safe_eval(text: str) -> Any:
    """rl-zoo writes ``policy_kwargs: "dict(net_arch=[64, 64])"``: evaluate with dict and torch.nn
    only."""
    import torch.nn as nn

    try:
        return eval(text, {"__builtins__": {}}, {"dict": dict, "nn": nn})  # noqa: S307
    except Exception as err:  # noqa: BLE001
        raise ValueError(f"cannot parse {text!r}: {err}") from None


def load_config(algo: str, path: str | Path | None = None) -> dict[str, Any]:
    """The ``BusDecel-v0`` section of the YAML, with lexbus' defaults filled in and validated."""
    path = Path(path) if path is not None else default_config_path(algo)
    data = read_yaml(path, "config")
    if not isinstance(data, Mapping) or ENV_ID not in data:
        raise ValueError(f"{path}: expected a top-level '{ENV_ID}' section")
    cfg = dict(data[ENV_ID])
    for key, defaults in (("shield", _SHIELD_DEFAULTS), ("eval", _EVAL_DEFAULTS),
                          ("checkpoint", _CHECKPOINT_DEFAULTS)):
        section = cfg.get(key) or {}
        if not isinstance(section, Mapping):
            raise ValueError(f"{path}: '{key}' must be a mapping")
        unknown = set(section) - set(defaults)
        if unknown:
            raise ValueError(f"{path}: unknown '{key}' keys {sorted(unknown)}; "
                             f"valid: {sorted(defaults)}")
        cfg[key] = {**copy.deepcopy(defaults), **section}
    cfg.setdefault("policy", "MlpPolicy")
    cfg.setdefault("n_envs", 1)
    cfg.setdefault("normalize", False)
    cfg.setdefault("env_wrapper", ["lexbus.training.features.BusFeatures"])
    cfg.setdefault("env_config", {})
    cfg.setdefault("eval_env_config", {})
    if "n_timesteps" not in cfg:
        raise ValueError(f"{path}: 'n_timesteps' is required")
    if cfg["shield"]["mode"] not in SHIELD_CHOICES:
        raise ValueError(f"{path}: shield.mode must be one of {SHIELD_CHOICES}, "
                         f"got {cfg['shield']['mode']!r}")
    return cfg


def _wrappers(spec: Any) -> list[Callable[[gym.Env], gym.Env]]:
    """rl-zoo's ``env_wrapper``: a dotted name, a list of them, or {name: kwargs} items."""
    if spec is None:
        return []
    items = spec if isinstance(spec, list) else [spec]
    out = []
    for item in items:
        kwargs: dict[str, Any] = {}
        if isinstance(item, Mapping):
            ((item, kwargs),) = item.items()
            kwargs = dict(kwargs or {})
        module, _, name = str(item).rpartition(".")
        if not module:
            raise ValueError(f"env_wrapper {item!r} must be a dotted class name")
        try:
            cls = getattr(importlib.import_module(module), name)
        except (ImportError, AttributeError) as err:
            raise ValueError(f"env_wrapper {item!r}: cannot import it ({err})") from None
        out.append(lambda env, cls=cls, kw=kwargs: cls(env, **kw))
    return out


# ---------------------------------------------------------------------------- envs
def make_env(env_config: Mapping[str, Any], shield: Mapping[str, Any],
             wrappers: Any, seeds: Sequence[int] | None = None) -> gym.Env:
    """One env: BusDecel-v0 -> seeds (training range, or the fixed ``seeds``) -> MPCShield (if
    ``shield["mode"]`` is not "none") -> the rl-zoo wrappers -> Monitor."""
    env: gym.Env = gym.make(f"lexbus:{ENV_ID}", config=dict(env_config))
    env = TrainSeeds(env) if seeds is None else FixedSeeds(env, list(seeds))
    if shield["mode"] != "none":
        env = MPCShield(env, mode=shield["mode"],
                        config={**dict(shield.get("config") or {}),
                                "intervention_penalty": float(shield["intervention_penalty"])})
    for wrap in _wrappers(wrappers):
        env = wrap(env)
    return Monitor(env)


def make_vec_env(cfg: Mapping[str, Any], n_envs: int, seed: int,
                 seeds: Sequence[int] | None = None, env_key: str = "env_config") -> VecEnv:
    """``n_envs`` envs, in subprocesses when more than one (SubprocVecEnv)."""
    shield = cfg["shield"]
    fns = [lambda: make_env(cfg[env_key], shield, cfg["env_wrapper"], seeds)
           for _ in range(n_envs)]
    venv: VecEnv = SubprocVecEnv(fns) if n_envs > 1 else DummyVecEnv(fns)
    venv.seed(seed)
    return venv


def _normalize_kwargs(spec: Any) -> dict[str, Any] | None:
    if spec is False or spec is None:
        return None
    if spec is True:
        return {}
    if isinstance(spec, str):
        spec = _safe_eval(spec)
    if not isinstance(spec, Mapping):
        raise ValueError(f"normalize must be a bool or a dict of VecNormalize arguments, "
                         f"got {spec!r}")
    return dict(spec)


# ---------------------------------------------------------------------------- callbacks
class TqdmProgress(BaseCallback):
    """A tqdm progress bar over timesteps (SB3's own needs rich as well)."""

    def __init__(self, total: int) -> None:
        super().__init__()
        self.total = total
        self._bar: Any = None

    def _on_training_start(self) -> None:
        from tqdm.auto import tqdm

        self._bar = tqdm(total=self.total, initial=self.model.num_timesteps, unit="step",
                         dynamic_ncols=True, mininterval=2.0)

    def _on_step(self) -> bool:
        self._bar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        self._bar.close()


class RewindEvalCallback(EvalCallback):
    """EvalCallback whose env replays the same validation seeds at every evaluation."""

    def _on_step(self) -> bool:
        if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            self.eval_env.env_method("rewind")
        return super()._on_step()


class EpisodeStats(BaseCallback):
    """Counts over training: episodes, collisions, passenger steps and falls, a_max excess steps,
    shield interventions (measures the effect of the shield options)."""

    def __init__(self) -> None:
        super().__init__()
        self.stats = {"episodes": 0, "collisions": 0, "passenger_steps": 0, "passenger_falls": 0,
                      "safety_excess_steps": 0, "shield_interventions": 0, "steps": 0,
                      "episode_return_sum": 0.0}

    def _on_step(self) -> bool:
        s = self.stats
        for info, done in zip(self.locals["infos"], self.locals["dones"], strict=True):
            s["steps"] += 1
            s["passenger_steps"] += int(info.get("passenger_steps", 0))
            s["passenger_falls"] += int(info.get("passenger_falls", 0))
            s["safety_excess_steps"] += int(info.get("safety_excess_time", 0.0) > 0.0)
            s["shield_interventions"] += int(info.get("shield_active", False))
            if done:
                s["episodes"] += 1
                s["collisions"] += int(bool(info.get("collision", False)))
                ep = info.get("episode")
                if ep is not None:
                    s["episode_return_sum"] += float(ep["r"])
        return True


# ---------------------------------------------------------------------------- run folder
def git_commit() -> str | None:
    """HEAD of the repository holding this file (None outside git); '+dirty' if modified."""
    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=root, capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+dirty" if dirty.strip() else "")


def agent_spec(algo: str, cfg: Mapping[str, Any], model_file: str,
               vecnorm: VecNormalize | None) -> dict[str, Any]:
    """What :func:`lexbus.training.load_agent` needs to rebuild the deployable policy."""
    env = gym.make(f"lexbus:{ENV_ID}", config=dict(cfg["env_config"]))
    spec: dict[str, Any] = {
        "kind": "sb3", "algo": algo, "model": model_file,
        "feature_config": FeatureConfig.from_env(env).as_dict()
        if "lexbus.training.features.BusFeatures" in str(cfg["env_wrapper"]) else None,
        "normalize": None,
        "shield": {"mode": None if cfg["shield"]["mode"] == "none" else cfg["shield"]["mode"],
                   "config": dict(cfg["shield"].get("config") or {})},
    }
    env.close()
    if vecnorm is not None and vecnorm.norm_obs:
        rms = vecnorm.obs_rms
        spec["normalize"] = {"mean": np.asarray(rms.mean).tolist(),
                             "var": np.asarray(rms.var).tolist(),
                             "clip_obs": float(vecnorm.clip_obs),
                             "epsilon": float(vecnorm.epsilon)}
    return spec


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return x


# ---------------------------------------------------------------------------- training
def build_model(algo: str, cfg: Mapping[str, Any], venv: VecEnv, seed: int,
                tensorboard_log: str | None) -> Any:
    """A fresh SB3 model from the config section."""
    store = bool(cfg["shield"]["store_executed_action"]) and cfg["shield"]["mode"] != "none"
    cls = algo_class(algo, store)
    kwargs = {k: copy.deepcopy(v) for k, v in cfg.items() if k not in _OWN_KEYS}
    pk = cfg.get("policy_kwargs") or {}
    if isinstance(pk, str):
        pk = _safe_eval(pk)
    if "activation_fn" in pk and isinstance(pk["activation_fn"], str):
        import torch.nn as nn

        pk = {**pk, "activation_fn": getattr(nn, pk["activation_fn"])}
    if isinstance(kwargs.get("train_freq"), list):
        kwargs["train_freq"] = tuple(kwargs["train_freq"])
    noise = cfg.get("noise_type")
    if noise:
        n = venv.action_space.shape[0]
        std = float(cfg.get("noise_std", 0.1)) * np.ones(n)
        if noise == "normal":
            kwargs["action_noise"] = NormalActionNoise(np.zeros(n), std)
        elif noise == "ornstein-uhlenbeck":
            kwargs["action_noise"] = OrnsteinUhlenbeckActionNoise(np.zeros(n), std)
        else:
            raise ValueError(f"noise_type must be 'normal' or 'ornstein-uhlenbeck', got {noise!r}")
    try:
        return cls(cfg["policy"], venv, seed=seed, verbose=0, policy_kwargs=dict(pk),
                   tensorboard_log=tensorboard_log, device="cpu", **kwargs)
    except TypeError as err:  # an unknown key of the section: "got an unexpected keyword ..."
        raise ValueError(f"config for {algo}: {err}") from None


def _sibling(checkpoint: Path, kind: str) -> Path | None:
    """CheckpointCallback's ``{prefix}_{kind}_{n}_steps.pkl`` next to ``{prefix}_{n}_steps.zip``;
    or ``vecnormalize.pkl`` / ``replay_buffer.pkl`` next to a run's ``model.zip``."""
    stem = checkpoint.stem
    if stem.endswith("_steps"):
        prefix, _, rest = stem[: -len("_steps")].rpartition("_")
        cand = checkpoint.with_name(f"{prefix}_{kind}_{rest}_steps.pkl")
    else:
        cand = checkpoint.with_name(f"{kind}.pkl")
    return cand if cand.is_file() else None


def _resume(algo: str, cfg: Mapping[str, Any], ckpt: Path, venv: VecEnv,
            tb: str | None) -> tuple[Any, VecEnv]:
    """The model of a (trusted) checkpoint, with its VecNormalize and replay buffer when
    present; a file that does not load is a ``ValueError``."""
    store = bool(cfg["shield"]["store_executed_action"]) and cfg["shield"]["mode"] != "none"
    cls = algo_class(algo, store)
    try:
        vn = _sibling(ckpt, "vecnormalize")
        if vn is not None and isinstance(venv, VecNormalize):
            venv = VecNormalize.load(str(vn), venv.venv)
        model = cls.load(str(ckpt), env=venv, device="cpu", tensorboard_log=tb)
        rb = _sibling(ckpt, "replay_buffer")
        if rb is not None and hasattr(model, "load_replay_buffer"):
            model.load_replay_buffer(str(rb))
    except Exception as err:  # noqa: BLE001  (a corrupt zip, another algo's or env's model, ...)
        raise ValueError(f"cannot resume from {str(ckpt)!r} with --algo {algo}: "
                         f"{type(err).__name__}: {err}") from None
    return model, venv


def train(algo: str, cfg: dict[str, Any], *, seed: int = 0, timesteps: int | None = None,
          n_envs: int | None = None, run_dir: str | Path | None = None,
          resume: str | Path | None = None, trust: bool = False, progress: bool = True,
          argv: Sequence[str] | None = None) -> Path:
    """Train; returns the run folder (see the module docstring for what it holds).

    ``resume``: a checkpoint ``.zip`` to continue from; it and its VecNormalize / replay buffer
    files are pickles, so ``trust=True`` is required (:class:`lexbus.training.UntrustedFileError`
    otherwise). Bad input (config, checkpoint, run folder) is a ``ValueError`` raised before
    anything is written."""
    t_start = time.perf_counter()
    cfg = copy.deepcopy(cfg)
    if timesteps is not None:
        cfg["n_timesteps"] = int(timesteps)
    if n_envs is not None:
        cfg["n_envs"] = int(n_envs)
    total = int(cfg["n_timesteps"])
    k = int(cfg["n_envs"])
    if total < 1 or k < 1:
        raise ValueError(f"timesteps and n_envs must be >= 1, got {total}, {k}")
    if run_dir is None:
        mode = cfg["shield"]["mode"]
        run_dir = Path("runs") / f"{algo}-{mode}-{seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    run = Path(run_dir)
    if run.exists() and not run.is_dir():
        raise ValueError(f"run folder {str(run)!r} is a file")
    if resume is not None:
        if not Path(resume).is_file():
            raise ValueError(f"resume checkpoint {str(resume)!r}: no such file")
        if not trust:
            raise UntrustedFileError(f"refusing to resume from {str(resume)!r} without trust: "
                                     f"{PICKLE_WARNING}")
    for key in ("env_config", "eval_env_config"):  # a bad config fails here, in this process
        try:
            gym.make(f"lexbus:{ENV_ID}", config=dict(cfg[key])).close()
        except (TypeError, ValueError) as err:
            raise ValueError(f"{key}: {err}") from None
    norm = _normalize_kwargs(cfg["normalize"])
    set_random_seed(seed)
    venv = make_vec_env(cfg, k, seed)
    eval_env = make_vec_env(cfg, 1, seed, seeds=validation_seeds(cfg["eval"]["episodes"]),
                            env_key="eval_env_config") if cfg["eval"]["episodes"] > 0 else None
    if norm is not None:
        gamma = cfg.get("gamma", 0.99)
        try:
            venv = VecNormalize(venv, gamma=gamma, **norm)
        except TypeError as err:
            venv.close()
            raise ValueError(f"normalize: {err}") from None
        if eval_env is not None:
            eval_env = VecNormalize(eval_env, training=False, norm_reward=False, gamma=gamma,
                                    **{k_: v for k_, v in norm.items() if k_ != "norm_reward"})
    tb = str(run / "tb") if importlib.util.find_spec("tensorboard") is not None else None
    try:
        if resume is not None:
            model, venv = _resume(algo, cfg, Path(resume), venv, tb)
        else:
            model = build_model(algo, cfg, venv, seed, tb)
    except BaseException:
        venv.close()
        if eval_env is not None:
            eval_env.close()
        raise
    run.mkdir(parents=True, exist_ok=True)
    if tb is None:
        warnings.warn("tensorboard is not installed: no TensorBoard logs "
                      "(pip install tensorboard to get them)", stacklevel=2)
    stats = EpisodeStats()
    callbacks: list[BaseCallback] = [stats]
    ck = cfg["checkpoint"]
    if ck["freq"] > 0:
        callbacks.append(CheckpointCallback(
            max(int(ck["freq"]) // k, 1), str(run / "checkpoints"), name_prefix="model",
            save_replay_buffer=bool(ck["save_replay_buffer"]),
            save_vecnormalize=norm is not None))
    if eval_env is not None and cfg["eval"]["freq"] > 0:
        callbacks.append(RewindEvalCallback(
            eval_env, n_eval_episodes=int(cfg["eval"]["episodes"]),
            eval_freq=max(int(cfg["eval"]["freq"]) // k, 1), log_path=str(run / "eval"),
            best_model_save_path=str(run / "eval"), deterministic=True, verbose=0))
    if progress:
        callbacks.append(TqdmProgress(total))
    remaining = max(total - model.num_timesteps, 0)
    t_learn = time.perf_counter()
    model.learn(total_timesteps=remaining, callback=CallbackList(callbacks),
                reset_num_timesteps=resume is None, progress_bar=False)
    learn_seconds = time.perf_counter() - t_learn
    model.save(str(run / "model.zip"))
    vecnorm = venv if isinstance(venv, VecNormalize) else None
    if vecnorm is not None:
        vecnorm.save(str(run / "vecnormalize.pkl"))
    if ck["save_replay_buffer"] and hasattr(model, "save_replay_buffer"):
        model.save_replay_buffer(str(run / "replay_buffer.pkl"))
    spec = agent_spec(algo, cfg, "model.zip", vecnorm)
    (run / "agent.json").write_text(json.dumps(spec, indent=1))
    (run / "config.yaml").write_text(yaml.safe_dump({ENV_ID: _jsonable(cfg)}, sort_keys=False))
    venv.close()
    if eval_env is not None:
        eval_env.close()
    metrics: dict[str, Any] = {"training": {**stats.stats, "learn_seconds": learn_seconds,
                                            "steps_per_second": stats.stats["steps"]
                                            / max(learn_seconds, 1e-9),
                                            "num_timesteps": int(model.num_timesteps)}}
    evals = run / "eval" / "evaluations.npz"
    if evals.is_file():
        data = np.load(evals)
        metrics["validation_curve"] = {"timesteps": data["timesteps"].tolist(),
                                       "mean_return": data["results"].mean(axis=1).tolist()}
    n_final = int(cfg["eval"]["final_episodes"])
    if n_final > 0:
        from lexbus.training import load_agent
        from lexbus.training.evaluate import compare

        agent = load_agent(run, trust=True)  # the files this run just wrote
        metrics["validation"] = compare(agent.policy, n_final, cfg["eval_env_config"],
                                        agent.shield_mode, agent.shield_config, name=algo)
        metrics["validation"].pop("episodes", None)
    (run / "metrics.json").write_text(json.dumps(_jsonable(metrics), indent=1))
    meta = {"algo": algo, "seed": seed, "timesteps": int(model.num_timesteps), "n_envs": k,
            "shield": cfg["shield"]["mode"], "git_commit": git_commit(),
            "command": "python -m lexbus.training.train " + " ".join(argv or []),
            "resumed_from": None if resume is None else str(resume),
            "wall_seconds": time.perf_counter() - t_start, "learn_seconds": learn_seconds,
            "python": platform.python_version(), "versions": _versions(),
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}
    (run / "meta.json").write_text(json.dumps(meta, indent=1))
    return run


def _versions() -> dict[str, str]:
    out = {}
    for name in ("stable_baselines3", "torch", "gymnasium", "numpy"):
        try:
            out[name] = importlib.import_module(name).__version__
        except ImportError:  # pragma: no cover
            pass
    return out


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="python -m lexbus.training.train",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--algo", required=True, choices=("ppo", "sac", "td3"))
    parser.add_argument("--shield", choices=SHIELD_CHOICES, default=None,
                        help="wrap the training env in MPCShield (default: the config's)")
    parser.add_argument("--timesteps", type=int, default=None,
                        help="total env steps (default: the config's n_timesteps)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-envs", type=int, default=None,
                        help="parallel envs; > 1 runs them in subprocesses")
    parser.add_argument("--config", type=Path, default=None,
                        help="lexbus training YAML (default: training/configs/ALGO.yaml; "
                             "rl-zoo3's own files are training/zoo/ALGO.yml)")
    parser.add_argument("--run-dir", type=Path, default=None)
    parser.add_argument("--resume", type=Path, default=None,
                        help="a checkpoint .zip to continue from (its VecNormalize and replay "
                             "buffer files are picked up when present); needs --trust")
    parser.add_argument("--trust", action="store_true",
                        help="allow --resume to unpickle its files (pickle runs code: only for "
                             "files you made or trust)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch CPU threads (default 1: the envs need the other cores)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    import torch

    torch.set_num_threads(args.threads)
    try:
        cfg = load_config(args.algo, args.config)
        if args.shield is not None:
            cfg["shield"]["mode"] = args.shield
        run = train(args.algo, cfg, seed=args.seed, timesteps=args.timesteps,
                    n_envs=args.n_envs, run_dir=args.run_dir, resume=args.resume,
                    trust=args.trust, progress=not args.no_progress, argv=argv)
    except ValueError as err:  # bad input: one line, exit status 2, nothing written
        print(f"{parser.prog}: error: {' '.join(str(err).split())}", file=sys.stderr)
        return 2
    metrics = json.loads((run / "metrics.json").read_text())
    tr = metrics["training"]
    print(f"run folder: {run}")
    print(f"trained {tr['num_timesteps']} steps in {tr['learn_seconds']:.0f} s "
          f"({tr['steps_per_second']:.0f} steps/s); episodes {tr['episodes']}, "
          f"collisions {tr['collisions']}, shield interventions {tr['shield_interventions']}")
    if "validation" in metrics:
        print("validation vs LexMPC(strict):", json.dumps(metrics["validation"]["targets"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
