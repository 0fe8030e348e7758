"""Shared fixtures: engine runs are cached per session (each takes seconds)."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from sitl.engine import run_inprocess
from sitl.scenario import load_scenario


@functools.cache
def cached_run(name: str, **changes):
    """The in-process run of a built-in scenario with dataclass field changes."""
    sc = load_scenario(name)
    if changes:
        sc = dataclasses.replace(sc, **changes)
    return run_inprocess(sc)


@pytest.fixture(scope="session")
def run_of():
    """Callable fixture: run_of(name, **changes) -> RunRecord (cached)."""
    return cached_run


def column(rec, topic: str, name: str) -> np.ndarray:
    """One column of a run's topic."""
    from analysis.logschema import TOPICS

    return rec.rows[topic][:, TOPICS[topic].columns.index(name)]
