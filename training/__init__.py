"""Learning agents for ``BusDecel-v0``: stable-baselines3 (PPO, SAC, TD3, with or without the
shield) and a small net imitating the strict LexMPC.

- ``python -m lexbus.training.train`` (``lexbus train``) trains an SB3 agent
  (:mod:`lexbus.training.train`);
- ``python -m lexbus.training.imitation`` trains the imitation net
  (:mod:`lexbus.training.imitation`);
- ``python -m lexbus.training.evaluate`` compares an agent with ``LexMPC("strict")`` on the
  validation seeds (:mod:`lexbus.training.evaluate`);
- :func:`load_pretrained` loads the agents shipped under ``training/pretrained/``.

How the benchmark uses a loaded agent (rows ``sac``, ``sac+shield``, ``ppo+shield``,
``imitation``, ``imitation+shield``)::

    agent = training.load_pretrained("sac-shield")
    env = agent.wrap(gym.make("lexbus:BusDecel-v0"))   # MPCShield(env, mode=agent.shield_mode,
                                                         #   config=agent.shield_config) or env
    action, _ = agent.predict(obs)                       # == agent.policy.predict(obs)

``agent.policy`` acts from raw observations (it applies the feature map and the observation
normalisation it was trained with); the shield is never inside the policy: a shielded agent has
``shield_mode`` "project" or "override" and must drive inside ``agent.wrap(env)``, an unshielded
one has ``shield_mode`` None (``wrap`` returns the env unchanged). ``imitation-shield`` is the
imitation policy with ``shield_mode="project"``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

#: name -> (file stem under training/pretrained/, shield mode override or None to keep the spec's)
PRETRAINED: dict[str, tuple[str, str | None]] = {
    "sac": ("sac", None),
    "sac-shield": ("sac-shield", None),
    "ppo-shield": ("ppo-shield", None),
    "imitation": ("imitation", None),
    "imitation-shield": ("imitation", "project"),
}


@dataclass
class LoadedAgent:
    """A deployable agent: a policy with SB3's ``predict`` and the shield it expects.

    Attributes:
        name: pretrained name or the path it was loaded from.
        policy: acts from raw ``BusDecel-v0`` observations
        (:class:`lexbus.training.agents.AgentPolicy`). shield_mode: None (drives the env directly)
            or an :class:`lexbus.controllers.shield.MPCShield` mode ("project", "override") to wrap
            the env in (:meth:`wrap`).
        shield_config: more :class:`lexbus.controllers.shield.ShieldConfig` fields for that wrapper.
        spec: the stored description (algo, feature config, normalisation, ...).
    """

    name: str
    policy: Any
    shield_mode: str | None = None
    shield_config: dict[str, Any] = field(default_factory=dict)
    spec: dict[str, Any] = field(default_factory=dict)

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[Any, Any]:
        """``self.policy.predict`` (stable-baselines3's signature)."""
        return self.policy.predict(observation, state, episode_start, deterministic)

    def reset(self) -> None:
        """Nothing to forget (the policies are stateless)."""

    def wrap(self, env: Any) -> Any:
        """``env`` inside the agent's shield, or ``env`` itself for an unshielded agent.

        The policy then reads its features from ``env``'s observation fields by name (an env
        with more fields, such as BusTraffic-v0, works; ValueError if one it needs is missing).
        """
        fields = getattr(env.unwrapped, "observation_fields", None)
        feature_map = getattr(self.policy, "feature_map", None)
        if fields is not None and feature_map is not None:
            self.policy.feature_map = feature_map.for_fields(fields)
        if self.shield_mode is None:
            return env
        from lexbus.controllers.shield import MPCShield

        return MPCShield(env, mode=self.shield_mode, config=dict(self.shield_config))


def pretrained_dir() -> Path:
    """The folder of the shipped agents (package data)."""
    return Path(str(resources.files("lexbus.training") / "pretrained"))


def _from_spec(spec_path: Path, name: str, shield_mode: Any = "keep") -> LoadedAgent:
    from lexbus.training.agents import AgentPolicy
    from lexbus.training.features import FeatureConfig, FeatureMap

    spec = json.loads(spec_path.read_text())
    folder = spec_path.parent
    fmap = FeatureMap(FeatureConfig.from_dict(spec["feature_config"]))
    fast = None
    if spec["kind"] == "imitation":
        from lexbus.training.imitation import NumpyMLP

        model: Any = NumpyMLP.load(folder / spec["model"])
    elif spec["kind"] == "sb3":
        from lexbus.training.agents import ALGOS, numpy_actor

        cls = ALGOS[spec["algo"]][0]
        model = cls.load(str(folder / spec["model"]), device="cpu")
        fast = numpy_actor(model)
    else:
        raise ValueError(f"{spec_path}: unknown agent kind {spec['kind']!r}")
    norm = spec.get("normalize")
    if norm:
        policy = AgentPolicy(model, fmap, norm["mean"], norm["var"], norm["clip_obs"],
                             norm["epsilon"], fast=fast)
    else:
        policy = AgentPolicy(model, fmap, fast=fast)
    shield = spec.get("shield") or {}
    mode = shield.get("mode") if shield_mode == "keep" else shield_mode
    return LoadedAgent(name, policy, mode, dict(shield.get("config") or {}), spec)


def load_pretrained(name: str) -> LoadedAgent:
    """A shipped agent: ``sac``, ``sac-shield``, ``ppo-shield``, ``imitation`` or
    ``imitation-shield`` (see the module docstring for how to drive it)."""
    if name not in PRETRAINED:
        raise ValueError(f"unknown pretrained agent {name!r}; choose from {', '.join(PRETRAINED)}")
    stem, mode = PRETRAINED[name]
    path = pretrained_dir() / f"{stem}.json"
    if not path.is_file():
        raise ValueError(f"pretrained agent {name!r} is missing ({path})")
    return _from_spec(path, name, "keep" if mode is None else mode)


def load_agent(source: str | Path) -> LoadedAgent:
    """A pretrained name, a run folder of ``training.train`` / ``training.imitation`` (its
    ``agent.json``) or the path of such a JSON spec."""
    if isinstance(source, str) and source in PRETRAINED:
        return load_pretrained(source)
    path = Path(source)
    if path.is_dir():
        path = path / "agent.json"
    if not path.is_file():
        raise ValueError(f"no agent at {source!r} (expected a pretrained name: "
                         f"{', '.join(PRETRAINED)}, a run folder or an agent .json)")
    return _from_spec(path, str(source))


__all__: Sequence[str] = ("LoadedAgent", "PRETRAINED", "load_agent", "load_pretrained",
                          "pretrained_dir")
