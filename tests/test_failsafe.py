"""Radio impairments in lockstep and the controllers' radio-loss hold (issue 10 items 4, 5).

An outage of 3τ: both controllers hold (the quadrotor its position and altitude, the UGV
stops), resume when samples come back, and the quadrotor still lands; the same fates and
the same hold in the in-process engine and the lockstep SITL.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from tandem.analysis.logformat.schema import TOPICS
from tandem.comms.radio import DELIVERED, DROPPED, LATE, OUTAGE, Impairments
from tandem.sitl.scenario import ScenarioError, load_scenario, with_overrides
from tandem.sitl.sim.engine import run_inprocess
from tandem.vehicles.controller_api import FAILSAFE_HOLD, FAILSAFE_JOINT, FAILSAFE_RESUMING
from tandem.vehicles.controllers import FailsafeParams
from tests.test_cross_engine import compare_engines, run_log

FAILSAFE = TOPICS["/failsafe"].columns
QUAD, UGV = 1.0, 2.0  # /failsafe vehicle codes


def _scenario(tmp_path, radio: str, run: str = "", name: str = "impaired"):
    path = tmp_path / f"{name}.toml"
    path.write_text(
        f'name = "{name}"\n[run]\ndelay_s = 1\nseed = 1\n{run}\n'
        "[environment]\nnoise = true\nwind = true\ndrag = true\n"
        f"[radio]\n{radio}\n"
    )
    return load_scenario(path)


def _transitions(rows: np.ndarray, vehicle: float) -> list[tuple[float, int]]:
    mine = rows[rows[:, 1] == vehicle]
    return [(float(t), int(s)) for t, s in mine[:, :3][:, [0, 2]]]


@pytest.fixture(scope="module")
def outage_run(tmp_path_factory):
    """seed-delay-1s (noise, gusts, drag) with every sample stamped in [10 s, 13 s) lost."""
    sc = _scenario(tmp_path_factory.mktemp("outage"), "outages = [[10.0, 3.0]]",
                   "duration_s = 60.0")  # fmt: skip
    return run_inprocess(sc)


def test_an_outage_of_3_tau_holds_resumes_and_lands(outage_run):
    rec = outage_run
    sc = rec.scenario
    fs, tau, dtc = FailsafeParams(), sc.delay_s, sc.control_dt_s
    rows = rec.rows["/failsafe"]
    for vehicle in (QUAD, UGV):
        (t_hold, s1), (t_resume, s2), (t_joint, s3) = _transitions(rows, vehicle)
        assert (s1, s2, s3) == (FAILSAFE_HOLD, FAILSAFE_RESUMING, FAILSAFE_JOINT)
        # the last sample before the outage is stamped 10 s − Δt: hold once it is τ + grace old
        assert t_hold == pytest.approx(10.0 + tau + fs.grace_s, abs=1.5 * dtc)
        assert t_resume == pytest.approx(13.0 + tau, abs=0.5 * dtc)  # the first sample back
        assert t_joint == pytest.approx(t_resume + fs.blend_s, abs=1.5 * dtc)
    link = rec.rows["/radio/link"]
    assert np.sum(link[:, 4] == OUTAGE) == 2 * round(3.0 / dtc)  # both directions
    assert set(np.unique(link[:, 4])) == {DELIVERED, OUTAGE}
    # during the hold, after the blend: the UGV stands (v̄ = 0) and the quadrotor keeps
    # its altitude (the approach altitude, 5 m) within 1 cm
    t_hold, t_resume = rows[0, 0], rows[2, 0]
    ugv = rec.rows["/ugv/command"]
    held = (ugv[:, 0] >= t_hold + fs.blend_s) & (ugv[:, 0] < t_resume)
    assert held.sum() > 1.0 / dtc
    assert np.all(ugv[held][:, 3:5] == 0.0)
    quad = rec.rows["/quad/state"]
    held = (quad[:, 0] >= t_hold) & (quad[:, 0] < t_resume)
    assert np.all(np.abs(quad[held][:, 5] - 5.0) < 0.01)
    # and it lands afterwards, on the deck
    assert rec.touchdown_time_s is not None and rec.touchdown_time_s > t_resume
    assert not rec.below_deck_outside_footprint


def test_the_blends_bound_the_command_change_per_step(outage_run):
    """v1 changes per control step in the hold and the resume by at most the laws' own
    change plus their difference × Δt/blend_s: measured here against free flight."""
    rows = outage_run.rows
    t_hold, t_joint = rows["/failsafe"][0, 0], rows["/failsafe"][-1, 0]
    cmd = rows["/quad/command"]
    t = cmd[1:, 0]
    dv = np.abs(np.diff(cmd[:, TOPICS["/quad/command"].columns.index("v1")]))
    free = dv[(t > t_joint + 1.0) & (t < 45.0)].max()
    switching = dv[(t >= t_hold) & (t <= t_joint + 0.1)].max()
    assert switching < 3.0 * free, (switching, free)


def test_a_hold_during_the_descent_aborts_it_and_the_landing_comes_later(tmp_path):
    sc = _scenario(tmp_path, "outages = [[47.0, 2.0]]", "duration_s = 90.0")
    rec = run_inprocess(sc)
    landing = rec.rows["/landing"]
    t_hold = rec.rows["/failsafe"][0, 0]
    assert landing[0, 1] == 1 and landing[0, 0] < t_hold  # the descent had begun
    assert landing[1, 0] == t_hold and landing[1, 1] == 2  # aborted by the hold
    assert rec.touchdown_time_s is not None and not rec.below_deck_outside_footprint


def test_impairments_are_deterministic_and_seeded(tmp_path):
    base = _scenario(
        tmp_path, "loss = 0.2\njitter_s = 1.3", "duration_s = 8.0\ncontrol_rate_hz = 100"
    )
    a, b = run_inprocess(base), run_inprocess(base)
    c = run_inprocess(with_overrides(base, seed=2))
    np.testing.assert_array_equal(a.rows["/quad/state"], b.rows["/quad/state"])
    np.testing.assert_array_equal(a.rows["/radio/link"], b.rows["/radio/link"])
    assert not np.array_equal(a.rows["/radio/link"][:, 4], c.rows["/radio/link"][:, 4])
    status = a.rows["/radio/link"][:, 4]
    assert {DELIVERED, LATE, DROPPED} <= set(np.unique(status))
    assert 0.15 < np.mean(status == DROPPED) < 0.25
    # the samples used never go back in time, even when a late one comes after newer ones
    used = a.rows["/radio"]
    assert np.all(np.diff(used[:, 1]) >= 0.0) and np.all(np.diff(used[:, 3]) >= 0.0)
    assert np.all(used[:, 2] >= 1.0 - 1e-9) and np.all(used[:, 4] >= 1.0 - 1e-9)


def test_no_impairments_leaves_the_run_as_it_was(tmp_path):
    plain = load_scenario("seed-delay-1s")
    zero = with_overrides(plain, duration_s=5.0, radio=Impairments())
    a, b = run_inprocess(with_overrides(plain, duration_s=5.0)), run_inprocess(zero)
    for topic in ("/quad/state", "/ugv/state", "/radio"):
        np.testing.assert_array_equal(a.rows[topic], b.rows[topic])
    assert len(a.rows["/radio/link"]) == 0 and len(a.rows["/failsafe"]) == 0


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ("loss = 1.0", "radio: radio loss probability must be in [0, 1)"),
        ("jitter_s = -1.0", "radio: radio jitter_s must be finite and non-negative"),
        ("outages = [[5.0, 0.0]]", "radio outage length must be finite and > 0 s"),
        ("outages = [[5.0]]", "radio.outages[0]: expected a list of 2 numbers"),
        ("outages = 3", "radio.outages: expected a list of [start_s, length_s]"),
        ("burst = 1", "radio.burst: unknown key"),
    ],
)
def test_bad_radio_tables_are_named(tmp_path, table, message):
    with pytest.raises(ScenarioError, match=re.escape(message)):
        _scenario(tmp_path, table)


def _sorted(rows: dict) -> dict:
    """/failsafe rows by (t, vehicle): the two controllers' rows of one step come in
    either order from the SITL."""
    out = dict(rows)
    fs = rows["/failsafe"]
    out["/failsafe"] = fs[np.lexsort((fs[:, 1], fs[:, 0]))]
    return out


@pytest.mark.slow
def test_lockstep_sitl_loses_and_delays_what_the_inprocess_engine_does(tmp_path):
    """Loss, late samples (jitter beyond τ) and an outage: the same fates, the same
    holds and every topic within the engines' tolerance (float32 MAVLink states)."""
    path = tmp_path / "impaired.toml"
    path.write_text(
        'name = "impaired"\n[run]\ndelay_s = 1\nduration_s = 20.0\ncontrol_rate_hz = 100\n'
        "[environment]\nnoise = true\n"
        "[radio]\nloss = 0.05\njitter_s = 1.2\noutages = [[8.0, 3.0]]\n"
    )
    sitl = run_log(str(path), 20.0, tmp_path / "sitl")
    ref = run_log(str(path), 20.0, tmp_path / "inprocess", "--inprocess")
    compare_engines(_sorted(sitl.rows), _sorted(ref.rows))
    a, b = sitl.rows["/radio/link"], ref.rows["/radio/link"]
    a, b = a[np.lexsort((a[:, 1], a[:, 0]))], b[np.lexsort((b[:, 1], b[:, 0]))]
    cols = [0, 1, 2, 4]  # all but the wall time (NaN in process)
    np.testing.assert_array_equal(a[:, cols], b[:, cols])
    assert {DELIVERED, LATE, DROPPED, OUTAGE} == set(np.unique(a[:, 4]))
    assert len(sitl.rows["/failsafe"]) == 6
