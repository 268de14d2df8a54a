"""Learning agents for ``BusDecel-v0``: stable-baselines3 (PPO, SAC, TD3, with or without the
shield) and a small net imitating the strict LexMPC.

- ``python -m lexbus.training.train`` (``lexbus train``) trains an SB3 agent
  (:mod:`lexbus.training.train`);
- ``python -m lexbus.training.imitation`` trains the imitation net
  (:mod:`lexbus.training.imitation`);
- ``python -m lexbus.training.residual`` trains the residual agent: LexMPC plus a learned,
  guarded jerk correction (:mod:`lexbus.training.residual`);
- ``python -m lexbus.training.evaluate`` compares an agent with ``LexMPC("strict")`` on the
  validation seeds (:mod:`lexbus.training.evaluate`);
- :func:`load_pretrained` loads the agents shipped under ``training/pretrained/``.

How the benchmark uses a loaded agent (rows ``sac``, ``sac+shield``, ``ppo+shield``,
``imitation``, ``imitation+shield``, ``agent``, ``agent-no-correction``)::

    agent = training.load_pretrained("sac-shield")
    env = agent.wrap(gym.make("lexbus:BusDecel-v0"))   # MPCShield(env, mode=agent.shield_mode,
                                                         #   config=agent.shield_config) or env
    action, _ = agent.predict(obs)                       # == agent.policy.predict(obs)

``agent.policy`` acts from raw observations (it applies the feature map and the observation
normalisation it was trained with); the shield is never inside the policy: a shielded agent has
``shield_mode`` "project" or "override" and must drive inside ``agent.wrap(env)``, an unshielded
one has ``shield_mode`` None (``wrap`` returns the env unchanged). ``imitation-shield`` is the
imitation policy with ``shield_mode="project"``. ``agent`` is the residual agent (its base MPC
is built on the env ``wrap`` returns); ``agent-no-correction`` the same with its learned
correction switched off.

Untrusted files. An SB3 agent file (``.zip``) and a ``vecnormalize.pkl`` / replay buffer are
*pickles*: loading one runs whatever code it holds. The shipped agents load by name
(:func:`load_pretrained`, part of the installed package); an agent from a path
(:func:`load_agent`) or a checkpoint to resume (``train(resume=...)``) loads only with
``trust=True`` (CLI ``--trust``), otherwise :class:`UntrustedFileError` says why. Configs are read
with ``yaml.safe_load`` (no ``!!python`` tags).

Plain stable-baselines3. A shipped ``.zip`` is an ordinary SB3 save of the trained network, and
its input is the 31 scaled features of :class:`lexbus.training.features.BusFeatures` (distances
over the sensor range, the phase in the MPC's 1 s grid, braking demands), not the env's 28 raw
observation fields: ``SAC.load("training/pretrained/sac.zip").predict(raw_obs)`` fails with SB3's
"Unexpected observation shape". With plain SB3, drive it in ``BusFeatures(env)`` (a shielded
agent in ``BusFeatures(MPCShield(env, mode="project"))``); the shipped agents were trained
without VecNormalize, so nothing else is needed. :func:`load_pretrained` does this for you and
is the documented way: its policy takes raw observations, applies the feature map (by field name,
so BusTraffic-v0's observations work too) and any normalisation, and carries the shield mode.
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

#: why a file from a path needs ``trust=True`` (the end of every :class:`UntrustedFileError`)
PICKLE_WARNING = ("SB3 agent files (.zip) and VecNormalize / replay-buffer files (.pkl) are "
                  "pickles, and unpickling runs any code the file holds; pass trust=True "
                  "(CLI: --trust) only for files you made or trust")


class UntrustedFileError(ValueError):
    """Loading a file from a path would unpickle it, and ``trust=True`` was not given."""


#: name -> (file stem under training/pretrained/, shield mode override or None to keep the spec's)
PRETRAINED: dict[str, tuple[str, str | None]] = {
    "sac": ("sac", None),
    "sac-shield": ("sac-shield", None),
    "ppo-shield": ("ppo-shield", None),
    "imitation": ("imitation", None),
    "imitation-shield": ("imitation", "project"),
    "agent": ("agent", None),
    "agent-no-correction": ("agent", None),
}
#: pretrained names that load their agent with the learned correction switched off
NO_CORRECTION = frozenset({"agent-no-correction"})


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
        """Forget the episode: the residual agent's base MPC follows a plan; the other
        policies are stateless."""
        reset = getattr(self.policy, "reset", None)
        if reset is not None:
            reset()

    def wrap(self, env: Any) -> Any:
        """``env`` inside the agent's shield, or ``env`` itself for an unshielded agent.

        The policy then reads its features from ``env``'s observation fields by name (an env
        with more fields, such as BusTraffic-v0, works; ValueError if one it needs is missing).
        """
        fields = getattr(env.unwrapped, "observation_fields", None)
        feature_map = getattr(self.policy, "feature_map", None)
        if fields is not None and feature_map is not None:
            self.policy.feature_map = feature_map.for_fields(fields)
        if self.shield_mode is not None:
            from lexbus.controllers.shield import MPCShield

            env = MPCShield(env, mode=self.shield_mode, config=dict(self.shield_config))
        bind = getattr(self.policy, "bind", None)
        if bind is not None:  # the residual agent's base MPC drives this env
            bind(env)
        return env


def pretrained_dir() -> Path:
    """The folder of the shipped agents (package data)."""
    return Path(str(resources.files("lexbus.training") / "pretrained"))


def _from_spec(spec_path: Path, name: str, shield_mode: Any = "keep",
               correction: bool = True) -> LoadedAgent:
    from lexbus.training.agents import AgentPolicy
    from lexbus.training.features import FeatureConfig, FeatureMap

    spec = json.loads(spec_path.read_text())
    folder = spec_path.parent
    shield = spec.get("shield") or {}
    mode = shield.get("mode") if shield_mode == "keep" else shield_mode
    if spec["kind"] == "residual":
        from lexbus.training.residual import residual_policy_from_spec

        return LoadedAgent(name, residual_policy_from_spec(spec, folder, correction), mode,
                           dict(shield.get("config") or {}), spec)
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
    return LoadedAgent(name, policy, mode, dict(shield.get("config") or {}), spec)


def load_pretrained(name: str) -> LoadedAgent:
    """A shipped agent: ``sac``, ``sac-shield``, ``ppo-shield``, ``imitation``,
    ``imitation-shield``, ``agent`` or ``agent-no-correction`` (see the module docstring for how
    to drive it). Its files are part of
    the installed package, so no ``trust`` is asked for. Its ``policy`` acts from raw
    observations; the ``.zip``'s own network expects ``BusFeatures`` (module docstring)."""
    if name not in PRETRAINED:
        raise ValueError(f"unknown pretrained agent {name!r}; choose from {', '.join(PRETRAINED)}")
    stem, mode = PRETRAINED[name]
    path = pretrained_dir() / f"{stem}.json"
    if not path.is_file():
        raise ValueError(f"pretrained agent {name!r} is missing ({path})")
    return _from_spec(path, name, "keep" if mode is None else mode,
                      correction=name not in NO_CORRECTION)


def load_agent(source: str | Path, *, trust: bool = False) -> LoadedAgent:
    """A pretrained name (:func:`load_pretrained`), or from a path: a run folder of
    ``training.train`` / ``training.imitation`` (its ``agent.json``) or the path of such a JSON
    spec, only with ``trust=True`` (an SB3 agent file is a pickle: :class:`UntrustedFileError`
    otherwise, before any file is opened)."""
    if isinstance(source, str) and source in PRETRAINED:
        return load_pretrained(source)
    path = Path(source)
    if path.is_dir():
        path = path / "agent.json"
    if not path.is_file():
        raise ValueError(f"no agent at {str(source)!r} (expected a pretrained name: "
                         f"{', '.join(PRETRAINED)}, a run folder or an agent .json)")
    if not trust:
        raise UntrustedFileError(f"refusing to load the agent at {str(source)!r} without trust: "
                                 f"{PICKLE_WARNING}. The shipped agents load by name: "
                                 f"{', '.join(PRETRAINED)}")
    try:
        return _from_spec(path, str(source))
    except (OSError, KeyError, TypeError, json.JSONDecodeError, zipfile.BadZipFile) as err:
        raise ValueError(f"cannot load the agent at {str(source)!r}: "
                         f"{type(err).__name__}: {err}") from err


def read_config_fields(path: str | Path, what: str) -> dict[str, Any]:
    """A YAML file of a config dataclass's fields (:func:`read_yaml`); ``ValueError`` naming
    ``what`` (e.g. ``"ResidualConfig"``) unless it holds a mapping."""
    loaded = read_yaml(path)
    if not isinstance(loaded, Mapping):
        raise ValueError(f"{path}: expected a mapping of {what} fields")
    return dict(loaded)


def read_yaml(path: str | Path, what: str = "config") -> Any:
    """``yaml.safe_load`` of a file, every failure a one-line ``ValueError`` naming the file: a
    missing or unreadable file, a syntax error, a ``!!python`` tag (safe_load builds no Python
    objects: such a tag is refused, never run)."""
    import yaml

    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise ValueError(f"{what} {str(path)!r}: no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        reason = getattr(err, "strerror", None) or str(err)
        raise ValueError(f"{what} {str(path)!r}: cannot read it ({reason})") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f", line {mark.line + 1}" if mark is not None else ""
        problem = getattr(err, "problem", None) or str(err)
        hint = (" (read with yaml.safe_load, which builds no Python objects)"
                if "constructor" in str(problem) else "")
        raise ValueError(f"{what} {str(path)!r}{where}: not plain YAML: "
                         f"{' '.join(str(problem).split())}{hint}") from None


__all__: Sequence[str] = ("PICKLE_WARNING", "PRETRAINED", "LoadedAgent", "UntrustedFileError",
                          "load_agent", "load_pretrained", "pretrained_dir", "read_yaml")
