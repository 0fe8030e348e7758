"""`tandem check`, `tandem log info/export`, `tandem sweep`: exit statuses and outputs."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest

from tandem.analysis.logformat.schema import TOPICS
from tandem.sitl.cli.log import parse_delays
from tandem.sitl.cli.main import main
from tandem.sitl.sim.sweep import JOB_FIELDS, empirical_limit
from tests.test_logread import forged_log, ideal_log, truncated_log


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_check_consistent_exits_0_with_json(capsys):
    code, out, _ = _run(capsys, "check", str(ideal_log()), "--json")
    assert code == 0
    d = json.loads(out)
    assert d["verdict"] == "consistent"
    assert d["reasons"] == []
    assert d["predicted"]["stable"] is True
    assert d["predicted"]["delay_margin_s"] == pytest.approx(6.6445, abs=1e-4)
    assert d["observed"]["delay_s"]["max"] == pytest.approx(1.0)
    assert d["observed"]["landed"] is True
    assert d["truncated"] is False
    assert d["log_state"] == "complete" and d["damage"] == []


def test_check_forged_delay_exits_1_and_names_the_delay(capsys):
    code, out, _ = _run(capsys, "check", str(forged_log()))
    assert code == 1
    assert "inconsistent" in out
    assert "radio delay" in out and "τ = 1 s" in out


def test_check_report_writes_figures_and_html(capsys, tmp_path):
    code, out, _ = _run(capsys, "check", str(truncated_log()), "--report", str(tmp_path / "r"))
    assert code in (0, 1)
    assert "truncated" in out
    names = {p.name for p in (tmp_path / "r").iterdir()}
    assert {
        "error_envelope.png",
        "delay_histogram.png",
        "ground_tracks.png",
        "quad_position.png",
        "report.html",
    } <= names
    page = (tmp_path / "r" / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 5
    assert "delay margin" in page


@pytest.mark.parametrize("case", ["missing", "not_mcap", "no_metadata", "folder"])
def test_bad_input_exits_2_with_one_line(capsys, tmp_path, case):
    path = tmp_path / "x.mcap"
    if case == "not_mcap":
        path.write_text("hello")
    elif case == "no_metadata":
        path.write_bytes(ideal_log().read_bytes()[:3000])
    elif case == "folder":
        path = tmp_path
    for argv in (["check", str(path)], ["log", "info", str(path)]):
        code, _, err = _run(capsys, *argv)
        assert code == 2, (argv, err)
        assert len(err.strip().splitlines()) == 1 and "error" in err
        assert "Traceback" not in err


def test_bad_input_has_no_traceback_in_a_real_process(tmp_path):
    path = tmp_path / "bad.mcap"
    path.write_bytes(b"not mcap")
    p = subprocess.run(
        [sys.executable, "-m", "tandem.sitl.cli", "check", str(path)],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2
    assert p.stderr.strip() == f"tandem check: error: {path}: not an MCAP file"


def test_log_info(capsys):
    code, out, _ = _run(capsys, "log", "info", str(ideal_log()), "--json")
    assert code == 0
    d = json.loads(out)
    assert d["truncated"] is False
    assert d["state"] == "complete" and d["damage"] == [] and d["cut"] is None
    assert d["scenario"]["name"] == "ideal-delay-1s" and d["scenario"]["delay_s"] == 1.0
    topics = {t["topic"]: t for t in d["topics"]}
    assert topics["/relative"]["count"] == 120001
    assert topics["/relative"]["rate_hz"] == pytest.approx(1000.0)
    assert topics["/radio"]["first_s"] == pytest.approx(1.0)
    assert all(t["gaps"] == 0 for t in topics.values())
    code, out, _ = _run(capsys, "log", "info", str(truncated_log()))
    assert code == 0
    state = next(ln for ln in out.splitlines() if ln.startswith("state"))
    assert state.split(None, 1)[1].startswith("TRUNCATED (no footer: the file ends inside a ")
    code, out, _ = _run(capsys, "log", "info", str(truncated_log()), "--json")
    assert code == 0 and json.loads(out)["state"] == "truncated"


def test_the_rate_of_30_hz_frames_on_the_1_ms_grid_is_30_hz():
    """Frames at the first 1 ms step at or after k/30 s are 33 or 34 ms apart: the rate is
    intervals over their span (30 Hz), not 1 / the median period (30.303 Hz); a gap is
    left out of it."""
    import numpy as np

    from tandem.sitl.cli.log import _topic_info

    t = np.ceil(np.arange(0, 1800) / 30 * 1000 - 1e-9) / 1000  # 60 s of frames
    info = _topic_info("/foxglove/tf", t, "json")
    assert info["median_period_s"] == pytest.approx(0.033)
    assert info["rate_hz"] == pytest.approx(30.0, rel=1e-4)
    gapped = np.concatenate((t[:900], t[1200:]))  # 10 s missing
    info = _topic_info("/foxglove/tf", gapped, "json")
    assert info["gaps"] == 1 and info["rate_hz"] == pytest.approx(30.0, rel=1e-3)


def test_log_info_finds_gaps(capsys, tmp_path, run_of):
    import numpy as np

    from tests.test_logread import write_rows

    rec = run_of("ideal-delay-1s")
    rows = {"/relative": np.delete(rec.rows["/relative"], np.arange(2000, 2500), axis=0)}
    path = write_rows(tmp_path / "gap.mcap", rec.scenario.to_dict(), {"K": []}, rows)
    code, out, _ = _run(capsys, "log", "info", str(path), "--json")
    assert code == 0
    rel = next(t for t in json.loads(out)["topics"] if t["topic"] == "/relative")
    assert rel["gaps"] == 1
    assert rel["largest_gaps"][0]["from_s"] == pytest.approx(1.999)
    assert rel["largest_gaps"][0]["length_s"] == pytest.approx(0.501)


def test_log_export(capsys, tmp_path):
    code, _, _ = _run(capsys, "log", "export", str(ideal_log()), "--csv", str(tmp_path / "c"))
    assert code == 0
    with open(tmp_path / "c" / "quad_state.csv") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == TOPICS["/quad/state"].columns
    assert len(rows) == 1 + 120001
    assert float(rows[1][1]) == pytest.approx(5.0)  # x_m at t = 0 (section IV)
    with open(tmp_path / "c" / "landing.csv") as f:
        assert len(list(csv.reader(f))) >= 2


def test_sweep_writes_csv_and_png(capsys, tmp_path):
    code, out, err = _run(
        capsys,
        "sweep",
        "ideal-delay-1s",
        "--delays",
        "1:1.5:0.5",
        "--duration",
        "120",
        "--out",
        str(tmp_path),
        "--json",
        "--serial",
    )
    assert code == 0, err
    d = json.loads(out)
    assert d["delays_s"] == [1.0, 1.5]
    with open(tmp_path / "sweep.csv") as f:
        rows = list(csv.DictReader(f))  # in the order the jobs finished
    assert sorted(float(r["delay_s"]) for r in rows) == [1.0, 1.5]
    for r in rows:
        assert r["predicted_stable"] == "True" and r["tail_class"] == "converging"
        obs, pred = float(r["observed_decay_rate_per_s"]), float(r["predicted_real_part_per_s"])
        assert abs(obs - pred) <= 0.1 * abs(pred)
    assert (tmp_path / "sweep.png").stat().st_size > 0
    assert (tmp_path / "sweep_summary.png").stat().st_size > 0
    assert d["limits"][0]["converging_s"] == 1.5
    assert "2/2" in err  # progress on stderr


@pytest.mark.parametrize("bad", ["1:2", "a:2:1", "2:1:0.5", "1:2:0", "1:2:-1", "0.0005:1:1"])
def test_sweep_bad_delays_exit_2(capsys, tmp_path, bad):
    code, _, err = _run(capsys, "sweep", "ideal-delay-1s", "--delays", bad, "--out", str(tmp_path))
    assert code == 2
    assert len(err.strip().splitlines()) == 1


def test_parse_delays_and_empirical_limit():
    assert parse_delays("5:6:0.25") == [5.0, 5.25, 5.5, 5.75, 6.0]
    assert parse_delays("1:1:1") == [1.0]

    def row(delay_s: float, tail_class: str) -> dict:
        r = dict.fromkeys(JOB_FIELDS)
        r.update(scenario="s", design="scenario", design_id="k", wind_w20_mps=0.0,
                 duration_s=10.0, delay_s=delay_s, seed=1, tail_class=tail_class,
                 landed=False, landing_success=False, predicted_margin_s=5.0)  # fmt: skip
        return r

    rows = [row(1.0, "converging"), row(2.0, "converging"), row(2.0, "converging"),
            row(3.0, "bounded"), row(3.0, "converging"), row(4.0, "converging")]  # fmt: skip
    assert empirical_limit(rows) == (2.0, 3.0)
    assert empirical_limit(rows[:3]) == (2.0, None)
    assert empirical_limit(rows[3:4]) == (None, 3.0)
