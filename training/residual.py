"""A residual policy over LexMPC: the MPC's jerk plus a bounded learned correction.

    python -m lexbus.training.residual --config training/pretrained/agent-train.yaml --out runs/r
    python -m lexbus.training.residual --report     # the shipped agent's corrections, test seeds

Policy. For an observation o, the base controller ``LexMPC("strict", speed_levels="settling")``
(the benchmark row ``lexmpc-strict-settling``) proposes the normalised jerk b(o); a small MLP
reads the scaled features of o (:class:`lexbus.training.features.FeatureMap`) and b, and adds
a correction bounded by ``bound``::

    action = clip(b + bound * tanh(net([features(o), b])), -1, 1)

With ``correction=False`` the same object drives as the base MPC alone, which is what the
benchmark row ``agent-no-correction`` runs: the learned part's contribution is the difference
between the two rows. The policy keeps the mean and the largest |correction| it applied
(:attr:`ResidualPolicy.correction_stats`, in m/s^3).

Learning. The MPC plans for what it sees and knows nothing of the passengers; the passengers
(bus_env/passengers.py) lose their balance mostly in emergency braking above a_c and at sudden
braking onsets (leaning lags the onset). The correction is learned by DAgger (Ross et al. 2011)
from a *passenger-aware teacher*, ``LexMPC`` with the passenger levels of
:mod:`lexbus.controllers.mpc` (braking beyond ``passenger_accel`` and jerk beyond
``comfort_jerk`` as soft levels between safety and speed; the row ``lexmpc-passenger``): at
every visited state the label is the teacher's jerk minus the base's, and the executed action is
the teacher's with probability beta (halved per iteration), else the student's. Both MPCs are
stateful closed loops (they follow their plans and re-plan off them), so both are queried at
every step of every rollout. Rollouts are drawn from the *train* seeds of the benchmark suites
the agent is judged on (``evaluation/suites.yaml``); the held-out report uses validation seeds.

Safety is the shield's, as for every shipped agent: the policy drives inside
``MPCShield(env, mode="override")`` (:mod:`lexbus.controllers.shield`): where its action has
no safe continuation, the strict LexMPC's is executed.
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

import numpy as np

from lexbus.bus_env.checks import POSITIVE, Checked, require_choice, spec_field
from lexbus.bus_env.config import PROBABILITY, Integer, Real
from lexbus.controllers.mpc import PASSENGER_LEVELS, LexMPC
from lexbus.controllers.policy import SB3Policy
from lexbus.training.features import FeatureConfig, FeatureMap
from lexbus.training.imitation import ImitationConfig, NumpyMLP, fit

#: The suites the agent is judged on (issue: sudden-obstacle, lead-vehicle, red-light,
#: pedestrians, mixed); training uses their train seeds only.
TARGET_SUITES = ("sudden-obstacle", "lead-vehicle", "red-light", "pedestrians", "mixed")

#: The base controller (``lexmpc-strict-settling``) and the default teacher (``lexmpc-passenger``).
BASE_MPC: dict[str, Any] = {"policy": "strict", "speed_levels": "settling"}
TEACHER_MPC: dict[str, Any] = {"policy": "strict", "speed_levels": "settling",
                               **PASSENGER_LEVELS}


def make_mpc(env: Any, options: Mapping[str, Any]) -> LexMPC:
    """``LexMPC(**options, env=env)`` (``options`` holds ``policy`` and keyword arguments)."""
    opts = dict(options)
    return LexMPC(opts.pop("policy", "strict"), env=env, **opts)


class ResidualPolicy(SB3Policy):
    """Base MPC jerk plus a bounded learned correction (module docstring).

    Args:
        net: the correction MLP (input: features + base action; output: one raw value), or
            None for the base MPC alone.
        feature_map: the feature map it was trained with.
        bound: the largest correction, in normalised jerk units.
        base: the base MPC's options (:data:`BASE_MPC`).
        env: the env to drive (the base MPC reads its fields, control period and limits); can
            be given later with :meth:`bind`.
        correction: False drives with the base MPC alone (the row ``agent-no-correction``).
    """

    _env_hint = "ResidualPolicy(..., env=env) or policy.bind(env)"
    one_env = True

    def __init__(self, net: NumpyMLP | None, feature_map: FeatureMap, bound: float,
                 base: Mapping[str, Any] | None = None, env: Any = None,
                 correction: bool = True) -> None:
        bound = _BOUND.check_as("bound", bound)
        if correction and net is None:
            raise ValueError("correction=True needs a net")
        if net is not None and net.n_inputs != feature_map.size + 1:
            raise ValueError(f"the net reads {net.n_inputs} inputs, the features are "
                             f"{feature_map.size} + the base action")
        self.net = net
        self.feature_map = feature_map
        self.bound = bound
        self.base_options = dict(base or BASE_MPC)
        self.correction = bool(correction)
        self.env: Any = None
        self.base: LexMPC | None = None
        self._sum = 0.0
        self._max = 0.0
        self._count = 0
        if env is not None:
            self.bind(env)

    def bind(self, env: Any) -> ResidualPolicy:
        """Drive ``env``: build the base MPC on it and read its observation fields by name."""
        self.env = env
        self.base = make_mpc(env, self.base_options)
        base_env = env.unwrapped
        self.feature_map = self.feature_map.for_fields(base_env.observation_fields)
        self._max_jerk = float(base_env.config["max_jerk"])
        self._jerk_step = self._max_jerk * float(base_env.config["dt"])  # m/s^2 per unit action
        self._comfort = float(base_env.params.comfort_accel)
        self._accel_command = list(base_env.observation_fields).index("accel_command")
        return self

    def reset(self) -> None:
        """Forget the base MPC's plan (call at episode start)."""
        if self.base is not None:
            self.base.reset()

    def net_input(self, obs: np.ndarray, base_action: float) -> np.ndarray:
        """The net's input: the scaled features of ``obs`` and the base's action."""
        return np.append(self.feature_map(obs), base_action)

    def corrected(self, obs: np.ndarray, base_action: float,
                  net_input: np.ndarray | None = None) -> float:
        """The base's action plus the learned correction, within the comfort guard.

        Guard: the corrected command a_cmd + jerk dt lies between the base's command a_b and
        min(a_b, -a_c). The correction only brakes more (or accelerates less) than the MPC:
        braking less leaves more to brake later, above a_c or in the shield's emergency stop,
        and accelerating more drives into what the MPC planned to avoid; and it never brakes
        beyond a_c unless the MPC does (the MPC rides |a| = a_c exactly on comfortable stops;
        a small learned error there would count as time above a_c). What stays learnable is
        what the passengers gain most from: braking earlier with a gentler onset (the
        teacher's jerk level) and gentler launches."""
        assert self.net is not None
        x = self.net_input(obs, base_action) if net_input is None else net_input
        return self.guarded(obs, base_action, float(self.net.forward(x)[0]))

    def guarded(self, obs: np.ndarray, base_action: float, raw: float) -> float:
        """The action for the net's raw output ``raw``: ``b + bound * tanh(raw)`` within the
        comfort guard of :meth:`corrected` (RL fine-tuning acts through this)."""
        b = base_action
        a = b + self.bound * math.tanh(raw)
        a_cmd = float(obs[self._accel_command])
        a_base = a_cmd + b * self._jerk_step
        lo = min(a_base, -self._comfort)
        a_new = min(a_base, max(lo, a_cmd + a * self._jerk_step))
        return min(1.0, max(-1.0, (a_new - a_cmd) / self._jerk_step))

    def _act(self, obs: np.ndarray) -> np.ndarray:
        assert self.base is not None
        b = float(self.base.predict(obs)[0][0])
        if not self.correction:
            return np.array([b], dtype=np.float32)
        a = self.corrected(obs, b)
        applied = abs(a - b) * self._max_jerk
        self._sum += applied
        self._count += 1
        self._max = max(self._max, applied)
        return np.array([a], dtype=np.float32)

    @property
    def correction_stats(self) -> dict[str, float]:
        """Mean and largest |applied correction| (m/s^3) over the decisions so far."""
        return {"decisions": self._count,
                "mean_abs_m_s3": self._sum / self._count if self._count else 0.0,
                "max_abs_m_s3": self._max}


# ---------------------------------------------------------------------------------- training
#: the shield modes the agent can ship with (:mod:`lexbus.controllers.shield`)
SHIELD_MODES = ("project", "override")
#: the largest correction, normalised jerk (2: from one end of the action range to the other)
_BOUND = Real(0.0, 2.0, open_low=True)
_COUNT = Integer(1, 10**9)
_COUNT_OR_NONE = Integer(0, 10**9)


@dataclass
class ResidualConfig(Checked):
    """Hyperparameters of :func:`train_residual`.

    Attributes:
        teacher: the passenger-aware teacher MPC's options (:data:`TEACHER_MPC`).
        bound: the largest correction (normalised jerk; 1 = max_jerk).
        hidden, activation, epochs, batch_size, learning_rate: of the MLP and of each refit.
        suites: benchmark suites whose train seeds the rollouts use.
        bc_episodes: teacher-driven episodes per suite (behaviour cloning).
        dagger_iters, dagger_episodes: DAgger iterations, episodes per suite per iteration.
        beta0: probability of the teacher's action in the first DAgger iteration (halved after).
        heldout_episodes: validation-seed episodes per suite for the reported errors.
        seed: of the seed draws and the net.
        shield_mode: the shield the agent ships with: ``"override"`` (the strict LexMPC's
            action when the agent's is unsafe; chosen on validation seeds: ``"project"``, the
            closest safe jerk, cost 0.25 falls per episode even on the MPC's own actions,
            docs/performance.md) or ``"project"``.
    """

    teacher: dict[str, Any] = field(default_factory=lambda: dict(TEACHER_MPC))
    bound: float = spec_field(1.0, _BOUND)
    hidden: tuple[int, ...] = (64, 64)
    activation: str = "tanh"
    epochs: int = spec_field(40, _COUNT)
    batch_size: int = spec_field(1024, _COUNT)
    learning_rate: float = spec_field(1e-3, POSITIVE)
    suites: tuple[str, ...] = TARGET_SUITES
    bc_episodes: int = spec_field(20, _COUNT)
    dagger_iters: int = spec_field(4, _COUNT_OR_NONE)
    dagger_episodes: int = spec_field(10, _COUNT_OR_NONE)
    beta0: float = spec_field(0.5, PROBABILITY)
    heldout_episodes: int = spec_field(4, _COUNT_OR_NONE)
    seed: int = spec_field(0, _COUNT_OR_NONE)
    shield_mode: str = "override"

    def __post_init__(self) -> None:
        super().__post_init__()
        self.hidden = tuple(int(h) for h in self.hidden)
        self.suites = tuple(self.suites)
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"ResidualConfig.hidden must be positive widths, got {self.hidden!r}")
        if not self.suites:
            raise ValueError("ResidualConfig.suites must name at least one suite")
        require_choice(self, "shield_mode", SHIELD_MODES)

    def fit_config(self) -> ImitationConfig:
        return ImitationConfig(hidden=self.hidden, activation=self.activation,
                               epochs=self.epochs, batch_size=self.batch_size,
                               learning_rate=self.learning_rate, seed=self.seed)


def _target(teacher: float, base: float, bound: float) -> float:
    """The raw net output whose ``bound * tanh`` is the label (clipped inside tanh's range)."""
    y = max(-0.999, min(0.999, (teacher - base) / bound))
    return math.atanh(y)


def rollouts(suite: Any, seeds: Sequence[int], teacher_options: Mapping[str, Any],
             student: ResidualPolicy | None, beta: float, bound: float,
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """Inputs (features + base action) of every visited state and the raw-output labels.

    The executed action is the teacher's with probability ``beta`` per step, else the student's
    (the teacher alone when ``student`` is None).
    """
    env = suite.make_env()
    if student is not None:
        student.bind(env)
        base = student.base
    else:
        base = make_mpc(env, BASE_MPC)
    teacher = make_mpc(env, teacher_options)
    fmap = student.feature_map if student is not None else \
        FeatureMap(FeatureConfig.from_env(env))
    xs: list[np.ndarray] = []
    ys: list[float] = []
    stats = {"episodes": 0, "steps": 0, "student_steps": 0, "abs_label_sum": 0.0}
    for seed in seeds:
        obs, _ = env.reset(seed=int(seed))
        base.reset()
        teacher.reset()
        done = False
        while not done:
            b = float(base.predict(obs)[0][0])
            t = float(teacher.predict(obs)[0][0])
            x = np.append(fmap(obs), b)
            xs.append(x.astype(np.float32))
            ys.append(_target(t, b, bound))
            stats["abs_label_sum"] += abs(t - b)
            action = t
            if student is not None and rng.random() >= beta:
                action = student.corrected(obs, b, x)
                stats["student_steps"] += 1
            obs, _, terminated, truncated, _ = env.step(np.array([action], dtype=np.float32))
            done = terminated or truncated
            stats["steps"] += 1
        stats["episodes"] += 1
    env.close()
    return np.array(xs, dtype=np.float32), np.array(ys, dtype=np.float32), stats


def _collect(suites: Sequence[Any], per_suite: int, split: str, start: int,
             config: ResidualConfig, student: ResidualPolicy | None, beta: float,
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    xs, ys, total = [], [], {"episodes": 0, "steps": 0, "student_steps": 0, "abs_label_sum": 0.0}
    for suite in suites:
        seeds = [suite.seed(start + i, split) for i in range(per_suite)]
        x, y, st = rollouts(suite, seeds, config.teacher, student, beta, config.bound, rng)
        xs.append(x)
        ys.append(y)
        for k in total:
            total[k] += st[k]
    return np.concatenate(xs), np.concatenate(ys), total


def train_residual(config: ResidualConfig, out: str | Path | None = None,
                   log: Any = print) -> tuple[NumpyMLP, dict[str, Any]]:
    """Behaviour cloning then DAgger of the teacher's correction over the base MPC; writes
    ``agent.npz``, ``agent.json`` and ``metrics.json`` into ``out`` when given."""
    from lexbus.evaluation.suites import load_suites

    t_start = time.perf_counter()
    all_suites = load_suites()
    unknown = [s for s in config.suites if s not in all_suites]
    if unknown:
        raise ValueError(f"unknown suites {unknown}; valid: {', '.join(all_suites)}")
    suites = [all_suites[s] for s in config.suites]
    rng = np.random.default_rng(config.seed)
    fit_cfg = config.fit_config()
    next_seed = 0
    x, y, st = _collect(suites, config.bc_episodes, "train", next_seed, config, None, 1.0, rng)
    next_seed += config.bc_episodes
    log(f"behaviour cloning: {st['episodes']} teacher episodes, {len(x)} states, mean |label| "
        f"{st['abs_label_sum'] / max(st['steps'], 1):.4f}")
    net, fit_stats = fit(x, y, fit_cfg)
    probe_env = suites[0].make_env()
    fmap = FeatureMap(FeatureConfig.from_env(probe_env))
    probe_env.close()
    history = [{"iteration": 0, "beta": 1.0, **fit_stats, **st}]
    beta = config.beta0
    for it in range(1, config.dagger_iters + 1):
        student = ResidualPolicy(net, fmap, config.bound)
        xd, yd, st = _collect(suites, config.dagger_episodes, "train", next_seed, config,
                              student, beta, rng)
        next_seed += config.dagger_episodes
        x, y = np.concatenate([x, xd]), np.concatenate([y, yd])
        net, fit_stats = fit(x, y, fit_cfg, init=net)
        log(f"DAgger {it}: beta {beta:.3f}, {st['episodes']} episodes ({st['student_steps']} "
            f"student steps), aggregate {len(x)} states, train MSE {fit_stats['train_mse']:.3e}")
        history.append({"iteration": it, "beta": beta, **fit_stats, **st})
        beta *= 0.5
    metrics: dict[str, Any] = {"config": {**asdict(config), "hidden": list(config.hidden),
                                          "suites": list(config.suites)},
                               "history": history}
    if config.heldout_episodes:
        student = ResidualPolicy(net, fmap, config.bound)
        xe, ye, st_e = _collect(suites, config.heldout_episodes, "validation", 0, config,
                                student, 0.0, rng)
        pred = np.tanh(net.forward(xe.astype(np.float64)).reshape(-1)) * config.bound
        label = np.tanh(ye.astype(np.float64)) * config.bound
        err = np.abs(pred - label)
        metrics["heldout_student_states"] = {
            "samples": int(err.size), "mae": float(err.mean()),
            "p95": float(np.percentile(err, 95)), "max": float(err.max()), **st_e}
        log(f"held-out (validation seeds, student driving): correction MAE {err.mean():.4f} "
            f"(normalised jerk)")
    metrics["wall_seconds"] = time.perf_counter() - t_start
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        net.save(out / "agent.npz")
        spec = {"kind": "residual", "model": "agent.npz", "bound": config.bound,
                "base": dict(BASE_MPC), "teacher": dict(config.teacher),
                "feature_config": fmap.config.as_dict(), "normalize": None,
                "shield": {"mode": config.shield_mode, "config": {}}}
        (out / "agent.json").write_text(json.dumps(spec, indent=1))
        (out / "metrics.json").write_text(json.dumps(metrics, indent=1, default=float))
    return net, metrics


def residual_policy_from_spec(spec: Mapping[str, Any], folder: Path,
                              correction: bool = True) -> ResidualPolicy:
    """The :class:`ResidualPolicy` an ``agent.json`` of kind ``residual`` describes (unbound:
    the loaded agent's ``wrap(env)`` binds it)."""
    net = NumpyMLP.load(folder / spec["model"])
    fmap = FeatureMap(FeatureConfig.from_dict(spec["feature_config"]))
    return ResidualPolicy(net, fmap, float(spec["bound"]), spec.get("base"),
                          correction=correction)


def correction_report(agent_name: str = "agent", episodes: int = 100, split: str = "test",
                      suites: Sequence[str] = TARGET_SUITES,
                      progress: bool = True) -> dict[str, dict[str, float]]:
    """The learned correction the shipped agent applies on the benchmark's episodes of
    ``suites`` (the same env, seeds and shield as ``lexbus bench``): per suite and over all,
    decisions, mean and largest |applied correction| (m/s^3)."""
    from tqdm import tqdm

    from lexbus.evaluation.suites import load_suites
    from lexbus.training import load_pretrained

    all_suites = load_suites()
    out: dict[str, dict[str, float]] = {}
    total = {"decisions": 0, "sum": 0.0, "max": 0.0}
    bar = tqdm(total=episodes * len(suites), disable=not progress, desc="correction report")
    for name in suites:
        suite = all_suites[name]
        agent = load_pretrained(agent_name)
        env = agent.wrap(suite.make_env())
        for episode in suite.episodes(episodes, split):
            obs, _ = env.reset(seed=episode.seed, options=suite.reset_options(episode))
            agent.reset()
            done = False
            while not done:
                action, _ = agent.predict(obs)
                obs, _, terminated, truncated, _ = env.step(action)
                done = terminated or truncated
            bar.update()
        env.close()
        stats = agent.policy.correction_stats
        out[name] = stats
        total["decisions"] += stats["decisions"]
        total["sum"] += stats["mean_abs_m_s3"] * stats["decisions"]
        total["max"] = max(total["max"], stats["max_abs_m_s3"])
    bar.close()
    n = total["decisions"]
    out["all"] = {"decisions": n, "mean_abs_m_s3": total["sum"] / n if n else 0.0,
                  "max_abs_m_s3": total["max"]}
    return out


def main(argv: Sequence[str] | None = None) -> int:
    from lexbus.argtypes import positive_int, user_errors

    parser = argparse.ArgumentParser(
        prog="python -m lexbus.training.residual",
        description="Train the residual correction over LexMPC by DAgger from the "
                    "passenger-aware teacher (lexmpc-passenger).")
    parser.add_argument("--config", help="YAML file of ResidualConfig fields")
    parser.add_argument("--out", help="run folder to write (training)")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--report", action="store_true",
                        help="instead of training: the shipped agent's mean and largest "
                             "correction on the benchmark episodes of the target suites")
    parser.add_argument("--episodes", type=positive_int, default=100,
                        help="episodes per suite of --report (default 100)")
    parser.add_argument("--split", choices=("train", "validation", "test"), default="test")
    args = parser.parse_args(argv)
    if args.report:
        report = correction_report(episodes=args.episodes, split=args.split)
        print(json.dumps(report, indent=1))
        return 0
    if not args.out:
        parser.error("--out is required for training")
    with user_errors(parser):
        from lexbus.training import read_config_fields

        fields = read_config_fields(args.config, "ResidualConfig") if args.config else {}
        if args.seed is not None:
            fields["seed"] = args.seed
        config = ResidualConfig(**fields)
        import torch

        torch.set_num_threads(1)  # small nets: threads only contend with the rollouts
        train_residual(config, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
