"""``-conf lexbus.training.zoo.td3``: rl-zoo3 reads :data:`hyperparams`, the entries of
``training/zoo/td3.yml`` (the same file as ``-conf training/zoo/td3.yml``, found in an installed
package too)."""

from __future__ import annotations

from typing import Any

from lexbus.training.zoo import load_hyperparams


def __getattr__(name: str) -> Any:
    # a fresh dict at every access: rl-zoo3 deletes the keys it consumes
    if name == "hyperparams":
        return load_hyperparams("td3")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
