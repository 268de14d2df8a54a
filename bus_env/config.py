"""Validation of the envs' configuration dicts, driven by tables of key -> spec.

A *spec* checks one value and names the key and the allowed range in its ``ValueError``::

    DT = Real(0.0, 1.0, "s", open_low=True)
    DT.check("dt", 0.0)    # ValueError: config['dt'] must be in (0, 1] s, got 0.0

:func:`check_table` applies a table ``{key: spec}`` to a config dict (dotted keys reach into
nested dicts, ``"render.width"``). :class:`Section` does the same for a frozen dataclass whose
fields carry their spec (:func:`spec_field`): the spawn models, the reward weights; the
parameter dataclasses (``BusParams``, ...) check theirs the same way, named ``<class>.<field>``
(:class:`lexbus.bus_env.checks.Checked`). Every spec's ``check`` takes an optional ``key``, the
function that turns the name into the label of its messages (default ``config['<name>']``).
:func:`merge` lays a user's config over the defaults, where an unknown key is a ``ValueError``
naming it.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import field, fields
from typing import Any, ClassVar, NamedTuple, Protocol

import numpy as np

INF = math.inf

_NUMBER_TYPES = (int, float, np.integer, np.floating)


def _key(name: str) -> str:
    return f"config['{name}']"


def _fmt(x: float) -> str:
    return f"{x:g}"


#: How a spec's messages name a value: ``key(name)``, by default ``config['<name>']``.
Key = Callable[[str], str]


class Spec(Protocol):
    """Checks one config value: returns it normalised or raises a ``ValueError`` naming it
    (``key(name)``).

    The specs below are immutable (named tuples of their parameters)."""

    def check(self, name: str, value: Any, key: Key = _key) -> Any: ...


class Real(NamedTuple):
    """A real number in [lo, hi] (``open_low``: (lo, hi]), in SI ``unit``.

    ``inf_ok`` also admits +inf ("forever"); ``whole`` admits whole numbers only (counts).
    ``check`` returns the value as a Python float.
    """

    lo: float
    hi: float
    unit: str = ""
    open_low: bool = False
    inf_ok: bool = False
    whole: bool = False

    def describe(self) -> str:
        """The range as text, e.g. ``"(0, 1] s"``."""
        close = ")" if self.hi == INF and not self.inf_ok else "]"
        text = f"{'(' if self.open_low else '['}{_fmt(self.lo)}, {_fmt(self.hi)}{close}"
        if self.unit:
            text += f" {self.unit}"
        if self.inf_ok:
            text += " or inf"
        return text

    def check(self, name: str, value: Any, key: Key = _key) -> float:
        return self.check_as(key(name), value)

    def check_as(self, label: str, value: Any) -> float:
        """:meth:`check` with the value named ``label`` in the message (e.g. a dataclass's
        ``"BusParams.mass"``)."""
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, _NUMBER_TYPES):
            raise ValueError(f"{label} must be a number in {self.describe()}, got {value!r}")
        try:
            v = float(value)
        except OverflowError:  # an int beyond the floats (10**400)
            raise ValueError(f"{label} must be in {self.describe()}, got {value!r}") from None
        if v == INF and self.inf_ok:
            return v
        if not math.isfinite(v):
            raise ValueError(f"{label} must be finite, in {self.describe()}, got {value!r}")
        if v < self.lo or v > self.hi or (self.open_low and v == self.lo):
            raise ValueError(f"{label} must be in {self.describe()}, got {value!r}")
        if self.whole and v != int(v):
            raise ValueError(f"{label} must be a whole number in {self.describe()}, "
                             f"got {value!r}")
        return v


#: A probability in [0, 1].
PROBABILITY = Real(0.0, 1.0)
#: A finite real number > 0.
POSITIVE = Real(0.0, INF, open_low=True)
#: A finite real number >= 0.
NONNEGATIVE = Real(0.0, INF)


class Integer(NamedTuple):
    """A Python int in [lo, hi] (not a bool), in ``unit``."""

    lo: int
    hi: int
    unit: str = ""

    def check(self, name: str, value: Any, key: Key = _key) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or not self.lo <= value <= self.hi:
            unit = f" {self.unit}" if self.unit else ""
            raise ValueError(f"{key(name)} must be an int in [{self.lo}, {self.hi}]{unit}, "
                             f"got {value!r}")
        return value


class Flag(NamedTuple):
    """A bool; ``none_ok`` also admits None."""

    none_ok: bool = False

    def check(self, name: str, value: Any, key: Key = _key) -> bool | None:
        if value is None and self.none_ok:
            return None
        if not isinstance(value, bool):
            what = "a bool or None" if self.none_ok else "a bool"
            raise ValueError(f"{key(name)} must be {what}, got {value!r}")
        return value


class Choice(NamedTuple):
    """One of ``options``; ``none_ok`` also admits None."""

    options: tuple[str, ...]
    none_ok: bool = False

    def check(self, name: str, value: Any, key: Key = _key) -> Any:
        if value is None and self.none_ok:
            return None
        if not isinstance(value, str) or value not in self.options:
            raise ValueError(f"{key(name)}: unknown value {value!r}; valid: "
                             f"{', '.join(self.options)}")
        return value


class Optional(NamedTuple):
    """None or a value checked by ``spec``."""

    spec: Spec

    def check(self, name: str, value: Any, key: Key = _key) -> Any:
        return None if value is None else self.spec.check(name, value, key)


class Pair(NamedTuple):
    """A ``[low, high]`` pair of ``item`` values with low <= high, returned as a tuple; a single
    number means ``[x, x]`` (unless not ``single``)."""

    item: Real
    single: bool = True

    def check(self, name: str, value: Any, key: Key = _key) -> tuple[float, float]:
        if (self.single and isinstance(value, _NUMBER_TYPES)
                and not isinstance(value, (bool, np.bool_))):
            value = (value, value)
        if not isinstance(value, (list, tuple)) or len(value) != 2:
            raise ValueError(f"{key(name)} must be a [low, high] pair in "
                             f"{self.item.describe()}, got {value!r}")
        lo = self.item.check(f"{name}[0]", value[0], key)
        hi = self.item.check(f"{name}[1]", value[1], key)
        if lo > hi:
            raise ValueError(f"{key(name)} must have low <= high, got {value!r}")
        return (lo, hi)


class Vector(NamedTuple):
    """A list of ``item`` values: exactly ``length`` of them, or at least ``min_length``;
    ``increasing``: strictly increasing. Returned as a list of floats."""

    item: Real
    length: int | None = None
    min_length: int = 0
    increasing: bool = False

    def check(self, name: str, value: Any, key: Key = _key) -> list[float]:
        n = len(value) if isinstance(value, (list, tuple)) else -1
        if n < 0 or (self.length is not None and n != self.length) or n < self.min_length:
            size = (f"{self.length}" if self.length is not None
                    else f">= {self.min_length}")
            raise ValueError(f"{key(name)} must be a list of {size} values in "
                             f"{self.item.describe()}, got {value!r}")
        out = [self.item.check(f"{name}[{i}]", v, key) for i, v in enumerate(value)]
        if self.increasing and any(b <= a for a, b in zip(out, out[1:], strict=False)):
            raise ValueError(f"{key(name)} must increase strictly, got {value!r}")
        return out


def lookup(cfg: Mapping[str, Any], key: str) -> Any:
    """``cfg[a][b]`` for the dotted key ``"a.b"``."""
    value: Any = cfg
    for part in key.split("."):
        value = value[part]
    return value


def check_table(cfg: Mapping[str, Any], table: Mapping[str, Spec]) -> dict[str, Any]:
    """Check every key of ``table`` in ``cfg``; return ``{key: checked value}``."""
    return {key: spec.check(key, lookup(cfg, key)) for key, spec in table.items()}


# ---------------------------------------------------------------------------- dataclasses
def spec_field(default: Any, spec: Spec) -> Any:
    """A dataclass field with its default and the spec that checks it (:class:`Section`,
    :class:`lexbus.bus_env.checks.Checked`)."""
    return field(default=default, metadata={"spec": spec})


def field_specs(cls: type) -> dict[str, Spec]:
    """``{field: spec}`` of the :func:`spec_field`\\ s of the dataclass ``cls``."""
    return {f.name: f.metadata["spec"] for f in fields(cls) if "spec" in f.metadata}


def checked_fields(obj: Any, prefix: str = "", key: Key = _key) -> list[tuple[str, Spec, Any]]:
    """``(field, spec, checked value)`` of each :func:`spec_field` of the dataclass instance
    ``obj``, checked by its spec in field order (named ``prefix + field``, labelled by ``key``):
    the first that fails raises its ``ValueError``."""
    return [(name, spec, spec.check(prefix + name, getattr(obj, name), key))
            for name, spec in field_specs(type(obj)).items()]


class Section:
    """Validation of a frozen dataclass whose fields are :func:`spec_field`\\ s.

    Every field is checked by its spec when the instance is made, with the name
    ``<prefix>.<field>``; ``[low, high]`` ranges (:class:`Pair`) are stored as tuples of
    floats, every other value as given.
    """

    prefix: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for name, spec, checked in checked_fields(self, f"{self.prefix}."):
            if isinstance(spec, Pair):
                object.__setattr__(self, name, checked)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> Any:
        """An instance from a dict of some of its fields (unknown ones are a ValueError)."""
        return build_dataclass(cls.prefix, {} if data is None else data, cls)

    def as_dict(self) -> dict[str, Any]:
        """The fields as a config dict (tuples as lists)."""
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
                for f in fields(self)}  # type: ignore[arg-type]


def build_dataclass(name: str, value: Any, cls: type, *, lists_as_tuples: bool = False) -> Any:
    """``cls(**value)`` from a dict of its fields, or ``value`` itself if it is a ``cls``.

    Unknown fields are a ``ValueError`` naming them (``name.field``), and so are the errors of
    the dataclass's own validation (prefixed with the key unless ``cls`` is a :class:`Section`,
    whose errors name it already). ``lists_as_tuples``: list values become tuples.
    """
    if isinstance(value, cls):
        return value
    if not isinstance(value, Mapping):
        raise ValueError(f"{_key(name)} must be a dict, got {value!r}")
    known = {f.name for f in fields(cls)}
    for key in value:
        if key not in known:
            raise ValueError(f"unknown config key '{name}.{key}'; valid: "
                             f"{', '.join(sorted(known))}")
    kw = {k: (tuple(v) if lists_as_tuples and isinstance(v, list) else v)
          for k, v in value.items()}
    try:
        return cls(**kw)
    except ValueError as err:
        if issubclass(cls, Section):
            raise
        raise ValueError(f"{_key(name)}: {err}") from None
    except TypeError as err:
        raise ValueError(f"{_key(name)}: {err}") from None


def merge(base: Mapping[str, Any], update: Mapping[str, Any],
          open_keys: Sequence[str] = (), path: str = "") -> dict[str, Any]:
    """``update`` merged into a deep copy of ``base`` (nested dicts merged key by key).

    A key of ``update`` that ``base`` lacks is a ``ValueError`` naming it, except inside the
    top-level ``open_keys``: their dicts are checked by their own dataclasses.
    """
    out = copy.deepcopy(dict(base))
    if not isinstance(update, Mapping):
        raise ValueError(f"{_key(path) if path else 'config'} must be a dict, got {update!r}")
    for key, value in update.items():
        name = f"{path}.{key}" if path else str(key)
        if key not in out:
            raise ValueError(f"unknown config key '{name}'; valid: {', '.join(sorted(out))}")
        if not path and key in open_keys:
            if isinstance(value, Mapping) and isinstance(out[key], Mapping):
                merged = dict(out[key])
                merged.update(value)
                out[key] = merged
            else:
                out[key] = copy.deepcopy(value)
        elif isinstance(out[key], dict):
            out[key] = merge(out[key], value, open_keys, name)
        else:
            out[key] = copy.deepcopy(value)
    return out
