"""`tandem run --gains FILE`: a designed K (as `tandem design --out` writes it) replaces the
scenario's design in both engines; a bad file is one line and exit status 2."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tandem.analysis.logformat.reader import read_log

TANDEM = [sys.executable, "-m", "tandem.sitl.cli"]


def _tandem(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([*TANDEM, *args], capture_output=True, text=True, timeout=timeout,
                          check=False)  # fmt: skip


@pytest.fixture(scope="module")
def designed(tmp_path_factory) -> tuple[str, list]:
    """`tandem design --delay 6.2 --out K.json`: the file and its K."""
    out = tmp_path_factory.mktemp("design") / "K.json"
    proc = _tandem("design", "--delay", "6.2", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    return str(out), json.loads(out.read_text())["K"]


def test_the_designed_gains_land_at_tau_6_2_s_where_the_default_does_not(designed, tmp_path):
    """seed-delay-6.2s (noise, gusts, drag, the safe rule), seed 4: the designed K lands on
    the deck within 100 s (62 s here; the default LQR does not land in 300 s)."""
    path, K = designed
    out = tmp_path / "run"
    proc = _tandem("run", "seed-delay-6.2s", "--inprocess", "--gains", path, "--seed", "4",
                   "--duration", "100", "--out", str(out), "--json")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["design"] == {"method": "given", "K": K}
    assert summary["landed"] and not summary["below_deck_outside_footprint"]
    assert summary["touchdown_time_s"] < 100.0
    assert read_log(out / "run.mcap").design["K"] == K


@pytest.mark.slow
def test_every_sitl_process_takes_the_same_gains(designed, tmp_path):
    path, K = designed
    out = tmp_path / "sitl"
    proc = _tandem("run", "seed-delay-6.2s", "--gains", path, "--duration", "8", "--out",
                   str(out), "--quiet")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    log = read_log(out / "run.mcap")
    assert log.design["K"] == K and log.design["method"] == "given"
    assert json.loads((out / "summary.json").read_text())["design"]["K"] == K


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "cannot read it"),
        ("{", "invalid JSON"),
        ('{"gains": 1}', 'expected a JSON object {"K"'),
        ('{"K": [[1, 2, 3, 4], [5, 6, 7, 8]], "extra": 1}', "unknown keys extra"),
        ('{"K": [[1, 2], [3, 4]]}', "shape (2, 4)"),
    ],
)
def test_a_bad_gains_file_is_one_line_and_exit_2(tmp_path, content, message):
    path = tmp_path / "K.json"
    if content is not None:
        path.write_text(content)
    proc = _tandem("run", "seed-delay-1s", "--inprocess", "--gains", str(path), "--out",
                   str(tmp_path / "out"), timeout=60)  # fmt: skip
    assert proc.returncode == 2
    assert message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert "Traceback" not in proc.stderr
