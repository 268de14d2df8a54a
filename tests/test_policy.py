"""stable-baselines3's predict, shared by the controllers (controllers.policy)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import lexbus  # noqa: F401  (registers BusDecel-v0)
from lexbus.controllers.baselines import IDMPolicy, RandomPolicy, TTCBrakePolicy
from lexbus.controllers.defensive import DefensiveMPC
from lexbus.controllers.mpc import LexMPC
from lexbus.controllers.policy import SB3Policy


class _Counter(SB3Policy):
    """Acts with the number of actions since its last reset (and the observation's first value)."""

    def __init__(self) -> None:
        self.count = 0
        self.resets = 0

    def reset(self) -> None:
        self.count = 0
        self.resets += 1

    def _act(self, obs: np.ndarray) -> np.ndarray:
        self.count += 1
        return np.array([self.count + obs[0]], dtype=np.float32)


def test_single_and_batched_observations_state_and_episode_start() -> None:
    p = _Counter()
    a, state = p.predict([0.5, 0.0], state="kept")
    assert a.dtype == np.float32 and a.shape == (1,) and a[0] == 1.5 and state == "kept"
    a, _ = p.predict(np.zeros((3, 2)))
    assert a.shape == (3, 1) and a[:, 0].tolist() == [2.0, 3.0, 4.0]   # one row each, in order
    a, _ = p.predict(np.zeros(2), episode_start=np.array([False]))
    assert a[0] == 5.0 and p.resets == 0
    a, _ = p.predict(np.zeros((2, 2)), episode_start=[False, True])
    assert p.resets == 1 and a[:, 0].tolist() == [1.0, 2.0]


def test_env_and_one_env_requirements() -> None:
    class _OneEnv(_Counter):
        _env_hint = "_OneEnv(env=env)"
        one_env = True
        env = None

    p = _OneEnv()
    with pytest.raises(ValueError, match=r"_OneEnv.predict needs an env: _OneEnv\(env=env\)"):
        p.predict(np.zeros(2))
    p.env = object()
    assert p.predict(np.zeros((1, 2)))[0].shape == (1, 1)
    with pytest.raises(ValueError, match="one env at a time"):
        p.predict(np.zeros((2, 2)))


def test_the_controllers_share_it() -> None:
    env = gym.make("lexbus:BusDecel-v0", config={"passengers": None})
    obs, _ = env.reset(seed=0)
    for ctrl in (IDMPolicy(env), TTCBrakePolicy(env), RandomPolicy(0), LexMPC("strict", env=env),
                 DefensiveMPC(env=env)):
        assert isinstance(ctrl, SB3Policy)
        one, _ = ctrl.predict(obs)
        ctrl.reset()
        batch, _ = ctrl.predict(obs[None, :], episode_start=np.array([True]))
        assert one.dtype == batch.dtype == np.float32
        assert one.shape == (1,) and batch.shape == (1, 1)
        if not isinstance(ctrl, RandomPolicy):
            assert batch[0].tobytes() == one.tobytes()     # the same decision from a reset
    for ctrl in (LexMPC("strict", env=env), DefensiveMPC(env=env)):
        with pytest.raises(ValueError, match="one env at a time"):
            ctrl.predict(np.stack([obs, obs]))
    random = RandomPolicy(7)
    a, _ = random.predict(np.stack([obs, obs]), episode_start=[True, True])  # no reseeding
    assert a.tobytes() == np.random.default_rng(7).uniform(-1, 1, (2, 1)).astype(
        np.float32).tobytes()
