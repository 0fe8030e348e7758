"""tandem.sitl.sim.sweep: the plan of a delay sweep (no runs; the CLI tests run one)."""

from __future__ import annotations

import pytest

from tandem.sitl.scenario import ScenarioError, load_scenario
from tandem.sitl.sim.sweep import plan_sweep


def test_plan_without_noise_and_wind_runs_seed_1_only_with_landing_disabled():
    plan = plan_sweep(load_scenario("ideal-delay-1s"), [1.0, 1.5], 3, duration_s=40.0)
    assert plan.seeds == (1,)
    assert [(sc.delay_s, sc.seed) for sc in plan.scenarios] == [(1.0, 1), (1.5, 1)]
    for sc in plan.scenarios:
        assert sc.duration_s == 40.0
        assert sc.landing.trigger == "timed" and sc.landing.descent_time_s == 1e9


def test_plan_with_noise_runs_every_seed_delay_major():
    plan = plan_sweep(load_scenario("seed-delay-1s"), [1.0, 2.0], 2)
    assert plan.seeds == (1, 2)
    assert [(sc.delay_s, sc.seed) for sc in plan.scenarios] == [(1, 1), (1, 2), (2, 1), (2, 2)]


def test_plan_rejects_a_delay_the_scenario_rejects():
    with pytest.raises(ScenarioError):
        plan_sweep(load_scenario("ideal-delay-1s"), [0.0005], 1)
