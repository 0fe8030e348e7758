"""The radio process: a Zenoh radio between the two onboard controllers.

Embedded default: it hosts the Zenoh endpoint (router mode, `--listen`); under
docker compose it is a client of a separate router. It also answers two
queries the others start with: `tandem/ctl/radio_ready/{quad,ugv}` ("yes" once
both controllers have asked, i.e. subscribed to their deliveries) and `tandem/ctl/epoch` (the run's
wall-clock start, fixed by the first query, for real-time pacing). Every sample
it carries is logged on /radio/link. It ends when the recorder says it is done,
or on SIGINT/SIGTERM.

Payload (protocol version 2 and later, docs/wire-protocol.md): MAVLink 2 frames of the tandem
dialect, several per Zenoh message. The radio parses every message it receives on
`tandem/radio/tx/<me>` to learn each sample's stamp (seq·Δt_c, exactly). Frames of
another message or system id than the sender's (TANDEM_QUAD_STATE from sysid 1 on
the quadrotor's key, TANDEM_UGV_STATE from sysid 2 on the UGV's) are dropped and
counted as `foreign`; malformed frames and junk bytes are dropped and counted as
`malformed` / `junk_bytes` (the done message's `frames` entry, and a log line).
Lockstep: a message whose every byte is a valid frame of its sender is forwarded
unchanged; otherwise only its valid frames are, re-packed (their own sysid, compid
and payload; the radio's packet sequence numbers). Real time: due frames are
re-packed, one message per direction and release.

Real time: late samples (reaching the radio after stamp + τ: a sender behind the wall
clock, or jitter beyond τ) are one warning line at the 1st, 10th, 100th, ... (`_LateWarnings`).

Impairments (the scenario's `[radio]` table or this process' options; `tandem.comms.radio`)
apply in both modes, drawn from the run's seed. In lockstep the radio then passes each
sample on for its delivery step: on the sender's sample of step s it sends the
receiver what is due at step s + N (late samples first, oldest first, then the sample
itself if it is on time) followed by a TANDEM_RADIO_SLOT frame (sender's sysid,
component 68) closing step s + N: the receiver, which may be steps behind, files the
samples under that step, and never waits for a sample that will not come. Repeated or
older steps of a sender are dropped and counted (`stale`), so a repeat cannot shift the
fates.
"""

from __future__ import annotations

import json
import logging
import queue
import time

import zenoh

from tandem.comms import keys
from tandem.comms.mavframe import (
    MSG_TANDEM_QUAD_STATE,
    MSG_TANDEM_RADIO_SLOT,
    MSG_TANDEM_UGV_STATE,
    StateStats,
    pack_states,
    parse_states,
)
from tandem.comms.radio import (
    DELIVERED,
    DROPPED,
    LATE,
    Impairments,
    LockstepLink,
    RadioBuffer,
    link_fates,
)
from tandem.sitl.procs.common import LogStreams, Stop, open_bus, publish_done, say_ready
from tandem.sitl.procs.options import LAG_TAG, QUAD_SYSID, RADIO_TX, UGV_SYSID, SitlOptions

__all__ = ["radio_main"]

log = logging.getLogger(__name__)
_DIRECTION = {"quad": 0, "ugv": 1}  # 0 quadrotor→UGV, 1 UGV→quadrotor
_PEER = {"quad": "ugv", "ugv": "quad"}
_MSGID = {"quad": MSG_TANDEM_QUAD_STATE, "ugv": MSG_TANDEM_UGV_STATE}  # what each end sends
_SYSID = {"quad": QUAD_SYSID, "ugv": UGV_SYSID}
_SENDER = ("quad", "ugv")  # by direction
SLOT_COMPID = 68  # MAV_COMP_ID_TELEMETRY_RADIO: the radio's own TANDEM_RADIO_SLOT frames
_CONTROLLER = {"quad-ctrl": "quad", "ugv-ctrl": "ugv"}
DRAIN_S = 1.0  # how long the radio waits for a controller's last frames after its done
_STATUS_NAME = {DELIVERED: "delivered", LATE: "late", DROPPED: "dropped"}  # else "outage"
_EPOCH_LEAD_S = 0.5  # the epoch is set this far after the first query
# Real time: a sample is passed on this much before its due wall time, so that it is
# waiting in the receiver's buffer when the receiver's step at stamp + τ comes (the
# wake-up of a process here can take milliseconds); the receiver uses it at exactly
# stamp + τ of sim time, never earlier. Measured: with 2 ms, 3 % of samples were used
# a step or more late. Across a network the lead must also cover the one-way latency
# between the radio and the receiver (`--release-lead`, $TANDEM_RADIO_LEAD_S): with the
# 20 ms default, 50 ± 10 ms of latency made every quadrotor→UGV sample 20–290 ms late
# (tests/test_netns.py); the radio never passes a sample on before its stamp.
RELEASE_LEAD_S = 0.02
RELEASE_LEAD_ENV = "TANDEM_RADIO_LEAD_S"


def release_lead_s(given: float | None, delay_s: float) -> float:
    """--release-lead, else $TANDEM_RADIO_LEAD_S, else RELEASE_LEAD_S (s); ValueError (one
    line) unless 0 ≤ lead ≤ τ."""
    import math
    import os

    text = os.environ.get(RELEASE_LEAD_ENV) if given is None else None
    where = f"${RELEASE_LEAD_ENV}" if text else "--release-lead"
    try:
        lead = float(text) if text else (RELEASE_LEAD_S if given is None else float(given))
    except ValueError:
        raise ValueError(f"{where} {text!r}: not a number of seconds") from None
    if not (math.isfinite(lead) and 0.0 <= lead <= delay_s):
        raise ValueError(f"{where} {lead:g} s: must be between 0 and the delay τ = {delay_s:g} s")
    return lead


def radio_main(
    opts: SitlOptions,
    listen: str | None,
    impairments: Impairments | None,
    lead_s: float = RELEASE_LEAD_S,
) -> int:
    """Run the radio until the recorder is done (or a signal).

    impairments: replace the scenario's `[radio]` table (None: the scenario's).
    lead_s: real time, how long before stamp + τ a sample is passed on (`release_lead_s`).
    """
    sc = opts.resolve()
    imp = sc.radio if impairments is None else impairments
    stop = Stop()
    session = open_bus(listen or opts.endpoint, router=listen is not None)
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    subs = [
        session.declare_subscriber(
            keys.radio_tx(me),
            lambda s, me=me: inbox.put(("tx", me, s.payload.to_bytes())),
        )
        for me in RADIO_TX
    ]
    done_sub = session.declare_subscriber(
        keys.done("*"),
        lambda s: inbox.put(("done", str(s.key_expr).rsplit("/", 1)[-1], s.payload.to_bytes())),
    )
    pubs = {
        me: session.declare_publisher(
            keys.radio_rx(me), congestion_control=zenoh.CongestionControl.BLOCK
        )
        for me in RADIO_TX
    }
    logs = LogStreams(session, ["/radio/link"], batch=500, writer="radio")
    epoch: list[float] = []

    subscribed: set[str] = set()

    def on_ready(query: zenoh.Query) -> None:
        # A controller asks after declaring its delivery subscriber; its declaration and
        # its query travel in order on one link, so once it asks, deliveries reach it.
        # (A publisher's matching status cannot tell: a router sees its clients as matching.)
        who = str(query.key_expr).rsplit("/", 1)[-1]
        if who in RADIO_TX:
            subscribed.add(who)
        query.reply(str(query.key_expr), "yes" if subscribed >= set(RADIO_TX) else "no")

    def on_epoch(query: zenoh.Query) -> None:
        if not epoch:
            epoch.append(time.time() + _EPOCH_LEAD_S)
        query.reply(keys.EPOCH, repr(epoch[0]))

    queryables = [
        session.declare_queryable(keys.radio_ready("*"), on_ready),
        session.declare_queryable(keys.EPOCH, on_epoch),
    ]
    fates = link_fates(imp, sc.seed) if imp.active else None
    buf = RadioBuffer(sc.delay_s, fates)
    rx = _Frames(sc.control_dt_s)
    tau = sc.delay_s
    lock = None
    if fates is not None and not opts.realtime:
        lock = _Impaired(sc.delay_steps, sc.control_dt_s, fates, rx, buf.counts)
    late = _LateWarnings(tau)
    t_start = time.monotonic()
    # a controller's done message may overtake its last tx message (other subscriber
    # callbacks, other threads): the radio's counts wait until every frame it says it sent
    # is in, for at most DRAIN_S
    sent: dict[str, int | None] = {}
    drain_until: float | None = None
    try:
        say_ready("radio")
        while not stop.requested:
            timeout = 0.2
            if opts.realtime and buf.next_time() is not None and epoch:
                timeout = max(0.0, min(timeout, epoch[0] + buf.next_time() - lead_s - time.time()))
            try:
                kind, who, data = inbox.get(timeout=timeout)
            except queue.Empty:
                kind = None
            if kind == "tx":
                frames_in, clean = rx.parse(who, data)
                wall = time.monotonic() - t_start
                d = _DIRECTION[who]
                if lock is not None:
                    out = lock.carry(d, frames_in, logs, wall, tau)
                    if out:
                        pubs[_PEER[who]].put(out)
                elif not opts.realtime:
                    if frames_in:  # lockstep: the receiver holds until due
                        pubs[_PEER[who]].put(data if clean else rx.repack(d, frames_in))
                    for stamp, _, _ in frames_in:
                        logs.add("/radio/link", (stamp, d, stamp + tau, wall, DELIVERED))
                    buf.counts["delivered"] += len(frames_in)
                else:
                    now = time.time() - epoch[0] if epoch else 0.0
                    for item in frames_in:
                        due, status = buf.accept(d, item, now)
                        if status > LATE:  # lost: logged now (the others when passed on)
                            logs.add("/radio/link", (item[0], d, due, wall, status))
                        elif status == LATE:
                            late.count(who, item[0], now, due)
            elif kind == "done":
                if who in _CONTROLLER:
                    sent[_CONTROLLER[who]] = _sent_frames(data)
                    if len(sent) == 2:
                        drain_until = time.monotonic() + DRAIN_S
                elif who == "recorder":
                    break
            if drain_until is not None and (
                time.monotonic() >= drain_until
                or all(n is None or rx.stats[me].frames >= n for me, n in sent.items())
            ):
                drain_until = None
                info = {"counts": buf.counts, "frames": rx.as_dict()}
                publish_done(session, "radio", info, [logs])
            if opts.realtime and epoch:
                _deliver(buf, rx, pubs, logs, epoch[0], t_start, sc.delay_s, lead_s)
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        logs.close()
        for q in queryables:
            q.undeclare()
        for s in (*subs, done_sub):
            s.undeclare()
        for p in pubs.values():
            p.undeclare()
        session.close()
        log.info("radio counts %s, frames %s", json.dumps(buf.counts), json.dumps(rx.as_dict()))


class _LateWarnings:
    """Real time: one warning line (tagged LAG_TAG, which `tandem run` shows on the
    terminal while the run goes) at the 1st late sample, then at the 10th, the 100th, the
    1000th... (a log that says when lateness starts and how it grows, never a flood).

    A sample is late when it reaches the radio (plus its drawn jitter) after its due time
    stamp + τ, so that it cannot be delivered at τ (the summary's radio_counts "late",
    counted at delivery: the same samples). The line names the count and the latest late
    sample: its sender, its stamp, how long after its stamp it reached the radio, and why:
    past stamp + τ already on arrival, its sender is behind the wall clock (a process that
    cannot keep up, the sims' warning says which); on time but for the radio's jitter
    (`--jitter` beyond τ), the impairment asked for."""

    def __init__(self, delay_s: float) -> None:
        self.delay_s = delay_s
        self.n = 0
        self.next = 1  # the count of the next line

    def count(self, who: str, stamp_s: float, now_s: float, due_s: float) -> None:
        self.n += 1
        if self.n < self.next:
            return
        self.next *= 10
        tau = f"τ = {self.delay_s:g} s"
        why = (f"past {tau}: its sender, {who}-ctrl, is behind the wall clock" if now_s > due_s
               else f"and the radio's jitter took it past {tau}")  # fmt: skip
        log.warning("radio: %s %d late sample%s so far (radio_counts late): the latest, %s→%s "
                    "stamped %.3f s, reached the radio %.3f s after its stamp, %s", LAG_TAG,
                    self.n, "" if self.n == 1 else "s", who, _PEER[who], stamp_s,
                    now_s - stamp_s, why)  # fmt: skip


class _Impaired:
    """Lockstep with impairments: each sample passed on at its delivery step, or a slot."""

    def __init__(self, n: int, dtc: float, fates, rx: _Frames, counts: dict) -> None:
        self.n, self.dtc, self.rx, self.counts = n, dtc, rx, counts
        self.links = [LockstepLink(n, dtc, fates[d]) for d in (0, 1)]
        self.last = [-1, -1]  # the newest sender step seen, by direction

    def carry(self, d: int, frames_in: list, logs: LogStreams, wall: float, tau: float) -> bytes:
        """The frames of one tx message of direction d → the bytes for the receiver."""
        parts = []
        link, rx, counts = self.links[d], self.rx, self.counts
        for item in frames_in:
            seq = item[2][1]
            if seq <= self.last[d]:
                rx.stale[_SENDER[d]] += 1
                continue
            self.last[d] = seq
            status, _ = link.push(seq, item)
            counts[_STATUS_NAME.get(status, "outage")] += 1
            logs.add("/radio/link", (item[0], d, item[0] + tau, wall, status))
            step = seq + self.n
            due = link.due(step)
            if due:
                parts.append(rx.repack(d, due))
            parts.append(rx.slot(d, step, status))
        return b"".join(parts)


class _Frames:
    """Parsing and re-packing of the radio's MAVLink frames, with their counts."""

    def __init__(self, dtc: float) -> None:
        self.dtc = dtc
        self.stats = {me: StateStats() for me in RADIO_TX}
        self.foreign = {me: 0 for me in RADIO_TX}
        self.stale = {me: 0 for me in RADIO_TX}  # impaired lockstep: repeated/older steps
        self.empty = 0  # empty messages
        self.repacked = 0  # messages forwarded re-packed (lockstep: not clean)
        self.slots = 0  # TANDEM_RADIO_SLOT frames sent
        self._seq = [0, 0]  # the radio's packet sequence numbers, by direction

    def parse(self, who: str, data: bytes) -> tuple[list[tuple], bool]:
        """A tx message of `who` → ([(stamp_s, compid, fields)], clean).

        clean: every byte was a valid frame of `who`'s message and system id.
        """
        st = self.stats[who]
        before = _rejected(st)
        try:
            got = parse_states(data, st)
        except Exception:  # parse_states does not raise on content; be sure
            log.exception("radio: a %s message failed to parse", who)
            st.truncated += 1
            return [], False
        if not data:
            self.empty += 1
        msgid, sysid, dtc = _MSGID[who], _SYSID[who], self.dtc
        out = [(s[1] * dtc, c, s) for m, sy, c, s in got if m == msgid and sy == sysid]
        foreign = len(got) - len(out)
        self.foreign[who] += foreign
        clean = bool(data) and not foreign and _rejected(st) == before
        return out, clean

    def repack(self, direction: int, items) -> bytes:
        """MAVLink 2 frames of the sender's message for `items`, in order (runs of one compid)."""
        who = _SENDER[direction]
        msgid, sysid = _MSGID[who], _SYSID[who]
        seq = self._seq[direction]
        parts = []
        i, n = 0, len(items)
        while i < n:
            compid = items[i][1]
            j = i
            while j < n and items[j][1] == compid:
                j += 1
            parts.append(pack_states(msgid, [it[2] for it in items[i:j]], sysid, compid, seq))
            seq += j - i
            i = j
        self._seq[direction] = seq & 0xFF
        self.repacked += 1
        return b"".join(parts)

    def slot(self, direction: int, step: int, status: int) -> bytes:
        """A TANDEM_RADIO_SLOT frame closing the receiver's `step` (for direction's sender)."""
        seq = self._seq[direction]
        self._seq[direction] = (seq + 1) & 0xFF
        self.slots += 1
        fields = (round(step * self.dtc * 1e6), step, status)
        return pack_states(MSG_TANDEM_RADIO_SLOT, [fields], _SYSID[_SENDER[direction]],
                           SLOT_COMPID, seq)  # fmt: skip

    def as_dict(self) -> dict:
        out = {}
        for me, st in self.stats.items():
            out[me] = {"frames": st.frames, "foreign": self.foreign[me],
                       "malformed": st.bad_crc + st.bad_length + st.bad_flags + st.unknown
                       + st.truncated, "junk_bytes": st.junk, "signed": st.signed,
                       "stale": self.stale[me]}  # fmt: skip
        out["empty_messages"] = self.empty
        out["repacked_messages"] = self.repacked
        out["slot_frames"] = self.slots
        return out


def _sent_frames(payload: bytes) -> int | None:
    """The radio frames a controller's done message says it sent (None: not said)."""
    try:
        n = json.loads(payload).get("radio_tx_frames")
    except (ValueError, AttributeError):
        return None
    return n if isinstance(n, int) else None


def _rejected(st: StateStats) -> int:
    """Everything parse_states refused: every byte of a message is either in an accepted
    frame or counted here, so no change across a parse means the message was all frames."""
    return st.bad_crc + st.bad_length + st.bad_flags + st.unknown + st.truncated + st.junk


def _deliver(buf: RadioBuffer, rx: _Frames, pubs, logs: LogStreams, epoch: float,
             t_start: float, delay_s: float, lead_s: float) -> None:  # fmt: skip
    """Real time: pass on every sample whose time has come (lead_s before stamp + τ), one
    message per direction."""
    due = buf.pop_due(time.time() - epoch + lead_s)
    if not due:
        return
    wall = time.monotonic() - t_start
    by_dir: dict[int, list] = {0: [], 1: []}
    for direction, item, status in due:
        by_dir[direction].append(item)
        logs.add("/radio/link", (item[0], direction, item[0] + delay_s, wall, status))
    for direction, items in by_dir.items():
        if items:
            receiver = "ugv" if direction == 0 else "quad"
            pubs[receiver].put(rx.repack(direction, items))
