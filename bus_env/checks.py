"""The checks of the settings dataclasses' ``__post_init__``, one rule for every part.

:class:`Checked`: a dataclass whose fields carry their range (``spec_field(default, spec)``, e.g.
``spec_field(1.0, POSITIVE)`` or ``spec_field(12.0, Real(1.0, 30.0, "m"))``) is checked field by
field when it is made; :func:`require_finite`: each named field is a finite real number (not a
bool) above ``low`` (or at least ``low``); :func:`require_int`: each is a whole number (not a
bool) of at least ``low``; :func:`require_choice`: a field is one of a few values. They raise
``ValueError`` naming the first field that is not, with the range (or the choices) and the
value. They live at the bottom layer, so that ``bus_env``, ``controllers``, ``training`` and
``evaluation`` share them (docs/design.md, "Parts and dependencies"). A number's range check is
the config validator's own (:class:`lexbus.bus_env.config.Real`): one rule for config keys and
parameters.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Sequence
from typing import Any, ClassVar

import numpy as np

from lexbus.bus_env.config import (
    NONNEGATIVE,
    POSITIVE,
    Real,
    checked_fields,
    field_specs,
    spec_field,
)

__all__ = ["NONNEGATIVE", "POSITIVE", "Checked", "require_choice", "require_finite",
           "require_int", "spec_field"]


def _label(obj: Any, label: str | None, name: str) -> str:
    return f"{type(obj).__name__}.{name}" if label is None else label.format(name=name)


class Checked:
    """Validation of a (frozen) dataclass of settings whose fields carry their spec
    (:func:`~lexbus.bus_env.config.spec_field`).

    When an instance is made, every such field is checked by its spec, in field order, and the
    first that fails raises the spec's ``ValueError`` naming ``<class>.<field>`` (each end of a
    pair ``<class>.<field>[0]``) and the range, e.g. ``BusParams.mass must be in [100, 1e+06]
    kg, got 0``; values are stored as given. Fields without a spec, and rules between fields,
    are the class's own: its ``__post_init__`` calls ``super().__post_init__()`` first.
    """

    #: False: a number (each end of a pair) must be a Python int or float (``np.float64`` is
    #: one); other numpy scalars are refused.
    numpy_numbers: ClassVar[bool] = True

    def __post_init__(self) -> None:
        cls = type(self).__name__

        def key(name: str) -> str:
            return f"{cls}.{name}"

        if not self.numpy_numbers:
            for name in field_specs(type(self)):
                _require_python_numbers(key(name), getattr(self, name))
        checked_fields(self, key=key)


def _require_python_numbers(label: str, value: Any) -> None:
    for v in value if isinstance(value, (tuple, list)) else (value,):
        if isinstance(v, np.generic) and not isinstance(v, (int, float)):
            raise ValueError(f"{label} must be a Python number, got {value!r}")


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
