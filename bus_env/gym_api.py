"""What Gymnasium hands BusDecel-v0 and BusTraffic-v0, checked the same way in both: the action
and the render mode.

The action is the normalised jerk u in [-1, 1]: the commanded jerk is u * ``max_jerk``
(m/s^3), held for one control period (eq. (2)).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

_INF = math.inf


def read_action(action: Any) -> tuple[float, bool]:
    """``(u, clipped)``: the one number of ``action`` (array, list or scalar) clipped to
    [-1, 1], and whether it had to be clipped. Anything but exactly one finite number is a
    ``ValueError``."""
    try:
        u = float(action.item())
    except AttributeError:
        arr = np.asarray(action, dtype=np.float64).reshape(-1)
        if arr.size != 1:
            raise ValueError(f"action must hold exactly one value, got {action!r}") from None
        u = float(arr[0])
    except (ValueError, TypeError):
        raise ValueError(f"action must hold exactly one number, got {action!r}") from None
    if u != u or u == _INF or u == -_INF:
        raise ValueError(f"action must be finite, got {action!r}")
    if u > 1.0:
        return 1.0, True
    if u < -1.0:
        return -1.0, True
    return u, False


def check_render_mode(render_mode: str | None, modes: Sequence[str]) -> None:
    """A ``ValueError`` unless ``render_mode`` is None or one of ``modes``."""
    if render_mode is not None and render_mode not in modes:
        raise ValueError(f"render_mode must be one of {list(modes)}, got {render_mode!r}")


def warn_no_render_mode() -> None:
    """Gymnasium's warning for ``render()`` on an env made without a render mode."""
    gym.logger.warn("render() called without a render_mode; pass render_mode= to gym.make "
                    "(\"rgb_array\" or \"human\")")
