"""Named benchmark suites: an env configuration and disjoint train / validation / test seeds.

A suite is data (``evaluation/suites.yaml``; users add their own in a YAML file of the same
shape). Episode ``i`` of a split uses seed ``start + i`` of that split's range and, for a suite
with named scenarios, scenario ``i % len(scenarios)``. Training uses the train and validation
seeds only; the benchmark evaluates on test seeds. The default ranges are train
[0, 1,000,000), validation [1,000,000, 1,100,000) and test [2,000,000, 2,100,000), the same for
every suite (their env configs differ, so equal seeds still give different episodes).

    >>> from lexbus.evaluation.suites import load_suites
    >>> suite = load_suites()["sudden-obstacle"]
    >>> suite.episode(0, "test")
    Episode(suite='sudden-obstacle', index=0, seed=2000000, scenario=None)
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

SPLITS: tuple[str, ...] = ("train", "validation", "test")
#: Seed ranges (start, count) of a suite that does not set its own (nor its file's defaults).
DEFAULT_SEEDS: dict[str, tuple[int, int]] = {
    "train": (0, 1_000_000), "validation": (1_000_000, 100_000), "test": (2_000_000, 100_000)}
DEFAULT_SUITE_FILE = "suites.yaml"


@dataclass(frozen=True)
class Episode:
    """One episode of a suite: its seed and, if any, the named scenario it replays."""

    suite: str
    index: int
    seed: int
    scenario: str | None


@dataclass(frozen=True)
class Suite:
    """A benchmark suite.

    Attributes:
        name: suite name (``lexbus bench --suite NAME``).
        description: one line.
        env_id: Gymnasium id of the env (``BusDecel-v0``, ``BusTraffic-v0``).
        config: env config merged over the env's ``default_config()``.
        scenarios: named scenarios cycled over the episodes (empty: random worlds).
        seeds: split -> (start, count) of its seed range; the ranges are disjoint.
    """

    name: str
    description: str
    env_id: str
    config: Mapping[str, Any]
    scenarios: tuple[str, ...] = ()
    seeds: Mapping[str, tuple[int, int]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        missing = [s for s in SPLITS if s not in self.seeds]
        if missing:
            raise ValueError(f"suite {self.name!r}: missing seed splits {missing}")
        for split, (start, count) in self.seeds.items():
            if split not in SPLITS:
                raise ValueError(f"suite {self.name!r}: unknown seed split {split!r}; "
                                 f"valid: {', '.join(SPLITS)}")
            if start < 0 or count <= 0:
                raise ValueError(f"suite {self.name!r}: seeds.{split} must be [start >= 0, "
                                 f"count > 0], got {[start, count]}")
        ranges = sorted(self.seeds.values())
        for (a, n), (b, _) in zip(ranges, ranges[1:], strict=False):
            if a + n > b:
                raise ValueError(f"suite {self.name!r}: seed ranges overlap: {dict(self.seeds)}")

    def seed(self, index: int, split: str = "test") -> int:
        """Seed of episode ``index`` of ``split``."""
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; valid: {', '.join(SPLITS)}")
        start, count = self.seeds[split]
        if not 0 <= index < count:
            raise ValueError(f"suite {self.name!r}: episode {index} outside the {split} range "
                             f"of {count} seeds")
        return start + index

    def episode(self, index: int, split: str = "test") -> Episode:
        """Episode ``index`` of ``split``: seed and named scenario."""
        scenario = self.scenarios[index % len(self.scenarios)] if self.scenarios else None
        return Episode(self.name, index, self.seed(index, split), scenario)

    def episodes(self, count: int, split: str = "test") -> list[Episode]:
        """The first ``count`` episodes of ``split``."""
        return [self.episode(i, split) for i in range(count)]

    def make_env(self, overrides: Mapping[str, Any] | None = None, **kwargs: Any) -> Any:
        """A fresh env of this suite (``gym.make(env_id, config=config)``), with the top-level
        config entries of ``overrides`` replacing the suite's."""
        import gymnasium as gym

        import lexbus  # noqa: F401  (registers the envs)

        config = copy.deepcopy(dict(self.config))
        config.update(copy.deepcopy(dict(overrides or {})))
        return gym.make(self.env_id, config=config, **kwargs)

    def reset_options(self, episode: Episode) -> dict[str, Any] | None:
        """``options`` for ``env.reset`` replaying ``episode``."""
        return {"scenario": episode.scenario} if episode.scenario else None

    def check(self, episodes: int, split: str = "test") -> None:
        """Raise ValueError unless ``episodes`` episodes of ``split`` can run: enough seeds in
        the range, a config the env accepts and scenario names it knows (one env is made and
        reset once per scenario)."""
        self.seed(episodes - 1, split)
        env = self.make_env()
        try:
            for name in self.scenarios or (None,):
                env.reset(seed=self.seeds[split][0], options={"scenario": name} if name else None)
        finally:
            env.close()

    @property
    def available(self) -> bool:
        """Whether its env is registered (BusTraffic-v0 arrives with its issue)."""
        import gymnasium as gym

        import lexbus  # noqa: F401

        return self.env_id in gym.registry


def _suite_from_dict(name: str, data: Mapping[str, Any], defaults: Mapping[str, Any]) -> Suite:
    if not isinstance(data, Mapping):
        raise ValueError(f"suite {name!r} must be a mapping, got {data!r}")
    known = {"description", "env", "config", "scenarios", "seeds"}
    unknown = set(data) - known
    if unknown:
        raise ValueError(f"suite {name!r}: unknown keys {sorted(unknown)}; valid: {sorted(known)}")
    seeds: dict[str, Any] = dict(DEFAULT_SEEDS)
    seeds.update(defaults.get("seeds", {}) or {})
    seeds.update(data.get("seeds", {}) or {})
    try:
        parsed = {split: (int(v[0]), int(v[1])) for split, v in seeds.items()}
    except (TypeError, ValueError, IndexError) as err:
        raise ValueError(f"suite {name!r}: seeds must map split -> [start, count]: {seeds}"
                         ) from err
    config = data.get("config", {}) or {}
    if not isinstance(config, Mapping):
        raise ValueError(f"suite {name!r}: config must be a mapping, got {config!r}")
    scenarios = data.get("scenarios", []) or []
    if isinstance(scenarios, str) or not all(isinstance(s, str) for s in scenarios):
        raise ValueError(f"suite {name!r}: scenarios must be a list of names, got {scenarios!r}")
    return Suite(name=name, description=str(data.get("description", "")),
                 env_id=str(data.get("env", defaults.get("env", "BusDecel-v0"))),
                 config=dict(config), scenarios=tuple(scenarios), seeds=parsed)


def parse_suites(document: Mapping[str, Any]) -> dict[str, Suite]:
    """Suites from a parsed YAML document with ``defaults`` and ``suites`` mappings."""
    if not isinstance(document, Mapping) or "suites" not in document:
        raise ValueError("a suite file needs a top-level 'suites' mapping")
    unknown = set(document) - {"defaults", "suites"}
    if unknown:
        raise ValueError(f"suite file: unknown top-level keys {sorted(unknown)}")
    defaults = document.get("defaults", {}) or {}
    return {name: _suite_from_dict(name, data, defaults)
            for name, data in document["suites"].items()}


def load_suites(path: str | Path | None = None) -> dict[str, Suite]:
    """The built-in suites, or those of the YAML file ``path`` added to (and overriding) them."""
    text = resources.files("lexbus.evaluation").joinpath(DEFAULT_SUITE_FILE).read_text()
    suites = parse_suites(yaml.safe_load(text))
    if path is not None:
        with open(path) as fh:
            suites.update(parse_suites(yaml.safe_load(fh)))
    return suites
