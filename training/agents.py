"""Algorithms and deployable policies of the learning agents.

- :data:`ALGOS`: the stable-baselines3 classes behind ``--algo``. The off-policy ones (SAC, TD3)
  can store the action the shield *executed* in the replay buffer instead of the one the policy
  proposed (``shield.store_executed_action``): the transition (s, a_executed, r, s') is what
  happened, while (s, a_policy, r, s') pretends the unsafe action was safe.
- :class:`AgentPolicy`: a trained model plus the observation pipeline it was trained with (the
  :class:`lexbus.training.features.FeatureMap` and, with ``normalize``, VecNormalize's running mean
  and variance), acting from raw ``BusDecel-v0`` observations with stable-baselines3's ``predict``
  signature.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3 import PPO, SAC, TD3
from stable_baselines3.common.base_class import BaseAlgorithm

from lexbus.training.features import FeatureMap


class ExecutedActionMixin:
    """Replace the replay buffer's action by ``info["executed_action"]`` when present.

    The action space is [-1, 1], so the buffer's (normalised) action is the env's action.
    """

    store_executed_action: bool = True

    def _store_transition(self, replay_buffer: Any, buffer_action: np.ndarray, new_obs: Any,
                          reward: np.ndarray, dones: np.ndarray,
                          infos: list[dict[str, Any]]) -> None:
        if self.store_executed_action:
            buffer_action = np.array(buffer_action, copy=True)
            for i, info in enumerate(infos):
                executed = info.get("executed_action")
                if executed is not None:
                    buffer_action[i] = np.clip(np.asarray(executed).reshape(-1), -1.0, 1.0)
        super()._store_transition(replay_buffer, buffer_action, new_obs,  # type: ignore[misc]
                                  reward, dones, infos)


class ShieldSAC(ExecutedActionMixin, SAC):
    """SAC that stores the shield's executed action (see :class:`ExecutedActionMixin`)."""


class ShieldTD3(ExecutedActionMixin, TD3):
    """TD3 that stores the shield's executed action (see :class:`ExecutedActionMixin`)."""


#: algo -> (class, class storing the executed action or None if not applicable).
ALGOS: dict[str, tuple[type[BaseAlgorithm], type[BaseAlgorithm] | None]] = {
    "ppo": (PPO, None),  # on-policy: an action it did not sample has no valid log-probability
    "sac": (SAC, ShieldSAC),
    "td3": (TD3, ShieldTD3),
}


def algo_class(algo: str, store_executed_action: bool = False) -> type[BaseAlgorithm]:
    """The SB3 class for ``algo`` (``ValueError`` for an unknown one or an unsupported option)."""
    if algo not in ALGOS:
        raise ValueError(f"unknown algo {algo!r}; choose from {', '.join(ALGOS)}")
    base, executed = ALGOS[algo]
    if store_executed_action:
        if executed is None:
            raise ValueError(f"shield.store_executed_action is for off-policy algorithms "
                             f"(sac, td3), not {algo!r}")
        return executed
    return base


def numpy_actor(model: BaseAlgorithm) -> Any:
    """The deterministic actor of an SB3 MlpPolicy as a :class:`lexbus.training.imitation.NumpyMLP`
    (no torch call per decision: ~10 us instead of ~100 us to ms under load), or None when the
    policy is not a plain MLP (gSDE, a custom extractor, mixed activations).

    SAC: tanh(mu(latent_pi(x))); TD3: its ``mu`` network (ending in tanh); PPO: the Gaussian's
    mean action_net(policy_net(x)), clipped to [-1, 1] as PPO's ``predict`` does.
    """
    import torch.nn as nn
    from stable_baselines3.common.torch_layers import FlattenExtractor

    from lexbus.training.imitation import NumpyMLP

    policy = model.policy
    if isinstance(model, SAC):
        actor = policy.actor
        if actor.use_sde or not isinstance(actor.features_extractor, FlattenExtractor):
            return None
        layers, output = [*actor.latent_pi, actor.mu], "tanh"
    elif isinstance(model, TD3):
        actor = policy.actor
        if not isinstance(actor.features_extractor, FlattenExtractor):
            return None
        layers = list(actor.mu)
        if not layers or not isinstance(layers[-1], nn.Tanh):
            return None
        layers, output = layers[:-1], "tanh"
    elif isinstance(model, PPO):
        if policy.use_sde or not isinstance(policy.pi_features_extractor, FlattenExtractor):
            return None
        layers, output = [*policy.mlp_extractor.policy_net, policy.action_net], "clip"
    else:
        return None
    linears = [m for m in layers if isinstance(m, nn.Linear)]
    acts = {type(m) for m in layers if not isinstance(m, nn.Linear)}
    if len(acts) > 1 or not acts <= {nn.ReLU, nn.Tanh} or len(linears) < 1:
        return None
    if any(not isinstance(m, (nn.Linear, nn.ReLU, nn.Tanh)) for m in layers):
        return None
    activation = "tanh" if acts == {nn.Tanh} else "relu"
    return NumpyMLP([m.weight.detach().cpu().numpy().astype(np.float64) for m in linears],
                    [m.bias.detach().cpu().numpy().astype(np.float64) for m in linears],
                    activation, output)


class AgentPolicy:
    """A policy acting from raw ``BusDecel-v0`` observations (SB3's ``predict`` signature).

    Args:
        model: anything with ``predict(features, deterministic=...)`` (an SB3 model, an
            imitation net).
        feature_map: the observation -> feature map it was trained with.
        obs_mean, obs_var, clip_obs, epsilon: VecNormalize statistics over the features, or None.
        fast: a numpy copy of the model's deterministic actor (:func:`numpy_actor`), used for
            ``deterministic=True``; None to always call ``model``.
    """

    def __init__(self, model: Any, feature_map: FeatureMap,
                 obs_mean: np.ndarray | None = None, obs_var: np.ndarray | None = None,
                 clip_obs: float = 10.0, epsilon: float = 1e-8, fast: Any = None) -> None:
        self.model = model
        self.fast = fast
        self.feature_map = feature_map
        self.obs_mean = None if obs_mean is None else np.asarray(obs_mean, dtype=np.float64)
        self.obs_std = None if obs_var is None else np.sqrt(np.asarray(obs_var) + epsilon)
        self.clip_obs = float(clip_obs)

    def features(self, observation: np.ndarray) -> np.ndarray:
        """The model's input for raw observation(s)."""
        f = self.feature_map(observation)
        if self.obs_mean is not None and self.obs_std is not None:
            f = np.clip((f - self.obs_mean) / self.obs_std, -self.clip_obs,
                        self.clip_obs).astype(np.float32)
        return f

    def predict(self, observation: np.ndarray, state: Any = None,
                episode_start: Sequence[bool] | np.ndarray | None = None,
                deterministic: bool = True) -> tuple[np.ndarray, Any]:
        """Normalised jerk action(s) in [-1, 1]: shape (1,) for one observation, (n, 1) for a
        batch of n."""
        obs = np.asarray(observation, dtype=np.float32)
        if obs.ndim not in (1, 2):
            raise ValueError(f"observation must be 1-D or a 2-D batch, got shape {obs.shape}")
        net = self.fast if (deterministic and self.fast is not None) else self.model
        action, _ = net.predict(self.features(obs), deterministic=deterministic)
        action = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        return action.reshape((1,) if obs.ndim == 1 else (obs.shape[0], 1)), state

    def reset(self) -> None:
        """Stateless: nothing to forget (present so it can stand in for an MPC controller)."""
