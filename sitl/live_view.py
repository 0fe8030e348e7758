"""The live view: a run served over the Foxglove WebSocket protocol (`tandem run --foxglove`).

A `foxglove-sdk` WebSocket server (`foxglove.start_server`, its own `foxglove.Context`)
bound to one loopback address, with one channel per topic:

- the Foxglove well-known topics of the log (`tandem.analysis.logformat.foxglove`:
  /foxglove/tf, /foxglove/scene, /foxglove/quad/fix, /foxglove/ugv/fix at 30 Hz of sim
  time, /foxglove/log), derived by the same `FoxgloveDeriver` as the log's;
- the flat topics `LIVE_TOPICS`, decimated to 30 Hz of sim time (the first row at or
  after each k/30 s) and the event topics (/landing, /contact, /failsafe) whole, as JSON
  with the log's JSON schemas (`tandem.analysis.logformat.schema`).

Every message's log time is its sim time. Channels are advertised when the server
starts; a client subscribes to what it wants (Foxglove: "Open connection" → Foxglove
WebSocket, ws://127.0.0.1:PORT; the subprotocol is the SDK's, `foxglove.sdk.v1`).

Cost: `add_rows` first asks the SDK whether any client subscribed to any channel (a
few hundred ns); if none did, it returns at once, so a run that nobody watches pays
nothing else. A slow client never blocks the run: `Channel.log` only queues, and the
SDK drops the oldest data message of a client whose queue (`BACKLOG_MESSAGES`) is full.
A failure of the view itself (deriving or sending) stops the view with one warning
(`failure`), never the run or its log (its caller hands the same rows to the log apart).

Fed by the in-process engine (`tandem run --inprocess --foxglove`: its sink, beside the
log writer) and by the SITL recorder (`tandem recorder --foxglove HOST:PORT`, which
`tandem run --foxglove` starts: it has every row of every process).
"""

from __future__ import annotations

import logging

import foxglove
import numpy as np

from tandem.analysis.logformat.foxglove import (
    RATE_HZ,
    WELL_KNOWN,
    FoxgloveDeriver,
    FoxgloveMessage,
    Geometry,
    decimate,
    flat_messages,
    schema_data,
)
from tandem.analysis.logformat.schema import TOPICS
from tandem.comms.frames import DEFAULT_HOME

__all__ = ["BACKLOG_MESSAGES", "DEFAULT_PORT", "EVENT_TOPICS", "LIVE_TOPICS", "LiveView",
           "LiveViewError", "parse_address"]  # fmt: skip

log = logging.getLogger(__name__)

DEFAULT_PORT = 8765  # Foxglove's default for a WebSocket connection
# per client, then its oldest data message goes: 11 periodic channels at 30 Hz (4 well-known,
# the 7 LIVE_TOPICS) are 330 messages a second of sim time, so ~12 s of them (~4 MB)
BACKLOG_MESSAGES = 4096
# flat topics sent live, decimated to RATE_HZ; event topics sent whole
LIVE_TOPICS = ("/quad/state", "/ugv/state", "/relative", "/joint", "/quad/command",
               "/ugv/command", "/radio")  # fmt: skip
EVENT_TOPICS = ("/landing", "/contact", "/failsafe")


class LiveViewError(Exception):
    """The live view cannot start (its address is taken or invalid)."""


def parse_address(text: str) -> tuple[str, int]:
    """HOST:PORT (an IPv6 host in brackets, [::1]:8765) → (host, port), the host without
    brackets; LiveViewError (one line) if it is not that."""
    from tandem.comms.address import AddressError, split_host_port

    try:
        return split_host_port(text, "--foxglove")
    except AddressError as exc:
        raise LiveViewError(str(exc)) from None


class LiveView:
    """The WebSocket server and its channels; `add_rows` as a log writer's (a sink).

    host: an address to bind (IPv6 with or without brackets: "::1", "[::1]"); port 0
    lets the system pick one (`port` then says which). LiveViewError (one line) if the
    server cannot bind, e.g. the port was taken since `tandem run` checked it.
    """

    def __init__(self, host: str, port: int, geometry: Geometry | None = None,
                 home=DEFAULT_HOME, rate_hz: float = RATE_HZ) -> None:  # fmt: skip
        self._ctx = foxglove.Context()
        host = host.removeprefix("[").removesuffix("]")
        try:
            self._server = foxglove.start_server(
                name="tandem", host=host, port=port, context=self._ctx,
                message_backlog_size=BACKLOG_MESSAGES,
            )  # fmt: skip
        except (RuntimeError, OSError, ValueError) as exc:
            raise LiveViewError(f"--foxglove: cannot serve on {host}:{port}: {exc}") from None
        self.host, self.port = host, self._server.port
        self.rate_hz = rate_hz
        self._deriver = FoxgloveDeriver(geometry or Geometry(), home, rate_hz)
        self._channels: dict[str, foxglove.Channel] = {}
        for topic, name in WELL_KNOWN.items():
            schema = foxglove.Schema(name=name, encoding="jsonschema", data=schema_data(name))
            self._channels[topic] = foxglove.Channel(
                topic, schema=schema, message_encoding="json", context=self._ctx
            )
        for topic in (*LIVE_TOPICS, *EVENT_TOPICS):
            schema = foxglove.Schema(name=topic, encoding="jsonschema",
                                     data=TOPICS[topic].json_schema())  # fmt: skip
            self._channels[topic] = foxglove.Channel(
                topic, schema=schema, message_encoding="json", context=self._ctx
            )
        self._last = dict.fromkeys(LIVE_TOPICS, -1)  # last 30 Hz frame sent, per topic
        self.sent = 0  # messages handed to the SDK
        self.failure: str | None = None  # why the view stopped itself, if it did
        self._closed = False

    @property
    def url(self) -> str:
        """ws://HOST:PORT (ws://[HOST]:PORT for IPv6), what Foxglove connects to."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def watched(self) -> bool:
        """Whether any client subscribed to any channel now."""
        return any(ch.has_sinks() for ch in self._channels.values())

    def add_rows(self, topic: str, rows) -> int:
        """Send what rows of one topic (n, m; t_s first) give; returns the row count."""
        rows = np.asarray(rows, dtype=np.float64)
        if self._closed or not len(rows) or not self.watched():
            return len(rows)
        try:
            msgs: list[FoxgloveMessage] = self._deriver.add(topic, rows)
            if topic in self._last:
                kept, self._last[topic] = decimate(rows, self._last[topic], self.rate_hz)
                msgs += flat_messages(topic, kept)
            elif topic in EVENT_TOPICS:
                msgs += flat_messages(topic, rows)
            self._send(msgs)
        except Exception as exc:  # any failure of the view, not of the run
            self._fail(exc)
        return len(rows)

    def event(self, t_s: float, level: int, name: str, text: str) -> None:
        """A foxglove.Log message on /foxglove/log (as `LogWriter.add_event`)."""
        if not self._closed:
            try:
                self._send([self._deriver.event(t_s, level, name, text)])
            except Exception as exc:
                self._fail(exc)

    def _fail(self, exc: Exception) -> None:
        """The live view stops, the run and its log go on: one warning with the reason."""
        self.failure = f"{type(exc).__name__}: {exc}"
        log.warning("live view on %s stopped (the run goes on): %s", self.url, self.failure)
        self.close()

    def _send(self, msgs: list[FoxgloveMessage]) -> None:
        for m in msgs:
            self._channels[m.topic].log(m.payload, log_time=m.log_time_ns)
        self.sent += len(msgs)

    def close(self) -> None:
        """Stop the server (clients are disconnected); idempotent."""
        if self._closed:
            return
        self._closed = True
        for ch in self._channels.values():
            ch.close()
        self._server.stop()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
