"""RL fine-tuning of the residual agent's correction: PPO from the DAgger warm start.

    python -m lexbus.training.finetune --config training/pretrained/agent-finetune.yaml \
        --out runs/agent-ft

DAgger (:mod:`lexbus.training.residual`) can at best copy its teacher, ``lexmpc-passenger``,
and loses part of the teacher's gain to imitation error. Fine-tuning optimises what the
benchmark measures instead, on the passenger model itself: the correction's MDP
(:class:`CorrectionEnv`) observes the net's input (the scaled features and the base MPC's jerk
b), its action is the net's raw output z, the executed jerk is the residual policy's
``b + bound * tanh(z)`` within the same comfort guard (:meth:`ResidualPolicy.guarded`), and the
env is the benchmark's: the suites' envs inside the agent's own shield (``MPCShield``, the fast
path the agent is judged in), episodes drawn from the suites' *train* seeds. The reward
(:class:`PassengerReward`) is per step::

    r = -(w_fall * falls + w_step * recovery steps + w_comfort * seconds above a_c
          + w_time * (dt - dx / v_des)
          + w_margin * dt * sum_i max(0, m_0 - margin_i))

the fourth term is the time lost against driving at the desired speed (its sum over an episode
is the time lost to the route, or the distance lost at the time limit, in seconds); the last
penalises the standing passengers' balance margins below m_0 (``bus_env/passengers.py``: 1 =
capture point centred, 0 = at the edge of the support), a dense signal before a fall.

PPO (stable-baselines3) starts from the shipped net: the actor's layers are the DAgger net's
(same widths, tanh), its Gaussian has a small fixed-at-start ``log_std``; the critic is new,
so for the first ``value_warmup`` steps only the critic learns (the actor's parameters are
frozen), then both. The fine-tuned actor's mean is exported back into the same ``NumpyMLP``
format, so the agent is loaded, shielded and benchmarked exactly as before.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from lexbus.bus_env.checks import POSITIVE, Checked, spec_field
from lexbus.bus_env.config import Integer, Real
from lexbus.bus_env.reward import WEIGHT
from lexbus.controllers.shield import MPCShield
from lexbus.training.features import FeatureConfig, FeatureMap
from lexbus.training.imitation import NumpyMLP
from lexbus.training.residual import SHIELD_MODES, TARGET_SUITES, ResidualPolicy

_COUNT = Integer(1, 10**9)
_COUNT_OR_NONE = Integer(0, 10**9)
#: the largest |raw output| the Gaussian's actions are clipped to (tanh(4) = 0.9993)
RAW_LIMIT = 4.0
#: the train seeds of each suite the fine-tuning draws from (DAgger used the first few hundred)
FIRST_TRAIN_INDEX = 10_000


@dataclass(frozen=True)
class PassengerReward(Checked):
    """Per-step cost weights of the fine-tuning reward (module docstring; each weight has the
    env's reward-weight range, :data:`lexbus.bus_env.reward.WEIGHT`)."""

    fall: float = spec_field(1.0, WEIGHT)
    step: float = spec_field(0.05, WEIGHT)
    comfort: float = spec_field(1.0, WEIGHT)
    time: float = spec_field(1.0, WEIGHT)
    margin: float = spec_field(0.0, WEIGHT)
    margin_threshold: float = spec_field(0.5, Real(0.0, 1.0))

    def __call__(self, info: Mapping[str, Any], dt: float, dx: float, v_des: float,
                 margins: np.ndarray | None = None) -> float:
        """The step's reward; ``margins``: the passengers' balance margins after the step
        (``bus_env.passengers``; -1 for the fallen, who are left out)."""
        lost = dt - dx / v_des if v_des > 0.0 else 0.0
        cost = (self.fall * float(info["passenger_falls"])
                + self.step * float(info["passenger_steps"])
                + self.comfort * float(info["comfort_excess_time"])
                + self.time * lost)
        if self.margin > 0.0 and margins is not None and margins.size:
            standing = margins[margins > -1.0]
            short = np.maximum(self.margin_threshold - standing, 0.0)
            cost += self.margin * dt * float(short.sum())
        return -cost


class CorrectionEnv(gym.Env):
    """The learned correction's MDP on the benchmark suites (module docstring).

    Observation: the residual net's input ``[features(o), b]``; action: its raw output z
    (clipped to ``[-RAW_LIMIT, RAW_LIMIT]``). Each reset draws a suite (uniformly, from
    ``seed``'s generator) and that suite's next train seed. ``info["passenger_episode"]`` at the
    end of an episode holds its falls, recovery steps, seconds above a_c and mean speed over the
    desired speed.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, suites: Sequence[Any], feature_config: FeatureConfig, bound: float,
                 shield_mode: str = "override", reward: PassengerReward | None = None,
                 seed: int = 0, first_index: int = FIRST_TRAIN_INDEX) -> None:
        if not suites:
            raise ValueError("CorrectionEnv needs at least one suite")
        if shield_mode not in SHIELD_MODES:
            raise ValueError(f"shield_mode must be one of {SHIELD_MODES}, got {shield_mode!r}")
        self.suites = list(suites)
        self.reward_fn = reward or PassengerReward()
        self._envs = [MPCShield(s.make_env(), mode=shield_mode) for s in self.suites]
        self._policies = [ResidualPolicy(None, FeatureMap(feature_config), bound,
                                         correction=False).bind(e) for e in self._envs]
        size = self._policies[0].feature_map.size + 1
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (size,), np.float32)
        self.action_space = gym.spaces.Box(-RAW_LIMIT, RAW_LIMIT, (1,), np.float32)
        self._rng = np.random.default_rng(seed)
        self._next_index = [first_index + 7919 * seed] * len(self.suites)
        self._current = -1
        self._obs: np.ndarray | None = None
        self._b = 0.0
        base = self._envs[0].unwrapped
        fields = list(base.observation_fields)
        self._dt = float(base.config["dt"])
        self._v_des_field = fields.index("desired_speed")

    def _observe(self, obs: np.ndarray) -> np.ndarray:
        policy = self._policies[self._current]
        assert policy.base is not None
        self._obs = obs
        self._b = float(policy.base.predict(obs)[0][0])
        return policy.net_input(obs, self._b).astype(np.float32)

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._current = int(self._rng.integers(len(self.suites)))
        suite = self.suites[self._current]
        index = self._next_index[self._current]
        self._next_index[self._current] += 1
        episode = suite.episode(index, "train")
        obs, info = self._envs[self._current].reset(seed=episode.seed,
                                                    options=suite.reset_options(episode))
        self._policies[self._current].reset()
        self._episode = {"falls": 0, "steps": 0, "comfort_s": 0.0, "speed_ratio_sum": 0.0,
                         "n": 0}
        return self._observe(obs), {"suite": suite.name, "seed": episode.seed}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._obs is None:
            raise gym.error.ResetNeeded("CorrectionEnv: call reset() before step()")
        raw = float(np.asarray(action, dtype=np.float64).reshape(-1)[0])
        if not np.isfinite(raw):
            raise ValueError(f"CorrectionEnv: the action must be finite, got {raw!r}")
        raw = min(RAW_LIMIT, max(-RAW_LIMIT, raw))
        policy = self._policies[self._current]
        obs0 = self._obs
        a = policy.guarded(obs0, self._b, raw)
        v_des = float(obs0[self._v_des_field])
        x0 = float(self._envs[self._current].unwrapped.dynamics.position)
        obs, _, terminated, truncated, info = self._envs[self._current].step(
            np.array([a], dtype=np.float32))
        dx = float(info["position"]) - x0
        passengers = self._envs[self._current].unwrapped.passengers
        margins = passengers.margins if passengers is not None else None
        reward = self.reward_fn(info, self._dt, dx, v_des, margins)
        ep = self._episode
        ep["falls"] += int(info["passenger_falls"])
        ep["steps"] += int(info["passenger_steps"])
        ep["comfort_s"] += float(info["comfort_excess_time"])
        if v_des > 0.0:
            ep["speed_ratio_sum"] += float(info["speed"]) / v_des
        ep["n"] += 1
        out = {key: info[key] for key in ("passenger_falls", "passenger_steps",
                                          "comfort_excess_time", "position", "speed",
                                          "collision")}
        out["shield_active"] = info.get("shield_active", False)
        if terminated or truncated:
            out["passenger_episode"] = {"falls": ep["falls"], "steps": ep["steps"],
                                        "comfort_s": ep["comfort_s"],
                                        "speed_ratio": ep["speed_ratio_sum"] / max(ep["n"], 1),
                                        "collision": bool(info["collision"]),
                                        "suite": self.suites[self._current].name}
            self._obs = None
            return np.zeros(self.observation_space.shape, np.float32), reward, terminated, \
                truncated, out
        return self._observe(obs), reward, terminated, truncated, out

    def close(self) -> None:
        for env in self._envs:
            env.close()


_RATE = Real(0.0, 1.0, open_low=True)


@dataclass
class FinetuneConfig(Checked):
    """Hyperparameters of :func:`finetune`.

    Attributes:
        init: the residual agent to start from (a name in ``training/pretrained`` or a folder
            with ``agent.json``).
        suites: benchmark suites whose train seeds the episodes use.
        reward: :class:`PassengerReward` weights.
        timesteps, n_envs: PPO's budget and parallel envs (one process each when > 1).
        value_warmup: steps during which only the critic learns.
        log_std_init: the Gaussian's initial log standard deviation (raw-output units).
        n_steps, batch_size, n_epochs, learning_rate, gamma, gae_lambda, clip_range,
        vf_hidden: PPO's (vf_hidden: the critic's widths).
        seed: of PPO and of the suite and seed draws.
        checkpoint_every: save the actor every this many steps (0: only at the end).
    """

    init: str = "agent"
    suites: tuple[str, ...] = TARGET_SUITES
    reward: dict[str, float] | None = None
    timesteps: int = spec_field(400_000, _COUNT)
    n_envs: int = spec_field(2, _COUNT)
    value_warmup: int = spec_field(40_000, _COUNT_OR_NONE)
    log_std_init: float = spec_field(-2.5, Real(-10.0, 2.0))
    n_steps: int = spec_field(1024, _COUNT)
    batch_size: int = spec_field(256, _COUNT)
    n_epochs: int = spec_field(5, _COUNT)
    learning_rate: float = spec_field(3e-5, POSITIVE)
    gamma: float = spec_field(0.99, _RATE)
    gae_lambda: float = spec_field(0.95, _RATE)
    clip_range: float = spec_field(0.1, _RATE)
    vf_hidden: tuple[int, ...] = (128, 128)
    seed: int = spec_field(0, _COUNT_OR_NONE)
    checkpoint_every: int = spec_field(0, _COUNT_OR_NONE)

    def __post_init__(self) -> None:
        super().__post_init__()
        self.suites = tuple(self.suites)
        self.vf_hidden = tuple(int(h) for h in self.vf_hidden)
        if not self.suites:
            raise ValueError("FinetuneConfig.suites must name at least one suite")
        PassengerReward(**(self.reward or {}))  # a bad weight fails here, not in a worker


def _load_init(init: str) -> tuple[dict[str, Any], Path]:
    from lexbus.training import pretrained_dir

    folder = Path(init) if Path(init).is_dir() else pretrained_dir()
    name = "agent.json" if Path(init).is_dir() else f"{init}.json"
    path = folder / name
    if not path.is_file():
        raise ValueError(f"no residual agent {init!r} ({path} not found)")
    spec = json.loads(path.read_text())
    if spec.get("kind") != "residual":
        raise ValueError(f"{path}: kind {spec.get('kind')!r}, expected 'residual'")
    return spec, folder


def _actor_layers(model: Any) -> list[Any]:
    """The linear layers of PPO's actor mean, input to output."""
    import torch

    layers = [m for m in model.policy.mlp_extractor.policy_net if isinstance(m, torch.nn.Linear)]
    return [*layers, model.policy.action_net]


def _copy_actor(model: Any, net: NumpyMLP) -> None:
    """The DAgger net's layers into PPO's actor (same widths)."""
    import torch

    layers = _actor_layers(model)
    if len(layers) != len(net.weights):
        raise ValueError(f"the actor has {len(layers)} layers, the net {len(net.weights)}")
    with torch.no_grad():
        for layer, w, b in zip(layers, net.weights, net.biases, strict=True):
            if tuple(layer.weight.shape) != w.shape:
                raise ValueError(f"layer shape {tuple(layer.weight.shape)} != {w.shape}")
            layer.weight.copy_(torch.as_tensor(w))
            layer.bias.copy_(torch.as_tensor(b))


def actor_to_numpy(model: Any, like: NumpyMLP) -> NumpyMLP:
    """PPO's actor mean as a :class:`NumpyMLP` in ``like``'s activation and output format."""
    layers = _actor_layers(model)
    return NumpyMLP([layer.weight.detach().cpu().numpy().astype(np.float64) for layer in layers],
                    [layer.bias.detach().cpu().numpy().astype(np.float64) for layer in layers],
                    activation=like.activation, output=like.output)


def _curve_callback(log: Any) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    class PassengerCurve(BaseCallback):
        """Per rollout: episodes ended, their mean falls, steps, seconds above a_c, speed."""

        def __init__(self) -> None:
            super().__init__()
            self.rows: list[dict[str, float]] = []
            self._eps: list[dict[str, Any]] = []

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                ep = info.get("passenger_episode")
                if ep is not None:
                    self._eps.append(ep)
            return True

        def _on_rollout_end(self) -> None:
            if not self._eps:
                return
            eps, self._eps = self._eps, []
            row = {"timesteps": float(self.num_timesteps), "episodes": float(len(eps))}
            for key in ("falls", "steps", "comfort_s", "speed_ratio", "collision"):
                row[key] = float(np.mean([float(e[key]) for e in eps]))
            self.rows.append(row)
            log(f"{self.num_timesteps:>8d} steps: {len(eps):3d} episodes, falls "
                f"{row['falls']:.2f}, steps {row['steps']:.1f}, t>a_c {row['comfort_s']:.2f} s, "
                f"v/v_des {row['speed_ratio']:.3f}, collisions {row['collision']:.2f}")

    return PassengerCurve()


def _warmup_callback(steps: int) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    class ActorWarmup(BaseCallback):
        """Freeze the actor (and its log_std) for the first ``steps`` steps."""

        def _set(self, trainable: bool) -> None:
            policy = self.model.policy
            params = [*policy.mlp_extractor.policy_net.parameters(),
                      *policy.action_net.parameters(), policy.log_std]
            for p in params:
                p.requires_grad_(trainable)

        def _on_training_start(self) -> None:
            self._set(steps <= 0)

        def _on_step(self) -> bool:
            return True

        def _on_rollout_start(self) -> None:
            if self.num_timesteps >= steps:
                self._set(True)

    return ActorWarmup()


def _checkpoint_callback(every: int, folder: Path | None, like: NumpyMLP) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    class ActorCheckpoints(BaseCallback):
        """The actor as ``checkpoints/agent-<steps>.npz`` after the first rollout past every
        ``every`` steps (for a choice on validation seeds)."""

        def __init__(self) -> None:
            super().__init__()
            self._next = every

        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:
            if folder is None or every <= 0 or self.num_timesteps < self._next:
                return
            self._next += every
            (folder / "checkpoints").mkdir(parents=True, exist_ok=True)
            actor_to_numpy(self.model, like).save(
                folder / "checkpoints" / f"agent-{self.num_timesteps}.npz")

    return ActorCheckpoints()


def plot_learning_curve(rows: Sequence[Mapping[str, float]], path: str | Path,
                        window: int = 150, reference: Mapping[str, float] | None = None) -> Path:
    """Falls, seconds above a_c and speed ratio of the training episodes against timesteps,
    as means over windows of about ``window`` episodes (``rows``: ``metrics["curve"]``);
    ``reference`` (the same keys) draws horizontal lines, e.g. the warm start's validation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = (("falls", "falls per episode"), ("comfort_s", "t > a_c (s)"),
            ("speed_ratio", "v / v_des"))
    xs: list[float] = []
    ys: dict[str, list[float]] = {k: [] for k, _ in keys}
    acc: list[Mapping[str, float]] = []
    for row in rows:
        acc.append(row)
        n = sum(r["episodes"] for r in acc)
        if n >= window or row is rows[-1]:
            xs.append(row["timesteps"])
            for k, _ in keys:
                ys[k].append(sum(r[k] * r["episodes"] for r in acc) / n)
            acc = []
    fig, axes = plt.subplots(len(keys), 1, figsize=(6.0, 6.0), sharex=True)
    for ax, (k, label) in zip(axes, keys, strict=True):
        ax.plot(xs, ys[k], "o-", color="tab:blue", lw=1.4, ms=3, label="training episodes")
        if reference is not None and k in reference:
            ax.axhline(reference[k], color="k", ls="--", lw=1.0, label="warm start")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("PPO timesteps")
    fig.suptitle(f"fine-tuning, means over ~{window} training episodes (stochastic policy)",
                 fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def finetune(config: FinetuneConfig, out: str | Path | None = None,
             log: Any = print) -> tuple[NumpyMLP, dict[str, Any]]:
    """PPO fine-tuning of a residual agent's net (module docstring); writes ``agent.npz``,
    ``agent.json`` and ``metrics.json`` (with the learning curve) into ``out`` when given."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import CallbackList
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from lexbus.evaluation.suites import load_suites

    t_start = time.perf_counter()
    spec, folder = _load_init(config.init)
    net = NumpyMLP.load(folder / spec["model"])
    all_suites = load_suites()
    unknown = [s for s in config.suites if s not in all_suites]
    if unknown:
        raise ValueError(f"unknown suites {unknown}; valid: {', '.join(all_suites)}")
    suites = [all_suites[s] for s in config.suites]
    feature_config = FeatureConfig.from_dict(spec["feature_config"])
    reward = PassengerReward(**(config.reward or {}))
    shield_mode = (spec.get("shield") or {}).get("mode") or "override"
    bound = float(spec["bound"])

    def maker(rank: int) -> Any:
        return lambda: CorrectionEnv(suites, feature_config, bound, shield_mode, reward,
                                     seed=config.seed * 1000 + rank)

    makers = [maker(i) for i in range(config.n_envs)]
    venv = SubprocVecEnv(makers) if config.n_envs > 1 else DummyVecEnv(makers)
    hidden = [int(w.shape[0]) for w in net.weights[:-1]]
    if net.activation != "tanh":
        raise ValueError(f"fine-tuning supports tanh nets, got {net.activation!r}")
    torch.set_num_threads(1)
    model = PPO("MlpPolicy", venv, n_steps=config.n_steps, batch_size=config.batch_size,
                n_epochs=config.n_epochs, learning_rate=config.learning_rate,
                gamma=config.gamma, gae_lambda=config.gae_lambda, clip_range=config.clip_range,
                ent_coef=0.0, seed=config.seed, device="cpu", verbose=0,
                policy_kwargs={"net_arch": {"pi": hidden, "vf": list(config.vf_hidden)},
                               "activation_fn": torch.nn.Tanh,
                               "log_std_init": config.log_std_init, "ortho_init": False})
    _copy_actor(model, net)
    curve = _curve_callback(log)
    try:
        model.learn(config.timesteps, callback=CallbackList(
            [_warmup_callback(config.value_warmup), curve,
             _checkpoint_callback(config.checkpoint_every, None if out is None else Path(out),
                                  net)]))
    finally:
        venv.close()
    tuned = actor_to_numpy(model, net)
    metrics: dict[str, Any] = {"config": asdict(config), "curve": curve.rows,
                               "wall_seconds": time.perf_counter() - t_start,
                               "init": config.init}
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        tuned.save(out / "agent.npz")
        new_spec = {k: v for k, v in spec.items() if k not in ("meta", "metrics")}
        new_spec["model"] = "agent.npz"
        new_spec["finetune"] = {"from": config.init, "reward": asdict(reward),
                                "timesteps": config.timesteps}
        (out / "agent.json").write_text(json.dumps(new_spec, indent=1))
        (out / "metrics.json").write_text(json.dumps(metrics, indent=1, default=float))
        if curve.rows:
            plot_learning_curve(curve.rows, out / "curve.png")
    return tuned, metrics


def main(argv: Sequence[str] | None = None) -> int:
    from lexbus.argtypes import user_errors

    parser = argparse.ArgumentParser(
        prog="python -m lexbus.training.finetune",
        description="PPO fine-tuning of the residual agent's correction on the passenger "
                    "reward, in its shield, from its DAgger net.")
    parser.add_argument("--config", help="YAML file of FinetuneConfig fields")
    parser.add_argument("--out", required=True, help="run folder to write")
    parser.add_argument("--timesteps", type=int, default=None)
    parser.add_argument("--seed", type=int, default=None)
    args = parser.parse_args(argv)
    with user_errors(parser):
        from lexbus.training import read_config_fields

        fields = read_config_fields(args.config, "FinetuneConfig") if args.config else {}
        for key in ("timesteps", "seed"):
            if getattr(args, key) is not None:
                fields[key] = getattr(args, key)
        finetune(FinetuneConfig(**fields), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
