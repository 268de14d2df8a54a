"""The checks of the settings dataclasses' ``__post_init__``, one rule for every part.

:func:`require_finite`: each named field is a finite real number (not a bool) above ``low``
(or at least ``low``); :func:`require_int`: each is a whole number (not a bool) of at least
``low``; :func:`require_choice`: a field is one of a few values. They raise ``ValueError``
naming the first field that is not, with the range (or the choices) and the value. They live at
the bottom layer, so that ``bus_env``, ``controllers``, ``training`` and ``evaluation`` share
them (docs/design.md, "Parts and dependencies"). A number's range check is the config
validator's own (:class:`lexbus.bus_env.config.Real`): one rule for config keys and parameters.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Sequence
from typing import Any

from lexbus.bus_env.config import Real

__all__ = ["require_choice", "require_finite", "require_int"]


def _label(obj: Any, label: str | None, name: str) -> str:
    return f"{type(obj).__name__}.{name}" if label is None else label.format(name=name)


def require_finite(obj: Any, names: Iterable[str], *, low: float = 0.0, strict: bool = True,
                   label: str | None = None, store: bool = False) -> None:
    """ValueError naming the first of the fields ``names`` of ``obj`` that is not a finite real
    number (a bool is not one) ``> low`` (``strict``) or ``>= low``.

    Args:
        label: how the message names a field, a format string of ``name`` (default
            ``"<class name>.{name}"``; e.g. ``"shield config '{name}'"``).
        store: write each checked field back as a Python float (``object.__setattr__``: frozen
            dataclasses too).
    """
    spec = Real(low, math.inf, open_low=strict)
    for name in names:
        value = spec.check_as(_label(obj, label, name), getattr(obj, name))
        if store:
            object.__setattr__(obj, name, value)


def require_int(obj: Any, names: Iterable[str], *, low: int = 0,
                label: str | None = None) -> None:
    """ValueError naming the first of the fields ``names`` of ``obj`` that is not an int (a
    bool is not one) ``>= low``; ``label`` as in :func:`require_finite`."""
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
            raise ValueError(f"{_label(obj, label, name)} must be an int >= {low}, "
                             f"got {value!r}")


def require_choice(obj: Any, name: str, choices: Sequence[Any], *,
                   label: str | None = None) -> None:
    """ValueError naming the field ``name`` of ``obj`` unless it is one of ``choices``;
    ``label`` as in :func:`require_finite`."""
    value = getattr(obj, name)
    if value not in choices:
        raise ValueError(f"{_label(obj, label, name)} must be one of {choices}, got {value!r}")
