"""Scenario loading (`sitl/scenario.py`): built-ins, derived values, and every rejection.

Each bad input must be a `ScenarioError` whose message names the field; through the
CLI it is one line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tandem.sitl.scenario import (
    Scenario,
    ScenarioError,
    builtin_scenarios,
    load_scenario,
    with_overrides,
)
from tandem.vehicles.design import lqr_design
from tandem.vehicles.joint import JOINT_A, JOINT_B

REPO = Path(__file__).resolve().parents[1]
BUILTIN = ("ideal-delay-1s", "ideal-delay-6.2s", "seed-delay-1s", "seed-delay-6.2s")


def _write(tmp_path: Path, text: str, name: str = "sc.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def _load(tmp_path: Path, text: str) -> Scenario:
    return load_scenario(_write(tmp_path, text))


# ---------------------------------------------------------------- loading


def test_builtin_scenarios_all_load():
    found = builtin_scenarios()
    assert set(BUILTIN) <= set(found)
    for name, path in found.items():
        assert path.suffix == ".toml"
        assert path.exists()
        sc = load_scenario(name)
        assert sc.name == name
        assert sc.source == str(path)
        assert sc.design.method == "lqr"
        assert sc.design.K == lqr_design().K  # the built-ins use the default weights


def test_builtin_values():
    one = load_scenario("seed-delay-1s")
    assert (one.delay_s, one.duration_s, one.seed) == (1.0, 120.0, 1)
    assert (one.noise_on, one.wind_on, one.drag_on) == (True, True, True)
    assert one.delay_steps == 1000
    assert one.n_steps == 120_000
    assert one.physics_per_control == 1
    assert one.dt_s == one.control_dt_s == pytest.approx(1e-3)
    long = load_scenario("ideal-delay-6.2s")
    assert long.delay_steps == 6200
    assert long.n_steps == 600_000
    assert not (long.noise_on or long.wind_on or long.drag_on)
    assert long.landing.descend_error_m == 0.005
    # section IV initial conditions
    q = long.quad_initial_state()
    assert q[:6] == [5.0, 0.0, 4.0, 0.0, 5.0, 0.0]
    assert q[6] == q[8] == q[10] == pytest.approx(np.radians(10.0))
    assert long.ugv_initial_state() == pytest.approx([0.0, 1.0, np.radians(45.0)])


def test_load_by_path_and_defaults(tmp_path):
    sc = _load(tmp_path, "")
    assert sc.name == "sc"  # the file's stem
    assert sc.source == str(tmp_path / "sc.toml")
    assert (sc.delay_s, sc.duration_s, sc.physics_rate_hz, sc.control_rate_hz) == (
        1.0,
        120.0,
        1000,
        1000,
    )
    assert not (sc.noise_on or sc.wind_on or sc.drag_on)


def test_load_full_file(tmp_path):
    sc = _load(
        tmp_path,
        """
name = "mine"
description = "a test"
[run]
delay_s = 0.5
duration_s = 10
physics_rate_hz = 1000
control_rate_hz = 250
seed = 7
[environment]
noise = true
[design]
method = "place"
poles = [-1, -2, -3, -4]
[quadrotor]
position_m = [1, 2, 3]
attitude_deg = [0, 0, 0]
mass_kg = 2.0
[ugv]
heading_deg = 90
x_icr_m = 0.05
[landing]
trigger = "timed"
[wind]
mean_wind_mps = [1, 0, 0]
""",
    )
    assert sc.name == "mine"
    assert sc.description == "a test"
    assert sc.delay_steps == 125
    assert sc.physics_per_control == 4
    assert sc.n_steps == 10_000
    assert sc.seed == 7
    assert sc.noise_on and not sc.wind_on
    assert sc.design.method == "place"
    eig = np.sort(np.linalg.eigvals(JOINT_A - JOINT_B @ sc.design.gain).real)
    np.testing.assert_allclose(eig, [-4, -3, -2, -1], atol=1e-8)
    assert sc.quad_position_m == (1.0, 2.0, 3.0)
    assert sc.quad.mass_kg == 2.0
    assert sc.ugv.x_icr_m == 0.05
    assert sc.ugv_heading_deg == 90.0
    assert sc.landing.trigger == "timed"
    assert sc.wind.mean_wind_mps == (1.0, 0.0, 0.0)


def test_given_design(tmp_path):
    K = lqr_design().gain
    sc = _load(tmp_path, f'[design]\nmethod = "given"\nK = {_toml_matrix(K)}\n')
    assert sc.design.method == "given"
    np.testing.assert_array_equal(sc.design.gain, K)


def test_to_dict_is_json_and_has_gain():
    sc = load_scenario("seed-delay-6.2s")
    d = json.loads(json.dumps(sc.to_dict()))
    assert d["design"]["K"] == [list(r) for r in sc.design.K]
    assert d["delay_s"] == 6.2
    assert d["quad"]["mass_kg"] == sc.quad.mass_kg
    assert d["wind"]["mean_wind_mps"] == [0.0, 0.0, 0.0]
    assert d["name"] == "seed-delay-6.2s"


def test_with_overrides_validates():
    sc = load_scenario("ideal-delay-1s")
    o = with_overrides(sc, delay_s=2.5, duration_s=30, seed=3)
    assert (o.delay_steps, o.n_steps, o.seed) == (2500, 30_000, 3)
    assert o.design == sc.design
    assert with_overrides(sc) == sc
    with pytest.raises(ScenarioError, match=r"run\.delay_s"):
        with_overrides(sc, delay_s=0.0005)  # half a step at 1 kHz
    with pytest.raises(ScenarioError, match=r"run\.delay_s"):
        with_overrides(sc, delay_s=-1.0)
    with pytest.raises(ScenarioError, match=r"run\.delay_s"):
        with_overrides(sc, delay_s=0.0)  # no delay line of zero steps
    with pytest.raises(ScenarioError, match=r"run\.duration_s"):
        with_overrides(sc, duration_s=0.0)
    with pytest.raises(ScenarioError, match=r"run\.seed"):
        with_overrides(sc, seed=-1)


# ---------------------------------------------------------------- rejections


def _toml_matrix(K) -> str:
    return "[" + ", ".join("[" + ", ".join(repr(float(v)) for v in r) + "]" for r in K) + "]"


BAD = {
    "unknown top-level key": ("colour = 1\n", "colour"),
    "unknown run key": ("[run]\ndelay = 1.0\n", "run.delay"),
    "unknown quadrotor key": ("[quadrotor]\nmas_kg = 1.0\n", "quadrotor.mas_kg"),
    "unknown environment key": ("[environment]\nrain = true\n", "environment.rain"),
    "unknown design key": ('[design]\nmethod = "lqr"\npoles = [-1, -2, -3, -4]\n', "poles"),
    "unknown design method": ('[design]\nmethod = "magic"\n', "design.method"),
    "string for run number": ('[run]\ndelay_s = "1"\n', "run.delay_s"),
    "string for quad number": ('[quadrotor]\nmass_kg = "heavy"\n', "quadrotor.mass_kg"),
    "bool for a number": ("[noise]\nangle_rad = true\n", "noise.angle_rad"),
    "number for a bool": ("[environment]\nnoise = 1\n", "environment.noise"),
    "float rate": ("[run]\nphysics_rate_hz = 1000.5\n", "run.physics_rate_hz"),
    "negative physics rate": ("[run]\nphysics_rate_hz = -1000\n", "run.physics_rate_hz"),
    "zero physics rate": ("[run]\nphysics_rate_hz = 0\n", "run.physics_rate_hz"),
    "zero control rate": ("[run]\ncontrol_rate_hz = 0\n", "run.control_rate_hz"),
    "rates not multiples": ("[run]\ncontrol_rate_hz = 300\n", "run.control_rate_hz"),
    "delay not whole steps": ("[run]\ndelay_s = 1.0005\n", "run.delay_s"),
    "delay not whole at 250 Hz": (
        "[run]\ncontrol_rate_hz = 250\ndelay_s = 1.001\n",
        "run.delay_s",
    ),
    "negative delay": ("[run]\ndelay_s = -1.0\n", "run.delay_s"),
    "infinite delay": ("[run]\ndelay_s = inf\n", "run.delay_s"),
    "negative seed": ("[run]\nseed = -3\n", "run.seed"),
    "duration not whole steps": ("[run]\nduration_s = 1.0005\n", "run.duration_s"),
    "unstable given K": (
        '[design]\nmethod = "given"\nK = [[1, 0, 0, 0], [0, 0, 0, 0]]\n',
        "without delay",
    ),
    "unstable given K, negated LQR": (
        f'[design]\nmethod = "given"\nK = {_toml_matrix(-lqr_design().gain)}\n',
        "without delay",
    ),
    "marginal given K": (  # e1 left uncontrolled: an eigenvalue at 0 is not stable
        '[design]\nmethod = "given"\nK = [[0, 0, 0, 0], [0, 4, 6, 4]]\n',
        "without delay",
    ),
    "given K wrong shape": ('[design]\nmethod = "given"\nK = [[1, 2, 3, 4]]\n', "design.K"),
    "given K short row": (
        '[design]\nmethod = "given"\nK = [[1, 2, 3], [1, 2, 3, 4]]\n',
        "design.K[0]",
    ),
    "place without poles": ('[design]\nmethod = "place"\n', "design.poles"),
    "place positive pole": ('[design]\nmethod = "place"\npoles = [-1, -2, -3, 4]\n', "poles"),
    "lqr negative weight": ("[design]\nq_diag = [1, -1, 1, 1]\n", "Q diagonal"),
    "quad position wrong length": ("[quadrotor]\nposition_m = [1, 2]\n", "quadrotor.position_m"),
    "quad below ground": ("[quadrotor]\nposition_m = [1, 2, -1]\n", "quadrotor.position_m"),
    "ugv x0 zero": ("[ugv]\nx0_m = 0.0\n", "x0_m"),
    "landing trigger": ('[landing]\ntrigger = "soon"\n', "trigger"),
    "wind altitude": ("[wind]\naltitude_m = 1.0\n", "altitude_m"),
    "wind vector length": ("[wind]\nmean_wind_mps = [1, 2]\n", "wind.mean_wind_mps"),
    "section not a table": ("quadrotor = 3\n", "quadrotor"),
    "design not a table": ("design = 3\n", "design"),
    "name not a string": ("name = 3\n", "name"),
}


@pytest.mark.parametrize(("text", "fragment"), BAD.values(), ids=BAD.keys())
def test_bad_scenario_is_scenario_error_naming_field(tmp_path, text, fragment):
    with pytest.raises(ScenarioError) as info:
        _load(tmp_path, text)
    assert fragment in str(info.value)
    assert "\n" not in str(info.value)


def test_unstable_given_gains_are_really_unstable():
    # the oracle behind the two "unstable given K" cases above
    for K in ([[1, 0, 0, 0], [0, 0, 0, 0]], -lqr_design().gain):
        assert max(np.linalg.eigvals(JOINT_A - JOINT_B @ np.array(K)).real) > 0
    marginal = JOINT_A - JOINT_B @ np.array([[0, 0, 0, 0], [0, 4, 6, 4]])
    assert max(np.linalg.eigvals(marginal).real) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("text", ["run = 5\n", 'environment = "x"\n'], ids=["run", "environment"])
def test_run_or_environment_not_a_table_is_scenario_error(tmp_path, text):
    with pytest.raises(ScenarioError):
        _load(tmp_path, text)


def test_design_method_list_is_scenario_error(tmp_path):
    with pytest.raises(ScenarioError, match=r"design\.method"):
        _load(tmp_path, '[design]\nmethod = ["lqr"]\n')


def test_missing_file_and_invalid_toml(tmp_path):
    with pytest.raises(ScenarioError, match="no such file") as info:
        load_scenario(tmp_path / "nope.toml")
    assert "nope.toml" in str(info.value)
    with pytest.raises(ScenarioError, match="no scenario named 'seed-delay-2s'"):
        load_scenario("seed-delay-2s")
    path = _write(tmp_path, "[run\ndelay_s = 1\n", "broken.toml")
    with pytest.raises(ScenarioError, match="not valid TOML") as info:
        load_scenario(path)
    assert "broken.toml" in str(info.value)
    bad_utf8 = tmp_path / "latin.toml"
    bad_utf8.write_bytes(b'name = "\xe9"\n')
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(bad_utf8)


def test_scenario_error_is_value_error():
    assert issubclass(ScenarioError, ValueError)


# ---------------------------------------------------------------- CLI

CLI_BAD = {
    "unknown key": ("[run]\ndelay = 1.0\n", "run.delay"),
    "negative step rate": ("[run]\nphysics_rate_hz = -1000\n", "run.physics_rate_hz"),
    "tau not whole steps": ("[run]\ndelay_s = 1.0005\n", "run.delay_s"),
    "unstable gains": (
        '[design]\nmethod = "given"\nK = [[1, 0, 0, 0], [0, 0, 0, 0]]\n',
        "without delay",
    ),
    "run not a table": ("run = 5\n", "run"),  # the AttributeError bug above
}


@pytest.fixture(scope="module")
def cli_results(tmp_path_factory):
    """Run `python -m tandem.sitl.cli run BAD.toml` for every CLI_BAD case, in parallel."""
    root = tmp_path_factory.mktemp("cli")
    procs = {}
    for i, (case, (text, _)) in enumerate(CLI_BAD.items()):
        bad = _write(root, text, f"bad{i}.toml")
        cmd = [sys.executable, "-m", "tandem.sitl.cli", "run", str(bad), "--inprocess", "--quiet"]
        cmd += ["--out", str(root / f"o{i}")]
        procs[case] = (
            subprocess.Popen(
                cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
            ),
            root / f"o{i}",
        )
    out = {}
    for case, (p, out_dir) in procs.items():
        stdout, stderr = p.communicate(timeout=120)
        out[case] = (p.returncode, stdout, stderr, out_dir)
    return out


def _check_cli(result, fragment):
    code, stdout, stderr, out_dir = result
    assert "Traceback" not in stderr, stderr
    assert code == 2, stderr
    assert stdout == ""
    assert stderr.count("\n") == 1 and stderr.endswith("\n"), stderr
    assert fragment in stderr
    assert stderr.startswith("tandem run: error:")
    assert not (out_dir / "run.mcap").exists()


@pytest.mark.parametrize("case", [c for c in CLI_BAD if c != "run not a table"])
def test_cli_bad_scenario_one_line_exit_2(cli_results, case):
    _check_cli(cli_results[case], CLI_BAD[case][1])


def test_cli_run_not_a_table_one_line_exit_2(cli_results):
    _check_cli(cli_results["run not a table"], "run")
