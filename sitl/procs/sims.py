"""The two simulator processes: quad-sim and ugv-sim, the vehicles a MAVLink client sees.

Each owns its plant (`tandem.sitl.sim.plants`, the same code as the in-process
engine), talks to its onboard controller over the lockstep MAVLink link
(`tandem.comms.simlink`) and to ground stations (`tandem.comms.gcs`), and publishes
its true state to the recorder. Lockstep: a sim sends the measured state of control
step j and steps only when its controller answered for j. Real time (`--realtime`):
each control step is paced to the shared epoch plus its sim time (and its lag watched:
"Keeping up" below).

Ground stations (`tandem.comms.gcs`): each sim's GCS port offers its vehicle's
parameters (`tandem.sitl.procs.vehicle_params`, values of the resolved scenario) and
runs on the wall clock (`GcsEndpoint.start_wall_clock`): heartbeats at 1 Hz of wall
time and answers to requests even while a lockstep sim waits for a slow controller; the
thread never touches the simulation. In lockstep every PARAM_SET is refused. In real
time an accepted one is applied at the sim's next control step: a sim-side parameter
(the noise σ) by the sim, logged on /params at that step; a controller-side one is
forwarded to the vehicle's controller (`tandem.comms.keys.params`), which applies and
logs it at its next control step.

Every sim second each sim logs a /mavlink row of its controller link's counters and one of
its GCS port's (process codes in `tandem.sitl.procs.options.PROCESS_CODE`), and one more of
each at its end. Its done message says how its loop ended (`ended_by`: "duration",
"peer_silent:PEER" or "overloaded"), the sim time it reached, its ports and their counters.

A silent peer (the controller does not answer a step, or the quad-sim gets no UGV true
pose, for --peer-timeout wall seconds: a hung or dead peer that `tandem run` did not
already stop the run for) is one line on stderr naming it and the sim time; the sim then
sends its done message with ended_by "peer_silent:PEER" and exits with status
`EXIT_PEER_SILENT` (3), so the run ends and the recorder records why.

Keeping up (real time, `_Pacer`): at each control step a sim measures its lag, how far its
sim time t trails the wall clock (lag = now − (epoch + t); a sim ahead sleeps, lag 0).
It is "behind" while lag > `LAG_S` (0.1 s), and has been behind for B wall seconds, counted
from when its lag passed LAG_S after the last control step at which it was not behind
(sim time t_ok: B = now − (epoch + t_ok + LAG_S); so a sim stopped or starved between two
steps counts the whole stretch, and one that catches up starts afresh). Why the lag and
0.1 s: a real-time sim never runs ahead and runs unpaced when behind, so a real-time factor
over a window is 1 whenever it keeps up and says nothing of the lag it carries, while the
lag is what the others see: a ground station gets the vehicle that much late, and a
sender more than τ − the radio's lead (τ ≥ 1 s in the built-in scenarios) behind makes
its radio samples late; 0.1 s is far above the jitter of pacing on a loaded machine (the
wake-up of a sleeping process: milliseconds) and still well under τ, so the warning comes
before the radio's samples turn late. The first time it has been behind for
`WARN_AFTER_S` (1 s; or the overload limit if shorter) the sim logs ONE warning line
(tagged `LAG_TAG`, which `tandem run` shows on the terminal while the run goes) naming its
lag, the sim time and how long it has been behind: one second, so that a hiccup it
recovers from at once (a garbage collection, the start-up of a process that asked for the
epoch late) says nothing. Behind for `--overload-limit` seconds in a row (default
`OVERLOAD_LIMIT_S`, 10 s; 0: never): one error line, the done message with ended_by
"overloaded" and an ended_detail sentence naming the lag, and exit status
`EXIT_OVERLOADED` (4): non-zero, so `tandem run` stops the run at once (as for a silent
peer) and the recorder, which has the done message first, records the run as cut short
by "overloaded". Its done message also carries `max_lag_s`, the largest lag it measured.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import threading
import time
from collections.abc import Callable

import numpy as np

from tandem.analysis.logformat.schema import TOPICS
from tandem.comms import frames, keys
from tandem.comms.bus import RowSubscriber
from tandem.comms.errors import CommsError
from tandem.comms.gcs import GcsEndpoint, Telemetry
from tandem.comms.signing import signing_from
from tandem.comms.simlink import SimLink, StateMsg, mavlink
from tandem.sitl.procs.common import (
    EXIT_OVERLOADED,
    EXIT_PEER_SILENT,
    LogStreams,
    Stop,
    link_hello_key,
    open_bus,
    publish_done,
    say_ready,
    wait_recorder,
)
from tandem.sitl.procs.controller import SETUP_TIMEOUT_S
from tandem.sitl.procs.options import (
    LAG_S,
    LAG_TAG,
    QUAD_SYSID,
    UGV_SYSID,
    SitlOptions,
    batch_rows,
    counters_row,
)
from tandem.sitl.procs.vehicle_params import (
    LOCKSTEP_REFUSAL,
    UNSIGNED_REFUSAL,
    VEHICLE_CODE,
    apply_sim_param,
    gcs_params,
    param_by_name,
)
from tandem.sitl.sim.control_step import controller_class
from tandem.sitl.sim.plants import Normals, QuadPlant, UgvPlant, contact_row
from tandem.vehicles.sensors import quad_sigmas, ugv_sigmas

__all__ = ["WARN_AFTER_S", "quad_sim_main", "ugv_sim_main"]

log = logging.getLogger(__name__)

WARN_AFTER_S = 1.0  # real time: the warning once behind (LAG_S) this long (wall s)

_ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
_IN_AIR = mavlink.MAV_LANDED_STATE_IN_AIR


class _PeerSilentError(Exception):
    """The sim's peer (its controller, or the ugv-sim's true pose) stayed silent."""

    def __init__(self, peer: str, detail: str) -> None:
        super().__init__(detail)
        self.peer = peer


def _controls(link: SimLink, time_usec: int, peer: str) -> tuple[float, ...]:
    """The controller's answer for time_usec; _PeerSilentError after the link's peer timeout."""
    try:
        return link.recv_controls(time_usec)
    except CommsError as exc:
        raise _PeerSilentError(peer, str(exc)) from None


def _ports_info(name: str, link: SimLink, gcs: GcsEndpoint) -> dict:
    """The done message's ports: the controller link and the GCS port, with counters."""
    host, port = link.address
    ghost, gport = gcs.local_address
    counts = dict(gcs.counters)  # one atomic copy: the endpoint's wall-clock thread counts too
    return {
        "ports": {
            f"{name}/ctrl": {"address": f"{host}:{port}", **link.counters.as_dict()},
            f"{name}/gcs": {"address": f"{ghost}:{gport}", **gcs.link_counters._asdict(),
                            "detail": {k: v for k, v in counts.items() if "." not in k}},
        },
        "counters": link.counters.as_dict(), "gcs": counts,
    }  # fmt: skip


def _silent(name: str, exc: _PeerSilentError, t_s: float, timeout_s: float) -> dict:
    """One line naming the silent peer; the done message's ending."""
    log.error("%s: %s silent for %g s at t = %.3f s (%s); ending the run", name, exc.peer,
              timeout_s, t_s, exc)  # fmt: skip
    detail = f"{name}: {exc.peer} silent for {timeout_s:g} s at t = {t_s:.3f} s"
    return {"ended_by": f"peer_silent:{exc.peer}", "end_time_s": t_s, "ended_detail": detail}


def _epoch(session, timeout_s: float) -> float:
    """The run's shared wall-clock start (time.time()), from the radio's queryable."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for reply in session.get(keys.EPOCH, timeout=1.0):
            if reply.ok is not None:
                return float(reply.ok.payload.to_string())
        time.sleep(0.05)
    raise OSError("no epoch from the radio (is the radio process running?)")


class _OverloadedError(Exception):
    """The sim stayed behind the wall clock for longer than --overload-limit."""

    def __init__(self, detail: str) -> None:
        super().__init__(detail)
        self.detail = detail


class _Pacer:
    """Real time: each control step paced to epoch + t, the lag watched (the module
    docstring, "Keeping up"): one warning line, and _OverloadedError once behind for
    limit_s (0: never)."""

    def __init__(self, name: str, epoch: float, limit_s: float) -> None:
        self.name, self.epoch, self.limit_s = name, epoch, limit_s
        self.warn_s = min(WARN_AFTER_S, limit_s) if limit_s > 0 else WARN_AFTER_S
        self.t_ok = 0.0  # the sim time of the latest control step at which it was not behind
        self.warned = False
        self.max_lag_s = 0.0

    def pace(self, t_s: float) -> None:
        """Sleep until wall time epoch + t_s; or, behind, watch how long it has been."""
        now = time.time()
        lag = now - (self.epoch + t_s)
        if lag < -0.0005:
            time.sleep(-lag)
        if lag <= LAG_S:
            self.t_ok = t_s
            return
        self.max_lag_s = max(self.max_lag_s, lag)
        behind = now - (self.epoch + self.t_ok + LAG_S)  # wall s behind, in a row
        limit = self.limit_s
        if not self.warned and behind >= self.warn_s:
            self.warned = True
            then = (f"it ends overloaded after {limit:g} s behind (--overload-limit)"
                    if limit > 0 else "--overload-limit 0: it goes on")  # fmt: skip
            log.warning("%s: %s %.3f s behind the wall clock at t = %.3f s, more than %g s "
                        "behind for %.1f s: the run is not keeping up; %s", self.name,
                        LAG_TAG, lag, t_s, LAG_S, behind, then)  # fmt: skip
        if limit > 0 and behind >= limit:
            what = (
                f"more than {LAG_S:g} s behind the wall clock for {behind:.1f} s "
                f"(--overload-limit {limit:g} s), {lag:.3f} s behind at t = {t_s:.3f} s"
            )
            log.error("%s: %s overloaded: %s; ending the run", self.name, LAG_TAG, what)
            raise _OverloadedError(f"{self.name}: {what}")


def _lag_info(pacer: _Pacer | None) -> dict:
    """The done message's `max_lag_s` (real time; nothing in lockstep)."""
    return {} if pacer is None else {"max_lag_s": pacer.max_lag_s}


def _overloaded(exc: _OverloadedError, t_s: float) -> dict:
    """The done message's ending of a sim that could not keep up."""
    return {"ended_by": "overloaded", "end_time_s": t_s, "ended_detail": exc.detail}


class _ParamChanges:
    """A real-time sim's accepted PARAM_SETs, taken at each control step: sim-side ones
    (the noise σ) applied to the plant and logged on /params, controller-side ones
    forwarded to the vehicle's controller (which logs them when it applies them)."""

    def __init__(self, gcs: GcsEndpoint, vehicle: str, session, logs: LogStreams, plant,
                 sigmas: Callable) -> None:  # fmt: skip
        self.gcs, self.vehicle, self.session, self.logs = gcs, vehicle, session, logs
        self.plant, self.sigmas = plant, sigmas
        self.noise = plant.sc.noise  # the NoiseParams in force
        self.code = VEHICLE_CODE[vehicle]

    def apply(self, t_s: float, step: int) -> None:
        for ch in self.gcs.take_param_changes():
            _, p = param_by_name(self.vehicle, ch.name)
            if p.side == "sim":
                self.noise = apply_sim_param(self.noise, self.vehicle, ch.name, ch.new)
                noise = self.plant.noise
                self.plant.noise = Normals(noise.rng, noise.width, self.sigmas(self.noise))
                self.logs.add("/params", (t_s, step, self.code, ch.index, ch.old, ch.new))
                log.info("%s: %s %g -> %g at step %d", self.vehicle, ch.name, ch.old, ch.new,
                         step)  # fmt: skip
            else:
                self.session.put(keys.params(self.vehicle), json.dumps(ch._asdict()))


def quad_sim_main(opts: SitlOptions) -> int:
    """The quadrotor simulator: model (1), wind, drag, sensors, deck contact, MAVLink."""
    sc = opts.resolve()
    stop = Stop()
    with contextlib.ExitStack() as stack:  # everything opened is closed, however it ends
        return _quad_sim(opts, sc, stop, stack)


def _quad_sim(opts: SitlOptions, sc, stop: Stop, stack: contextlib.ExitStack) -> int:
    link, gcs, session = _open(stack, opts, sc, QUAD_SYSID, "quad", opts.quad_port)
    batch = batch_rows(sc) * sc.physics_per_control
    topics = ["/quad/state", "/environment", "/contact", "/mavlink"]
    logs = LogStreams(session, topics + (["/params"] if opts.realtime else []), batch,
                      writer="quad-sim")  # fmt: skip
    stack.callback(logs.close)
    truth = RowSubscriber(session, keys.log("/ugv/state"), len(TOPICS["/ugv/state"].columns))
    stack.callback(truth.close)
    plant = QuadPlant(sc)
    changes = _ParamChanges(gcs, "quad", session, logs, plant, quad_sigmas)
    # the UGV sim runs at most 2N control steps (plus a batch) ahead of us in lockstep
    ahead = 2 * sc.delay_steps * sc.physics_per_control + 100_000
    ugv = _UgvTruth(truth, sc.dt_s, ahead, opts.peer_timeout_s)
    t = 0.0
    pacer: _Pacer | None = None  # real time: set at the epoch
    loop0 = time.perf_counter()

    def counters(t_s: float) -> None:
        logs.add("/mavlink", counters_row(t_s, "quad-sim", link.counters))
        logs.add("/mavlink", counters_row(t_s, "quad-gcs", gcs.link_counters))

    def done(ending: dict) -> None:
        counters(t)
        logs.flush()
        publish_done(session, "quad-sim", {**ending, **_ports_info("quad-sim", link, gcs),
                                           "loop_wall_s": time.perf_counter() - loop0,
                                           "ugv_truth_rejected": ugv.rejected,
                                           **_lag_info(pacer)},
                     [logs])  # fmt: skip

    try:
        wait_recorder(session, SETUP_TIMEOUT_S)
        say_ready("quad-sim")
        link.wait_for_controller(SETUP_TIMEOUT_S)
        if opts.realtime:
            pacer = _Pacer("quad-sim", _epoch(session, SETUP_TIMEOUT_S), opts.overload_limit_s)
        dt, ppc, n = sc.dt_s, sc.physics_per_control, sc.n_steps
        u = (0.0, 0.0, 0.0, 0.0)
        loop0 = time.perf_counter()
        for k in range(n + 1):
            t = k * dt
            qs = plant.state
            logs.add("/quad/state", (t, *qs, 1.0 if plant.landed else 0.0))
            if k == n or stop.requested:
                break
            if k % ppc == 0:
                if opts.realtime:
                    pacer.pace(t)
                    changes.apply(t, k // ppc)
                if k == 0:
                    loop0 = time.perf_counter()  # stepping starts (after the epoch wait)
                m = plant.measure()
                roll, pitch, yaw = frames.paper_to_ned_euler(m[6], m[8], m[10])
                p, q, r = frames.paper_to_ned_rates(m[7], m[9], m[11])
                north, east, down = frames.paper_to_ned_position(m[0], m[2], m[4])
                vn, ve, vd = frames.paper_to_ned_velocity(m[1], m[3], m[5])
                link.send_state(StateMsg(
                    round(t * 1000), roll, pitch, yaw, p, q, r, north, east, down, vn, ve, vd,
                    _ON_GROUND if plant.landed else _IN_AIR,
                ))  # fmt: skip
                u = tuple(_controls(link, round(t * 1e6), "quad-ctrl")[:4])
                if t >= gcs.next_due_s:
                    gcs.update(t, _quad_telemetry(qs, plant.landed))
            if plant.needs_ugv():
                now, nxt = ugv.pose(k)
            else:
                now = nxt = None
                if k % 1000 == 0:
                    ugv.drain(k)
            event = plant.step(u, now, nxt)
            logs.add("/environment", (t, *plant.gust, *plant.drag))
            if event is not None:
                logs.add("/contact", contact_row(event, (k + 1) * dt, plant))
            if k % round(1.0 / dt) == 0:
                counters(t)
                print(f"PROGRESS {t:.3f}", flush=True)
        done({"ended_by": "duration" if k == n else "interrupted", "end_time_s": t})
        return 0
    except _PeerSilentError as exc:
        done(_silent("quad-sim", exc, t, opts.peer_timeout_s))
        return EXIT_PEER_SILENT
    except _OverloadedError as exc:
        done(_overloaded(exc, t))
        return EXIT_OVERLOADED
    except KeyboardInterrupt:
        logs.flush()
        return 0


def _retunable(sc, vehicle: str) -> bool:
    """Whether the run's controller of `vehicle` takes run-time parameter changes."""
    spec = sc.controller
    ref = spec.quad if vehicle == "quad" else spec.ugv
    return callable(getattr(controller_class(ref, vehicle, spec.search_path), "retune", None))


def _open(stack: contextlib.ExitStack, opts: SitlOptions, sc, sysid: int, vehicle: str,
          port: int):  # fmt: skip
    """A sim's controller link (signed with --signing-key too), GCS endpoint (the
    vehicle's parameters; signed with --signing-key, link id = its system id; on the wall
    clock) and Zenoh session, each
    closed by `stack` (the GCS endpoint's close stops and joins its thread)."""
    signing = signing_from(opts.signing_key, sysid)
    link = SimLink(sysid, (opts.host, port), opts.peer_timeout_s,
                   signing_key=None if signing is None else signing.key,
                   hello_key=link_hello_key())  # fmt: skip
    stack.callback(link.close)
    gcs = GcsEndpoint(
        sysid, "quadrotor" if vehicle == "quad" else "rover", remote=opts.gcs_address,
        bind=(opts.host, 0), signing=signing,
        params=gcs_params(sc, vehicle, opts.realtime, _retunable(sc, vehicle)),
        refuse_param_set=_param_set_refusal(opts, signing is not None),
    )  # fmt: skip
    stack.callback(gcs.close)
    gcs.start_wall_clock()
    session = open_bus(opts.endpoint)
    stack.callback(session.close)
    return link, gcs, session


def _param_set_refusal(opts: SitlOptions, signed: bool) -> str | None:
    """Why this sim refuses every PARAM_SET (None: it takes them): lockstep always; real
    time from an unsigned ground station unless --gcs-control says so."""
    if not opts.realtime:
        return LOCKSTEP_REFUSAL
    if not signed and not opts.gcs_control:
        return UNSIGNED_REFUSAL
    return None


def _quad_telemetry(qs: list[float], landed: bool) -> Telemetry:
    n, e, d = frames.paper_to_ned_position(qs[0], qs[2], qs[4])
    vn, ve, vd = frames.paper_to_ned_velocity(qs[1], qs[3], qs[5])
    roll, pitch, yaw = frames.paper_to_ned_euler(qs[6], qs[8], qs[10])
    p, q, r = frames.paper_to_ned_rates(qs[7], qs[9], qs[11])
    return Telemetry(n, e, d, vn, ve, vd, roll, pitch, yaw, p, q, r,
                     landed_state=_ON_GROUND if landed else _IN_AIR, armed=not landed)  # fmt: skip


class _UgvTruth:
    """The UGV's true poses (its /ugv/state rows, keyed by physics step) for the deck
    contact. Bounded memory: poses older than the step in use are forgotten (and not
    stored when they arrive late), and rows that cannot be the UGV's — a t_s not finite and
    ≥ 0, a step more than `ahead` beyond the current one (the UGV sim is at most the
    radio's lookahead ahead), a value that is not finite — are dropped and counted
    (`rejected`, in the done message)."""

    def __init__(self, sub: RowSubscriber, dt: float, ahead: int, timeout_s: float) -> None:
        self.sub, self.dt, self.ahead, self.timeout_s = sub, dt, ahead, timeout_s
        self.rows: dict[int, list] = {}
        self.rejected = 0

    def _store(self, arr: np.ndarray, k: int) -> None:
        rows, dt, last = self.rows, self.dt, k + self.ahead
        t_max = (last + 1) * dt  # (a t_s such as 1e308 is checked before it is divided)
        for row in arr.tolist():
            t = row[0]
            ok = math.isfinite(t) and 0.0 <= t <= t_max and all(map(math.isfinite, row[1:]))
            s = round(t / dt) if ok else -1
            if k <= s <= last:
                rows[s] = row
            elif s < 0 or s > last:  # (a pose of a step already past is not needed)
                self.rejected += 1
                if self.rejected == 1:
                    log.warning("quad-sim: a /ugv/state row for t = %r dropped at step %d (not "
                                "finite and ≥ 0, or too far ahead)", t, k)  # fmt: skip

    def drain(self, k: int) -> None:
        """Take the batches that arrived; forget poses older than step k."""
        while (item := self.sub.try_recv()) is not None:
            self._store(item[1], k)
        for old in [s for s in self.rows if s < k]:
            del self.rows[old]

    def pose(self, k: int):
        """The UGV's true [X, Y, θ] at physics steps k and k + 1 (waits for the UGV sim)."""
        rows = self.rows
        rows.pop(k - 1, None)  # used at the step before: one pose per step is kept
        while k not in rows or k + 1 not in rows:
            item = self.sub.recv(self.timeout_s)
            if item is None:
                raise _PeerSilentError("ugv-sim", f"no true pose for physics step {k}")
            self._store(item[1], k)
        return rows[k][1:4], rows[k + 1][1:4]


def ugv_sim_main(opts: SitlOptions) -> int:
    """The UGV simulator: model (6), pose sensor, MAVLink."""
    sc = opts.resolve()
    stop = Stop()
    with contextlib.ExitStack() as stack:  # everything opened is closed, however it ends
        return _ugv_sim(opts, sc, stop, stack)


def _ugv_sim(opts: SitlOptions, sc, stop: Stop, stack: contextlib.ExitStack) -> int:
    link, gcs, session = _open(stack, opts, sc, UGV_SYSID, "ugv", opts.ugv_port)
    batch = batch_rows(sc) * sc.physics_per_control
    logs = LogStreams(session, ["/ugv/state", "/mavlink"] + (["/params"] if opts.realtime
                                                              else []), batch,
                      writer="ugv-sim")  # fmt: skip
    stack.callback(logs.close)
    # the quad-sim reads our true pose for the deck contact until its very end: keep the
    # session open until it is done (a session closed at once can lose its last batch)
    quad_done = threading.Event()
    done_sub = session.declare_subscriber(keys.done("quad-sim"), lambda _s: quad_done.set())
    stack.callback(done_sub.undeclare)
    plant = UgvPlant(sc)
    changes = _ParamChanges(gcs, "ugv", session, logs, plant, ugv_sigmas)
    t = 0.0
    pacer: _Pacer | None = None  # real time: set at the epoch

    def counters(t_s: float) -> None:
        logs.add("/mavlink", counters_row(t_s, "ugv-sim", link.counters))
        logs.add("/mavlink", counters_row(t_s, "ugv-gcs", gcs.link_counters))

    def done(ending: dict) -> None:
        counters(t)
        logs.flush()
        publish_done(session, "ugv-sim", {**ending, **_ports_info("ugv-sim", link, gcs),
                                          **_lag_info(pacer)}, [logs])  # fmt: skip

    try:
        wait_recorder(session, SETUP_TIMEOUT_S)
        say_ready("ugv-sim")
        link.wait_for_controller(SETUP_TIMEOUT_S)
        if opts.realtime:
            pacer = _Pacer("ugv-sim", _epoch(session, SETUP_TIMEOUT_S), opts.overload_limit_s)
        dt, ppc, n = sc.dt_s, sc.physics_per_control, sc.n_steps
        vc = (0.0, 0.0)
        stopped_state = _ON_GROUND
        for k in range(n + 1):
            t = k * dt
            us = plant.state
            logs.add("/ugv/state", (t, *us))
            if k == n or stop.requested:
                break
            if k % ppc == 0:
                if opts.realtime:
                    pacer.pace(t)
                    changes.apply(t, k // ppc)
                m = plant.measure()
                north, east, yaw = frames.paper_to_ned_ugv_pose(m[0], m[1], m[2])
                zero = 0.0
                link.send_state(
                    StateMsg(round(t * 1000), zero, zero, yaw, zero, zero, zero,
                             north, east, zero, zero, zero, zero, stopped_state)
                )  # fmt: skip
                c = _controls(link, round(t * 1e6), "ugv-ctrl")
                vc = (c[0], c[1])
                if t >= gcs.next_due_s:
                    gcs.update(t, _ugv_telemetry(us, vc))
            plant.step(vc)
            if k % round(1.0 / dt) == 0:
                counters(t)
        done({"ended_by": "duration" if k == n else "interrupted", "end_time_s": t})
        if not quad_done.wait(opts.peer_timeout_s):
            log.warning("ugv-sim: the quad-sim did not finish within %g s", opts.peer_timeout_s)
        return 0
    except _PeerSilentError as exc:
        done(_silent("ugv-sim", exc, t, opts.peer_timeout_s))
        return EXIT_PEER_SILENT
    except _OverloadedError as exc:
        done(_overloaded(exc, t))
        return EXIT_OVERLOADED
    except KeyboardInterrupt:
        logs.flush()
        return 0


def _ugv_telemetry(us: list[float], vc) -> Telemetry:
    n, e, yaw = frames.paper_to_ned_ugv_pose(us[0], us[1], us[2])
    c, s = math.cos(us[2]), math.sin(us[2])
    vn, ve, _ = frames.paper_to_ned_velocity(c * vc[0], s * vc[0], 0.0)
    moving = abs(vc[0]) > 1e-6 or abs(vc[1]) > 1e-6
    return Telemetry(n, e, 0.0, vn, ve, 0.0, 0.0, 0.0, yaw, 0.0, 0.0, -vc[1],
                     landed_state=_ON_GROUND, armed=moving)  # fmt: skip
