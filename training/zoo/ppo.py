"""``-conf lexbus.training.zoo.ppo``: rl-zoo3 reads :data:`hyperparams`, the entries of
``training/zoo/ppo.yml`` (the same file as ``-conf training/zoo/ppo.yml``, found in an installed
package too)."""

from __future__ import annotations

from typing import Any

from lexbus.training.zoo import load_hyperparams


def __getattr__(name: str) -> Any:
    # a fresh dict at every access: rl-zoo3 deletes the keys it consumes
    if name == "hyperparams":
        return load_hyperparams("ppo")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
