"""The radio process: a Zenoh radio between the two onboard controllers.

Embedded default: it hosts the Zenoh endpoint (router mode, `--listen`); under
docker compose it is a client of a separate router. It also answers two
queries the others start with: `tandem/ctl/radio_ready/{quad,ugv}` ("yes" once
both controllers have asked, i.e. subscribed to their deliveries) and `tandem/ctl/epoch` (the run's
wall-clock start, fixed by the first query, for real-time pacing). Every sample
it carries is logged on /radio/link. It ends when the recorder says it is done,
or on SIGINT/SIGTERM.
"""

from __future__ import annotations

import json
import logging
import queue
import time

import numpy as np
import zenoh

from tandem.comms.radio import DELIVERED, Impairments, RadioBuffer
from tandem.sitl.procs.common import DONE_KEY, LogStreams, Stop, open_bus, publish_done, say_ready
from tandem.sitl.procs.options import RADIO_TX, SitlOptions

__all__ = ["radio_main"]

log = logging.getLogger(__name__)
_DIRECTION = {"quad": 0, "ugv": 1}  # 0 quadrotor→UGV, 1 UGV→quadrotor
_PEER = {"quad": "ugv", "ugv": "quad"}
_EPOCH_LEAD_S = 0.5  # the epoch is set this far after the first query
# Real time: a sample is passed on this much before its due wall time, so that it is
# waiting in the receiver's buffer when the receiver's step at stamp + τ comes (the
# wake-up of a process here can take milliseconds); the receiver uses it at exactly
# stamp + τ of sim time, never earlier. Measured: with 2 ms, 3 % of samples were used
# a step or more late.
RELEASE_LEAD_S = 0.02


def radio_main(opts: SitlOptions, listen: str | None, impairments: Impairments) -> int:
    """Run the radio until the recorder is done (or a signal)."""
    sc = opts.resolve()
    if (impairments.loss or impairments.jitter_s) and not opts.realtime:
        raise ValueError("radio impairments need --realtime (lockstep waits for every sample)")
    stop = Stop()
    session = open_bus(listen or opts.endpoint, router=listen is not None)
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    subs = [
        session.declare_subscriber(
            f"tandem/radio/tx/{me}",
            lambda s, me=me: inbox.put(("tx", me, s.payload.to_bytes())),
        )
        for me in RADIO_TX
    ]
    done_sub = session.declare_subscriber(
        f"{DONE_KEY}/*", lambda s: inbox.put(("done", str(s.key_expr).rsplit("/", 1)[-1], b""))
    )
    pubs = {
        me: session.declare_publisher(
            f"tandem/radio/rx/{me}", congestion_control=zenoh.CongestionControl.BLOCK
        )
        for me in RADIO_TX
    }
    logs = LogStreams(session, ["/radio/link"], batch=500)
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
        query.reply("tandem/ctl/epoch", repr(epoch[0]))

    queryables = [
        session.declare_queryable("tandem/ctl/radio_ready/*", on_ready),
        session.declare_queryable("tandem/ctl/epoch", on_epoch),
    ]
    buf = RadioBuffer(sc.delay_s, impairments, np.random.default_rng(sc.seed + 7919))
    t_start = time.monotonic()
    ctrl_done: set[str] = set()
    try:
        say_ready("radio")
        while not stop.requested:
            timeout = 0.2
            if opts.realtime and buf.next_time() is not None and epoch:
                timeout = max(
                    0.0, min(timeout, epoch[0] + buf.next_time() - RELEASE_LEAD_S - time.time())
                )
            try:
                kind, who, data = inbox.get(timeout=timeout)
            except queue.Empty:
                kind = None
            if kind == "tx":
                ncols = len(RADIO_TX[who])
                if len(data) == 0 or len(data) % (8 * ncols):
                    continue
                rows = np.frombuffer(data, dtype=np.float64).reshape(-1, ncols)
                wall = time.monotonic() - t_start
                if not opts.realtime:
                    pubs[_PEER[who]].put(data)  # lockstep: the receiver holds until due
                    for row in rows.tolist():
                        logs.add("/radio/link", (row[0], _DIRECTION[who], row[0] + sc.delay_s,
                                                 wall, DELIVERED))  # fmt: skip
                    buf.counts["delivered"] += len(rows)
                else:
                    now = time.time() - epoch[0] if epoch else 0.0
                    for row in rows.tolist():
                        due, status = buf.accept(_DIRECTION[who], tuple(row), now)
                        if status == 2:
                            logs.add("/radio/link", (row[0], _DIRECTION[who], due, wall, status))
            elif kind == "done":
                if who in ("quad-ctrl", "ugv-ctrl"):
                    ctrl_done.add(who)
                    if len(ctrl_done) == 2:
                        publish_done(session, "radio", {"counts": buf.counts}, [logs])
                elif who == "recorder":
                    break
            if opts.realtime and epoch:
                _deliver(buf, pubs, logs, epoch[0], t_start, sc.delay_s)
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
        log.info("radio counts %s", json.dumps(buf.counts))


def _deliver(buf: RadioBuffer, pubs, logs: LogStreams, epoch: float, t_start: float,
             delay_s: float) -> None:  # fmt: skip
    """Real time: pass on every sample whose time has come, one message per direction."""
    due = buf.pop_due(time.time() - epoch + RELEASE_LEAD_S)
    if not due:
        return
    wall = time.monotonic() - t_start
    by_dir: dict[int, list] = {0: [], 1: []}
    for direction, row, status in due:
        by_dir[direction].extend(row)
        logs.add("/radio/link", (row[0], direction, row[0] + delay_s, wall, status))
    for direction, flat in by_dir.items():
        if flat:
            receiver = "ugv" if direction == 0 else "quad"
            pubs[receiver].put(np.asarray(flat, dtype=np.float64).tobytes())
