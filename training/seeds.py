"""Scenario seed sets of the learning agents: training, validation and test never overlap.

A ``BusDecel-v0`` episode without a named scenario is a pure function of its reset seed
(``env.reset(seed=s)``), so a seed *is* a scenario. The three sets are disjoint ranges:

=========== ==================== =======================================================
set         seeds                used by
=========== ==================== =======================================================
training    0 .. 999_999         every training reset (:class:`TrainSeeds` draws from it)
validation  1_000_000 + i        ``EvalCallback`` during training, :mod:`lexbus.training.evaluate`
test        2_000_000 + i        the evaluation suites' final tables only, never training
=========== ==================== =======================================================

``evaluation/suites.py`` aligns its per-suite sets with these functions.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

TRAIN_SEED_LIMIT = 1_000_000
VALIDATION_SEED_BASE = 1_000_000
TEST_SEED_BASE = 2_000_000


def _count(n: int) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"number of seeds must be an int >= 0, got {n!r}")
    if n > TRAIN_SEED_LIMIT:
        raise ValueError(f"at most {TRAIN_SEED_LIMIT} seeds per set, got {n}")
    return int(n)


def validation_seeds(n: int) -> list[int]:
    """The first ``n`` validation seeds, 1_000_000 + i (model selection, agent reports)."""
    return [VALIDATION_SEED_BASE + i for i in range(_count(n))]


def test_seeds(n: int) -> list[int]:
    """The first ``n`` test seeds, 2_000_000 + i (final evaluation only)."""
    return [TEST_SEED_BASE + i for i in range(_count(n))]


test_seeds.__test__ = False  # type: ignore[attr-defined]  (not a pytest test)


def is_training_seed(seed: int) -> bool:
    """Whether ``seed`` is in the training range 0 .. 999_999."""
    return 0 <= int(seed) < TRAIN_SEED_LIMIT


class TrainSeeds(gym.Wrapper):
    """Reset every episode with a seed drawn from the training range (never validation/test).

    The draw comes from a generator seeded by the first ``reset(seed=s)`` (SB3 passes
    ``seed + rank`` once per worker), so a training run is reproducible; a reset with an explicit
    seed outside the training range is a ``ValueError``.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._rng = np.random.default_rng(0)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[Any, dict[str, Any]]:
        if seed is not None:
            if not is_training_seed(seed):
                raise ValueError(f"training reset seed {seed} is outside 0..{TRAIN_SEED_LIMIT - 1}"
                                 " (validation and test seeds are reserved)")
            self._rng = np.random.default_rng(seed)
        episode_seed = int(self._rng.integers(0, TRAIN_SEED_LIMIT))
        return self.env.reset(seed=episode_seed, options=options)


class FixedSeeds(gym.Wrapper):
    """Reset through a fixed list of seeds, cyclically; :meth:`rewind` starts it over.

    Used for the validation env of ``EvalCallback``: every evaluation replays the same episodes.
    """

    def __init__(self, env: gym.Env, seeds: list[int]) -> None:
        super().__init__(env)
        if not seeds:
            raise ValueError("FixedSeeds needs at least one seed")
        self.seeds = [int(s) for s in seeds]
        self._i = 0

    def rewind(self) -> None:
        """The next reset uses the first seed again."""
        self._i = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[Any, dict[str, Any]]:
        s = self.seeds[self._i % len(self.seeds)]
        self._i += 1
        return self.env.reset(seed=s, options=options)
