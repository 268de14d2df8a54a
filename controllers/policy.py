"""stable-baselines3's ``predict`` for the controllers, written once.

A controller implements :meth:`SB3Policy._act`, one observation (obs_dim,) to the env's
normalised jerk action (a float32 array (1,), jerk / ``max_jerk``), and :class:`SB3Policy` gives
it stable-baselines3's ``predict(observation, state=None, episode_start=None,
deterministic=True) -> (action, state)``:

* an observation (obs_dim,) gives an action (1,); a batch (n_envs, obs_dim) gives (n_envs, 1),
  one row per observation, in order;
* ``state`` is handed back unchanged (the controllers keep their memory themselves);
  ``deterministic`` is accepted and ignored (every controller here is deterministic given its
  own seed);
* a True in ``episode_start`` calls ``reset()`` first (``resets_on_episode_start``);
* a controller that needs an env to act (``_env_hint``, how to construct it with one) refuses
  ``predict`` without one, and one that follows a single env's episode (``one_env``) refuses a
  batch of more (or fewer) than one observation.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np


class SB3Policy:
    """Mixin: stable-baselines3's ``predict`` on top of :meth:`_act` (see the module docstring)."""

    #: How to construct the controller with an env, named by the error of :meth:`predict` when
    #: it has none (``self.env is None``); None: it acts without one.
    _env_hint: ClassVar[str | None] = None
    #: A batch must hold exactly one observation (the controller follows one env's episode).
    one_env: ClassVar[bool] = False
    #: A True in ``episode_start`` calls :meth:`reset` before acting.
    resets_on_episode_start: ClassVar[bool] = True

    def _act(self, obs: np.ndarray) -> np.ndarray:
        """The normalised jerk action, float32 (1,), for one observation (obs_dim,)."""
        raise NotImplementedError

    def reset(self) -> None:
        """Forget the episode (called on ``episode_start``); nothing by default."""

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: Sequence[bool] | np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """stable-baselines3's policy signature: observation(s) -> normalised jerk action(s)."""
        name = type(self).__name__
        if self._env_hint is not None and getattr(self, "env", None) is None:
            raise ValueError(f"{name}.predict needs an env: {self._env_hint}")
        obs = np.asarray(observation, dtype=float)
        if self.resets_on_episode_start and episode_start is not None and np.any(episode_start):
            self.reset()
        if obs.ndim != 2:
            return self._act(obs), state
        if self.one_env and obs.shape[0] != 1:
            raise ValueError(f"{name}.predict handles one env at a time (batch of 1)")
        return np.stack([self._act(o) for o in obs]), state
