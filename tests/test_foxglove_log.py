"""Foxglove well-known messages in a run's log, read with the official `mcap` reader.

Both engines: an in-process run that lands (descent and touchdown events) and a SITL
lockstep run with a radio outage (the controllers' radio-loss hold, lost samples).
Every well-known message is validated against the published JSON schema (the channel's
schema, byte for byte the vendored file); the transforms and fixes are checked against
/quad/state and /ugv/state at the same sim time, with an independent rotation oracle;
the rate is 30 Hz of sim time; `tandem check` and `tandem log info` read the logs.
"""

from __future__ import annotations

import inspect
import json
import math
import re
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from tandem.analysis.logformat.foxglove import (
    LOG_TOPIC,
    MAX_HELD_FRAMES,
    QUAD_FIX_TOPIC,
    RATE_HZ,
    SCENE_TOPIC,
    TF_TOPIC,
    UGV_FIX_TOPIC,
    WELL_KNOWN,
    FoxgloveDeriver,
    decimate,
    schema_data,
)
from tandem.analysis.logformat.reader import read_log
from tandem.analysis.logformat.schema import METADATA_SCENARIO, TOPICS
from tandem.analysis.logformat.writer import LogWriter
from tandem.comms.frames import (
    DEFAULT_HOME,
    global_to_ned,
    paper_to_ned_euler,
    paper_to_ned_ugv_pose,
)
from tests.conftest import free_tcp_port, free_udp_ports

pytestmark = pytest.mark.timeout(600)

SCHEMA_DIR = Path(__file__).resolve().parents[1] / "analysis/logformat/foxglove_schemas"


def _tandem(*args: str, timeout_s: float = 500) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "tandem.sitl.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )


@pytest.fixture(scope="module")
def inprocess_log(tmp_path_factory) -> Path:
    """seed-delay-1s in process for 55 s: it descends (~45 s) and lands (~51 s)."""
    out = tmp_path_factory.mktemp("inprocess")
    r = _tandem(
        "run", "seed-delay-1s", "--inprocess", "--duration", "55", "--out", str(out), "--quiet"
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return out / "run.mcap"


@pytest.fixture(scope="module")
def sitl_log(tmp_path_factory) -> Path:
    """ideal-delay-1s SITL lockstep for 9 s, the radio out from 2 s to 5 s: both
    controllers hold at 3.25 s (τ + grace after the last sample) and resume."""
    out = tmp_path_factory.mktemp("sitl")
    q, u = free_udp_ports(2)
    r = _tandem(
        "run",
        "ideal-delay-1s",
        "--duration",
        "9",
        "--outage",
        "2:3",
        "--out",
        str(out),
        "--quiet",
        "--zenoh",
        f"tcp/127.0.0.1:{free_tcp_port()}",
        "--ports",
        f"{q},{u}",
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return out / "run.mcap"


def _messages(path: Path) -> dict[str, list[tuple[int, dict]]]:
    """Every well-known message: topic → [(log time ns, decoded JSON)], checking each
    channel's encodings and that its schema is the published one."""
    out: dict[str, list[tuple[int, dict]]] = defaultdict(list)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        topics = {ch.topic for ch in summary.channels.values()}
        assert set(WELL_KNOWN) <= topics and set(TOPICS) <= topics
        for schema, channel, message in reader.iter_messages(topics=list(WELL_KNOWN)):
            assert channel.message_encoding == "json"
            assert schema.encoding == "jsonschema"
            assert schema.name == WELL_KNOWN[channel.topic]
            assert schema.data == (SCHEMA_DIR / f"{schema.name[9:]}.json").read_bytes()
            out[channel.topic].append((message.log_time, json.loads(message.data)))
    return out


def _validate(msgs: dict[str, list[tuple[int, dict]]]) -> None:
    for topic, name in WELL_KNOWN.items():
        schema = json.loads(schema_data(name))
        validator = jsonschema.validators.validator_for(schema)(schema)
        for t_ns, m in msgs[topic]:
            validator.validate(m)
            stamps = [x["timestamp"] for x in m.get("transforms", m.get("entities", [m]))]
            assert {s["sec"] * 10**9 + s["nsec"] for s in stamps} == {t_ns}  # the sim time


def _rotation(q: dict) -> np.ndarray:
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _zyx(phi: float, theta: float, psi: float) -> np.ndarray:
    """R_z(ψ)·R_y(θ)·R_x(φ), built from the three elementary rotations."""
    c, s = math.cos, math.sin
    rx = np.array([[1, 0, 0], [0, c(phi), -s(phi)], [0, s(phi), c(phi)]])
    ry = np.array([[c(theta), 0, s(theta)], [0, 1, 0], [-s(theta), 0, c(theta)]])
    rz = np.array([[c(psi), -s(psi), 0], [s(psi), c(psi), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _check_frames(path: Path, msgs, duration_s: float, atol_m: float) -> None:
    log = read_log(path, ("/quad/state", "/ugv/state"))
    assert not log.truncated
    deck_top = log.scenario["deck"]["top_m"]
    q, u = log.rows["/quad/state"], log.rows["/ugv/state"]
    tf = msgs[TF_TOPIC]
    # 30 Hz of sim time: one frame per 1/30 s, the first physics row at or after k/30
    n_frames = math.floor(duration_s * RATE_HZ + 1e-6) + 1
    for topic in (TF_TOPIC, SCENE_TOPIC, QUAD_FIX_TOPIC, UGV_FIX_TOPIC):
        times = np.array([t for t, _ in msgs[topic]]) * 1e-9
        assert len(times) == n_frames, topic
        k = np.arange(n_frames)
        dt = 1.0 / log.scenario["physics_rate_hz"]
        assert np.all(times >= k / RATE_HZ - 1e-7) and np.all(times < k / RATE_HZ + dt), topic
    for t_ns, m in tf:
        i = int(np.searchsorted(q[:, 0], t_ns * 1e-9 - 1e-10))
        assert abs(q[i, 0] - t_ns * 1e-9) < 1e-9 and abs(u[i, 0] - q[i, 0]) < 1e-9
        by_child = {t["child_frame_id"]: t for t in m["transforms"]}
        assert set(by_child) == {"quad", "ugv", "deck"}
        quad, ugv, deck = by_child["quad"], by_child["ugv"], by_child["deck"]
        assert (quad["parent_frame_id"], ugv["parent_frame_id"], deck["parent_frame_id"]) == (
            "world",
            "world",
            "ugv",
        )
        c = {n: q[i, TOPICS["/quad/state"].columns.index(n)] for n in TOPICS["/quad/state"].columns}
        p = quad["translation"]
        np.testing.assert_allclose(
            [p["x"], p["y"], p["z"]], [c["x_m"], c["y_m"], c["z_m"]], atol=atol_m
        )
        np.testing.assert_allclose(
            _rotation(quad["rotation"]), _zyx(c["phi_rad"], c["theta_rad"], c["psi_rad"]), atol=1e-8
        )
        X, Y, heading = u[i, 1:4]
        p = ugv["translation"]
        np.testing.assert_allclose([p["x"], p["y"], p["z"]], [X, Y, 0.0], atol=atol_m)
        np.testing.assert_allclose(_rotation(ugv["rotation"]), _zyx(0, 0, heading), atol=1e-8)
        assert deck["translation"] == {"x": 0.0, "y": 0.0, "z": deck_top}
    # the map: the GCS's projection about the GCS's home, back to paper x, y, z; the
    # heading the GCS's yaw (comms.frames), clockwise from north, in [0, 2π)
    qc, uc = TOPICS["/quad/state"].columns, TOPICS["/ugv/state"].columns
    for topic, frame in ((QUAD_FIX_TOPIC, "quad"), (UGV_FIX_TOPIC, "ugv")):
        for (t_ns, fix), (_, m) in zip(msgs[topic][::29], tf[::29], strict=True):
            assert fix["frame_id"] == frame and fix["position_covariance_type"] == 0
            north, east, down = global_to_ned(
                fix["latitude"], fix["longitude"], fix["altitude"], *DEFAULT_HOME
            )
            p = next(t for t in m["transforms"] if t["child_frame_id"] == frame)["translation"]
            np.testing.assert_allclose([north, -east, -down], [p["x"], p["y"], p["z"]], atol=1e-3)
            i = int(np.searchsorted(q[:, 0], t_ns * 1e-9 - 1e-10))
            if frame == "quad":
                r = q[i]
                yaw = paper_to_ned_euler(*(r[qc.index(n)] for n in ("phi_rad", "theta_rad",
                                                                   "psi_rad")))[2]  # fmt: skip
                assert fix["altitude"] == pytest.approx(DEFAULT_HOME[2] + r[qc.index("z_m")])
            else:
                yaw = paper_to_ned_ugv_pose(*(u[i, uc.index(n)] for n in uc[1:]))[2]
            assert 0.0 <= fix["heading"] < 2 * math.pi
            assert math.remainder(fix["heading"] - yaw, 2 * math.pi) == pytest.approx(0, abs=1e-9)
    # the scene: the deck's footprint from the scenario, the error arrow from the state
    _, scene = msgs[SCENE_TOPIC][-1]
    ents = {e["id"]: e for e in scene["entities"]}
    assert set(ents) == {"ugv", "deck", "quad", "error"}
    size = ents["deck"]["cubes"][0]["size"]
    assert (size["x"], size["y"]) == (
        log.scenario["deck"]["length_m"],
        log.scenario["deck"]["width_m"],
    )
    assert all(e["frame_locked"] for k, e in ents.items() if k != "error")
    assert ents["error"]["frame_id"] == "world"
    bottoms = [c["pose"]["position"]["z"] - c["size"]["z"] / 2 for c in ents["quad"]["cubes"]]
    assert min(bottoms) == pytest.approx(0.0)  # the quadrotor drawn on its reference point
    deck_cube = ents["deck"]["cubes"][0]  # its top at the deck frame's origin
    assert deck_cube["pose"]["position"]["z"] + deck_cube["size"]["z"] / 2 == pytest.approx(0)
    colors = [c["color"]["a"] for e in ents.values() for kind in ("cubes", "arrows", "lines",
              "texts") for c in e[kind]]  # fmt: skip
    assert len(colors) == 8 and min(colors) > 0.5  # 5 cubes, an arrow, a line, a label
    arrow = ents["error"]["arrows"][0]
    e = q[-1, [1, 3]] - u[-1, [1, 2]]
    assert arrow["shaft_length"] + arrow["head_length"] == pytest.approx(np.hypot(*e), abs=1e-6)
    assert arrow["pose"]["position"]["z"] == deck_top


def _events(msgs) -> list[tuple[float, str, str]]:
    return [(t * 1e-9, m["name"], m["message"]) for t, m in msgs[LOG_TOPIC]]


def test_inprocess_log_carries_valid_foxglove_messages(inprocess_log):
    msgs = _messages(inprocess_log)
    _validate(msgs)
    _check_frames(inprocess_log, msgs, 55.0, atol_m=2e-9)  # fixed point, 9 decimals
    log = read_log(inprocess_log, ("/landing", "/contact"))
    events = _events(msgs)
    descent = log.rows["/landing"][log.rows["/landing"][:, 1] == 1, 0]
    touchdown = log.rows["/contact"][log.rows["/contact"][:, 1] == 3, 0]
    assert len(descent) == 1 and len(touchdown) == 1  # the run lands
    assert [t for t, _, text in events if text.startswith("descent started")] == [
        pytest.approx(descent[0], abs=1e-9)
    ]
    assert [t for t, _, text in events if text.startswith("touchdown on the deck")] == [
        pytest.approx(touchdown[0], abs=1e-9)
    ]


def test_sitl_lockstep_log_carries_valid_foxglove_messages(sitl_log):
    msgs = _messages(sitl_log)
    _validate(msgs)
    _check_frames(sitl_log, msgs, 9.0, atol_m=2e-9)
    log = read_log(sitl_log, ("/failsafe",))
    events = _events(msgs)
    fs = log.rows["/failsafe"]
    holds = fs[fs[:, 2] == 1]
    assert len(holds) == 2  # each controller once
    got = sorted((t, name) for t, name, text in events if "radio-loss hold" in text)
    assert got == sorted(
        (pytest.approx(t, abs=1e-9), "quad-ctrl" if v == 1 else "ugv-ctrl") for t, v in holds[:, :2]
    )
    assert any(name == "radio" and "lost in an outage" in text for _, name, text in events)
    assert events[-1][1:] == ("recorder", "run ended: duration at t = 9.000 s")


@pytest.mark.parametrize("which", ["inprocess_log", "sitl_log"])
def test_check_and_log_info_read_the_new_logs(which, request):
    path = request.getfixturevalue(which)
    r = _tandem("check", str(path), "--json", timeout_s=120)
    assert r.returncode in (0, 1), r.stderr  # a verdict (1: negative), not bad input
    assert isinstance(json.loads(r.stdout), dict) and "Traceback" not in r.stderr
    r = _tandem("log", "info", str(path), "--json", timeout_s=120)
    assert r.returncode == 0, r.stderr
    info = {t["topic"]: t for t in json.loads(r.stdout)["topics"]}
    assert info[TF_TOPIC]["rate_hz"] == pytest.approx(RATE_HZ, rel=0.02)
    assert info[LOG_TOPIC]["events"] and info[LOG_TOPIC]["gaps"] == 0


def test_a_truncated_log_is_intact_up_to_its_flat_topics(tmp_path):
    """The Foxglove chunks are written after the rows they come from: a killed writer's
    log is intact up to the flat topics' last row, whatever the derived ones hold."""
    path = tmp_path / "run.mcap"
    w = LogWriter(path, foxglove=True)
    w.metadata(METADATA_SCENARIO, {"deck": {"top_m": 1.0, "length_m": 1.0, "width_m": 0.8}})
    t = np.arange(0, 2001) * 1e-3
    quad = np.zeros((len(t), len(TOPICS["/quad/state"].columns)))
    quad[:, 0], quad[:, 5] = t, 5.0
    ugv = np.zeros((len(t), 4))
    ugv[:, 0] = t
    w.add_rows("/quad/state", quad)
    w.add_rows("/ugv/state", ugv)
    w.flush()
    late_q, late_u = quad[-1:].copy(), ugv[-1:].copy()
    late_q[0, 0] = late_u[0, 0] = 3.0
    w.add_rows("/quad/state", late_q)
    w.add_rows("/ugv/state", late_u)
    w._f.flush()  # the rows of 3 s are in the file, their Foxglove frame held back
    cut = path.read_bytes()
    w.close()
    (tmp_path / "cut.mcap").write_bytes(cut)
    log = read_log(tmp_path / "cut.mcap", (), require_metadata=False)
    assert log.truncated and log.last_time_s == pytest.approx(3.0)
    assert log.topics[TF_TOPIC].times_s[-1] == pytest.approx(2.0)
    done = read_log(path, (), require_metadata=False)
    assert done.topics[TF_TOPIC].count == 61 + 1  # 0..2 s at 30 Hz, then 3 s


def test_decimation_and_the_join_of_separate_streams():
    """Rows of the two vehicles in blocks of any size, in any interleaving: the same
    frames, one per 1/30 s, as in one block."""
    t = np.arange(0, 3001) * 1e-3
    quad = np.zeros((len(t), len(TOPICS["/quad/state"].columns)))
    quad[:, 0], quad[:, 1] = t, np.sin(t)
    ugv = np.zeros((len(t), 4))
    ugv[:, 0], ugv[:, 1] = t, np.cos(t)
    whole = FoxgloveDeriver()
    ref = whole.add("/quad/state", quad) + whole.add("/ugv/state", ugv)
    assert len(ref) == 4 * 91  # frames 0..90: 3 s at 30 Hz
    split = FoxgloveDeriver()
    got = []
    rng = np.random.default_rng(1)
    qi = ui = 0
    while qi < len(t) or ui < len(t):
        if rng.random() < 0.5 and qi < len(t):
            n = int(rng.integers(1, 200))
            got += split.add("/quad/state", quad[qi : qi + n])
            qi += n
        elif ui < len(t):
            n = int(rng.integers(1, 200))
            got += split.add("/ugv/state", ugv[ui : ui + n])
            ui += n
    assert sorted(got) == sorted(ref)
    kept, last = decimate(quad, -1)
    assert last == 90 and len(kept) == 91
    assert np.all(np.diff(kept[:, 0]) > 1 / 30 - 1.001e-3)


def _state_rows(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    quad = np.zeros((len(t), len(TOPICS["/quad/state"].columns)))
    quad[:, 0], quad[:, 1] = t, np.sin(t)
    ugv = np.zeros((len(t), 4))
    ugv[:, 0], ugv[:, 1] = t, np.cos(t)
    return quad, ugv


def test_one_stream_far_ahead_of_the_other_loses_no_frame():
    """The quadrotor's rows 5 s (150 frames) ahead of the UGV's, in 50 ms blocks, as a
    recorder may get them from two sims: every frame of 20 s, each held until its pair."""
    t = np.arange(0, 20_001) * 1e-3
    quad, ugv = _state_rows(t)
    d = FoxgloveDeriver()
    got = []
    lead = 5000
    for i in range(0, len(t) + lead, 50):
        got += d.add("/quad/state", quad[i : i + 50])
        if i >= lead:
            got += d.add("/ugv/state", ugv[i - lead : i - lead + 50])
    tf = [m for m in got if m.topic == TF_TOPIC]
    assert len(tf) == 20 * 30 + 1
    assert [m.log_time_ns for m in tf] == sorted(m.log_time_ns for m in tf)


def test_a_stream_that_stops_leaves_a_bounded_hold():
    """The UGV's rows stop at 2 s, the quadrotor's go on: its frames are held for a pair
    that never comes, at most MAX_HELD_FRAMES of them; a UGV frame the quadrotor has
    passed is dropped at once."""
    t = np.arange(0, 2001) * 1e-3
    quad, ugv = _state_rows(t)
    d = FoxgloveDeriver(rate_hz=1000.0)  # a frame per row: the bound in 20 s of rows
    assert len(d.add("/ugv/state", ugv[::2])) == 0  # every other UGV row only
    d.add("/quad/state", quad[1::2])  # frames the UGV stream has passed (odd ms)
    assert not d._held["/quad/state"] and list(d._held["/ugv/state"]) == [2000]
    late = np.arange(2001, 2001 + MAX_HELD_FRAMES + 5000) * 1e-3
    more, _ = _state_rows(late)
    for i in range(0, len(more), 1000):
        assert d.add("/quad/state", more[i : i + 1000]) == []
    assert len(d._held["/quad/state"]) == MAX_HELD_FRAMES


def _layout_keys(cls) -> set[str]:
    """The JSON keys of a foxglove.layouts config class (and its bases): what Foxglove's
    current layout schema knows (the SDK's generated model, `_to_dict`)."""
    keys: set[str] = set()
    for c in cls.__mro__:
        if "_to_dict" in c.__dict__:
            keys |= set(re.findall(r'^\s*"(\w+)":', inspect.getsource(c.__dict__["_to_dict"]),
                                   re.M))  # fmt: skip
    return keys


def test_the_layout_uses_only_keys_foxglove_knows():
    """Every key of the layout's panel configs is one of Foxglove's current layout model
    (foxglove-sdk's `foxglove.layouts`, generated from the app's schema): a renamed or
    obsolete key (axisScale for axisSize, a grid's frameLocked) would be ignored."""
    fl = pytest.importorskip("foxglove.layouts")
    layout = json.loads((Path(__file__).resolve().parents[1] / "docs/foxglove-layout.json")
                        .read_text())  # fmt: skip
    title = {"foxglovePanelTitle"}  # the panel's title, kept beside its config

    def check(cfg: dict, cls, where: str) -> None:
        unknown = set(cfg) - _layout_keys(cls) - title
        assert not unknown, f"{where}: {sorted(unknown)} not in {cls.__name__}"

    for key, cfg in layout["configById"].items():
        kind = key.split("!")[0]
        if kind == "3D":
            check(cfg, fl.ThreeDeeConfig, key)
            check(cfg["cameraState"], fl.ThreeDeeCameraState, key + " cameraState")
            check(cfg["scene"], fl.BaseRendererSceneSettings, key + " scene")
            check(cfg["scene"]["transforms"], fl.BaseRendererTransforms, key + " transforms")
            check(cfg["publish"], fl.ThreeDeePublishSettings, key + " publish")
            for layer in cfg["layers"].values():
                check(layer, fl.BaseRendererGridLayerSettings, key + " layer")
            for frame in cfg["transforms"].values():
                check(frame, fl.BaseRendererLayerSettingsTransform, key + " frame")
            for topic in cfg["topics"].values():
                check(topic, fl.BaseRendererSceneUpdateTopicSettings, key + " topic")
            assert cfg["fixedFrame"] == "world"
        elif kind == "map":
            check(cfg, fl.MapConfig, key)
        elif kind == "Plot":
            check(cfg, fl.PlotConfig, key)
            for series in cfg["paths"]:
                check(series, fl.PlotSeries, key + " series")
            if "xAxisPath" in cfg:
                check(cfg["xAxisPath"], fl.PlotXAxisPath, key + " xAxisPath")
        else:
            assert kind == "RosOut"  # the Log panel's type (its legacy name)
            check(cfg, fl.LogConfig, key)


def test_the_layout_names_only_topics_fields_and_frames_that_logs_have():
    """docs/foxglove-layout.json (Foxglove's export format): each Plot path is a column of
    a flat topic, each 3D, Map and Log topic a well-known one, each frame one we send."""
    layout = json.loads((Path(__file__).resolve().parents[1] / "docs/foxglove-layout.json")
                        .read_text())  # fmt: skip
    panels = layout["configById"]
    assert {key.split("!")[0] for key in panels} == {"3D", "map", "Plot", "RosOut"}

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)  # every panel placed, once
    frames = {"world", "quad", "ugv", "deck"}
    plotted = 0
    for key, cfg in panels.items():
        kind = key.split("!")[0]
        if kind == "Plot":
            x_axis = cfg.get("xAxisPath", {}).get("value")
            for s in cfg["paths"]:
                for path in (s["value"], s.get("xValuePath"), x_axis):
                    if path is None:
                        continue
                    topic, _, field = path.rpartition(".")
                    assert field in TOPICS[topic].columns, path
                    plotted += 1
        elif kind == "3D":
            assert set(cfg["topics"]) <= set(WELL_KNOWN) and cfg["followTf"] in frames
            assert {k.removeprefix("frame:") for k in cfg["transforms"]} <= frames
        elif kind == "map":
            assert cfg["followTopic"] in (QUAD_FIX_TOPIC, UGV_FIX_TOPIC)
            assert set(cfg["topicColors"]) == {QUAD_FIX_TOPIC, UGV_FIX_TOPIC}
        else:
            assert cfg["topicToRender"] == LOG_TOPIC
    assert plotted >= 9  # figs. 1/4 (2 series), 2/5 (2 × x, y), 3 (x, y, z), landing
