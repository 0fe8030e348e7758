"""tandem.analysis.trend and tandem.analysis.textfmt: the one trend rule and number format."""

from __future__ import annotations

import math

import pytest

from tandem.analysis.textfmt import fmt_list, fmt_value
from tandem.analysis.trend import STEADY_RATE_PER_S, classify_trend


@pytest.mark.parametrize(
    ("rate", "diverged", "trend"),
    [
        (None, False, None),
        (None, True, "diverged"),
        (1.0, True, "diverged"),
        (-1.0, True, "diverged"),
        (2 * STEADY_RATE_PER_S, False, "diverging"),
        (-2 * STEADY_RATE_PER_S, False, "converging"),
        (0.5 * STEADY_RATE_PER_S, False, "steady"),
        (-0.5 * STEADY_RATE_PER_S, False, "steady"),
        (STEADY_RATE_PER_S, False, "steady"),  # the band's edges are steady
        (-STEADY_RATE_PER_S, False, "steady"),
    ],
)
def test_classify_trend(rate, diverged, trend):
    assert classify_trend(rate, diverged=diverged) == trend


@pytest.mark.parametrize(
    ("value", "text"),
    [
        (None, "—"),
        (True, "yes"),
        (False, "no"),
        (3, "3"),
        (1.0, "1"),
        (math.pi, "3.14159"),
        (-1234567.0, "-1.23457e+06"),
        (math.inf, "∞"),
        (complex(-1, 0), "-1"),
        (complex(-1, 2), "-1+2j"),
        (complex(-0.5, -1.25), "-0.5-1.25j"),
        ("text", "text"),
    ],
)
def test_fmt_value(value, text):
    assert fmt_value(value) == text


def test_fmt_value_reads_back_as_the_cli_reads_poles():
    z = complex(-1.5, 2.25)
    assert complex(fmt_value(z)) == z


def test_fmt_list():
    assert fmt_list([-1.0, complex(-2, 1), 3]) == "-1, -2+1j, 3"
    assert fmt_list([]) == ""
