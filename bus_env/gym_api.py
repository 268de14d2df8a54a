"""What Gymnasium hands BusDecel-v0 and BusTraffic-v0, checked the same way in both: the action,
the render mode and the env spec's ``max_episode_steps``.

The action is the normalised jerk u in [-1, 1]: the commanded jerk is u * ``max_jerk``
(m/s^3), held for one control period (eq. (2)).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec

_INF = math.inf
_REAL_KINDS = frozenset("iuf")  # numpy dtype kinds of real numbers (not bool, complex, object)


def read_action(action: Any) -> tuple[float, bool]:
    """``(u, clipped)``: the one real number of ``action`` (an array or a (nested) list of
    size 1, or a scalar) clipped to [-1, 1], and whether it had to be clipped.

    A ``TypeError`` if ``action`` is not a real number or an array of them (a str, None, a
    bool, a complex number, a dict, ...), a ``ValueError`` if it holds more or fewer than one
    number or a NaN or infinite one (also an int beyond the floats). Nothing else is raised.
    """
    try:
        u = action.item()  # numpy arrays and scalars (the common case: one float32)
    except Exception:  # noqa: BLE001  (no .item(), or not of size 1)
        u = _read_other(action)
    else:
        if type(u) is not float:
            u = _read_other(action)
    if u != u or u == _INF or u == -_INF:
        raise ValueError(f"action must be finite, got {action!r}")
    if u > 1.0:
        return 1.0, True
    if u < -1.0:
        return -1.0, True
    return u, False


def _type_error(action: Any) -> TypeError:
    return TypeError(f"action must be a real number or an array of one (the normalised jerk), "
                     f"got {action!r} of type {type(action).__name__}")


def _real(action: Any, value: Any) -> float:
    """``value`` (the one item of ``action``) as a float, if it is a real number."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise _type_error(action)
    try:
        return float(value)
    except OverflowError:  # an int beyond the floats: infinite for all purposes
        raise ValueError(f"action must be finite, got {action!r}") from None
    except (TypeError, ValueError):
        raise _type_error(action) from None


def _read_other(action: Any) -> float:
    """The slow path of :func:`read_action`: anything but a float array of size 1."""
    if isinstance(action, (str, bytes, dict, complex)) or action is None:
        raise _type_error(action)
    if isinstance(action, (numbers.Number, np.generic)):
        return _real(action, action.item() if isinstance(action, np.generic) else action)
    try:
        arr = np.asarray(action)
    except ValueError:  # ragged nested lists
        raise ValueError(f"action must hold exactly one number (the normalised jerk), "
                         f"got {action!r}") from None
    except Exception:  # noqa: BLE001
        raise _type_error(action) from None
    if arr.dtype.kind not in _REAL_KINDS and arr.dtype.kind != "O":
        raise _type_error(action)
    if arr.size != 1:
        raise ValueError(f"action must hold exactly one number (the normalised jerk), got "
                         f"{arr.size} in shape {arr.shape}: {action!r}")
    value = arr.reshape(-1)[0]
    if arr.dtype.kind == "O" and isinstance(value, (list, tuple, np.ndarray)):
        raise ValueError(f"action must hold exactly one number (the normalised jerk), "
                         f"got {action!r}")
    return _real(action, value.item() if isinstance(value, np.generic) else value)


def episode_steps(time_limit: float, dt: float) -> int:
    """Steps of an episode truncated at ``time_limit`` s with control period ``dt`` s: the
    first step that ends at or after it (at least one)."""
    return max(1, int(math.ceil(time_limit / dt - 1e-9)))


class EpisodeSpec:
    """Mixin of both envs: ``spec.max_episode_steps`` is the env's own ``max_episode_steps``,
    the most steps any episode of its configuration can last (the env truncates its episodes
    itself at their time limit, which can only be shorter), so that a gymnasium ``TimeLimit``
    built from the spec, and every wrapper reading it, never cuts an episode short.

    ``gym.make`` registers no ``max_episode_steps`` (it could not know the configured time
    limit and control period) and sets the env's ``spec``; this property hands it back with
    the env's value. An env made without ``gym.make`` has no spec (None), as in gymnasium.
    """

    max_episode_steps: int

    @property
    def spec(self) -> EnvSpec | None:
        spec = self.__dict__.get("_env_spec")
        n = self.__dict__.get("max_episode_steps")
        if spec is not None and n is not None and spec.max_episode_steps != n:
            spec = self.__dict__["_env_spec"] = dataclasses.replace(spec, max_episode_steps=n)
        return spec

    @spec.setter
    def spec(self, value: EnvSpec | None) -> None:
        self.__dict__["_env_spec"] = value


def check_render_mode(render_mode: str | None, modes: Sequence[str]) -> None:
    """A ``ValueError`` unless ``render_mode`` is None or one of ``modes``."""
    if render_mode is not None and render_mode not in modes:
        raise ValueError(f"render_mode must be one of {list(modes)}, got {render_mode!r}")


def warn_no_render_mode() -> None:
    """Gymnasium's warning for ``render()`` on an env made without a render mode."""
    gym.logger.warn("render() called without a render_mode; pass render_mode= to gym.make "
                    "(\"rgb_array\" or \"human\")")
