"""The onboard-controller process (quad-ctrl, ugv-ctrl): one program for both vehicles.

It reads its vehicle's measured state over the lockstep MAVLink link
(`tandem.comms.simlink`), converts it to the paper's frame, takes the peer's radio
samples the radio delivered, and calls the one control step
(`tandem.sitl.sim.control_step`) with the scenario's controller, exactly as the
in-process engine does. What differs between the two vehicles is only the `_Vehicle`
table below: which MAVLink fields make the measurement, which topics it logs.

Lockstep: at step j ≥ N (N = τ in control steps) it waits for the peer's sample
stamped exactly (j − N)·Δt and delivers it, with any late samples the radio passed on
for step j before it; with radio impairments, when that sample is lost or late, the
radio closes step j with a TANDEM_RADIO_SLOT frame instead (docs/wire-protocol.md).
Streams the other side waits on are
flushed at least every N/4 rows, so the two vehicle loops run in parallel with
lookahead τ. Real time: it delivers every sample the radio has passed on whose stamp
is ≤ t − τ (the radio holds each for τ of wall time, releasing it slightly early).

Ground-station parameters (real time only): the sim forwards an accepted PARAM_SET of a
controller-side parameter (`tandem.sitl.procs.vehicle_params`) on
`tandem.comms.keys.params`; it is applied through the controller's `retune` at the next
control step and logged on /params at that step.

Peer link (`--peer-link`, real time only; `tandem.comms.peerlink`): the same MAVLink
frames go straight to the other controller over UDP (a few per datagram) instead of
through the Zenoh radio, and this process enforces the delay itself: the peer's sample
of step s is delivered to step s + N exactly (`PeerBuffer`). Log rows, radio_used rows
and every handshake still go over Zenoh; the radio carries nothing for it.
"""

from __future__ import annotations

import json
import logging
import math
import sys
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tandem.comms import frames, keys
from tandem.comms.bus import BytesPublisher, BytesSubscriber, RowPublisher
from tandem.comms.mavframe import (
    MSG_TANDEM_QUAD_STATE,
    MSG_TANDEM_RADIO_SLOT,
    MSG_TANDEM_UGV_STATE,
    StateStats,
    pack_states,
    parse_states,
)
from tandem.comms.peerlink import PeerBuffer, PeerLink, parse_peer_link
from tandem.comms.signing import signing_from
from tandem.comms.simlink import ControllerLink, StateMsg, mavlink
from tandem.sitl.procs.common import (
    LogStreams,
    Stop,
    ask_yes,
    link_hello_key,
    open_bus,
    publish_done,
    say_ready,
    wait_for,
    wait_recorder,
)
from tandem.sitl.procs.options import (
    QUAD_SYSID,
    RADIO_USED_COLUMNS,
    UGV_SYSID,
    SitlOptions,
    batch_rows,
    check_peer_link,
    counters_row,
    sim_address,
)
from tandem.sitl.procs.vehicle_params import VEHICLE_CODE, param_by_name
from tandem.sitl.sim.control_step import QuadStep, UgvStep, build_controllers
from tandem.vehicles.controller_api import (
    QuadMeasurement,
    QuadSample,
    UgvMeasurement,
    UgvSample,
)

__all__ = ["controller_main", "quad_ctrl_main", "ugv_ctrl_main"]

log = logging.getLogger(__name__)
_ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
SETUP_TIMEOUT_S = 30.0
PEER_LINK_BATCH = 10  # frames per peer-link datagram at most (10 TANDEM_QUAD_STATE: 970 B)
_LATE_WARNINGS = 10  # late peer-link samples logged one by one, then every 1000th
_DELIVERED_WINDOW = 1 << 16  # radio samples remembered as delivered (duplicates dropped)
# a radio sample (or slot) more than this many steps beyond the farthest a peer can be ahead
# (2N: it waits for our samples) is not held: a forged frame for a far step would sit in
# memory for ever (counted as `radio_future`)
_FUTURE_STEPS = 10_000


def _quad_measurement(st: StateMsg) -> QuadMeasurement:
    x, y, z = frames.ned_to_paper_position(st.north, st.east, st.down)
    vx, vy, vz = frames.ned_to_paper_velocity(st.vn, st.ve, st.vd)
    phi, theta, psi = frames.ned_to_paper_euler(st.roll, st.pitch, st.yaw)
    dphi, dtheta, dpsi = frames.ned_to_paper_rates(st.rollspeed, st.pitchspeed, st.yawspeed)
    return QuadMeasurement(x, vx, y, vy, z, vz, phi, dphi, theta, dtheta, psi, dpsi)


def _ugv_measurement(st: StateMsg) -> UgvMeasurement:
    return UgvMeasurement(*frames.ned_to_paper_ugv_pose(st.north, st.east, st.yaw))


# --- the radio: MAVLink 2 frames of the tandem dialect (docs/wire-protocol.md) -------------

RADIO_COMPID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
RADIO_MSGID = {"quad": MSG_TANDEM_QUAD_STATE, "ugv": MSG_TANDEM_UGV_STATE}  # what `me` sends
RADIO_SYSID = {"quad": QUAD_SYSID, "ugv": UGV_SYSID}


def _quad_sample(s: tuple, dtc: float) -> QuadSample:
    """TANDEM_QUAD_STATE (declaration order) → QuadSample; stamp = seq·Δt_c exactly."""
    seq = s[1]
    return QuadSample(seq, seq * dtc, *s[2:11], bool(s[11]))


def _ugv_sample(s: tuple, dtc: float) -> UgvSample:
    """TANDEM_UGV_STATE (declaration order) → UgvSample; stamp = seq·Δt_c exactly."""
    seq = s[1]
    return UgvSample(seq, seq * dtc, *s[2:])


def _quad_fields(s: QuadSample) -> tuple:
    """QuadSample → TANDEM_QUAD_STATE fields (declaration order; time_usec = stamp in µs)."""
    return (round(s[1] * 1e6), s[0], *s[2:11], 1 if s[11] else 0)


def _ugv_fields(s: UgvSample) -> tuple:
    """UgvSample → TANDEM_UGV_STATE fields (declaration order; time_usec = stamp in µs)."""
    return (round(s[1] * 1e6), s[0], *s[2:])


_ENCODE = {"quad": _quad_fields, "ugv": _ugv_fields}


class _Batched:
    """Samples queued as dialect field tuples and sent `batch` at a time by `_send`."""

    def __init__(self, me: str, batch: int) -> None:
        self.encode = _ENCODE[me]
        self.batch = max(1, int(batch))
        self._rows: list[tuple] = []

    def add(self, sample) -> None:
        """Queue one sample; sends when the batch is full."""
        self._rows.append(self.encode(sample))
        if len(self._rows) >= self.batch:
            self.flush()

    def flush(self) -> None:
        if self._rows:
            self._send(self._rows)
            self._rows = []

    def _send(self, rows: list[tuple]) -> None:
        raise NotImplementedError


class RadioOut(_Batched):
    """The tx publisher: this vehicle's samples as MAVLink 2 frames, `batch` per message.

    Frames carry the vehicle's system id, component 191 and a running packet sequence
    number (mod 256) that continues across messages.
    """

    def __init__(self, session, me: str, batch: int) -> None:
        super().__init__(me, batch)
        self.pub = BytesPublisher(session, keys.radio_tx(me))
        self.msgid, self.sysid = RADIO_MSGID[me], RADIO_SYSID[me]
        self.mav_seq = 0
        self.sent_frames = 0

    def _send(self, rows: list[tuple]) -> None:
        self.pub.put(pack_states(self.msgid, rows, self.sysid, RADIO_COMPID, self.mav_seq))
        self.mav_seq = (self.mav_seq + len(rows)) & 0xFF
        self.sent_frames += len(rows)

    def close(self) -> None:
        self.flush()
        self.pub.close()


class RadioDecoder:
    """Bytes from the radio → the peer's samples (QuadSample/UgvSample), in frame order.

    Malformed frames (`parse_states`' rejections) and frames of another message or
    system id than the peer's are counted and dropped; a payload with no valid frame
    decodes to None (the subscriber counts it in `bad`). With radio impairments in
    lockstep every delivery step is closed by a TANDEM_RADIO_SLOT frame (the peer's
    system id): the samples before it (since the previous one) are that step's, and go
    to `slots[step]` instead of the return value.
    """

    def __init__(self, peer: str, sample, dtc: float) -> None:
        self.msgid, self.sysid, self.dtc = RADIO_MSGID[peer], RADIO_SYSID[peer], dtc
        self.sample = sample  # _quad_sample or _ugv_sample
        self.stats = StateStats()
        self.foreign = 0
        self.slots: dict[int, list] = {}  # receiver step → the samples the radio gave it

    def __call__(self, data: bytes) -> list | None:
        msgid, sysid, dtc, sample = self.msgid, self.sysid, self.dtc, self.sample
        out = []
        slot = False
        for m, sys_, _, s in parse_states(data, self.stats):
            if m == msgid and sys_ == sysid:
                out.append(sample(s, dtc))
            elif m == MSG_TANDEM_RADIO_SLOT and sys_ == sysid:
                self.slots[s[1]] = out
                out, slot = [], True
            else:
                self.foreign += 1
        if slot:
            self.foreign += len(out)  # samples after the last slot belong to no step
            return []
        return out or None

    def as_dict(self) -> dict:
        st = self.stats
        return {"frames": st.frames, "foreign": self.foreign,
                "malformed": st.bad_crc + st.bad_length + st.bad_flags + st.unknown
                + st.truncated, "junk_bytes": st.junk}  # fmt: skip


@dataclass(frozen=True)
class _Vehicle:
    """What makes quad-ctrl and ugv-ctrl different."""

    name: str  # process name
    me: str  # radio end: "quad" or "ugv"
    peer: str
    sysid: int
    topics: tuple[str, ...]  # log topics the control step writes (plus /mavlink)
    measurement: Callable[[StateMsg], tuple]
    peer_sample: Callable[[tuple, float], tuple]  # the peer's radio fields → its sample


QUAD = _Vehicle("quad-ctrl", "quad", "ugv", QUAD_SYSID,
                ("/quad/measured", "/quad/command", "/joint", "/landing", "/failsafe"),
                _quad_measurement, _ugv_sample)  # fmt: skip
UGV = _Vehicle("ugv-ctrl", "ugv", "quad", UGV_SYSID,
               ("/ugv/measured", "/ugv/command", "/failsafe"),
               _ugv_measurement, _quad_sample)  # fmt: skip


class RadioIn:
    """The peer's samples as they arrive from the radio, kept until their due step.

    `sub.recv`/`try_recv` give (key, samples), each sample indexable with the sender's
    step (seq) first (a `BytesSubscriber` with a `RadioDecoder`); `decode` is applied to
    a sample when it is delivered.
    """

    def __init__(self, sub, decode, dtc: float, timeout_s: float, slots=None,
                 delay_steps: int = 0) -> None:  # fmt: skip
        self.sub, self.decode, self.dtc, self.timeout_s = sub, decode, dtc, timeout_s
        self.rows: dict[int, tuple] = {}  # by the sender's step (seq)
        self.duplicates = 0
        self.future = 0  # samples and slots dropped for a step too far ahead (forged)
        self._ahead = 2 * delay_steps + _FUTURE_STEPS  # steps beyond ours a peer's can be
        self._step = 0  # our current control step
        self._delivered: set[int] = set()  # seqs delivered lately (a repeat is a duplicate)
        self._newest = -1  # the newest seq delivered
        # receiver step → its samples, from slot frames (RadioDecoder.slots)
        self.slots: dict[int, list] = {} if slots is None else slots

    def _take(self, arr) -> None:
        rows, delivered = self.rows, self._delivered
        horizon = self._step + self._ahead
        for row in arr.tolist() if isinstance(arr, np.ndarray) else arr:
            seq = int(row[0])
            if seq in rows or seq in delivered:
                self.duplicates += 1
                continue
            if seq > horizon:
                self.future += 1
                continue
            rows[seq] = row

    def _done(self, seq: int) -> None:
        """Remember `seq` as delivered (for _DELIVERED_WINDOW steps: bounded memory)."""
        delivered = self._delivered
        delivered.add(seq)
        if seq > self._newest:
            self._newest = seq
            if len(delivered) > 2 * _DELIVERED_WINDOW:
                floor = seq - _DELIVERED_WINDOW
                self._delivered = {s for s in delivered if s >= floor}

    def _pop(self, seq: int):
        """Deliver the sample of `seq`, remembered as done."""
        self._done(seq)
        return self.decode(self.rows.pop(seq))

    def exact(self, j: int, n: int) -> tuple:
        """Lockstep: what is delivered at step j, waiting for it: the sample of the peer's
        step j − n; or, with radio impairments, the samples of the slot the radio closed
        step j with (late ones, then the sample j − n unless it is lost or late)."""
        seq = j - n
        self._step = j
        rows, slots = self.rows, self.slots
        if len(slots) > self._ahead:  # slots for far steps (forged): bounded memory
            for k in [k for k in slots if k < j or k > j + self._ahead]:
                del slots[k]
                self.future += 1
        while seq not in rows and j not in slots:
            item = self.sub.recv(self.timeout_s)
            if item is None:
                have = f"{min(rows)}..{max(rows)}" if rows else "none"
                raise OSError(
                    f"no radio sample of step {seq} for {self.timeout_s:g} s "
                    f"(holding steps {have}; {self.sub.bad} malformed batches)"
                )
            self._take(item[1])
        if j in slots:
            out = []
            for sample in slots.pop(j):
                if sample[0] in self._delivered:
                    self.duplicates += 1
                    continue
                self._done(sample[0])
                out.append(sample)
            return tuple(out)
        rows = self.rows
        row = self._pop(seq)
        # samples arrive in step order, so anything older sits at the front of the dict
        while rows and next(iter(rows)) < seq:
            del rows[next(iter(rows))]
        return (row,)

    def released(self, t_s: float, tau_s: float) -> tuple:
        """Real time: every sample delivered so far with stamp ≤ t − τ, oldest first."""
        self._step = math.floor(t_s / self.dtc + 1e-9)
        while (item := self.sub.try_recv()) is not None:
            self._take(item[1])
        limit = math.floor((t_s - tau_s) / self.dtc + 1e-9)  # never a sample stamped later
        due = sorted(s for s in self.rows if s <= limit)
        return tuple(self._pop(s) for s in due)


class PeerOut(_Batched):
    """This vehicle's samples on the peer link: `batch` frames per datagram."""

    def __init__(self, link: PeerLink, me: str, batch: int) -> None:
        super().__init__(me, batch)
        self.link = link

    def _send(self, rows: list[tuple]) -> None:
        self.link.send(rows)


class PeerIn:
    """The peer's samples from the peer link, each delivered at exactly its stamp + τ."""

    def __init__(self, link: PeerLink, name: str, sample, dtc: float, delay_steps: int) -> None:
        self.link, self.name, self.sample, self.dtc = link, name, sample, dtc
        self.buf = PeerBuffer(delay_steps)

    def released(self, j: int) -> tuple:
        """Everything arrived so far is sorted in; the samples for step j come out."""
        add, sample, dtc = self.buf.add, self.sample, self.dtc
        for seq, fields in self.link.poll():
            if add(seq, sample(fields, dtc)) == "late":
                late = self.buf.counts["late"]
                if late <= _LATE_WARNINGS or late % 1000 == 0:
                    log.warning("%s: peer sample of step %d arrived late, before step %d "
                                "(due %d; %d late so far)", self.name, seq, j,
                                seq + self.buf.delay_steps, late)  # fmt: skip
        return self.buf.release(j)

    def as_dict(self) -> dict:
        return {**self.link.as_dict(), **self.buf.counts}


def _delivered(sample):
    """RadioIn's decode: the RadioDecoder already made the sample."""
    return sample


class ParamsIn:
    """The ground station's parameter changes the sim forwarded (real time): queued by a
    short Zenoh callback, applied with the controller's `retune` at a control step.

    The sim checked each against the scenario's range (`vehicle_params.param_range`);
    anything on the key is checked again here, since anyone who may put there could
    send it: a JSON object naming a controller-side parameter of this vehicle, with
    finite old and new values, the new one within the table's range. What fails is one
    warning and changes nothing. At most `MAX_PENDING` wait between two control steps
    (a flood cannot grow the queue); the rest are dropped and counted (`dropped`)."""

    MAX_PENDING = 64

    def __init__(self, session, me: str, controller, logs: LogStreams) -> None:
        self.me, self.controller, self.logs = me, controller, logs
        self.code = VEHICLE_CODE[me]
        self.pending: deque[bytes] = deque()
        self.dropped = 0
        self.sub = session.declare_subscriber(keys.params(me), self._arrived)

    def _arrived(self, sample) -> None:  # Zenoh's callback thread
        if len(self.pending) < self.MAX_PENDING:
            self.pending.append(sample.payload.to_bytes())
        else:
            self.dropped += 1

    def _change(self, raw: bytes) -> tuple[int, str, str, float, float]:
        """(param_index, section, field, old, new) of one forwarded change; ValueError
        saying what is wrong with it."""
        ch = json.loads(raw)
        if not isinstance(ch, dict) or not isinstance(ch.get("name"), str):
            raise ValueError("not an object with a parameter name")
        try:
            index, p = param_by_name(self.me, ch["name"])
        except KeyError as exc:
            raise ValueError(str(exc)) from None
        if p.side != "controller" or p.section is None or p.field is None:
            raise ValueError(f"{p.name} is not applied by the controller")
        old, new = ch.get("old"), ch.get("new")
        if not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                   for v in (old, new)):  # fmt: skip
            raise ValueError("old and new must be finite numbers")
        if not p.lo_value <= new <= p.hi_value:
            raise ValueError(f"{new!r} is outside [{p.lo_value:g}, {p.hi_value:g}]")
        return index, p.section, p.field, float(old), float(new)

    def apply(self, t_s: float, step: int) -> None:
        """Apply what arrived (call only when `pending` is not empty)."""
        if self.dropped:
            log.warning("%s: %d parameter changes dropped (more than %d between two steps)",
                        self.me, self.dropped, self.MAX_PENDING)  # fmt: skip
            self.dropped = 0
        while self.pending:
            raw = self.pending.popleft()
            try:
                index, section, field, old, new = self._change(raw)
                self.controller.retune(section, field, new)
            except (ValueError, TypeError, AttributeError, OverflowError, RecursionError) as exc:
                log.warning("%s: parameter change %r not applied: %s", self.me, raw[:200], exc)
                continue
            self.logs.add("/params", (t_s, step, self.code, index, old, new))
            log.info("%s: %s.%s %g -> %g at step %d", self.me, section, field, old, new, step)

    def close(self) -> None:
        self.sub.undeclare()


def _wait_radio_ready(session, me: str, timeout_s: float) -> None:
    """Wait until the radio has heard from both controllers (after their subscriptions)."""
    key = keys.radio_ready(me)
    wait_for("the radio to hear from both controllers", lambda: ask_yes(session, key), timeout_s)


def controller_main(opts: SitlOptions, v: _Vehicle) -> int:
    """Run one vehicle's onboard computer until the run ends (or a signal)."""
    check_peer_link(opts)
    stop = Stop()
    sc = opts.resolve()
    quad_ctrl, ugv_ctrl = build_controllers(sc)
    session = open_bus(opts.endpoint)
    b = batch_rows(sc)
    tx = RadioOut(session, v.me, b)
    rx_decode = RadioDecoder(v.peer, v.peer_sample, sc.control_dt_s)
    rx = BytesSubscriber(session, keys.radio_rx(v.me), rx_decode)
    extra = ["/params"] if opts.realtime else []
    logs = LogStreams(session, [*v.topics, "/mavlink", *extra], b, writer=v.name)
    used = RowPublisher(session, keys.radio_used(v.me), len(RADIO_USED_COLUMNS), b)
    link = peer_link = peer_in = peer_out = params_in = None
    try:
        N, dtc = sc.delay_steps, sc.control_dt_s
        if opts.peer_link is not None:  # bound before the handshakes: both ends listen then
            pb = min(PEER_LINK_BATCH, b)
            peer_link = PeerLink(parse_peer_link(opts.peer_link), RADIO_MSGID[v.me],
                                 RADIO_SYSID[v.me], RADIO_COMPID, RADIO_MSGID[v.peer],
                                 RADIO_SYSID[v.peer], backlog=max(16, 2 * N // pb))  # fmt: skip
            peer_out = PeerOut(peer_link, v.me, pb)
            peer_in = PeerIn(peer_link, v.name, v.peer_sample, dtc, N)
        port = opts.quad_port if v.me == "quad" else opts.ugv_port
        signing = signing_from(opts.signing_key, 0)  # (the link ids are the link's)
        link = ControllerLink(v.sysid, sim_address(opts, port), bind=(opts.host, 0),
                              peer_timeout_s=opts.peer_timeout_s,
                              signing_key=None if signing is None else signing.key,
                              hello_key=link_hello_key())  # fmt: skip
        emit = {topic: logs.pubs[topic].add for topic in v.topics}
        step = QuadStep(quad_ctrl, emit) if v.me == "quad" else UgvStep(ugv_ctrl, emit)
        radio = RadioIn(rx, _delivered, sc.control_dt_s, opts.peer_timeout_s, rx_decode.slots,
                        delay_steps=N)  # fmt: skip
        if opts.realtime:
            params_in = ParamsIn(session, v.me, step.controller, logs)
        pending = params_in.pending if params_in is not None else ()
        wait_recorder(session, SETUP_TIMEOUT_S)
        _wait_radio_ready(session, v.me, SETUP_TIMEOUT_S)
        say_ready(v.name)
        steps = math.ceil(sc.n_steps / sc.physics_per_control)
        none = ()
        for j in range(steps):
            st = link.recv_state(first=(j == 0))
            t = j * dtc
            if st.time_ms != round(t * 1000):
                raise OSError(f"{v.name}: sim sent step {st.time_ms} ms, expected "
                              f"{round(t * 1000)} ms")  # fmt: skip
            if peer_in is not None:
                peer = peer_in.released(j)
            elif opts.realtime:
                peer = radio.released(t, sc.delay_s)
            else:
                peer = radio.exact(j, N) if j >= N else none
            if pending:
                params_in.apply(t, j)
            meas = v.measurement(st)
            if v.me == "quad":
                out = step(j, t, meas, st.landed_state == _ON_GROUND, peer)
            else:
                out = step(j, t, meas, peer)
            link.send_controls(round(t * 1e6), out.command)
            if peer_out is not None:
                peer_out.add(out.sample)
            else:
                tx.add(out.sample)
            latest = step.latest
            if latest is not None:
                used.add((t, latest.t_s, t - latest.t_s))
            if j % sc.control_rate_hz == 0:
                logs.add("/mavlink", counters_row(t, v.name, link.counters))
            if stop.requested:
                break
        tx.flush()
        info = {
            "counters": link.counters.as_dict(), "radio_duplicates": radio.duplicates,
            "radio_future": radio.future,
            "radio_rx": {**rx_decode.as_dict(), "bad_messages": rx.bad},
            "radio_tx_frames": tx.sent_frames,
        }  # fmt: skip
        if peer_in is not None:
            peer_out.flush()
            info["peer_link"] = peer_in.as_dict()
            print(f"{v.name}: peer link {opts.peer_link}: {json.dumps(info['peer_link'])}",
                  file=sys.stderr, flush=True)  # fmt: skip
        publish_done(session, v.name, info, [logs, used])
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        if params_in is not None:
            params_in.close()
        for c in (tx, rx, logs, used):
            c.close()
        if link is not None:
            link.close()
        if peer_link is not None:
            peer_link.close()
        session.close()


def quad_ctrl_main(opts: SitlOptions) -> int:
    """The quadrotor's onboard computer (the scenario's quadrotor controller)."""
    return controller_main(opts, QUAD)


def ugv_ctrl_main(opts: SitlOptions) -> int:
    """The UGV's onboard computer (the scenario's UGV controller)."""
    return controller_main(opts, UGV)
