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


def bounded_int(low: int | None = None, high: int | None = None) -> Callable[[str], int]:
    """An integer in [low, high] (either end open when None)."""
    span = f"[{'-inf' if low is None else low}, {'inf' if high is None else high}]"

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if (low is not None and value < low) or (high is not None and value > high):
            raise argparse.ArgumentTypeError(f"{value} is outside {span}")
        return value

    parse.__name__ = "integer"
    return parse


positive_int = bounded_int(1)
nonnegative_int = bounded_int(0)
#: a seed of numpy's ``np.random.default_rng`` / gymnasium's ``reset(seed=...)``
seed = bounded_int(0, 2**63 - 1)


def finite_float(low: float = -math.inf, high: float = math.inf,
                 *, low_open: bool = False) -> Callable[[str], float]:
    """A finite float in [low, high] (``(low, high]`` with ``low_open``)."""
    span = f"{'(' if low_open else '['}{low:g}, {high:g}]"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not finite")
        if value < low or value > high or (low_open and value == low):
            raise argparse.ArgumentTypeError(f"{value:g} is outside {span}")
        return value

    parse.__name__ = "number"
    return parse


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
