"""`tandem run --loss/--jitter/--outage`: both engines get the same impairments, and in the
SITL every process resolves them (the radio, the controllers, the recorder's metadata)."""

from __future__ import annotations

import numpy as np
import pytest

from tandem.comms.radio import DELIVERED, OUTAGE
from tandem.vehicles.controller_api import FAILSAFE_HOLD, FAILSAFE_JOINT, FAILSAFE_RESUMING
from tandem.vehicles.controllers import FailsafeParams
from tests.test_cross_engine import compare_engines, run_log
from tests.test_failsafe import QUAD, UGV, _sorted, _transitions


@pytest.mark.slow
def test_an_outage_on_the_command_line_is_the_same_in_both_engines(tmp_path):
    args = ("--outage", "5:3")
    sitl = run_log("seed-delay-1s", 20.0, tmp_path / "sitl", *args)
    ref = run_log("seed-delay-1s", 20.0, tmp_path / "inprocess", "--inprocess", *args)
    for log in (sitl, ref):  # the scenario every process resolved, as recorded
        assert log.scenario["radio"]["outages"] == [[5.0, 3.0]]
        assert log.scenario["radio"]["loss"] == 0.0
    a, b = _sorted(sitl.rows), _sorted(ref.rows)
    np.testing.assert_array_equal(a["/failsafe"], b["/failsafe"])
    compare_engines(a, b)  # every other topic within the engines' float32 tolerance
    fs, dtc = FailsafeParams(), 1.0 / ref.scenario["control_rate_hz"]
    for vehicle in (QUAD, UGV):
        (t_hold, s1), (t_resume, s2), (_, s3) = _transitions(b["/failsafe"], vehicle)
        assert (s1, s2, s3) == (FAILSAFE_HOLD, FAILSAFE_RESUMING, FAILSAFE_JOINT)
        assert t_hold == pytest.approx(5.0 + 1.0 + fs.grace_s, abs=1.5 * dtc)  # ≈ 6.25 s
        assert t_resume == pytest.approx(9.0, abs=0.5 * dtc)  # the first sample back, τ late
    la, lb = sitl.rows["/radio/link"], ref.rows["/radio/link"]
    la, lb = la[np.lexsort((la[:, 1], la[:, 0]))], lb[np.lexsort((lb[:, 1], lb[:, 0]))]
    cols = [0, 1, 2, 4]  # all but the wall time (NaN in process)
    np.testing.assert_array_equal(la[:, cols], lb[:, cols])
    assert set(np.unique(lb[:, 4])) == {DELIVERED, OUTAGE}


def test_every_process_of_the_table_resolves_the_same_impairments(tmp_path):
    from tandem.sitl.cli.main import build_parser
    from tandem.sitl.deploy.process_table import process_table
    from tandem.sitl.procs.options import SitlOptions, options_from_args

    opts = SitlOptions("seed-delay-1s", duration_s=20.0, loss=0.05, jitter_s=0.5,
                       outages=((5.0, 3.0), (12.0, 0.5)))  # fmt: skip
    # (no run id: options_from_args sets the process's key prefix, here pytest's)
    want = opts.resolve().radio
    assert (want.loss, want.jitter_s, want.outages) == (0.05, 0.5, ((5.0, 3.0), (12.0, 0.5)))
    parser = build_parser()
    for spec in process_table(opts, tmp_path):
        got = options_from_args(parser.parse_args([spec.name, *spec.args]))
        assert (got.loss, got.jitter_s, got.outages) == (opts.loss, opts.jitter_s, opts.outages)
        assert got.resolve().radio == want, spec.name
