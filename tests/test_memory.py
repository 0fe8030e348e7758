"""Bounded memory of the in-process engine: with `keep`, a run holds only the topics the
summary (or the figures) read, streams every topic to its sink, and its summary is the
same as with every topic kept (issue 10 item 6)."""

from __future__ import annotations

import numpy as np
import pytest

from tandem.analysis.logformat.schema import TOPICS
from tandem.sitl.scenario import load_scenario, with_overrides
from tandem.sitl.sim.engine import SUMMARY_TOPICS, run_inprocess
from tandem.sitl.sim.summary import summarize


class _Sink:
    """Every block handed to add_rows, copied."""

    def __init__(self) -> None:
        self.blocks: dict[str, list[np.ndarray]] = {}

    def add_rows(self, topic: str, rows: np.ndarray) -> int:
        self.blocks.setdefault(topic, []).append(np.array(rows))
        return len(rows)

    def rows(self, topic: str) -> np.ndarray:
        blocks = self.blocks.get(topic, [np.empty((0, len(TOPICS[topic].columns)))])
        return np.concatenate(blocks)


def _same_summary(a, b) -> None:
    sa, sb = summarize(a, None), summarize(b, None)
    for s in (sa, sb):
        del s["wall_s"], s["real_time_factor"]
    assert sa == sb


@pytest.fixture(scope="module")
def both():
    """seed-delay-1s for 60 s (it descends and lands at 51.2 s), every topic kept and the
    summary's topics only, each with a sink; small flush blocks to cross many of them."""
    sc = with_overrides(load_scenario("seed-delay-1s"), duration_s=60.0)
    full_sink, kept_sink = _Sink(), _Sink()
    full = run_inprocess(sc, sink=full_sink, flush_steps=777)
    kept = run_inprocess(sc, sink=kept_sink, flush_steps=777, keep=SUMMARY_TOPICS)
    return full, full_sink, kept, kept_sink


def test_keep_holds_only_the_named_topics_and_the_sink_gets_every_row(both):
    full, full_sink, kept, kept_sink = both
    assert set(full.rows) == set(TOPICS)
    assert set(kept.rows) == set(SUMMARY_TOPICS)
    for topic in TOPICS:
        np.testing.assert_array_equal(kept_sink.rows(topic), full.rows[topic], err_msg=topic)
        np.testing.assert_array_equal(full_sink.rows(topic), full.rows[topic], err_msg=topic)
    for topic in SUMMARY_TOPICS:
        np.testing.assert_array_equal(kept.rows[topic], full.rows[topic], err_msg=topic)
    assert len(full.rows["/quad/state"]) == len(full.rows["/relative"]) == 60_001


def test_the_summary_is_the_same_whatever_is_kept(both):
    full, _, kept, _ = both
    assert full.touchdown_time_s is not None and full.descents == 1  # events to count
    assert (kept.descents, kept.aborts, kept.end_time_s, kept.touchdown_time_s) == (
        full.descents, full.aborts, full.end_time_s, full.touchdown_time_s,
    )  # fmt: skip
    _same_summary(full, kept)


def test_a_diverged_run_keeps_its_rows_up_to_the_stop():
    sc = with_overrides(load_scenario("ideal-delay-1s"), duration_s=30.0)
    # the error grows from 5.8 m to 16.4 m in the first 6 s: "diverged" at 12 m
    full = run_inprocess(sc, divergence_m=12.0)
    kept = run_inprocess(sc, divergence_m=12.0, keep=("/relative",))
    assert full.diverged and kept.diverged and 1.0 < full.end_time_s < 10.0
    assert kept.end_time_s == full.end_time_s == full.rows["/relative"][-1, 0]
    np.testing.assert_array_equal(kept.rows["/relative"], full.rows["/relative"])
    _same_summary(full, kept)


def test_keep_names_only_known_topics():
    with pytest.raises(ValueError, match="unknown topics"):
        run_inprocess(load_scenario("ideal-delay-1s"), keep=("/relative", "/nope"))


# --- the SITL recorder: what it holds does not grow with the run (its summary is the same
# as of every row kept: tests/test_streaming_summary.py) ------------------------------------


def _recorder_peak_mb(out, duration_s: float) -> float:
    """The recorder's peak RSS (VmHWM, MB) over a lockstep `tandem run seed-delay-1s`:
    its /proc/PID/status read every 20 ms until it exits (its last reading within 20 ms
    of its end, after the summary)."""
    import contextlib
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    from tests.conftest import free_tcp_port, free_udp_ports, run_processes

    q, u = free_udp_ports(2)
    cmd = [sys.executable, "-m", "tandem.sitl.cli", "run", "seed-delay-1s", "--duration",
           f"{duration_s:g}", "--out", str(out), "--quiet", "--ports", f"{q},{u}",
           "--zenoh", f"tcp/127.0.0.1:{free_tcp_port()}"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)  # fmt: skip
    peak_kb, pid = 0, None
    try:
        while proc.poll() is None:
            if pid is None:
                pid = next((p for p, (_, c) in run_processes(proc.pid).items()
                            if "tandem.sitl.cli" in c
                            and c[c.index("tandem.sitl.cli") + 1:][:1] == ["recorder"]),
                           None)  # fmt: skip
            if pid is not None:
                with contextlib.suppress(OSError, ValueError):
                    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                        if line.startswith("VmHWM:"):
                            peak_kb = max(peak_kb, int(line.split()[1]))
            time.sleep(0.02)
        err = proc.stderr.read().decode(errors="replace")
        assert proc.returncode == 0, err[-3000:]
    finally:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        proc.stderr.close()
    assert peak_kb > 0, "never saw the recorder"
    return peak_kb / 1024.0


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_the_recorders_memory_does_not_grow_with_the_run(tmp_path):
    """The recorder of a 300 s lockstep run peaks within 15 % of a 40 s run's (it kept
    every row of every topic for the summary: ~1.4 kB a physics step, 221 MB at 40 s,
    1 GB at 600 s, 5.3 GB at 3600 s; now the rows go to the log as they come and the
    summary reads what `tandem.sitl.sim.streaming.SummaryStream` keeps: 167 MB, 176 MB,
    206 MB, the rest of the growth the log writer's chunk index)."""
    short = _recorder_peak_mb(tmp_path / "short", 40.0)
    long = _recorder_peak_mb(tmp_path / "long", 300.0)
    assert long < 1.15 * short, f"40 s: {short:.1f} MB, 300 s: {long:.1f} MB"
