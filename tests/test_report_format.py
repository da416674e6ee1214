"""Tests of the report numbers (fovden.report_format), shared by eval, the training record and log."""

from __future__ import annotations

import math

import pytest

from fovden import evaluate
from fovden.report_format import finite_mean, format_number
from fovden.train import trainer, validate


def test_finite_mean_skips_missing_values_and_inf_wins():
    assert finite_mean([1.0, None, 2.0, math.nan, 6.0]) == pytest.approx(3.0)
    assert finite_mean([1.0, math.inf, 3.0]) == math.inf
    assert finite_mean([]) is None and finite_mean([None, math.nan]) is None
    assert math.isnan(finite_mean([math.nan], empty=math.nan))


@pytest.mark.parametrize("v, digits, notation, text", [
    (None, 4, "f", "-"),
    (0.123456, 4, "f", "0.1235"),
    (0.0004567, 4, "f", "4.567e-04"),          # small errors keep their digits
    (0.0, 4, "f", "0.0000"),
    (27.5, 1, "f", "27.5"),
    (3, 4, "f", "3"),
    (math.inf, 4, "f", "inf"),
    (-math.inf, 3, "f", "-inf"),
    (math.nan, 4, "f", "nan"),
    (0.0004567, 4, "g", "0.0004567"),
    (27.43219, 4, "g", "27.43"),
    (123456789.0, 6, "g", "1.23457e+08"),
])
def test_format_number(v, digits, notation, text):
    assert format_number(v, digits, notation) == text


def test_each_report_prints_with_the_shared_rule():
    assert evaluate._fmt(0.0004567) == "4.567e-04" and evaluate._fmt(None) == "-"
    assert validate._fmt(27.43219) == "27.43" and validate._fmt(0.05300, 3) == "0.053"
    assert math.isnan(validate._mean([math.nan])) and validate._mean([1.0, 3.0]) == 2.0
    # log.csv: an empty cell for a missing value, a NaN loss stays readable as a float
    assert trainer._csv_cell(None) == "" and trainer._csv_cell(0.1234567) == "0.123457"
    assert math.isnan(float(trainer._csv_cell(math.nan))) and trainer._csv_cell(7) == "7"
