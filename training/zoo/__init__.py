"""rl-baselines3-zoo (``rl_zoo3``) hyperparameters and helpers for the lexbus envs.

``training/zoo/{sac,ppo,td3}.yml`` are real rl-zoo3 hyperparameter files, one entry per env id:

- ``BusDecel-v0``: the bus alone (the reward and training world of ``training/configs/ALGO.yaml``);
- ``BusDecelShielded-v0``: ``BusDecel-v0`` inside :class:`lexbus.controllers.shield.MPCShield`,
  with the reward shaping and intervention penalty of the shipped shielded agents
  (``training/configs/*-shaped2.yaml``).

rl-zoo3 picks a file's entry by env id, so the shielded variant is its own id, registered here
(``--gym-packages lexbus.training.zoo``): :func:`make_shielded_env` takes the env's ``config``
and the shield's (``shield``: :class:`lexbus.controllers.shield.ShieldConfig` fields, ``mode``
"project" by default) as ``env_kwargs``, so ``gym.make("BusDecelShielded-v0")`` is shielded
wherever it is made and SB3's ``Monitor`` (which rl-zoo3 puts around the made env, inside the
``env_wrapper`` list) logs the reward the agent optimises, intervention penalty included.
``MPCShield`` also works as an ``env_wrapper`` entry with kwargs, before ``BusFeatures``::

    env_wrapper:
      - lexbus.training.zoo.ZooTrainSeeds
      - lexbus.controllers.shield.MPCShield: {mode: override}
      - lexbus.training.features.BusFeatures

(the logged episode reward is then the env's, without the penalty). Both train as rl-zoo3 builds
every model: plain SB3 classes, so an off-policy replay buffer stores the action the policy
proposed, not the one the shield executed (``lexbus train``'s ``shield.store_executed_action``).

Commands (from the repository root; ``-conf lexbus.training.zoo.sac`` reads the same file from an
installed package, :data:`hyperparams` of :mod:`lexbus.training.zoo.sac`)::

    python -m rl_zoo3.train --algo sac --env BusDecel-v0 --gym-packages lexbus.training.zoo \\
        -conf training/zoo/sac.yml
    python -m rl_zoo3.train --algo sac --env BusDecelShielded-v0 \\
        --gym-packages lexbus.training.zoo -conf training/zoo/sac.yml
    python -m rl_zoo3.enjoy --algo sac --env BusDecelShielded-v0 \\
        --gym-packages lexbus.training.zoo -f logs --exp-id 1 --no-render -n 2000

``--gym-packages lexbus`` suffices for ``BusDecel-v0`` alone. The agents see the scaled features
of :class:`lexbus.training.features.BusFeatures` (an ``env_wrapper``), never the raw observation;
:class:`ZooTrainSeeds` draws every training episode from the training seed range.

rl-zoo3 (2.9) builds the env of its ``EvalCallback`` from ``--eval-env-kwargs`` only, not from
the file's ``env_kwargs``: without that option its evaluations (``--eval-freq``) run the default
``BusDecel-v0`` world (1000 m, 180 s; for the shielded id a "project" shield without penalty),
the world the agents are benchmarked in, on training-range scenarios. The project's report on
the validation seeds is ``python -m lexbus.training.evaluate`` (for ``lexbus train`` runs and the
shipped agents). A saved zoo model acts on ``BusFeatures`` observations:
``SAC.load(path).predict(BusFeatures(env).observation(obs))``. Like every SB3 ``.zip``, and
rl-zoo3's ``config.yml`` (read back by ``rl_zoo3.enjoy`` with ``yaml.UnsafeLoader``), it is only
for runs you made or trust.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import yaml
from gymnasium.envs.registration import register, registry

import lexbus  # noqa: F401  (registers BusDecel-v0)
from lexbus.training.seeds import TrainSeeds
from lexbus.training.train import EpisodeStats

SHIELDED_ENV_ID = "BusDecelShielded-v0"
ENV_IDS = ("BusDecel-v0", SHIELDED_ENV_ID)
ALGOS = ("ppo", "sac", "td3")


def make_shielded_env(config: dict[str, Any] | None = None, shield: dict[str, Any] | None = None,
                      render_mode: str | None = None) -> gym.Env:
    """``BusDecelShielded-v0``: a ``BusDecelEnv(config)`` inside ``MPCShield`` configured by
    ``shield`` (:class:`lexbus.controllers.shield.ShieldConfig` fields; ``mode`` "project" unless
    given)."""
    from lexbus.bus_env.env import BusDecelEnv
    from lexbus.controllers.shield import MPCShield

    shield = dict(shield or {})
    env = BusDecelEnv(config=config, render_mode=render_mode)
    return MPCShield(env, mode=str(shield.get("mode", "project")), config=shield)


if SHIELDED_ENV_ID not in registry:
    register(id=SHIELDED_ENV_ID, entry_point="lexbus.training.zoo:make_shielded_env")


class ZooTrainSeeds(TrainSeeds):
    """:class:`lexbus.training.seeds.TrainSeeds` for rl-zoo3: every episode's scenario seed is
    drawn from the training range 0..999_999, from a generator seeded by whatever seed rl-zoo3
    passes (its ``--seed`` defaults to a random one up to 2**32, which ``TrainSeeds`` refuses as a
    scenario seed; here it only seeds the draw). Validation and test scenarios are never drawn,
    in training nor in rl-zoo3's own evaluation env (which gets the same wrappers)."""

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[Any, dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng(int(seed))
        return super().reset(seed=None, options=options)


class BusStatsCallback(EpisodeStats):
    """An rl-zoo3 ``callback``: logs lexbus' counts since the start of training under
    ``lexbus/`` at every rollout end (finished episodes, collisions per finished episode;
    passenger falls, shield interventions and steps with |a| > a_max per step), next to SB3's
    ``rollout/`` values in the console and TensorBoard."""

    def _on_rollout_end(self) -> None:
        s = self.stats
        steps = max(s["steps"], 1)
        self.logger.record("lexbus/episodes", s["episodes"])
        if s["episodes"] > 0:
            self.logger.record("lexbus/collisions_per_episode", s["collisions"] / s["episodes"])
        self.logger.record("lexbus/passenger_falls_per_step", s["passenger_falls"] / steps)
        self.logger.record("lexbus/shield_intervention_rate", s["shield_interventions"] / steps)
        self.logger.record("lexbus/safety_excess_rate", s["safety_excess_steps"] / steps)


def config_path(algo: str) -> Path:
    """The packaged rl-zoo3 file of ``algo`` (``training/zoo/{algo}.yml``), for ``-conf``."""
    if algo not in ALGOS:
        raise ValueError(f"no rl-zoo3 hyperparameters for algo {algo!r}; choose from "
                         f"{', '.join(ALGOS)}")
    return Path(str(resources.files("lexbus.training.zoo") / f"{algo}.yml"))


def load_hyperparams(algo: str) -> dict[str, Any]:
    """``{env id: entry}`` of ``training/zoo/{algo}.yml`` (a fresh copy: rl-zoo3 edits it)."""
    data = yaml.safe_load(config_path(algo).read_text())
    return copy.deepcopy(data)


def hyperparams_getattr(module: str) -> Callable[[str], Any]:
    """The module ``__getattr__`` of ``lexbus.training.zoo.ALGO`` (``module``, its
    ``__name__``), for rl-zoo3's ``-conf lexbus.training.zoo.ALGO``: its ``hyperparams`` are
    :func:`load_hyperparams` of ALGO, a fresh dict at every access (rl-zoo3 deletes the keys
    it consumes)."""
    algo = module.rpartition(".")[2]

    def __getattr__(name: str) -> Any:
        if name == "hyperparams":
            return load_hyperparams(algo)
        raise AttributeError(f"module {module!r} has no attribute {name!r}")

    return __getattr__


__all__ = ("ALGOS", "ENV_IDS", "SHIELDED_ENV_ID", "BusStatsCallback", "ZooTrainSeeds",
           "config_path", "hyperparams_getattr", "load_hyperparams", "make_shielded_env")
