"""`tandem margin`, `tandem roots`, `tandem chart`: outputs, JSON, and one-line errors (exit 2)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tandem.sitl.cli.main import main
from tandem.vehicles.design import lqr_design

TAU_BAR = 2.0 * math.pi / (3.0 * math.sqrt(3.0))
REPO = Path(__file__).resolve().parents[1]


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def run_json(capsys, *argv: str) -> dict:
    code, out, err = run(capsys, *argv, "--json")
    assert code == 0, err
    return json.loads(out)


def write(tmp_path: Path, name: str, obj) -> str:
    path = tmp_path / name
    path.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return str(path)


def assert_one_line_error(code: int, out: str, err: str, fragment: str) -> None:
    assert code == 2
    assert out == ""
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert "Traceback" not in err
    assert fragment in err, err


# ---------------------------------------------------------------- margin


def test_margin_default_is_default_lqr(capsys):
    d = run_json(capsys, "margin")
    assert d["delay_margin_s"] == pytest.approx(6.64, abs=0.01)
    assert d["stable_for_all_delays"] is False
    assert d["method"] == "exact"
    assert d["crossing_frequency_rad_s"] == pytest.approx(d["crossings"][0]["omega_rad_s"])
    assert d["design"]["method"] == "lqr"
    assert np.array(d["design"]["K"]) == pytest.approx(lqr_design().gain)
    c = d["crossings"][0]
    assert c["tau_s"] == pytest.approx(c["theta_rad"] / c["omega_rad_s"])


def test_margin_human_output(capsys):
    code, out, _ = run(capsys, "margin", "--poles", "-1", "-2", "-3", "-4")
    assert code == 0
    assert "delay margin" in out and " s" in out
    assert "place {-1, -2, -3, -4}" in out


def test_margin_sweep_reports_grid(capsys):
    d = run_json(capsys, "margin", "--method", "sweep", "--lqr-q", "1", "1", "1", "1")
    assert d["method"] == "sweep"
    assert d["grid"]["spacing"] == "log" and d["grid"]["points"] > 100
    assert d["delay_margin_s"] == pytest.approx(6.6445, abs=1e-3)


def test_margin_from_matrices_closed_form(tmp_path, capsys):
    a0 = write(tmp_path, "a0.json", [[-1.0]])
    a1 = tmp_path / "a1.npy"
    np.save(a1, np.array([[-2.0]]))
    d = run_json(capsys, "margin", "--a0", a0, "--a1", str(a1))
    assert d["delay_margin_s"] == pytest.approx(TAU_BAR, rel=1e-10)
    assert d["design"] == {"method": "matrices", "A0": [[-1.0]], "A1": [[-2.0]]}


def test_infinite_margin_json_and_human(tmp_path, capsys):
    a0 = write(tmp_path, "a0.json", [[-2.0]])
    a1 = write(tmp_path, "a1.json", [[1.0]])
    d = run_json(capsys, "margin", "--a0", a0, "--a1", a1)
    assert d["delay_margin_s"] is None
    assert d["stable_for_all_delays"] is True
    assert d["crossing_frequency_rad_s"] is None
    assert d["crossings"] == []
    code, out, _ = run(capsys, "margin", "--a0", a0, "--a1", a1)
    assert code == 0 and "none (stable for all delays)" in out


def test_margin_from_gains_file(tmp_path, capsys):
    K = lqr_design().gain.tolist()
    d = run_json(capsys, "margin", "--gains", write(tmp_path, "k.json", {"K": K}))
    assert d["design"]["method"] == "given"
    assert d["delay_margin_s"] == pytest.approx(6.6445, abs=1e-3)
    # A design record as printed by --json is accepted too.
    record = run_json(capsys, "margin")["design"]
    d2 = run_json(capsys, "margin", "--gains", write(tmp_path, "rec.json", record))
    assert d2["delay_margin_s"] == pytest.approx(d["delay_margin_s"], rel=1e-12)


def test_scenario_design(capsys):
    pytest.importorskip("tandem.sitl.scenario")
    from tandem.sitl.scenario import builtin_scenarios

    name = next(iter(builtin_scenarios()))
    d = run_json(capsys, "margin", "--scenario", name)
    assert d["delay_margin_s"] > 0.0
    code, out, err = run(capsys, "margin", "--scenario", "no-such-scenario")
    assert_one_line_error(code, out, err, "no-such-scenario")


@pytest.mark.parametrize(
    ("files", "fragment"),
    [
        ({"--gains": {"K": [[1, 2, 3, 4]]}}, "shape (2, 4)"),
        ({"--gains": {"K": [[1, 2, 3, 4], [1, 2, 3]]}}, "K is not a numeric 2×4 matrix"),
        ({"--gains": {"K": [[0, 0, 0, 0], [0, 0, 0, 0]]}}, "does not stabilize"),
        ({"--gains": '{"K": [[NaN, 0, 0, 0], [0, 1, 1, 1]]}'}, "NaN"),
        ({"--gains": {"K": [[0] * 4] * 2, "gain": 1}}, "unknown keys gain"),
        ({"--gains": [[1, 2, 3, 4], [1, 2, 3, 4]]}, "expected a JSON object"),
        ({"--gains": "{not json"}, "invalid JSON"),
        ({"--a0": [[-1, 0]], "--a1": [[0]]}, "A0 must be square"),
        ({"--a0": [[-1, 0], [0, -1]], "--a1": [[0]]}, "same size"),
        ({"--a0": [[-1, 0], [0, -1]], "--a1": "[[NaN, 0], [0, 0]]"}, "A1 contains NaN"),
        ({"--a0": [[1.0]], "--a1": [[0.0]]}, "unstable without delay"),
        ({"--a0": [1.0, 2.0], "--a1": [[0.0]]}, "2-dimensional"),
        ({"--a0": {"A": 1}, "--a1": [[0.0]]}, "expected a JSON array"),
        ({"--a0": "[[1, 2], [3]]", "--a1": [[0.0]]}, "not a numeric matrix"),
    ],
)
def test_bad_files_exit_2_with_one_line(tmp_path, capsys, files, fragment):
    argv = ["margin"]
    for i, (opt, content) in enumerate(files.items()):
        argv += [opt, write(tmp_path, f"f{i}.json", content)]
    assert_one_line_error(*run(capsys, *argv), fragment)


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["--gains", "/no/such/file.json"], "No such file or directory"),
        (["--poles", "-1", "-2", "-3", "--lqr-q", "1", "1", "1", "1"], "error"),
        (["--poles", "-1", "-2", "-3", "-4", "--lqr-r", "1", "1"], "choose one design"),
        (["--poles", "1", "-2", "-3", "-4"], "negative real parts"),
        (["--poles", "-1", "-2", "-3", "x"], "not a number"),
        (["--lqr-r", "0", "1"], "must be positive"),
        (["--a0", "a.json"], "--a0 and --a1 must be given together"),
        (["--method", "grid"], "invalid choice"),
    ],
)
def test_bad_arguments_exit_2(capsys, argv, fragment):
    assert_one_line_error(*run_or_exit(capsys, "margin", *argv), fragment)


def run_or_exit(capsys, *argv: str) -> tuple[int, str, str]:
    """Like `run`, but argparse's own errors exit through SystemExit."""
    try:
        code = main(list(argv))
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def test_module_entry_point_errors_are_one_line(tmp_path):
    # `python -m tandem.sitl.cli` runs cli.py as __main__; errors must still be one line, exit 2.
    bad = write(tmp_path, "k.json", {"K": [[1, 2, 3, 4]]})
    for argv in (
        ["margin", "--gains", bad],
        ["margin", "--poles", "-1", "-2", "-3", "-4", "--lqr-r", "1", "1"],
        ["roots", "--tau", "1", "--a0", bad],
    ):
        p = subprocess.run(
            [sys.executable, "-m", "tandem.sitl.cli", *argv],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
        assert_one_line_error(p.returncode, p.stdout, p.stderr, "error")


def test_module_entry_point_margin_json():
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "tandem.sitl.cli",
            "margin",
            "--poles",
            "-1",
            "-2",
            "-3",
            "-4",
            "--json",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    d = json.loads(p.stdout)
    assert d["delay_margin_s"] == pytest.approx(0.52, abs=0.01)


# ---------------------------------------------------------------- roots


def test_roots_default_lqr_at_6_2(capsys):
    d = run_json(capsys, "roots", "--tau", "6.2", "--count", "3")
    assert len(d["roots"]) == 3
    assert d["roots"][0]["real_per_s"] == pytest.approx(-0.0035, abs=1e-4)
    assert d["roots"][0]["converged"] is True
    assert d["tau_s"] == 6.2
    code, out, _ = run(capsys, "roots", "--tau", "6.2")
    assert code == 0 and "converged" in out


def test_roots_at_closed_form_margin(tmp_path, capsys):
    a0 = write(tmp_path, "a0.json", [[-1.0]])
    a1 = write(tmp_path, "a1.json", [[-2.0]])
    d = run_json(capsys, "roots", "--tau", repr(TAU_BAR), "--a0", a0, "--a1", a1)
    assert abs(d["roots"][0]["real_per_s"]) < 1e-8
    assert abs(d["roots"][0]["imag_rad_s"]) == pytest.approx(math.sqrt(3.0), rel=1e-10)


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["--tau", "-1"], "must be finite and ≥ 0"),
        (["--tau", "nan"], "must be finite"),
        (["--tau", "1", "--count", "0"], "at least 1"),
        ([], "--tau"),
    ],
)
def test_roots_bad_arguments(capsys, argv, fragment):
    assert_one_line_error(*run_or_exit(capsys, "roots", *argv), fragment)


# ---------------------------------------------------------------- chart


def test_chart_writes_pngs(tmp_path, capsys):
    out_dir = tmp_path / "charts"
    code, out, err = run(capsys, "chart", "--poles", "-1", "-2", "-3", "-4", "--out", str(out_dir))
    assert code == 0, err
    paths = [Path(line) for line in out.split()]
    assert {p.name for p in paths} == {"margin_vs_scale.png", "rightmost_vs_tau.png"}
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_chart_time_scaling_for_matrices(tmp_path, capsys):
    a0 = write(tmp_path, "a0.json", [[-1.0]])
    a1 = write(tmp_path, "a1.json", [[-2.0]])
    d = run_json(capsys, "chart", "--a0", a0, "--a1", a1, "--out", str(tmp_path / "c"))
    assert len(d["charts"]) == 2 and all(Path(p).exists() for p in d["charts"])
