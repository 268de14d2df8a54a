"""Argument types and input checks shared by the command lines (``lexbus bench|demo|video|...``).

Every bad command line ends the same way: one line naming the argument and the problem, exit
status 2 (argparse's usage error), nothing written. The types below turn a string into a checked
value or raise :class:`argparse.ArgumentTypeError`, which argparse reports that way;
:func:`user_errors` does the same for errors found after parsing (a suite file that does not
parse, an output folder that cannot be written).

This module imports nothing of lexbus, so that every part of the project may use it.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TypeVar

__all__ = [
    "bounded_int",
    "finite_float",
    "existing_file",
    "file_name",
    "nonnegative_int",
    "positive_float",
    "positive_int",
    "seed",
    "user_errors",
    "writable_dir",
    "writable_file",
]

_Number = TypeVar("_Number", int, float)


def _ranged(what: str, convert: Callable[[str], _Number], low: _Number | None,
            high: _Number | None, *, low_open: bool = False, show: str = "",
            span: str) -> Callable[[str], _Number]:
    """A parser of ``convert(text)`` in [low, high] (``(low, high]`` with ``low_open``; None:
    no bound at that end), the type's name the last word of ``what`` (``"an integer"``).

    ``convert`` raises ``ValueError`` for a text that is not ``what`` (reported so); a value
    outside the range is reported as ``format(value, show)`` and ``span``."""

    def parse(text: str) -> _Number:
        try:
            value = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        if ((low is not None and (value < low or (low_open and value == low)))
                or (high is not None and value > high)):
            raise argparse.ArgumentTypeError(f"{format(value, show)} is outside {span}")
        return value

    parse.__name__ = what.split()[-1]
    return parse


def bounded_int(low: int | None = None, high: int | None = None) -> Callable[[str], int]:
    """An integer in [low, high] (either end open when None)."""
    span = f"[{'-inf' if low is None else low}, {'inf' if high is None else high}]"
    return _ranged("an integer", int, low, high, span=span)


positive_int = bounded_int(1)
nonnegative_int = bounded_int(0)
#: a seed of numpy's ``np.random.default_rng`` / gymnasium's ``reset(seed=...)``
seed = bounded_int(0, 2**63 - 1)


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not finite")
    return value


def finite_float(low: float = -math.inf, high: float = math.inf,
                 *, low_open: bool = False) -> Callable[[str], float]:
    """A finite float in [low, high] (``(low, high]`` with ``low_open``)."""
    span = f"{'(' if low_open else '['}{low:g}, {high:g}]"
    return _ranged("a number", _finite, low, high, low_open=low_open, show="g", span=span)


positive_float = finite_float(0.0, low_open=True)


def existing_file(text: str) -> Path:
    """A path to a readable regular file."""
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{text!r}: no such file")
    if not os.access(path, os.R_OK):
        raise argparse.ArgumentTypeError(f"{text!r}: not readable")
    return path


def _nearest_existing(path: Path) -> Path:
    path = path.absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def writable_dir(text: str) -> Path:
    """A folder that exists and is writable, or that can be created (nothing is created here)."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} exists and is not a folder")
    base = _nearest_existing(path)
    try:  # a real probe: permissions bits do not tell for root or for special file systems
        if not base.is_dir():
            raise NotADirectoryError(str(base))
        with tempfile.TemporaryFile(dir=base):
            pass
    except OSError:
        raise argparse.ArgumentTypeError(f"{text!r}: cannot write in {str(base)!r}") from None
    return path


def writable_file(text: str) -> Path:
    """A file path whose folder exists or can be created, and that is not a folder itself."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a folder, not a file")
    if path.exists() and not os.access(path, os.W_OK):
        raise argparse.ArgumentTypeError(f"{text!r}: not writable")
    writable_dir(str(path.parent) if str(path.parent) else ".")
    return path


_FILE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+-]{0,127}")


def file_name(text: str) -> str:
    """A bare file name (letters, digits, ``._+-``; no folder, no ``..``)."""
    if not _FILE_NAME.fullmatch(text) or ".." in text:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a plain file name (letters, digits, '._+-', no '/' or '..')")
    return text


@contextmanager
def user_errors(parser: argparse.ArgumentParser,
                kinds: tuple[type[BaseException], ...] = (ValueError, OSError)) -> Iterator[None]:
    """Report ``kinds`` raised inside the block as a usage error of ``parser`` (exit status 2)."""
    try:
        yield
    except kinds as err:
        message = str(err) or type(err).__name__
        parser.error(" ".join(message.split()))
