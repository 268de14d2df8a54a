"""``lexbus.argtypes``: the command lines' argument types name the value and the problem."""

from __future__ import annotations

import argparse
import math

import pytest

from lexbus import argtypes as a


@pytest.mark.parametrize("parse, text, message", [
    (a.bounded_int(), "x", "'x' is not an integer"),
    (a.bounded_int(), "1.5", "'1.5' is not an integer"),
    (a.positive_int, "0", r"0 is outside [1, inf]"),
    (a.nonnegative_int, "-3", r"-3 is outside [0, inf]"),
    (a.bounded_int(None, 5), "6", r"6 is outside [-inf, 5]"),
    (a.seed, str(2**63), f"{2**63} is outside [0, {2**63 - 1}]"),
    (a.finite_float(), "abc", "'abc' is not a number"),
    (a.finite_float(), "nan", "'nan' is not finite"),
    (a.finite_float(), "-inf", "'-inf' is not finite"),
    (a.finite_float(0.0, 1.0), "1.5", "1.5 is outside [0, 1]"),
    (a.finite_float(-2.5, 1e300), "-3", "-3 is outside [-2.5, 1e+300]"),
    (a.positive_float, "0", "0 is outside (0, inf]"),
    (a.positive_float, "-0.0", "-0 is outside (0, inf]"),
])
def test_bad_values_are_argument_type_errors(parse, text: str, message: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError) as err:
        parse(text)
    assert str(err.value) == message


def test_good_values_and_names() -> None:
    assert a.bounded_int(-3, 3)("-3") == -3 and a.bounded_int(-3, 3)(" 3 ") == 3
    assert a.seed(str(2**63 - 1)) == 2**63 - 1 and isinstance(a.positive_int("7"), int)
    assert a.finite_float(0.0, 1.0)("0") == 0.0 and a.finite_float(0.0, 1.0)("1") == 1.0
    assert a.positive_float("1e-300") == 1e-300 and isinstance(a.positive_float("2"), float)
    assert a.finite_float()("1e308") == 1e308 and a.finite_float()("-0") == 0.0
    assert math.copysign(1.0, a.finite_float()("-0")) == -1.0
    # argparse names the type in its own messages
    assert a.positive_int.__name__ == "integer" and a.positive_float.__name__ == "number"


def test_argparse_reports_them_as_usage_errors(capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser(prog="p")
    parser.add_argument("--n", type=a.positive_int)
    with pytest.raises(SystemExit) as err:
        parser.parse_args(["--n", "0"])
    assert err.value.code == 2
    assert "argument --n: 0 is outside [1, inf]" in capsys.readouterr().err
