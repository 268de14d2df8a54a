"""lexbus: comfortable and safe decelerations for a self-driving transit bus.

One installed namespace (``docs/design.md``, "Layout"):

- :mod:`lexbus.bus_env`: the world, ``BusDecel-v0`` and ``BusTraffic-v0`` (Gymnasium);
- :mod:`lexbus.controllers`: the paper's lexicographic MPC (LexP (3), (8), (10)), the weighted
  QP (11), defensive driving (Sec. VII) and the MPC as a safety shield;
- :mod:`lexbus.training`: stable-baselines3 and imitation agents;
- :mod:`lexbus.evaluation`: suites, metrics, the benchmark and the paper's figures.

Importing :mod:`lexbus` registers ``BusDecel-v0`` and ``BusTraffic-v0``
(``gym.make("lexbus:BusDecel-v0")`` works without a prior import). The main objects are here
too, loaded on first use so that ``import lexbus`` stays light::

    from lexbus import LexMPC, WeightedMPC, MPCShield, DefensiveMPC, load_pretrained
"""

from __future__ import annotations

import importlib

import lexbus.bus_env  # noqa: F401  (registers BusDecel-v0 and BusTraffic-v0)

#: public name -> module that defines it (imported on first access)
_LAZY: dict[str, str] = {
    "BusParams": "lexbus.bus_env.params",
    "LexMPC": "lexbus.controllers.mpc",
    "WeightedMPC": "lexbus.controllers.weighted",
    "MPCShield": "lexbus.controllers.shield",
    "DefensiveMPC": "lexbus.controllers.defensive",
    "Plan": "lexbus.controllers.plan",
    "load_pretrained": "lexbus.training",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> object:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'lexbus' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_LAZY])
