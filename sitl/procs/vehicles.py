"""The four vehicle processes: quad-sim, ugv-sim, quad-ctrl, ugv-ctrl.

Sims own the plants (`tandem.sitl.sim.plants`, the same code as the in-process engine), talk
to their onboard controller over the lockstep MAVLink link (`tandem.comms.simlink`) and
to ground stations (`tandem.comms.gcs`), and publish their true state to the recorder.
Controllers run `tandem.vehicles.controllers` on the measurements they receive, and
exchange radio samples through the radio process over Zenoh.

Lockstep: a sim sends the measured state of control step j and steps only when
its controller answered for j; a controller at step j ≥ N (N = τ in control
steps) waits for the peer's sample stamped exactly (j − N)·Δt. Each stream the
other side waits on is flushed at least every N/4 rows (`batch_rows`), so the two
vehicle loops run in parallel with lookahead τ and never deadlock.

Real time (`--realtime`): the sims pace each physics step to the shared epoch
plus its sim time; a controller uses the latest sample the radio has delivered
(the radio holds each for τ of wall time).
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np

from tandem.analysis.logformat.schema import (
    EVENT_ABORT,
    EVENT_BELOW_DECK,
    EVENT_DESCENT,
    EVENT_TOUCHDOWN,
    TOPICS,
)
from tandem.comms import frames
from tandem.comms.bus import RowPublisher, RowSubscriber
from tandem.comms.gcs import GcsEndpoint, Telemetry
from tandem.comms.simlink import ControllerLink, SimLink, StateMsg, mavlink
from tandem.sitl.procs.common import (
    DONE_KEY,
    LogStreams,
    Stop,
    ask_yes,
    log_key,
    open_bus,
    publish_done,
    say_ready,
    wait_for,
    wait_recorder,
)
from tandem.sitl.procs.options import (
    QUAD_SYSID,
    RADIO_TX,
    RADIO_USED_COLUMNS,
    UGV_SYSID,
    SitlOptions,
    batch_rows,
    sim_address,
)
from tandem.sitl.sim.engine import PHASE_CODE
from tandem.sitl.sim.plants import QuadPlant, UgvPlant
from tandem.vehicles.controllers import QuadController, UgvController
from tandem.vehicles.landing import LandingPhase

__all__ = ["quad_ctrl_main", "quad_sim_main", "ugv_ctrl_main", "ugv_sim_main"]

log = logging.getLogger(__name__)

PROCESS_CODE = {"quad-sim": 1, "ugv-sim": 2, "quad-ctrl": 3, "ugv-ctrl": 4}
_ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
_IN_AIR = mavlink.MAV_LANDED_STATE_IN_AIR
_SETUP_TIMEOUT_S = 30.0


def _epoch(session, timeout_s: float) -> float:
    """The run's shared wall-clock start (time.time()), from the radio's queryable."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for reply in session.get("tandem/ctl/epoch", timeout=1.0):
            if reply.ok is not None:
                return float(reply.ok.payload.to_string())
        time.sleep(0.05)
    raise OSError("no epoch from the radio (is the radio process running?)")


def _pace(epoch: float, t_s: float) -> None:
    """Sleep until wall time epoch + t_s (real-time mode)."""
    delay = epoch + t_s - time.time()
    if delay > 0.0005:
        time.sleep(delay)


def _counters_row(t: float, name: str, c) -> tuple:
    return (t, PROCESS_CODE[name], c.tx, c.rx, c.rx_bad, c.rx_stale, c.rx_foreign)


def quad_sim_main(opts: SitlOptions) -> int:
    """The quadrotor simulator: model (1), wind, drag, sensors, deck contact, MAVLink."""
    sc = opts.resolve()
    stop = Stop()
    link = SimLink(QUAD_SYSID, (opts.host, opts.quad_port), opts.peer_timeout_s)
    session = open_bus(opts.endpoint)
    batch = batch_rows(sc) * sc.physics_per_control
    logs = LogStreams(session, ["/quad/state", "/environment", "/landing", "/mavlink"], batch)
    truth = RowSubscriber(session, log_key("/ugv/state"), len(TOPICS["/ugv/state"].columns))
    gcs = GcsEndpoint(QUAD_SYSID, "quadrotor", remote=opts.gcs_address,
                      bind=(opts.host, 0))  # fmt: skip
    plant = QuadPlant(sc)
    ugv_rows: dict[int, list] = {}
    try:
        wait_recorder(session, _SETUP_TIMEOUT_S)
        say_ready("quad-sim")
        link.wait_for_controller(_SETUP_TIMEOUT_S)
        epoch = _epoch(session, _SETUP_TIMEOUT_S) if opts.realtime else 0.0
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
                    _pace(epoch, t)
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
                u = tuple(link.recv_controls(round(t * 1e6))[:4])
                if t >= gcs.next_due_s:
                    gcs.update(t, _quad_telemetry(qs, plant.landed))
                if k % (ppc * 50) == 0:
                    gcs.poll()
            if plant.needs_ugv():
                now, nxt = _ugv_pose(truth, ugv_rows, k, dt, opts.peer_timeout_s)
            else:
                now = nxt = None
                if k % 1000 == 0:
                    _drain(truth, ugv_rows, k, dt)
            event = plant.step(u, now, nxt)
            logs.add("/environment", (t, *plant.gust, *plant.drag))
            if event == "touchdown":
                off = plant.touchdown_offset_m
                logs.add("/landing", ((k + 1) * dt, EVENT_TOUCHDOWN, math.hypot(*off), 0.0))
            elif event == "below_deck":
                off = plant.below_offset_m
                logs.add("/landing", ((k + 1) * dt, EVENT_BELOW_DECK, math.hypot(*off), 0.0))
            if k % round(1.0 / dt) == 0:
                logs.add("/mavlink", _counters_row(t, "quad-sim", link.counters))
                print(f"PROGRESS {t:.3f}", flush=True)
        logs.flush()
        publish_done(session, "quad-sim", {
            "counters": link.counters.as_dict(), "gcs": dict(gcs.counters),
            "loop_wall_s": time.perf_counter() - loop0,
        }, [logs])  # fmt: skip
        return 0
    except KeyboardInterrupt:
        logs.flush()
        return 0
    finally:
        logs.close()
        truth.close()
        link.close()
        gcs.close()
        session.close()


def _quad_telemetry(qs: list[float], landed: bool) -> Telemetry:
    n, e, d = frames.paper_to_ned_position(qs[0], qs[2], qs[4])
    vn, ve, vd = frames.paper_to_ned_velocity(qs[1], qs[3], qs[5])
    roll, pitch, yaw = frames.paper_to_ned_euler(qs[6], qs[8], qs[10])
    p, q, r = frames.paper_to_ned_rates(qs[7], qs[9], qs[11])
    return Telemetry(n, e, d, vn, ve, vd, roll, pitch, yaw, p, q, r,
                     landed_state=_ON_GROUND if landed else _IN_AIR, armed=not landed)  # fmt: skip


def _drain(sub: RowSubscriber, rows: dict[int, list], k: int, dt: float) -> None:
    """Take the UGV truth batches that arrived; forget poses older than step k."""
    while (item := sub.try_recv()) is not None:
        _store(rows, item[1], dt)
    for old in [s for s in rows if s < k]:
        del rows[old]


def _store(rows: dict[int, list], arr: np.ndarray, dt: float) -> None:
    for row in arr.tolist():
        rows[round(row[0] / dt)] = row  # keyed by physics step


def _ugv_pose(sub: RowSubscriber, rows: dict, k: int, dt: float, timeout_s: float):
    """The UGV's true [X, Y, θ] at physics steps k and k + 1 (waits for the UGV sim)."""
    while k not in rows or k + 1 not in rows:
        item = sub.recv(timeout_s)
        if item is None:
            raise OSError(f"ugv-sim sent no true pose for {timeout_s:g} s")
        _store(rows, item[1], dt)
    return rows[k][1:4], rows[k + 1][1:4]


def ugv_sim_main(opts: SitlOptions) -> int:
    """The UGV simulator: model (6), pose sensor, MAVLink."""
    sc = opts.resolve()
    stop = Stop()
    link = SimLink(UGV_SYSID, (opts.host, opts.ugv_port), opts.peer_timeout_s)
    session = open_bus(opts.endpoint)
    batch = batch_rows(sc) * sc.physics_per_control
    logs = LogStreams(session, ["/ugv/state", "/mavlink"], batch)
    # the quad-sim reads our true pose for the deck contact until its very end: keep the
    # session open until it is done (a session closed at once can lose its last batch)
    quad_done = threading.Event()
    done_sub = session.declare_subscriber(f"{DONE_KEY}/quad-sim", lambda _s: quad_done.set())
    gcs = GcsEndpoint(UGV_SYSID, "rover", remote=opts.gcs_address,
                      bind=(opts.host, 0))  # fmt: skip
    plant = UgvPlant(sc)
    try:
        wait_recorder(session, _SETUP_TIMEOUT_S)
        say_ready("ugv-sim")
        link.wait_for_controller(_SETUP_TIMEOUT_S)
        epoch = _epoch(session, _SETUP_TIMEOUT_S) if opts.realtime else 0.0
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
                    _pace(epoch, t)
                m = plant.measure()
                north, east, yaw = frames.paper_to_ned_ugv_pose(m[0], m[1], m[2])
                zero = 0.0
                link.send_state(
                    StateMsg(round(t * 1000), zero, zero, yaw, zero, zero, zero,
                             north, east, zero, zero, zero, zero, stopped_state)
                )  # fmt: skip
                c = link.recv_controls(round(t * 1e6))
                vc = (c[0], c[1])
                if t >= gcs.next_due_s:
                    gcs.update(t, _ugv_telemetry(us, vc))
                if k % (ppc * 50) == 0:
                    gcs.poll()
            plant.step(vc)
            if k % round(1.0 / dt) == 0:
                logs.add("/mavlink", _counters_row(t, "ugv-sim", link.counters))
        logs.flush()
        publish_done(session, "ugv-sim", {"counters": link.counters.as_dict(),
                                          "gcs": dict(gcs.counters)}, [logs])  # fmt: skip
        if not quad_done.wait(opts.peer_timeout_s):
            log.warning("ugv-sim: the quad-sim did not finish within %g s", opts.peer_timeout_s)
        return 0
    except KeyboardInterrupt:
        logs.flush()
        return 0
    finally:
        done_sub.undeclare()
        logs.close()
        link.close()
        gcs.close()
        session.close()


def _ugv_telemetry(us: list[float], vc) -> Telemetry:
    n, e, yaw = frames.paper_to_ned_ugv_pose(us[0], us[1], us[2])
    c, s = math.cos(us[2]), math.sin(us[2])
    vn, ve, _ = frames.paper_to_ned_velocity(c * vc[0], s * vc[0], 0.0)
    moving = abs(vc[0]) > 1e-6 or abs(vc[1]) > 1e-6
    return Telemetry(n, e, 0.0, vn, ve, 0.0, 0.0, 0.0, yaw, 0.0, 0.0, -vc[1],
                     landed_state=_ON_GROUND, armed=moving)  # fmt: skip


class _RadioIn:
    """The peer's samples as they arrive, kept until their due step."""

    def __init__(self, sub: RowSubscriber, dtc: float, timeout_s: float) -> None:
        self.sub, self.dtc, self.timeout_s = sub, dtc, timeout_s
        self.rows: dict[int, tuple] = {}
        self.duplicates = 0
        self.latest: tuple | None = None

    def _take(self, arr: np.ndarray) -> None:
        for row in arr.tolist():
            step = round(row[0] / self.dtc)
            if step in self.rows:
                self.duplicates += 1
            self.rows[step] = tuple(row)

    def exact(self, step: int) -> tuple:
        """The sample stamped `step` (lockstep): waits for it; older ones are dropped."""
        while step not in self.rows:
            item = self.sub.recv(self.timeout_s)
            if item is None:
                have = f"{min(self.rows)}..{max(self.rows)}" if self.rows else "none"
                raise OSError(
                    f"no radio sample stamped step {step} for {self.timeout_s:g} s "
                    f"(holding steps {have}; {self.sub.bad} malformed batches)"
                )
            self._take(item[1])
        row = self.rows.pop(step)
        for old in [s for s in self.rows if s < step]:
            del self.rows[old]
        return row

    def latest_due(self, t_s: float, tau_s: float) -> tuple | None:
        """Real time: the newest sample delivered so far with stamp ≤ t − τ."""
        while (item := self.sub.try_recv()) is not None:
            self._take(item[1])
        limit = math.floor((t_s - tau_s) / self.dtc + 1e-9)  # never a sample stamped later
        due = [s for s in self.rows if s <= limit]
        if due:
            best = max(due)
            self.latest = self.rows[best]
            for s in due:
                del self.rows[s]
        return self.latest


def _ctrl_setup(opts: SitlOptions, name: str, me: str, peer: str, topics: list[str]):
    sc = opts.resolve()
    session = open_bus(opts.endpoint)
    b = batch_rows(sc)
    tx = RowPublisher(session, f"tandem/radio/tx/{me}", len(RADIO_TX[me]), b)
    rx = RowSubscriber(session, f"tandem/radio/rx/{me}", len(RADIO_TX[peer]))
    logs = LogStreams(session, topics, b)
    used = RowPublisher(session, f"tandem/log_internal/radio_used/{me}",
                        len(RADIO_USED_COLUMNS), b)  # fmt: skip
    return sc, session, tx, rx, logs, used


def _wait_radio_ready(session, me: str, timeout_s: float) -> None:
    """Wait until the radio has heard from both controllers (after their subscriptions)."""
    key = f"tandem/ctl/radio_ready/{me}"
    wait_for("the radio to hear from both controllers", lambda: ask_yes(session, key), timeout_s)


def quad_ctrl_main(opts: SitlOptions) -> int:
    """The quadrotor's onboard computer: (3)–(5), the dynamic extension and v1 of (13)."""
    stop = Stop()
    sc, session, tx, rx, logs, used = _ctrl_setup(
        opts, "quad-ctrl", "quad", "ugv", ["/quad/measured", "/quad/command", "/joint", "/landing",
                                            "/mavlink"],
    )  # fmt: skip
    link = ControllerLink(
        QUAD_SYSID, (opts.host, opts.quad_port), peer_timeout_s=opts.peer_timeout_s
    )
    qs0 = sc.quad_initial_state()
    ctrl = QuadController(
        sc.design.gain, sc.delay_steps, sc.control_dt_s, sc.quad,
        z1_0=QuadPlant(sc).initial_thrust, z_ref_0_m=qs0[4],
        landing=sc.landing, deck=sc.deck, altitude=sc.altitude, yaw=sc.yaw,
        estimator=sc.estimator,
    )  # fmt: skip
    radio = _RadioIn(rx, sc.control_dt_s, opts.peer_timeout_s)
    try:
        wait_recorder(session, _SETUP_TIMEOUT_S)
        _wait_radio_ready(session, "quad", _SETUP_TIMEOUT_S)
        say_ready("quad-ctrl")
        N, dtc = sc.delay_steps, sc.control_dt_s
        steps = math.ceil(sc.n_steps / sc.physics_per_control)
        phase_seen = ctrl.phase
        for j in range(steps):
            st = link.recv_state(first=(j == 0))
            t = j * dtc
            if st.time_ms != round(t * 1000):
                raise OSError(f"quad-sim sent step {st.time_ms} ms, expected {round(t * 1000)} ms")
            if st.landed_state == _ON_GROUND and not ctrl.landed:
                ctrl.touchdown()
            x, y, z = frames.ned_to_paper_position(st.north, st.east, st.down)
            vx, vy, vz = frames.ned_to_paper_velocity(st.vn, st.ve, st.vd)
            phi, theta, psi = frames.ned_to_paper_euler(st.roll, st.pitch, st.yaw)
            dphi, dtheta, dpsi = frames.ned_to_paper_rates(st.rollspeed, st.pitchspeed, st.yawspeed)
            meas = [x, vx, y, vy, z, vz, phi, dphi, theta, dtheta, psi, dpsi]
            if opts.realtime:
                peer = radio.latest_due(t, sc.delay_s)
            else:
                peer = radio.exact(j - N) if j >= N else None
            u, sample, d = ctrl.step(t, meas, peer)
            link.send_controls(round(t * 1e6), u)
            tx.add((*sample[:10], 1.0 if sample[10] else 0.0))
            logs.add("/quad/measured", (t, *meas))
            logs.add("/quad/command", (t, *u, *d[:3], d[6], d[5], PHASE_CODE[ctrl.phase]))
            logs.add("/joint", (t, d[3], d[4], sample[3], sample[4], sample[7], sample[8]))
            if peer is not None:
                used.add((t, peer[0], t - peer[0]))
            if ctrl.phase is not phase_seen:
                code = {LandingPhase.DESCENT: EVENT_DESCENT, LandingPhase.APPROACH: EVENT_ABORT}
                if ctrl.phase in code:
                    logs.add("/landing", (t, code[ctrl.phase], math.nan, ctrl.supervisor.aborts))
                phase_seen = ctrl.phase
            if j % sc.control_rate_hz == 0:
                logs.add("/mavlink", _counters_row(t, "quad-ctrl", link.counters))
            if stop.requested:
                break
        tx.flush()
        logs.flush()
        used.flush()
        publish_done(session, "quad-ctrl", {
            "counters": link.counters.as_dict(), "radio_duplicates": radio.duplicates,
            "descents": ctrl.supervisor.descents, "aborts": ctrl.supervisor.aborts,
        }, [logs, used])  # fmt: skip
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        for c in (tx, rx, logs, used):
            c.close()
        link.close()
        session.close()


def ugv_ctrl_main(opts: SitlOptions) -> int:
    """The UGV's onboard computer: v̄ of (13) from τ-old samples, then the law (8)."""
    stop = Stop()
    sc, session, tx, rx, logs, used = _ctrl_setup(
        opts, "ugv-ctrl", "ugv", "quad", ["/ugv/measured", "/ugv/command", "/mavlink"]
    )
    link = ControllerLink(UGV_SYSID, sim_address(opts, opts.ugv_port), bind=(opts.host, 0),
                          peer_timeout_s=opts.peer_timeout_s)  # fmt: skip
    ctrl = UgvController(sc.design.gain, sc.delay_steps, sc.ugv)
    radio = _RadioIn(rx, sc.control_dt_s, opts.peer_timeout_s)
    try:
        wait_recorder(session, _SETUP_TIMEOUT_S)
        _wait_radio_ready(session, "ugv", _SETUP_TIMEOUT_S)
        say_ready("ugv-ctrl")
        N, dtc = sc.delay_steps, sc.control_dt_s
        steps = math.ceil(sc.n_steps / sc.physics_per_control)
        for j in range(steps):
            st = link.recv_state(first=(j == 0))
            t = j * dtc
            if st.time_ms != round(t * 1000):
                raise OSError(f"ugv-sim sent step {st.time_ms} ms, expected {round(t * 1000)} ms")
            X, Y, heading = frames.ned_to_paper_ugv_pose(st.north, st.east, st.yaw)
            meas = [X, Y, heading]
            if opts.realtime:
                peer = radio.latest_due(t, sc.delay_s)
            else:
                peer = radio.exact(j - N) if j >= N else None
            if peer is not None:
                peer = (*peer[:10], bool(peer[10]))
            vc, sample, d = ctrl.step(t, meas, peer)
            link.send_controls(round(t * 1e6), vc)
            tx.add(sample)
            logs.add("/ugv/measured", (t, *meas))
            logs.add("/ugv/command", (t, vc[0], vc[1], d[0], d[1]))
            if peer is not None:
                used.add((t, peer[0], t - peer[0]))
            if j % sc.control_rate_hz == 0:
                logs.add("/mavlink", _counters_row(t, "ugv-ctrl", link.counters))
            if stop.requested:
                break
        tx.flush()
        logs.flush()
        used.flush()
        publish_done(session, "ugv-ctrl", {"counters": link.counters.as_dict(),
                                           "radio_duplicates": radio.duplicates},
                     [logs, used])  # fmt: skip
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        for c in (tx, rx, logs, used):
            c.close()
        link.close()
        session.close()
