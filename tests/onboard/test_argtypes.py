"""The argparse types every command shares: bounds, non-finite numbers, one message each."""

from __future__ import annotations

import argparse

import pytest

from onboard.argtypes import non_negative_float, non_negative_int, positive_float, positive_int


@pytest.mark.parametrize("fn, text, want", [
    (positive_float, "0.5", 0.5), (non_negative_float, "0", 0.0),
    (non_negative_int, "0", 0), (positive_int, "3", 3),
])
def test_good_values_pass(fn, text, want):
    assert fn(text) == want


@pytest.mark.parametrize("fn, text, message", [
    (positive_float, "0", "must be > 0, got 0"),
    (positive_float, "-1e-9", "must be > 0"),
    (positive_float, "nan", "must be finite"),
    (positive_float, "inf", "must be finite"),
    (positive_float, "fast", "not a number: 'fast'"),
    (non_negative_float, "-0.1", "must be >= 0, got -0.1"),
    (non_negative_float, "-inf", "must be finite"),
    (non_negative_int, "-1", "must be >= 0, got -1"),
    (non_negative_int, "1.5", "not a whole number: '1.5'"),
    (positive_int, "0", "must be >= 1, got 0"),
])
def test_bad_values_name_the_problem(fn, text, message):
    with pytest.raises(argparse.ArgumentTypeError, match=message.replace(".", r"\.")):
        fn(text)
