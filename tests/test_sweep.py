"""tandem.sitl.sim.sweep: the plan, the tail class of known cases, the table, the limits.

Engine runs are short (40 s at a fast design whose period is 7–8 s); the 600 s drag-only
limit cycle at τ = 7 s is tests/test_trend.py's. Dask is tests/test_sweep_dask.py's.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tandem.sitl.scenario import ScenarioError, load_scenario
from tandem.sitl.sim.sweep import (
    JOB_FIELDS,
    Design,
    JobTable,
    SweepError,
    aggregate,
    empirical_limits,
    job_key,
    plan_sweep,
    run_jobs_serial,
    tail_class,
)
from tandem.vehicles.design import lqr_design

FAST_K = tuple(tuple(float(v) for v in r) for r in lqr_design([1, 1, 1, 1], [1, 1]).gain)
FAST = Design("fast", FAST_K)  # margin 1.51 s; period 7.7 s at τ = 0.5 s, 7.1 s at 1.8 s


def test_plan_without_noise_and_wind_runs_seed_1_only_with_landing_disabled():
    plan = plan_sweep(load_scenario("ideal-delay-1s"), [1.0, 1.5], 3, duration_s=40.0)
    assert plan.seeds == (1,)
    assert [(sc.delay_s, sc.seed) for sc in plan.scenarios] == [(1.0, 1), (1.5, 1)]
    for job in plan.jobs:
        assert job.scenario.duration_s == job.landing_scenario.duration_s == 40.0
        assert job.scenario.landing.trigger == "timed"
        assert job.scenario.landing.descent_time_s == 1e9
        assert job.landing_scenario.landing == load_scenario("ideal-delay-1s").landing
        assert job.predicted["predicted_margin_s"] == pytest.approx(6.6445, abs=1e-3)


def test_plan_is_design_major_then_wind_delay_seed_and_keys_differ():
    plan = plan_sweep(load_scenario("seed-delay-1s"), [1.0, 2.0], 2, 30.0,
                      designs=[Design("scenario"), FAST], winds_mps=[0.0, 3.0])  # fmt: skip
    got = [(j.design, j.wind_w20_mps, j.scenario.delay_s, j.scenario.seed) for j in plan.jobs]
    assert got[:4] == [("scenario", 0.0, 1.0, 1), ("scenario", 0.0, 1.0, 2),
                       ("scenario", 0.0, 2.0, 1), ("scenario", 0.0, 2.0, 2)]  # fmt: skip
    assert got[-1] == ("fast", 3.0, 2.0, 2) and len(got) == 16
    assert len({j.key for j in plan.jobs}) == 16
    wind3 = [j for j in plan.jobs if j.wind_w20_mps == 3.0]
    assert all(j.scenario.wind_on and j.scenario.wind.w20_mps == 3.0 for j in wind3)
    assert not any(j.scenario.wind_on for j in plan.jobs if j.wind_w20_mps == 0.0)
    assert plan.jobs[-1].scenario.design.gain.tolist() == [list(r) for r in FAST_K]


def test_plan_rejects_a_delay_the_scenario_rejects_and_empty_axes():
    with pytest.raises(ScenarioError):
        plan_sweep(load_scenario("ideal-delay-1s"), [0.0005], 1)
    with pytest.raises(SweepError):
        plan_sweep(load_scenario("ideal-delay-1s"), [], 1)
    with pytest.raises(SweepError):
        plan_sweep(load_scenario("ideal-delay-1s"), [1.0], 1, designs=[FAST, FAST])


# ------------------------------------------------------------------ tail class

DT = 0.001


def _signal(envelope, period=35.253, t_end=300.0):
    t = np.arange(0.0, t_end + DT / 2, DT)
    return t, np.abs(envelope(t) * np.cos(2 * np.pi * t / period))


def test_a_limit_cycle_is_bounded_with_its_amplitude_at_a_window_off_the_sample_grid():
    """A period that is no whole number of steps (35.253 s at 1 ms)."""
    t, e = _signal(lambda t: 1.6 + 3.0 * np.exp(-t / 20.0))
    got = tail_class(t, e, period_s=35.253, transient_s=30.0)
    assert got["tail_class"] == "bounded" and not got["noise_floor"]
    assert got["tail_amplitude_m"] == pytest.approx(1.6, rel=1e-3)
    assert abs(got["tail_rate_per_s"]) < 1e-3
    assert got["tail_window_s"] == pytest.approx(35.253)
    assert 30.0 < got["tail_start_s"] <= 300.0 - 3 * 35.253 + 0.01
    assert got["rms_wander_m"] == pytest.approx(1.6 / math.sqrt(2), rel=0.02)


def test_decay_growth_divergence_and_a_short_tail():
    t, e = _signal(lambda t: 5.0 * np.exp(-0.01 * t))
    got = tail_class(t, e, period_s=35.253, transient_s=30.0)
    assert got["tail_class"] == "converging"
    assert got["tail_rate_per_s"] == pytest.approx(-0.01, rel=0.05)
    t, e = _signal(lambda t: 0.1 * np.exp(0.01 * t))
    assert tail_class(t, e, period_s=35.253, transient_s=30.0)["tail_class"] == ("diverging")
    assert (
        tail_class(t, e, period_s=35.253, transient_s=30.0, diverged=True)["tail_class"]
        == "diverged"
    )
    short = tail_class(t, e, period_s=100.0, transient_s=30.0)
    assert short["tail_class"] == "undetermined" and short["tail_rate_per_s"] is None


def test_a_noise_floor_converges_inside_the_margin_and_is_a_limit_cycle_beyond_it():
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 300.0 + DT / 2, DT)
    e = np.abs(0.2 * np.cos(2 * np.pi * t / 35.253) + 0.05 * rng.standard_normal(t.size))
    kw = {"period_s": 35.253, "transient_s": 30.0, "noisy": True}
    floor = tail_class(t, e, **kw, predicted_stable=True, predicted_wander_m=0.1)
    assert floor["tail_class"] == "converging" and floor["noise_floor"]
    beyond = tail_class(t, e, **kw, predicted_stable=False, predicted_wander_m=None)
    assert beyond["tail_class"] == "bounded" and not beyond["noise_floor"]
    big = tail_class(t, e, **kw, predicted_stable=True, predicted_wander_m=0.01)
    assert big["tail_class"] == "bounded"  # 14 × the predicted wander: not a noise floor


def test_engine_runs_of_known_class_converge_below_and_diverge_beyond_the_margin():
    """The fast design (margin 1.51 s), no noise, no drag, 40 s: at τ = 0.5 s it converges
    and lands; at 1.8 s the error grows (+0.075 /s predicted) and it never lands."""
    plan = plan_sweep(load_scenario("ideal-delay-1s"), [0.5, 1.8], 1, 40.0, designs=[FAST])
    low, high = list(run_jobs_serial(plan.jobs))
    assert low["tail_class"] == "converging" and low["landing_success"] and low["landed"]
    assert 5.0 < low["time_to_land_s"] < 40.0
    assert low["tail_rate_per_s"] == pytest.approx(low["predicted_real_part_per_s"], rel=0.05)
    assert high["tail_class"] == "diverging" and not high["landed"]
    assert not high["landing_success"] and high["time_to_land_s"] is None
    assert 0.5 < high["tail_rate_per_s"] / high["predicted_real_part_per_s"] < 2.0  # 4 windows
    assert set(low) == set(JOB_FIELDS)


# ------------------------------------------------------------ table and limits


def _row(delay, seed, cls, *, design="d", amp=None, landed=True, t_land=20.0, rms=0.1):
    row = dict.fromkeys(JOB_FIELDS)
    row.update(scenario="s", design=design, design_id="abc", wind_w20_mps=0.0,
               delay_s=delay, seed=seed, duration_s=100.0, tail_class=cls,
               tail_amplitude_m=amp, noise_floor=False, landed=landed,
               landing_success=landed, time_to_land_s=t_land if landed else None,
               rms_wander_m=rms, tail_rate_per_s=-0.01, predicted_margin_s=6.6,
               predicted_real_part_per_s=-0.01, predicted_frequency_rad_s=0.2,
               predicted_stable=delay < 6.6,
               diverged=cls == "diverged")  # fmt: skip
    return row


def test_aggregate_takes_the_worst_class_and_the_limits_tell_bounded_from_converging():
    rows = [_row(5.0, 1, "converging", t_land=10.0), _row(5.0, 2, "converging", t_land=30.0),
            _row(6.0, 1, "converging"), _row(6.0, 2, "bounded", amp=1.6, landed=False),
            _row(7.0, 1, "bounded", amp=2.0), _row(7.0, 2, "bounded", amp=2.5),
            _row(8.0, 1, "diverging"), _row(8.0, 2, "bounded", amp=3.0)]  # fmt: skip
    s = aggregate(rows)
    assert [x["delay_s"] for x in s] == [5.0, 6.0, 7.0, 8.0]
    assert [x["tail_class"] for x in s] == ["converging", "bounded", "bounded", "diverging"]
    assert s[0]["time_to_land_median_s"] == 20.0 and s[0]["time_to_land_max_s"] == 30.0
    assert s[1]["landing_success_rate"] == 0.5 and s[1]["bounded_amplitude_m"] == 1.6
    assert s[2]["bounded_amplitude_m"] == 2.5
    assert s[3]["bounded_amplitude_m"] == 3.0  # worst is diverging; the amplitude is seed 2's
    (lim,) = empirical_limits(s)
    assert (lim.converging_s, lim.first_not_converging_s) == (5.0, 6.0)
    assert (lim.bounded_s, lim.first_unbounded_s) == (7.0, 8.0)


def test_the_table_reads_back_what_it_wrote_and_drops_a_cut_last_line(tmp_path):
    path = tmp_path / "sweep.csv"
    table = JobTable(path)
    rows = [_row(5.0, 1, "converging"), _row(6.0, 1, "bounded", amp=1.6, landed=False)]
    for r in rows:
        table.append(r)
    back = JobTable(path).rows
    assert [back[job_key(r)] for r in rows] == rows
    with open(path, "a") as f:
        f.write("s,d,abc,0.0,7.0,1,100.0,conv")  # a kill in the middle of a write
    again = JobTable(path)
    assert list(again.rows) == [job_key(r) for r in rows]
    assert path.read_text().endswith("\n") and len(path.read_text().splitlines()) == 3


def test_a_table_of_another_version_is_refused(tmp_path):
    (tmp_path / "sweep.csv").write_text("delay_s,seed\n1,1\n")
    with pytest.raises(SweepError):
        JobTable(tmp_path / "sweep.csv")
