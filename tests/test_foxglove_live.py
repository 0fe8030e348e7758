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
from mcap.reader import make_reader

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
from tandem.sitl.live_view import (
    EVENT_TOPICS,
    LIVE_TOPICS,
    LiveView,
    LiveViewError,
    parse_address,
)
from tests.conftest import free_tcp_port, free_udp_ports

pytestmark = pytest.mark.timeout(300)

SUBPROTOCOL = "foxglove.sdk.v1"
ALL_TOPICS = (*WELL_KNOWN, *LIVE_TOPICS, *EVENT_TOPICS)
PERIODIC = (TF_TOPIC, SCENE_TOPIC, QUAD_FIX_TOPIC, UGV_FIX_TOPIC, *LIVE_TOPICS)


async def _connect(port: int, deadline: float, host: str = "127.0.0.1"):
    """A client connection, retried until the server listens (or the deadline)."""
    url = f"ws://[{host}]:{port}" if ":" in host else f"ws://{host}:{port}"
    while True:
        try:
            return await websockets.connect(url, subprotocols=[SUBPROTOCOL], max_size=None)
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.05)


async def _watch(port: int, want: int, timeout_s: float, idle_port_client: bool = False,
                 until_text: str | None = None, host: str = "127.0.0.1",
                 proc: subprocess.Popen | None = None, interrupt: bool = False):  # fmt: skip
    """Connect, subscribe to every channel, and collect until each periodic topic has
    `want` messages (and, with until_text, a /foxglove/log message holds it). Returns
    (server info, channels by topic, topic → [(log time ns, payload bytes)], topic →
    [arrival time, monotonic s]). idle_port_client: also a client that subscribes to
    everything and never reads (a slow viewer: TCP backs up, the SDK drops its oldest),
    and one that subscribes and vanishes (a TCP reset, no close handshake). proc: the run,
    which must still be going when the last message needed has come; interrupt: it is sent
    SIGINT at that moment (before the close handshake, which can outlast a fast run)."""
    deadline = time.monotonic() + timeout_s
    ws = await _connect(port, deadline, host)
    idle = await _connect(port, deadline, host) if idle_port_client else None
    gone = await _connect(port, deadline, host) if idle_port_client else None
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
        for other in (idle, gone):
            if other is not None:
                await other.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        got: dict[str, list[tuple[int, bytes]]] = defaultdict(list)
        arrived: dict[str, list[float]] = defaultdict(list)  # monotonic s, as got
        seen_text = until_text is None
        while not seen_text or min(len(got[t]) for t in PERIODIC) < want:
            left = deadline - time.monotonic()
            assert left > 0, {t: len(got[t]) for t in ALL_TOPICS}
            m = await asyncio.wait_for(ws.recv(), left)
            if isinstance(m, bytes) and m[0] == 1:  # message data
                sub, log_time = struct.unpack_from("<IQ", m, 1)
                topic = ALL_TOPICS[sub]
                got[topic].append((log_time, bytes(m[13:])))
                arrived[topic].append(time.monotonic())
                if (
                    until_text
                    and topic == LOG_TOPIC
                    and until_text in json.loads(m[13:])["message"]
                ):
                    seen_text = True
                if gone is not None and len(got[TF_TOPIC]) == 5:
                    gone.transport.abort()  # vanishes mid-stream
        assert proc is None or proc.poll() is None, "the run ended before the client had it"
        if interrupt:
            proc.send_signal(signal.SIGINT)  # Ctrl-C: the log closed, the live view stopped
        return info, channels, got, arrived
    finally:
        await ws.close()
        if idle is not None:
            idle.transport.abort()
        if gone is not None:
            gone.transport.abort()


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


def test_inprocess_run_is_served_live_to_a_client_beside_a_slow_and_a_vanished_one(tmp_path):
    """One in-process run that lands (descent ~45 s, touchdown ~51 s of sim time), stopped
    with SIGINT once the client has seen the touchdown and 60 messages of each periodic
    topic: a client that never reads and one that vanishes (TCP reset) beside it do not
    hold the run up; the events served live are the log's own in the window watched."""
    port = free_tcp_port()
    proc = _start(["seed-delay-1s", "--inprocess", "--duration", "3600", "--foxglove",
                   str(port)], tmp_path)  # fmt: skip
    try:
        info, channels, got, _ = asyncio.run(_watch(
            port, 60, 150, idle_port_client=True, until_text="touchdown on the deck", proc=proc,
            interrupt=True,
        ))  # fmt: skip
    finally:
        _, err = _finish(proc, 120)
    assert proc.returncode == 128 + signal.SIGINT, err[-3000:]
    assert f"live view on ws://127.0.0.1:{port}" in err
    assert info["name"] == "tandem"
    _check(channels, got)
    # the live events are the log's, every one of them in the window the client watched
    live_events = [(t, json.loads(p)["message"]) for t, p in got[LOG_TOPIC]]
    first, last = got[TF_TOPIC][0][0], got[TF_TOPIC][-1][0]
    with open(tmp_path / "run.mcap", "rb") as f:
        logged = [(m.log_time, json.loads(m.data)["message"])
                  for _, _, m in make_reader(f).iter_messages(topics=[LOG_TOPIC])]  # fmt: skip
    assert sorted(e for e in live_events if first <= e[0] <= last) == sorted(
        e for e in logged if first <= e[0] <= last
    )  # (sent block by block, topic by topic: sorted by time to compare)
    texts = [text for _, text in live_events]
    assert any(t.startswith("descent started") for t in texts), texts
    assert any(t.startswith("touchdown on the deck") for t in texts), texts


def test_sitl_realtime_run_is_served_live_by_the_recorder(tmp_path):
    port = free_tcp_port()
    q, u = free_udp_ports(2)
    proc = _start(["ideal-delay-1s", "--realtime", "--duration", "8", "--foxglove", str(port),
                   "--zenoh", f"tcp/127.0.0.1:{free_tcp_port()}", "--ports", f"{q},{u}"],
                  tmp_path)  # fmt: skip
    try:
        _, channels, got, arrived = asyncio.run(_watch(port, 45, 120, proc=proc))
    finally:
        _, err = _finish(proc, 240)
    assert proc.returncode == 0, err[-3000:]
    _check(channels, got)
    tf = np.array([t for t, _ in got[TF_TOPIC]]) * 1e-9
    assert len(tf) >= 45 and tf[-1] < 8.0
    assert tf[-1] - tf[0] == pytest.approx((len(tf) - 1) / 30, abs=2e-3)  # no frame missed
    # live, not replayed: paced by the run, the frames arrived over at least half their sim
    # time of wall time (a real-time run under load only takes longer)
    wall = arrived[TF_TOPIC][-1] - arrived[TF_TOPIC][0]
    assert wall > 0.5 * (tf[-1] - tf[0]), (tf[-1] - tf[0], wall)
    run_ended = json.loads((tmp_path / "summary.json").read_text())
    assert run_ended["engine"] == "sitl-realtime" and run_ended["completed"]


def test_the_log_is_the_same_with_the_live_view(tmp_path):
    """--foxglove with nobody watching changes nothing of the log: the same bytes (the
    engine hands the live view 1 s blocks, the writer still gets 10,000-step ones)."""
    logs = []
    for name, extra in (("plain", []), ("live", ["--foxglove", str(free_tcp_port())])):
        proc = _start(["seed-delay-1s", "--inprocess", "--duration", "12", *extra],
                      tmp_path / name)  # fmt: skip
        _, err = _finish(proc, 120)
        assert proc.returncode == 0, err[-3000:]
        logs.append((tmp_path / name / "run.mcap").read_bytes())
    assert len(logs[0]) > 1_000_000 and logs[0] == logs[1]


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


def _have_ipv6_loopback() -> bool:
    try:
        with socket.socket(socket.AF_INET6) as s:
            s.bind(("::1", 0))
        return True
    except OSError:
        return False


@pytest.mark.skipif(not _have_ipv6_loopback(), reason="no IPv6 loopback (::1) on this host")
def test_a_live_view_on_ipv6_loopback_serves_rows_fed_to_it():
    """LiveView on [::1] (as `tandem recorder --foxglove [::1]:PORT` makes it): its URL
    bracketed, a client there receives what rows handed to it give, schema-valid."""
    assert parse_address("[::1]:8765") == ("::1", 8765)
    assert parse_address("127.0.0.1:8765") == ("127.0.0.1", 8765)
    for bad in ("::1:8765", "8765", "host:", "host:0", "host:65536", "[::1]"):
        with pytest.raises(LiveViewError, match=r"HOST:PORT|out of range"):
            parse_address(bad)
    with LiveView("::1", 0) as live:  # port 0: one the system picks
        assert live.url == f"ws://[::1]:{live.port}"

        async def feed_and_watch():
            task = asyncio.ensure_future(_watch(live.port, 30, 60, host="::1"))
            t = np.arange(0, 20_001) * 1e-3  # 20 s at 1 kHz, fed in 0.1 s blocks
            ncols = {topic: len(TOPICS[topic].columns) for topic in LIVE_TOPICS}
            k = 0
            while not task.done():
                assert k < len(t), "the client got too little of 20 s of rows"
                for topic in ("/quad/state", "/ugv/state", *LIVE_TOPICS[2:]):
                    rows = np.zeros((100, ncols[topic]))
                    rows[:, 0] = t[k : k + 100]
                    live.add_rows(topic, rows)
                k += 100
                await asyncio.sleep(0.01)
            return await task

        _, channels, got, _ = asyncio.run(feed_and_watch())
    _check(channels, got)


def test_a_port_taken_after_the_check_is_one_line_at_the_bind():
    """A port taken between `tandem run`'s check and the server's bind: LiveViewError, one
    line naming the address (the CLI prints it and exits 2; in SITL the recorder does, and
    tandem run names the recorder's log line)."""
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        with pytest.raises(LiveViewError) as err:
            LiveView("127.0.0.1", port)
    text = str(err.value)
    assert f"cannot serve on 127.0.0.1:{port}" in text and "\n" not in text, text


def test_the_live_flush_divides_the_log_flush():
    """Watched live, the engine flushes every ≤ 1 s of physics steps, a divisor of the
    writer's 10,000-step blocks (so the tee can regroup them exactly)."""
    from tandem.sitl.cli.run import _FLUSH_STEPS, _live_flush_steps

    for rate_hz, steps in ((1000.0, 1000), (300.0, 250), (100.0, 100), (0.5, 1), (5e4, 10_000)):
        assert _live_flush_steps(rate_hz) == steps and _FLUSH_STEPS % steps == 0


def test_a_failing_live_view_stops_alone(caplog):
    """A failure inside the view (here rows of the wrong width, which the log writer
    would refuse on its own) stops the server with one warning; add_rows still answers
    (the caller's run and log go on) and the client is disconnected."""
    with LiveView("127.0.0.1", 0) as live:

        async def scenario():
            ws = await _connect(live.port, time.monotonic() + 30)
            channels = {}
            while "/quad/state" not in channels:
                m = json.loads(await asyncio.wait_for(ws.recv(), 30))
                if m["op"] == "advertise":
                    channels.update({c["topic"]: c for c in m["channels"]})
            sub = {"id": 0, "channelId": channels["/quad/state"]["id"]}
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [sub]}))
            deadline = time.monotonic() + 30
            while not live.watched():
                assert time.monotonic() < deadline
                await asyncio.sleep(0.02)
            assert live.add_rows("/quad/state", np.zeros((10, 3))) == 10  # 3 of 13 columns
            assert live.failure is not None and "Error" in live.failure  # (its reason)
            assert live.add_rows("/quad/state", np.zeros((10, 3))) == 10  # closed: ignored
            with pytest.raises(websockets.ConnectionClosed):
                while True:
                    await asyncio.wait_for(ws.recv(), 30)

        with caplog.at_level("WARNING", logger="tandem.sitl.live_view"):
            asyncio.run(scenario())
    assert [r.message for r in caplog.records].count(
        f"live view on {live.url} stopped (the run goes on): {live.failure}"
    ) == 1
