"""A small MLP imitating ``LexMPC("strict")`` (10): behaviour cloning, then DAgger (amortised MPC).

    python -m lexbus.training.imitation --out runs/imitation --seed 0
    python -m lexbus.training.imitation --bc-episodes 10 --dagger-iters 1 --dagger-episodes 3 \
        --out runs/imitation

Data. The expert drives random scenarios of the training seeds (0..999_999, as the RL agents)
and every visited observation is labelled with its action (behaviour cloning). DAgger
(Ross et al. 2011) then lets the net drive: at each step the executed action is the net's with
probability 1 - beta (beta halves per iteration) and the expert's otherwise, and every visited
state is labelled with the expert's action; the net is refitted on the aggregate.

The expert is stateful: ``ClosedLoopMPC`` re-plans at the points of the absolute 1 s grid and, in
between, follows its plan with a constant jerk (``controllers/closed_loop.py``). The expert is
therefore queried at *every* step of every rollout, including those the net drives, so its plan
state always belongs to the trajectory being labelled (off its plan it re-plans from the visited
state). The net sees what determines that behaviour: the phase within the 1 s grid
(phi, sin 2 pi phi, cos 2 pi phi), the last commanded jerk and the current and commanded
acceleration, besides the scaled world fields and the comfortable braking demand
(:class:`lexbus.training.features.FeatureMap`).

The fitted net is exported to numpy (:class:`NumpyMLP`): one decision is a few small matrix
products, no torch call (timings: docs/performance.md, "Learning agents").
Reported (``metrics.json``): mean absolute action error against the expert on held-out
validation-seed states (the expert's own trajectories, and the trajectories the final net drives),
in normalised units and in m/s^3, and microseconds per decision.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import lexbus  # noqa: F401  (registers BusDecel-v0)
from lexbus.controllers.mpc import LexMPC
from lexbus.training.features import FeatureConfig, FeatureMap
from lexbus.training.seeds import TRAIN_SEED_LIMIT, validation_seeds

#: Training scenarios: the RL agents' (shorter routes, more obstacles); the policy runs on the
#: default config (same spawn models, same observation).
DEFAULT_ENV_CONFIG: dict[str, Any] = {"route_length": 400.0, "time_limit": 80.0,
                                      "obstacles": {"rate": 0.03}}


@dataclass
class ImitationConfig:
    """Hyperparameters of :func:`train_imitation`.

    Attributes:
        hidden: hidden layer widths; activation: "tanh" or "relu".
        epochs, batch_size, learning_rate, weight_decay: of each (re)fit (Adam, MSE loss).
        bc_episodes: expert episodes for behaviour cloning.
        dagger_iters, dagger_episodes: DAgger iterations and episodes per iteration.
        beta0: probability of the expert's action in the first DAgger iteration (halved after).
        heldout_episodes: validation-seed episodes for the reported errors.
        timing_repeats: decisions timed for the reported microseconds per decision.
        env_config: the training env config; heldout_env_config: the held-out episodes' (default
            ``{}``: the default config the policy must drive); seed: of the training seeds and
            the net.
    """

    hidden: tuple[int, ...] = (64, 64)
    activation: str = "tanh"
    epochs: int = 30
    batch_size: int = 512
    learning_rate: float = 1e-3
    weight_decay: float = 0.0
    bc_episodes: int = 40
    dagger_iters: int = 3
    dagger_episodes: int = 10
    beta0: float = 0.5
    heldout_episodes: int = 5
    timing_repeats: int = 2000
    env_config: dict[str, Any] = field(default_factory=lambda: dict(DEFAULT_ENV_CONFIG))
    heldout_env_config: dict[str, Any] = field(default_factory=dict)
    seed: int = 0

    def __post_init__(self) -> None:
        self.hidden = tuple(int(h) for h in self.hidden)
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"imitation 'hidden' must be positive widths, got {self.hidden!r}")
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"imitation 'activation' must be one of {tuple(_ACTIVATIONS)}, "
                             f"got {self.activation!r}")
        for name in ("epochs", "batch_size", "bc_episodes", "timing_repeats"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"imitation '{name}' must be >= 1, got {getattr(self, name)!r}")
        for name in ("dagger_iters", "dagger_episodes", "heldout_episodes"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"imitation '{name}' must be >= 0, got {getattr(self, name)!r}")
        if not (self.learning_rate > 0 and math.isfinite(self.learning_rate)):
            raise ValueError(f"imitation 'learning_rate' must be > 0, got {self.learning_rate!r}")
        if not 0.0 <= self.beta0 <= 1.0:
            raise ValueError(f"imitation 'beta0' must be in [0, 1], got {self.beta0!r}")


_ACTIVATIONS = {"tanh": np.tanh, "relu": lambda x: np.maximum(x, 0.0)}


OUTPUTS = ("clip", "tanh")


class NumpyMLP:
    """An MLP in numpy: y = g(W_L f(... f(W_1 x + b_1) ...) + b_L), clipped to [-1, 1].

    ``f`` is ``activation`` ("tanh", "relu"), ``g`` is ``output``: "clip" (identity, then the
    clip: the imitation net, PPO's Gaussian mean) or "tanh" (SAC's squashed mean, TD3's actor).
    ``predict`` has stable-baselines3's shape conventions: one feature vector (F,) -> (1,), a
    batch (n, F) -> (n, 1).
    """

    def __init__(self, weights: Sequence[np.ndarray], biases: Sequence[np.ndarray],
                 activation: str = "tanh", output: str = "clip") -> None:
        if len(weights) != len(biases) or not weights:
            raise ValueError("NumpyMLP needs as many bias vectors as weight matrices (>= 1)")
        if activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {tuple(_ACTIVATIONS)}, "
                             f"got {activation!r}")
        if output not in OUTPUTS:
            raise ValueError(f"output must be one of {OUTPUTS}, got {output!r}")
        self.output = output
        self.weights = [np.ascontiguousarray(w, dtype=np.float64) for w in weights]
        self.biases = [np.asarray(b, dtype=np.float64) for b in biases]
        self.activation = activation
        self._f = _ACTIVATIONS[activation]
        self._wt = [w.T.copy() for w in self.weights]  # (in, out) for batches

    @property
    def n_inputs(self) -> int:
        return int(self.weights[0].shape[1])

    def forward(self, x: np.ndarray) -> np.ndarray:
        """Raw outputs for features x of shape (F,) or (n, F)."""
        h = np.asarray(x, dtype=np.float64)
        f = self._f
        last = len(self.weights) - 1
        if h.ndim == 1:
            for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
                h = w @ h + b
                if i < last:
                    h = f(h)
            return h
        for i, (w, b) in enumerate(zip(self._wt, self.biases, strict=True)):
            h = h @ w + b
            if i < last:
                h = f(h)
        return h

    def predict(self, observation: np.ndarray, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, Any]:
        y = self.forward(observation)
        if self.output == "tanh":
            y = np.tanh(y)
        return np.clip(y, -1.0, 1.0).astype(np.float32), state

    def save(self, path: str | Path) -> None:
        arrays = {f"w{i}": w for i, w in enumerate(self.weights)}
        arrays.update({f"b{i}": b for i, b in enumerate(self.biases)})
        np.savez(Path(path), activation=np.array(self.activation),
                 output=np.array(self.output), **arrays)

    @classmethod
    def load(cls, path: str | Path) -> NumpyMLP:
        with np.load(Path(path)) as data:
            n = sum(1 for k in data.files if k.startswith("w"))
            output = str(data["output"]) if "output" in data.files else "clip"
            return cls([data[f"w{i}"] for i in range(n)], [data[f"b{i}"] for i in range(n)],
                       str(data["activation"]), output)


def fit(x: np.ndarray, y: np.ndarray, config: ImitationConfig,
        init: NumpyMLP | None = None) -> tuple[NumpyMLP, dict[str, float]]:
    """Fit an MLP to (x, y) by MSE with Adam (torch, one thread); warm start from ``init``."""
    import torch

    x = np.asarray(x, dtype=np.float32)
    y = np.asarray(y, dtype=np.float32).reshape(len(x), -1)
    if len(x) == 0:
        raise ValueError("fit needs at least one sample")
    torch.manual_seed(config.seed)
    sizes = (x.shape[1], *config.hidden, y.shape[1])
    layers: list[torch.nn.Module] = []
    act = torch.nn.Tanh if config.activation == "tanh" else torch.nn.ReLU
    for i in range(len(sizes) - 1):
        layers.append(torch.nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(act())
    net = torch.nn.Sequential(*layers)
    linears = [m for m in net if isinstance(m, torch.nn.Linear)]
    if init is not None and [w.shape for w in init.weights] == [m.weight.shape for m in linears]:
        with torch.no_grad():
            for m, w, b in zip(linears, init.weights, init.biases, strict=True):
                m.weight.copy_(torch.as_tensor(w))
                m.bias.copy_(torch.as_tensor(b))
    opt = torch.optim.Adam(net.parameters(), lr=config.learning_rate,
                           weight_decay=config.weight_decay)
    xt, yt = torch.as_tensor(x), torch.as_tensor(y)
    gen = torch.Generator().manual_seed(config.seed)
    n = len(x)
    loss = torch.zeros(())
    for _ in range(config.epochs):
        perm = torch.randperm(n, generator=gen)
        for start in range(0, n, config.batch_size):
            idx = perm[start:start + config.batch_size]
            opt.zero_grad()
            loss = torch.mean((net(xt[idx]) - yt[idx]) ** 2)
            loss.backward()
            opt.step()
    with torch.no_grad():
        mse = float(torch.mean((net(xt) - yt) ** 2))
    model = NumpyMLP([m.weight.detach().numpy().astype(np.float64) for m in linears],
                     [m.bias.detach().numpy().astype(np.float64) for m in linears],
                     config.activation)
    return model, {"train_mse": mse, "samples": float(n)}


def rollouts(env: gym.Env, expert: LexMPC, fmap: FeatureMap, seeds: Sequence[int],
             learner: NumpyMLP | None = None, beta: float = 1.0,
             rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Features of every visited state and the expert's action there.

    The executed action is the expert's with probability ``beta`` per step, else the
    learner's. Returns (features (n, F), expert actions (n,), stats).
    """
    rng = rng or np.random.default_rng(0)
    xs: list[np.ndarray] = []
    ys: list[float] = []
    stats = {"episodes": 0, "steps": 0, "collisions": 0, "learner_steps": 0}
    for seed in seeds:
        obs, _ = env.reset(seed=int(seed))
        expert.reset()
        done = False
        while not done:
            a_exp, _ = expert.predict(obs)
            f = fmap(obs)
            xs.append(f)
            ys.append(float(a_exp[0]))
            action = a_exp
            if learner is not None and rng.random() >= beta:
                action, _ = learner.predict(f)
                stats["learner_steps"] += 1
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            stats["steps"] += 1
        stats["episodes"] += 1
        stats["collisions"] += int(bool(info["collision"]))
    x = np.array(xs, dtype=np.float32).reshape(-1, fmap.size)
    return x, np.array(ys, dtype=np.float32), stats


def action_errors(model: NumpyMLP, x: np.ndarray, y: np.ndarray, max_jerk: float
                  ) -> dict[str, float]:
    """Mean / p95 / max absolute error of the net's actions against the expert's."""
    pred, _ = model.predict(x)
    err = np.abs(pred.reshape(-1).astype(np.float64) - y.astype(np.float64))
    if err.size == 0:
        return {"samples": 0}
    return {"samples": int(err.size), "mae": float(err.mean()),
            "mae_jerk_m_s3": float(err.mean() * max_jerk),
            "p95": float(np.percentile(err, 95)), "max": float(err.max()),
            "rmse": float(np.sqrt(np.mean(err ** 2)))}


def decision_time_us(policy: Any, obs: np.ndarray, repeats: int = 2000) -> dict[str, float]:
    """Median and p99 microseconds of ``policy.predict`` on one observation."""
    times = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        policy.predict(obs)
        times[i] = time.perf_counter() - t0
    return {"median_us": float(np.median(times) * 1e6),
            "p99_us": float(np.percentile(times, 99) * 1e6)}


def train_imitation(config: ImitationConfig, out: str | Path | None = None,
                    log: Any = print) -> tuple[NumpyMLP, dict[str, Any]]:
    """Behaviour cloning then DAgger; writes ``imitation.npz``, ``agent.json``,
    ``metrics.json`` into ``out`` when given. Returns the net and the metrics."""
    t_start = time.perf_counter()
    env = gym.make("lexbus:BusDecel-v0", config=dict(config.env_config))
    expert = LexMPC("strict", env=env)
    fmap = FeatureMap(FeatureConfig.from_env(env))
    rng = np.random.default_rng(config.seed)
    draw = lambda k: [int(s) for s in rng.integers(0, TRAIN_SEED_LIMIT, size=k)]  # noqa: E731
    x, y, st = rollouts(env, expert, fmap, draw(config.bc_episodes))
    log(f"behaviour cloning: {st['episodes']} expert episodes, {len(x)} states")
    model, fit_stats = fit(x, y, config)
    history = [{"iteration": 0, "beta": 1.0, **fit_stats, **st}]
    beta = config.beta0
    for it in range(1, config.dagger_iters + 1):
        xd, yd, st = rollouts(env, expert, fmap, draw(config.dagger_episodes), model, beta, rng)
        x, y = np.concatenate([x, xd]), np.concatenate([y, yd])
        model, fit_stats = fit(x, y, config, init=model)
        log(f"DAgger {it}: beta {beta:.3f}, {st['episodes']} episodes ({st['learner_steps']} "
            f"net steps, {st['collisions']} collisions), aggregate {len(x)} states, "
            f"train MSE {fit_stats['train_mse']:.2e}")
        history.append({"iteration": it, "beta": beta, **fit_stats, **st})
        beta *= 0.5
    env.close()
    # held-out: the default env config on validation seeds
    eval_env = gym.make("lexbus:BusDecel-v0", config=dict(config.heldout_env_config))
    eval_expert = LexMPC("strict", env=eval_env)
    seeds = validation_seeds(config.heldout_episodes)
    max_jerk = float(eval_env.unwrapped.config["max_jerk"])
    metrics: dict[str, Any] = {"config": {**asdict(config), "hidden": list(config.hidden)},
                               "history": history}
    if seeds:
        xe, ye, st_e = rollouts(eval_env, eval_expert, fmap, seeds)
        xl, yl, st_l = rollouts(eval_env, eval_expert, fmap, seeds, model, 0.0)
        metrics["heldout_expert_states"] = {**action_errors(model, xe, ye, max_jerk), **st_e}
        metrics["heldout_net_states"] = {**action_errors(model, xl, yl, max_jerk), **st_l}
        log(f"held-out MAE (normalised jerk): expert states "
            f"{metrics['heldout_expert_states']['mae']:.4f}, net-driven states "
            f"{metrics['heldout_net_states']['mae']:.4f}")
    from lexbus.training.agents import AgentPolicy

    obs, _ = eval_env.reset(seed=validation_seeds(1)[0])
    policy = AgentPolicy(model, fmap)
    n = config.timing_repeats
    metrics["decision_time"] = {"policy_single_obs": decision_time_us(policy, obs, n),
                                "net_only_single": decision_time_us(model, fmap(obs), n),
                                "features_only_single": decision_time_us(_Call(fmap), obs, n)}
    batch = np.repeat(obs[None, :], 1024, axis=0)
    t0 = time.perf_counter()
    policy.predict(batch)
    metrics["decision_time"]["policy_batch_1024_us_per_obs"] = \
        (time.perf_counter() - t0) * 1e6 / 1024
    eval_env.close()
    metrics["wall_seconds"] = time.perf_counter() - t_start
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        model.save(out / "imitation.npz")
        spec = {"kind": "imitation", "model": "imitation.npz",
                "feature_config": fmap.config.as_dict(), "normalize": None,
                "shield": {"mode": None, "config": {}}}
        (out / "agent.json").write_text(json.dumps(spec, indent=1))
        (out / "metrics.json").write_text(json.dumps(metrics, indent=1, default=float))
    return model, metrics


class _Call:
    """``predict`` around a plain function (to time the feature map alone)."""

    def __init__(self, fn: Any) -> None:
        self.fn = fn

    def predict(self, obs: Any) -> Any:
        return self.fn(obs)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lexbus.training.imitation",
                                     description=__doc__.splitlines()[0])
    d = ImitationConfig()
    parser.add_argument("--out", type=Path, default=Path("runs/imitation"))
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--bc-episodes", type=int, default=d.bc_episodes)
    parser.add_argument("--dagger-iters", type=int, default=d.dagger_iters)
    parser.add_argument("--dagger-episodes", type=int, default=d.dagger_episodes)
    parser.add_argument("--beta0", type=float, default=d.beta0)
    parser.add_argument("--epochs", type=int, default=d.epochs)
    parser.add_argument("--hidden", type=int, nargs="+", default=list(d.hidden))
    parser.add_argument("--activation", choices=tuple(_ACTIVATIONS), default=d.activation)
    parser.add_argument("--lr", type=float, default=d.learning_rate)
    parser.add_argument("--heldout-episodes", type=int, default=d.heldout_episodes)
    parser.add_argument("--env-config", type=str, default=None,
                        help="JSON env config of the training scenarios (default: "
                             f"{json.dumps(DEFAULT_ENV_CONFIG)})")
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    try:
        env_config: Mapping[str, Any] = (json.loads(args.env_config) if args.env_config
                                         else DEFAULT_ENV_CONFIG)
        cfg = ImitationConfig(hidden=tuple(args.hidden), activation=args.activation,
                              epochs=args.epochs, learning_rate=args.lr,
                              bc_episodes=args.bc_episodes, dagger_iters=args.dagger_iters,
                              dagger_episodes=args.dagger_episodes, beta0=args.beta0,
                              heldout_episodes=args.heldout_episodes,
                              env_config=dict(env_config), seed=args.seed)
    except (ValueError, json.JSONDecodeError) as err:
        parser.error(str(err))
    _, metrics = train_imitation(cfg, args.out)
    meta = {"command": "python -m lexbus.training.imitation " + " ".join(argv or sys.argv[1:]),
            "seed": args.seed, "wall_seconds": metrics["wall_seconds"]}
    from lexbus.training.train import git_commit

    meta["git_commit"] = git_commit()
    (args.out / "meta.json").write_text(json.dumps(meta, indent=1))
    print(f"wrote {args.out} in {metrics['wall_seconds']:.0f} s; decision time "
          f"{metrics['decision_time']['policy_single_obs']['median_us']:.1f} us (median)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
