"""[design] method = "delay-aware": options, resolution at load, --delay overrides, the cache."""

from __future__ import annotations

import json
import multiprocessing
import os
import stat
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from tandem.analysis import delay_design
from tandem.analysis.errors import AnalysisError
from tandem.analysis.wander import WanderModel
from tandem.sitl import design_cache
from tandem.sitl.scenario import ScenarioError, load_scenario, with_overrides
from tandem.vehicles.design import design_from_dict, lqr_design

SEED_6_2 = """
name = "da-6.2"
[run]
delay_s = 6.2
duration_s = 60.0
[environment]
noise = true
wind = true
drag = true
[design]
method = "delay-aware"
"""


def _write(folder: Path, text: str, name: str = "s.toml") -> Path:
    p = folder / name
    p.write_text(text, encoding="utf-8")
    return p


def _scenario(folder: Path, design: str, env: str = "noise = true\nwind = true\ndrag = true",
              delay_s: float = 6.2) -> Path:  # fmt: skip
    text = f"""name = "t"
[run]
delay_s = {delay_s}
duration_s = 60.0
[environment]
{env}
[design]
method = "delay-aware"
{design}
"""
    return _write(folder, text)


@pytest.fixture
def cache(tmp_path, monkeypatch) -> Path:
    """A private cache folder (XDG_CACHE_HOME) for the test; returns its designs folder."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    return tmp_path / "xdg" / "tandem" / "designs"


class FakeOptimizer:
    """delay_aware_design stand-in: the start's K, counted; `fail` raises AnalysisError."""

    def __init__(self, fail: str | None = None, sleep_s: float = 0.0, count_file=None):
        self.calls: list[tuple] = []
        self.fail = fail
        self.sleep_s = sleep_s
        self.count_file = count_file

    def __call__(self, tau_s, robustness=1.5, objective="balanced", start=None, **kw):
        self.calls.append((tau_s, robustness, objective, kw))
        if self.count_file is not None:
            with open(self.count_file, "a") as f:
                f.write(f"{os.getpid()}\n")
        time.sleep(self.sleep_s)
        if self.fail:
            raise AnalysisError(self.fail)
        K = np.array(start[0][1], dtype=float)
        return SimpleNamespace(K=K, margin_s=1.5 * tau_s + 1.0, rightmost_per_s=-0.1,
                               wander=SimpleNamespace(rms_m=0.5), objective_value=-1.0,
                               start=start[0][0])  # fmt: skip


@pytest.fixture
def fake(monkeypatch) -> FakeOptimizer:
    f = FakeOptimizer()
    monkeypatch.setattr(delay_design, "delay_aware_design", f)
    return f


# ------------------------------------------------------------------ the real optimization


def test_resolved_design_is_tandem_designs_and_is_cached(tmp_path, cache, monkeypatch):
    path = _write(tmp_path, SEED_6_2)
    sc = load_scenario(path)
    ref = delay_design.delay_aware_design(6.2, wander_model=WanderModel.from_scenario(sc))
    d = sc.design
    assert d.method == "delay-aware"
    np.testing.assert_array_equal(d.gain, ref.K)  # deterministic: the same K exactly
    spec = d.delay_aware
    assert (spec.delay_s, spec.delay_from, spec.robustness, spec.objective) == (
        6.2, "run", 1.5, "balanced")  # fmt: skip
    assert spec.margin_s == pytest.approx(ref.margin_s, rel=1e-9)
    assert spec.margin_s >= 1.5 * 6.2
    assert spec.rightmost_per_s == pytest.approx(ref.rightmost_per_s, rel=1e-9)
    assert spec.predicted_wander_m == pytest.approx(ref.wander.rms_m, rel=1e-9)
    entries = list(cache.glob("*.json"))
    assert [e.stem for e in entries] == [spec.cache_key]
    # the second load reads the entry: no optimization
    monkeypatch.setattr(delay_design, "delay_aware_design", FakeOptimizer(fail="must not run"))
    again = load_scenario(path)
    assert again.design == d
    np.testing.assert_array_equal(again.design.gain, ref.K)
    # the log's metadata carries K and the options; rebuilt as it was
    meta = json.loads(json.dumps(sc.to_dict()["design"]))
    assert meta["K"] == [list(r) for r in d.K]
    assert meta["delay_aware"]["delay_s"] == 6.2
    assert meta["delay_aware"]["start"] == {"method": "lqr"}
    assert design_from_dict(meta) == d


# ------------------------------------------------------------------ options and errors


@pytest.mark.parametrize(
    ("design", "field", "words"),
    [
        ("delay_s = -1.0", "design.delay_s", "positive"),
        ('delay_s = "6.2"', "design.delay_s", "number"),
        ("robustness = 0.5", "design.robustness", "at least 1"),
        ('objective = "fast"', "design.objective", "balanced, decay, wander"),
        ("poles = [-1.0, -2.0, 3.0, -4.0]", "design.poles", "negative"),
        ("poles = [-1.0, -2.0]", "design.poles", "4 numbers"),
        ("poles = [-1.0, -2.0, -3.0, -4.0]\nq_diag = [1.0, 1.0, 1.0, 1.0]", "design.poles",
         "not both"),
        ("q_diag = [1.0, 1.0]", "design.q_diag", "4 numbers"),
        ("r_diag = [-1.0, 1.0]", "design.r_diag", "positive"),
        ("K = [[1.0, 1.0, 1.0, 1.0], [1.0, 1.0, 1.0, 1.0]]", "design.K", "unknown key"),
        ("iterations = 3", "design.iterations", "unknown key"),
    ],
)  # fmt: skip
def test_bad_options_name_the_field(tmp_path, cache, fake, design, field, words):
    with pytest.raises(ScenarioError) as exc:
        load_scenario(_scenario(tmp_path, design))
    assert str(exc.value).startswith(field), str(exc.value)
    assert words in str(exc.value)
    assert fake.calls == []  # rejected before any optimization


def test_wander_objective_without_noise_or_gusts_is_refused(tmp_path, cache, fake):
    env = "noise = false\nwind = true\ndrag = false"  # gusts without drag push nothing
    with pytest.raises(ScenarioError, match=r"^design\.objective: 'balanced' weighs"):
        load_scenario(_scenario(tmp_path, "", env))
    sc = load_scenario(_scenario(tmp_path, 'objective = "decay"', env))
    assert sc.design.delay_aware.objective == "decay"
    assert fake.calls[0][2] == "decay"


def test_no_feasible_design_is_a_scenario_error(tmp_path, cache, monkeypatch):
    failing = FakeOptimizer(fail="no feasible design: the best delay margin ...")
    monkeypatch.setattr(delay_design, "delay_aware_design", failing)
    with pytest.raises(ScenarioError, match=r"^design: delay-aware design at τ = 6.2 s: no "):
        load_scenario(_scenario(tmp_path, "robustness = 50"))


def test_options_reach_the_optimizer(tmp_path, cache, fake):
    table = ('robustness = 2.0\nobjective = "wander"\n'
             "q_diag = [2.0, 1.0, 1.0, 1.0]\nr_diag = [500.0, 500.0]")  # fmt: skip
    sc = load_scenario(_scenario(tmp_path, table))
    tau, r, obj, kw = fake.calls[0]
    assert (tau, r, obj) == (6.2, 2.0, "wander")
    assert kw["wander_model"] == WanderModel.from_scenario(sc)
    assert (kw["restarts"], kw["iterations"], kw["rescale"]) == (1, 25, True)
    np.testing.assert_array_equal(sc.design.gain, lqr_design((2, 1, 1, 1), (500, 500)).gain)
    assert sc.design.delay_aware.start_dict() == {
        "method": "lqr", "q_diag": [2.0, 1.0, 1.0, 1.0], "r_diag": [500.0, 500.0]}  # fmt: skip


# ------------------------------------------------------------------ --delay overrides


def test_a_design_following_the_run_is_redone_for_a_new_delay(tmp_path, cache, fake):
    sc = load_scenario(_scenario(tmp_path, ""))
    assert [c[0] for c in fake.calls] == [6.2]
    moved = with_overrides(sc, delay_s=3.0)
    assert moved.design.delay_aware.delay_s == 3.0
    assert moved.design.delay_aware.delay_from == "run"
    assert [c[0] for c in fake.calls] == [6.2, 3.0]
    assert moved.design.delay_aware.cache_key != sc.design.delay_aware.cache_key
    # back at 6.2 s: the cached entry, no optimization
    assert with_overrides(moved, delay_s=6.2).design == sc.design
    assert len(fake.calls) == 2
    # other overrides, and the same delay, keep the design as it is
    assert with_overrides(sc, duration_s=10.0, seed=3).design is sc.design
    assert with_overrides(sc, delay_s=6.2).design is sc.design
    # redesign=False keeps K (a sweep of one K over delays)
    kept = with_overrides(sc, delay_s=3.0, redesign=False)
    assert kept.design is sc.design and kept.delay_s == 3.0


def test_a_pinned_design_delay_ignores_the_run_delay(tmp_path, cache, fake):
    sc = load_scenario(_scenario(tmp_path, "delay_s = 2.0"))
    assert sc.delay_s == 6.2
    assert sc.design.delay_aware.delay_s == 2.0
    assert sc.design.delay_aware.delay_from == "design"
    moved = with_overrides(sc, delay_s=1.0)
    assert moved.design is sc.design
    assert [c[0] for c in fake.calls] == [2.0]


# ------------------------------------------------------------------ the cache


def _key(**changes) -> str:
    from tandem.vehicles.design import DelayAwareSpec

    spec = DelayAwareSpec(delay_s=changes.pop("delay_s", 6.2), **{
        k: changes.pop(k) for k in ("robustness", "objective", "start_method",
                                    "start_q_diag", "start_poles") if k in changes})  # fmt: skip
    model = changes.pop("model", WanderModel())
    assert not changes
    return design_cache.design_key(design_cache.design_inputs(spec, model))


def test_the_key_covers_every_input(monkeypatch):
    import dataclasses

    from tandem.vehicles.sensors import NoiseParams
    from tandem.vehicles.wind import DrydenParams

    base = _key()
    assert _key() == base  # stable
    m = WanderModel()
    variants = {
        "tau": _key(delay_s=6.201),
        "robustness": _key(robustness=1.6),
        "objective": _key(objective="wander"),
        "start q": _key(start_q_diag=(2.0, 1.0, 1.0, 1.0)),
        "start poles": _key(start_method="place", start_poles=(-1, -2, -3, -4)),
        "noise": _key(model=dataclasses.replace(m, noise=NoiseParams(position_m=0.2))),
        "no noise": _key(model=dataclasses.replace(m, noise=None)),
        "w20": _key(model=dataclasses.replace(m, wind=DrydenParams(w20_mps=2.0))),
        "drag": _key(model=dataclasses.replace(m, drag_per_mass_1pm=0.0)),
        "rate": _key(model=dataclasses.replace(m, control_dt_s=2e-3)),
    }
    monkeypatch.setattr(design_cache, "CACHE_VERSION", design_cache.CACHE_VERSION + 1)
    variants["version"] = _key()
    monkeypatch.setattr(design_cache, "CACHE_VERSION", design_cache.CACHE_VERSION - 1)
    monkeypatch.setattr(design_cache, "_code_digest", lambda: "another optimizer")
    variants["code"] = _key()
    assert base not in variants.values()
    assert len(set(variants.values())) == len(variants), variants


def test_cache_folder_follows_xdg(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert design_cache.cache_folder() == tmp_path / "tandem" / "designs"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/path")  # not absolute: ignored (XDG)
    assert design_cache.cache_folder() == Path.home() / ".cache" / "tandem" / "designs"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert design_cache.cache_folder() == Path.home() / ".cache" / "tandem" / "designs"


def test_cache_modes_and_atomic_entry(tmp_path, cache, fake):
    sc = load_scenario(_scenario(tmp_path, ""))
    assert stat.S_IMODE(cache.stat().st_mode) == 0o700
    assert stat.S_IMODE(cache.parent.stat().st_mode) == 0o700
    entry = cache / f"{sc.design.delay_aware.cache_key}.json"
    assert stat.S_IMODE(entry.stat().st_mode) == 0o600
    raw = json.loads(entry.read_text())
    assert raw["key"] == entry.stem
    assert raw["inputs"]["tau_s"] == 6.2
    assert not list(cache.glob(".*.tmp"))  # no temporary left behind


@pytest.mark.parametrize(
    "junk",
    ["", "{not json", '{"key": "another"}', "[1, 2]", None],  # None: a K with NaN
)
def test_a_broken_entry_is_ignored_and_rewritten(tmp_path, cache, fake, junk):
    path = _scenario(tmp_path, "")
    first = load_scenario(path).design
    entry = cache / f"{first.delay_aware.cache_key}.json"
    if junk is None:
        raw = json.loads(entry.read_text())
        raw["K"][0][0] = "NaN"
        junk = json.dumps(raw)
    entry.write_text(junk)
    again = load_scenario(path).design
    assert again == first
    assert len(fake.calls) == 2  # recomputed ...
    assert json.loads(entry.read_text())["key"] == entry.stem  # ... and rewritten
    load_scenario(path)
    assert len(fake.calls) == 2


def test_an_unusable_cache_folder_still_designs(tmp_path, monkeypatch, fake, caplog):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker))  # the folder would be under a file
    sc = load_scenario(_scenario(tmp_path, ""))
    assert sc.design.method == "delay-aware"
    assert len(fake.calls) == 1
    assert "designing without a cache" in caplog.text


def _load_in_child(path: str, count_file: str, out: str) -> None:
    delay_design.delay_aware_design = FakeOptimizer(sleep_s=0.5, count_file=count_file)
    sc = load_scenario(path)
    Path(out).write_text(json.dumps(sc.design.to_dict()["K"]))


def test_processes_starting_together_run_one_optimization(tmp_path, cache):
    path = _scenario(tmp_path, "")
    count = tmp_path / "calls.txt"
    ctx = multiprocessing.get_context("fork")
    procs = [ctx.Process(target=_load_in_child, args=(str(path), str(count),
                                                      str(tmp_path / f"K{i}.json")))
             for i in range(4)]  # fmt: skip
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    assert len(count.read_text().split()) == 1
    Ks = {(tmp_path / f"K{i}.json").read_text() for i in range(4)}
    assert len(Ks) == 1
