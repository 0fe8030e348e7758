"""A real telemetry link between the two onboard controllers, instead of the radio emulator.

The controllers exchange the same MAVLink 2 frames as on the Zenoh radio
(TANDEM_QUAD_STATE sysid 1 / TANDEM_UGV_STATE sysid 2, compid 191; `mavframe.pack_states`
and `parse_states`, a few frames per datagram), but over UDP, as mavlink-router or a
radio modem's UDP bridge presents them. Nothing holds the samples in between: the
*receiving* controller enforces the constant delay τ with `PeerBuffer`.

Addresses (`parse_peer_link`; the names mavlink-router and MAVProxy use):

- ``udp:BIND_HOST:PORT``: listen on BIND_HOST:PORT and send to the last sender a valid
  frame of the peer came from (mavutil ``udpin``, mavlink-router's server mode). Until a
  peer has been heard, outgoing datagrams are held (the newest `backlog` of them) and sent
  when it is.
- ``udpout:HOST:PORT``: send to HOST:PORT from an ephemeral port and accept datagrams
  only from HOST:PORT (mavutil ``udpout``, mavlink-router's normal mode).
- ``serial:DEVICE:BAUD`` is reserved for a serial radio and refused for now (pyserial is
  not a dependency, and a byte stream needs frame reassembly across reads).

One end of a pair listens, the other sends out to it.

`PeerBuffer` is the receive side's bookkeeping, with no sockets and no clocks: a sample
of the peer's step s (stamp s·Δt_c) is released to the control step s + N (N = τ/Δt_c)
exactly, never earlier. A sample that arrives after its due step is *late*: counted, and
released at the next step if it is newer than every sample released so far (the
receiver then uses it with a delay above τ, which its radio_used row shows), dropped
otherwise (the controller already holds a newer one). Duplicates of a held or released
step are counted and dropped, and so is a sample of a step more than `max_ahead` steps
beyond the current one (`future`: a peer in step with us cannot be that far ahead; a
forged frame for a far step would otherwise be held for ever).
"""

from __future__ import annotations

import collections
import contextlib
import heapq
import socket
from dataclasses import dataclass, field

from tandem.comms.errors import CommsError
from tandem.comms.mavframe import StateStats, pack_states, parse_states

__all__ = ["PeerBuffer", "PeerLink", "PeerLinkSpec", "parse_peer_link"]

_KINDS = ("udp", "udpout", "serial")
_MAX_DATAGRAM = 65535


@dataclass(frozen=True)
class PeerLinkSpec:
    """A parsed `--peer-link` address."""

    kind: str  # "udp" (listen) or "udpout" (send to)
    host: str
    port: int

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.kind}:{host}:{self.port}"


def parse_peer_link(text: str) -> PeerLinkSpec:
    """``udp:HOST:PORT``, ``udpout:HOST:PORT`` or ``serial:DEVICE:BAUD`` → PeerLinkSpec."""
    from tandem.comms.address import PortOutOfRangeError, split_host_port

    expected = (f"--peer-link {text!r}: expected udp:BIND_HOST:PORT, udpout:HOST:PORT or "
                "serial:DEVICE:BAUD")  # fmt: skip
    kind, sep, rest = text.partition(":")
    if not sep or kind not in _KINDS:
        raise CommsError(expected)
    if kind == "serial":
        raise CommsError(f"--peer-link {text!r}: serial links are not supported yet (use udp)")
    try:  # udp:HOST:0 listens on a free port
        host, n = split_host_port(rest, "--peer-link", min_port=0 if kind == "udp" else 1)
    except PortOutOfRangeError as exc:
        raise CommsError(f"--peer-link {text!r}: the port must be {exc.min_port}..65535") from None
    except ValueError:
        raise CommsError(expected) from None
    return PeerLinkSpec(kind, host, n)


@dataclass
class PeerBuffer:
    """The receive side of the constant delay: samples by the peer's step, released at
    step + `delay_steps` exactly. Call `add` for every arrival and `release(j)` once per
    control step j, in increasing j (arrivals added before `release(j)` count as arrived
    before step j)."""

    delay_steps: int
    max_ahead: int = 10_000  # steps beyond the current one a sample may be for (then `future`)
    counts: dict = field(default_factory=lambda: {
        "received": 0, "on_time": 0, "late": 0, "late_used": 0, "late_dropped": 0,
        "duplicates": 0, "future": 0})  # fmt: skip
    step: int = -1  # the last step released
    newest: int = -1  # the newest peer step released
    _held: dict = field(default_factory=dict)  # peer step → sample
    _heap: list = field(default_factory=list)  # the held steps
    _seen: set = field(default_factory=set)  # peer steps released (recent ones)

    def add(self, seq: int, sample) -> str:
        """One arrival of the peer's step `seq`; returns "on_time", "late", "duplicate" or
        "future"."""
        c = self.counts
        c["received"] += 1
        if seq in self._held or seq in self._seen:
            c["duplicates"] += 1
            return "duplicate"
        if seq > max(self.step, 0) + self.delay_steps + self.max_ahead:
            c["future"] += 1
            return "future"
        if seq + self.delay_steps > self.step:  # its step has not come yet
            c["on_time"] += 1
            self._held[seq] = sample
            heapq.heappush(self._heap, seq)
            return "on_time"
        c["late"] += 1
        if seq > self.newest:
            c["late_used"] += 1
            self._held[seq] = sample
            heapq.heappush(self._heap, seq)
        else:
            c["late_dropped"] += 1
        return "late"

    def release(self, step: int) -> tuple:
        """The samples for control step `step`: due by now (seq + N ≤ step), oldest first.

        On time, the only one is the sample of step − N; late ones come at the first step
        after they arrived.
        """
        self.step = step
        limit = step - self.delay_steps
        heap = self._heap
        if not heap or heap[0] > limit:
            return ()
        out = []
        while heap and heap[0] <= limit:
            s = heapq.heappop(heap)
            out.append(self._held.pop(s))  # every held step is newer than `newest` (see add)
            self.newest = s
            self._seen.add(s)
        floor = self.newest - 2 * self.delay_steps - 1  # older arrivals are late anyway
        if len(self._seen) > 4 * self.delay_steps + 16:
            self._seen = {s for s in self._seen if s > floor}
        return tuple(out)

    def holding(self) -> str:
        """The steps held, for messages."""
        return f"{min(self._held)}..{max(self._held)}" if self._held else "none"


class PeerLink:
    """One controller's end of the peer link: its own frames out, the peer's frames in.

    `send` packs this vehicle's samples (field tuples in declaration order) as MAVLink 2
    frames of `msgid` (sysid, compid, running packet sequence numbers); `poll` returns
    every valid frame of the peer's message and system id that has arrived, as
    (seq, fields), without blocking. Everything else is counted: datagrams from
    strangers (udpout: another address; udp: no valid frame of the peer), foreign frames
    (other message or system id) and malformed frames / junk bytes (`parse_states`).
    """

    def __init__(self, spec: PeerLinkSpec, msgid: int, sysid: int, compid: int,
                 peer_msgid: int, peer_sysid: int, backlog: int = 1000) -> None:  # fmt: skip
        self.spec = spec
        self.msgid, self.sysid, self.compid = msgid, sysid, compid
        self.peer_msgid, self.peer_sysid = peer_msgid, peer_sysid
        self.stats = StateStats()
        self.counts = {"tx_datagrams": 0, "tx_frames": 0, "tx_errors": 0, "tx_held": 0,
                       "tx_backlog_dropped": 0, "rx_datagrams": 0, "rx_frames": 0,
                       "rx_strangers": 0, "rx_foreign": 0}  # fmt: skip
        self.mav_seq = 0
        self._backlog: collections.deque = collections.deque()
        self._backlog_max = max(1, backlog)
        self.peer: tuple[str, int] | None = None
        self.sock: socket.socket | None = None
        try:
            addr = (socket.gethostbyname(spec.host), spec.port)
        except OSError as exc:
            raise CommsError(f"--peer-link {spec}: cannot resolve {spec.host} ({exc})") from None
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(addr if spec.kind == "udp" else ("0.0.0.0", 0))
        except OSError as exc:
            sock.close()
            raise CommsError(f"--peer-link {spec}: cannot bind: {exc.strerror}") from None
        sock.setblocking(False)
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.sock = sock
        if spec.kind == "udpout":
            self.peer = addr

    @property
    def local_address(self) -> tuple[str, int] | None:
        return self.sock.getsockname() if self.sock is not None else None

    # -- sending --------------------------------------------------------------------------

    def send(self, rows: list[tuple]) -> None:
        """This vehicle's samples (field tuples) as one datagram of frames."""
        if not rows:
            return
        data = pack_states(self.msgid, rows, self.sysid, self.compid, self.mav_seq)
        self.mav_seq = (self.mav_seq + len(rows)) & 0xFF
        self.counts["tx_frames"] += len(rows)
        if self.peer is None:  # udp listen: nobody heard yet
            self.counts["tx_held"] += 1
            self._backlog.append(data)
            if len(self._backlog) > self._backlog_max:
                self._backlog.popleft()
                self.counts["tx_backlog_dropped"] += 1
            return
        self._sendto(data)

    def _sendto(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.peer)
            self.counts["tx_datagrams"] += 1
        except OSError:  # e.g. ICMP port unreachable, no route: the sample is lost
            self.counts["tx_errors"] += 1

    # -- receiving ------------------------------------------------------------------------

    def poll(self) -> list[tuple[int, tuple]]:
        """Every peer frame arrived since the last poll: (seq, fields), in arrival order."""
        out: list[tuple[int, tuple]] = []
        sock = self.sock
        while True:
            try:
                data, addr = sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ICMP error reported on receive: nothing to read
                break
            self.counts["rx_datagrams"] += 1
            if self.spec.kind == "udpout" and addr != self.peer:
                self.counts["rx_strangers"] += 1
                continue
            got = self._frames(data)
            if not got:
                self.counts["rx_strangers"] += 1
                continue
            if self.spec.kind == "udp" and addr != self.peer:
                self.peer = addr  # answer the last sender
                while self._backlog:
                    self._sendto(self._backlog.popleft())
            out.extend(got)
        return out

    def _frames(self, data: bytes) -> list[tuple[int, tuple]]:
        msgid, sysid = self.peer_msgid, self.peer_sysid
        got = []
        for m, sy, _c, fields in parse_states(data, self.stats):
            if m == msgid and sy == sysid:
                got.append((fields[1], fields))
            else:
                self.counts["rx_foreign"] += 1
        self.counts["rx_frames"] += len(got)
        return got

    def as_dict(self) -> dict:
        st = self.stats
        malformed = st.bad_crc + st.bad_length + st.bad_flags + st.unknown + st.truncated
        peer = None if self.peer is None else f"{self.peer[0]}:{self.peer[1]}"
        return {**self.counts, "malformed": malformed, "junk_bytes": st.junk, "peer": peer}

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
