"""Trend of an error from its fitted exponential rate: converging, steady or diverging.

One rule for every caller (the run summary, the log check, the delay sweep): a rate
(1/s) above +`STEADY_RATE_PER_S` grows, below −`STEADY_RATE_PER_S` decays, and in
between the error neither grows nor decays (a noise floor or a sustained oscillation).
"""

from __future__ import annotations

from typing import Literal

__all__ = ["STEADY_RATE_PER_S", "Trend", "classify_trend"]

STEADY_RATE_PER_S = 1e-3  # |rate| below this (1/s): neither growing nor decaying

Trend = Literal["diverged", "diverging", "steady", "converging"]


def classify_trend(rate_per_s: float | None, *, diverged: bool = False) -> Trend | None:
    """The trend of an error whose exponential rate is rate_per_s (1/s).

    diverged: the run was stopped because the error blew up (the rate is then ignored).
    None when there is no rate and no divergence (too little signal to tell).
    """
    if diverged:
        return "diverged"
    if rate_per_s is None:
        return None
    if rate_per_s > STEADY_RATE_PER_S:
        return "diverging"
    if rate_per_s < -STEADY_RATE_PER_S:
        return "converging"
    return "steady"
