"""tandem sweep on Dask distributed: a LocalCluster of two workers gives the serial rows,
row by row; an interrupted sweep leaves a valid table and a rerun runs only what is
missing; a scheduler that does not answer is bad input (exit 2)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from tandem.sitl.scenario import load_scenario
from tandem.sitl.sim.sweep import (
    JOB_FIELDS,
    Design,
    JobTable,
    job_key,
    plan_sweep,
    run_jobs_serial,
    run_sweep,
)
from tandem.vehicles.design import lqr_design

pytest.importorskip("dask.distributed")

FAST_K = tuple(tuple(float(v) for v in r) for r in lqr_design([1, 1, 1, 1], [1, 1]).gain)
SAME = [k for k in JOB_FIELDS if k != "wall_s"]  # everything but the wall time


def _plan(delays=(0.5, 1.0), seeds=2, duration=10.0):
    return plan_sweep(load_scenario("seed-delay-1s"), list(delays), seeds, duration,
                      designs=[Design("fast", FAST_K)])  # fmt: skip


def _same(row: dict) -> dict:
    return {k: row[k] for k in SAME}


def test_a_local_cluster_of_two_workers_gives_the_serial_rows(tmp_path):
    plan = _plan()
    serial = sorted(run_jobs_serial(plan.jobs), key=job_key)
    seen = []
    result = run_sweep(plan, tmp_path, workers=2, on_row=lambda r, d, n: seen.append((d, n)))
    assert [d for d, _ in seen] == [1, 2, 3, 4] and {n for _, n in seen} == {4}
    assert [_same(r) for r in result.rows] == [_same(r) for r in serial]
    table = JobTable(tmp_path / "sweep.csv").rows  # what was written reads back the same
    assert [_same(table[job_key(r)]) for r in serial] == [_same(r) for r in serial]
    assert result.jobs_run == 4 and result.jobs_resumed == 0
    assert (tmp_path / "sweep_summary.csv").read_text().count("\n") == 3  # header + 2 delays
    assert result.summary_png_path.stat().st_size > 0 and result.png_path.stat().st_size > 0


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "tandem.sitl.cli", "sweep", "seed-delay-1s", *args]


def test_an_interrupted_sweep_leaves_a_valid_table_and_resumes_with_the_missing_jobs(
    tmp_path, monkeypatch
):
    gains = tmp_path / "fast.json"
    gains.write_text(json.dumps({"K": [list(r) for r in FAST_K]}))
    out = tmp_path / "out"
    args = ["--delays", "0.5:1.25:0.25", "--seeds", "1", "--duration", "10", "--wind", "0",
            "--gains", str(gains), "--jobs", "2", "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(_cli(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)  # fmt: skip
    table = out / "sweep.csv"
    deadline = time.monotonic() + 120
    try:  # wait for the first rows, then Ctrl-C the whole group
        while time.monotonic() < deadline and proc.poll() is None:
            if table.exists() and table.read_text().count("\n") >= 3:
                break
            time.sleep(0.1)
        assert proc.poll() is None, proc.communicate()
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err
    assert "interrupted" in err and "resume" in err
    kept = JobTable(table).rows  # a valid table: every line parses
    assert table.read_text().endswith("\n")
    assert 2 <= len(kept) < 8  # 4 delays × (scenario's design, fast)
    again = subprocess.run(_cli(*args, "--json", "--quiet"), check=False,
                           capture_output=True, text=True, timeout=240)  # fmt: skip
    assert again.returncode == 0, again.stderr
    got = json.loads(again.stdout)
    assert got["jobs"] == 8
    assert got["jobs_resumed"] == len(kept) and got["jobs_run"] == 8 - len(kept)
    final = JobTable(table).rows
    assert len(final) == 8 and table.read_text().count("\n") == 9  # no job twice
    assert all(_same(final[k]) == _same(r) for k, r in kept.items())  # kept as they were


def test_no_scheduler_there_is_bad_input():
    r = subprocess.run(_cli("--delays", "1:1:1", "--duration", "20", "--scheduler",
                            "tcp://127.0.0.1:9"), check=False, capture_output=True, text=True,
                       timeout=120)  # fmt: skip
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "no Dask scheduler at tcp://127.0.0.1:9" in (
        r.stderr
    )


def test_an_empty_delay_range_is_bad_input():
    r = subprocess.run(_cli("--delays", "2:1:0.5"), check=False, capture_output=True,
                       text=True, timeout=60)  # fmt: skip
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0
