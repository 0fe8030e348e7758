"""`tandem run --foxglove PORT`: the run served live over the Foxglove WebSocket protocol.

A real WebSocket client (the `websockets` package, the SDK's subprotocol
`foxglove.sdk.v1`) connects while a run goes, reads serverInfo and the advertised
channels, subscribes to every one, and decodes the binary message-data frames (opcode 1,
subscription id, log time, payload): each payload is JSON valid against its channel's
schema (the published Foxglove schema for the well-known topics, the log's for the flat
ones). In process (as fast as it goes, a client that never reads subscribed beside) and
SITL real time (the recorder serves). A taken port: one line, exit 2, nothing run.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import websockets

from tandem.analysis.logformat.foxglove import (
    LOG_TOPIC,
    QUAD_FIX_TOPIC,
    SCENE_TOPIC,
    TF_TOPIC,
    UGV_FIX_TOPIC,
    WELL_KNOWN,
    schema_data,
)
from tandem.analysis.logformat.schema import TOPICS
from tandem.sitl.live_view import EVENT_TOPICS, LIVE_TOPICS, LiveView
from tests.conftest import free_tcp_port, free_udp_ports

pytestmark = pytest.mark.timeout(300)

SUBPROTOCOL = "foxglove.sdk.v1"
ALL_TOPICS = (*WELL_KNOWN, *LIVE_TOPICS, *EVENT_TOPICS)
PERIODIC = (TF_TOPIC, SCENE_TOPIC, QUAD_FIX_TOPIC, UGV_FIX_TOPIC, *LIVE_TOPICS)


async def _connect(port: int, deadline: float):
    """A client connection, retried until the server listens (or the deadline)."""
    while True:
        try:
            return await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],
                                            max_size=None)  # fmt: skip
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.05)


async def _watch(port: int, want: int, timeout_s: float, idle_port_client: bool = False):
    """Connect, subscribe to every channel, and collect until each periodic topic has
    `want` messages. Returns (server info, channels by topic, topic → [(log time ns,
    payload bytes)], topic → [arrival time, monotonic s]). idle_port_client: also a
    second client that subscribes to everything and never reads (a slow viewer)."""
    deadline = time.monotonic() + timeout_s
    ws = await _connect(port, deadline)
    idle = await _connect(port, deadline) if idle_port_client else None
    try:
        assert ws.subprotocol == SUBPROTOCOL
        info = json.loads(await asyncio.wait_for(ws.recv(), timeout_s))
        assert info["op"] == "serverInfo"
        channels: dict[str, dict] = {}
        while len(channels) < len(ALL_TOPICS):
            m = json.loads(await asyncio.wait_for(ws.recv(), timeout_s))
            if m["op"] == "advertise":
                channels.update({c["topic"]: c for c in m["channels"]})
        subs = [{"id": i, "channelId": channels[t]["id"]} for i, t in enumerate(ALL_TOPICS)]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        if idle is not None:
            await idle.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        got: dict[str, list[tuple[int, bytes]]] = defaultdict(list)
        arrived: dict[str, list[float]] = defaultdict(list)  # monotonic s, as got
        while min(len(got[t]) for t in PERIODIC) < want:
            left = deadline - time.monotonic()
            assert left > 0, {t: len(got[t]) for t in ALL_TOPICS}
            m = await asyncio.wait_for(ws.recv(), left)
            if isinstance(m, bytes) and m[0] == 1:  # message data
                sub, log_time = struct.unpack_from("<IQ", m, 1)
                got[ALL_TOPICS[sub]].append((log_time, bytes(m[13:])))
                arrived[ALL_TOPICS[sub]].append(time.monotonic())
        return info, channels, got, arrived
    finally:
        await ws.close()
        if idle is not None:
            idle.transport.abort()


def _check(channels: dict[str, dict], got: dict[str, list[tuple[int, bytes]]]) -> None:
    """Every channel advertised with its schema; every payload JSON of that schema."""
    for topic in ALL_TOPICS:
        c = channels[topic]
        assert (c["encoding"], c["schemaEncoding"]) == ("json", "jsonschema"), topic
        if topic in WELL_KNOWN:
            assert c["schemaName"] == WELL_KNOWN[topic]
            assert json.loads(c["schema"]) == json.loads(schema_data(WELL_KNOWN[topic]))
        else:
            assert json.loads(c["schema"]) == json.loads(TOPICS[topic].json_schema())
    for topic, msgs in got.items():
        schema = json.loads(channels[topic]["schema"])
        validator = jsonschema.validators.validator_for(schema)(schema)
        times = []
        for log_time, payload in msgs:
            m = json.loads(payload)
            validator.validate(m)
            if "t_s" in m:  # a flat topic: log time = its sim time
                assert log_time == round(m["t_s"] * 1e9)
            times.append(log_time)
        if topic in PERIODIC:  # 30 Hz of sim time, in order
            dt = np.diff(times) * 1e-9
            assert np.all(dt > 1 / 30 - 1.001e-3), topic
    tf = json.loads(got[TF_TOPIC][-1][1])
    assert {t["child_frame_id"] for t in tf["transforms"]} == {"quad", "ugv", "deck"}


def _start(args: list[str], out: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "tandem.sitl.cli", "run", *args, "--out", str(out), "--quiet"]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # fmt: skip


def _finish(proc: subprocess.Popen, timeout_s: float) -> tuple[str, str]:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return out, err


def test_inprocess_run_is_served_live_and_a_slow_client_does_not_block_it(tmp_path):
    port = free_tcp_port()
    proc = _start(["seed-delay-1s", "--inprocess", "--duration", "300", "--foxglove",
                   str(port)], tmp_path)  # fmt: skip
    try:
        info, channels, got, _ = asyncio.run(_watch(port, 60, 120, idle_port_client=True))
    finally:
        _, err = _finish(proc, 240)
    assert proc.returncode == 0, err[-3000:]  # the idle client did not hold the run up
    assert f"live view on ws://127.0.0.1:{port}" in err
    assert info["name"] == "tandem"
    _check(channels, got)


def test_sitl_realtime_run_is_served_live_by_the_recorder(tmp_path):
    port = free_tcp_port()
    q, u = free_udp_ports(2)
    proc = _start(["ideal-delay-1s", "--realtime", "--duration", "12", "--foxglove", str(port),
                   "--zenoh", f"tcp/127.0.0.1:{free_tcp_port()}", "--ports", f"{q},{u}"],
                  tmp_path)  # fmt: skip
    try:
        _, channels, got, arrived = asyncio.run(_watch(port, 45, 120))
    finally:
        _, err = _finish(proc, 240)
    assert proc.returncode == 0, err[-3000:]
    _check(channels, got)
    tf = np.array([t for t, _ in got[TF_TOPIC]]) * 1e-9
    assert len(tf) >= 45 and tf[-1] < 12.0  # while the run went
    assert tf[-1] - tf[0] == pytest.approx((len(tf) - 1) / 30, abs=2e-3)  # no frame missed
    # live in real time: sim time went by about as fast as the wall clock as they arrived
    wall = arrived[TF_TOPIC][-1] - arrived[TF_TOPIC][0]
    assert 0.5 < (tf[-1] - tf[0]) / wall < 1.5, (tf[-1] - tf[0], wall)
    run_ended = json.loads((tmp_path / "summary.json").read_text())
    assert run_ended["engine"] == "sitl-realtime" and run_ended["completed"]


def test_a_taken_port_is_one_line_and_nothing_runs(tmp_path):
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        for engine in (["--inprocess"], []):
            out = tmp_path / ("inprocess" if engine else "sitl")
            proc = _start(["ideal-delay-1s", "--duration", "2", *engine, "--foxglove", str(port)],
                          out)  # fmt: skip
            _, err = _finish(proc, 60)
            assert proc.returncode == 2, err
            assert err.strip().count("\n") == 0 and f"127.0.0.1:{port} is taken" in err, err
            assert not (out / "run.mcap").exists()


def test_nobody_watching_costs_no_message():
    """Rows handed to a live view without a subscribed client are not even derived."""
    port = free_tcp_port()
    with LiveView("127.0.0.1", port) as live:
        assert live.url == f"ws://127.0.0.1:{port}"
        rows = np.zeros((1000, len(TOPICS["/quad/state"].columns)))
        rows[:, 0] = np.arange(1000) * 1e-3
        assert live.add_rows("/quad/state", rows) == 1000
        live.event(0.5, 2, "test", "nobody hears this")
        assert not live.watched()
        assert live.sent == 1  # the event only (handed to the SDK, which sends it to none)
    deadline = time.monotonic() + 5
    while True:  # closed: the port is free again (the SDK's server stops asynchronously)
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
                break
            except OSError:
                assert time.monotonic() < deadline, f"port {port} still taken after close"
        time.sleep(0.05)


def test_log_topic_is_served_as_events_arrive(tmp_path):
    """The /foxglove/log channel carries the in-process run's events live: a run that
    lands (descent at ~45 s, touchdown at ~51 s of sim time)."""
    port = free_tcp_port()
    proc = _start(["seed-delay-1s", "--inprocess", "--duration", "400", "--foxglove",
                   str(port)], tmp_path)  # fmt: skip
    try:

        async def until_touchdown():
            deadline = time.monotonic() + 150
            ws = await _connect(port, deadline)
            try:
                channels = {}
                while LOG_TOPIC not in channels:
                    m = json.loads(await asyncio.wait_for(ws.recv(), 30))
                    if m["op"] == "advertise":
                        channels.update({c["topic"]: c for c in m["channels"]})
                sub = {"id": 0, "channelId": channels[LOG_TOPIC]["id"]}
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": [sub]}))
                texts = []
                while not any("touchdown on the deck" in t for t in texts):
                    m = await asyncio.wait_for(ws.recv(), deadline - time.monotonic())
                    if isinstance(m, bytes) and m[0] == 1:
                        texts.append(json.loads(m[13:])["message"])
                return texts
            finally:
                await ws.close()

        texts = asyncio.run(until_touchdown())
    finally:
        _finish(proc, 240)
    assert proc.returncode == 0
    assert any(t.startswith("descent started") for t in texts), texts
