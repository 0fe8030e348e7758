"""The in-process engine: both vehicles, both controllers and an exact radio in one loop.

Explicit Euler at the physics rate (1 kHz by default, section IV); controllers run
every `physics_per_control` steps and hold their inputs in between; the radio is
an exact delay line of τ/Δt_control samples each way. Same `vehicles/` code as
the SITL processes. Records every step of every topic (columns in the order of
`analysis.logschema.TOPICS`) into flat lists; every `flush_steps` they become
arrays, handed to the optional `sink` (a log writer, e.g. in another process)
and kept for the summary and plots.

Random streams (seeded from the scenario's seed through numpy's SeedSequence,
spawned in this order): quadrotor measurement noise, UGV measurement noise,
Dryden gusts. Each is drawn only when its effect is on, in blocks, so one
effect's switch does not change another's numbers.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from analysis.logschema import TOPICS
from comms.delay_line import DelayLine
from sitl.scenario import Scenario
from vehicles.controllers import QuadController, UgvController
from vehicles.landing import LandingPhase, inside_footprint
from vehicles.quadrotor import hover_thrust, quad_euler_step
from vehicles.sensors import quad_sigmas, ugv_sigmas
from vehicles.ugv import ugv_euler_step
from vehicles.wind import DrydenState, drag_accel, dryden_coefficients, dryden_euler_step

__all__ = ["RunRecord", "run_inprocess"]

_BLOCK = 4096
_PHASE_CODE = {LandingPhase.APPROACH: 0, LandingPhase.DESCENT: 1, LandingPhase.LANDED: 2}
EVENT_DESCENT, EVENT_ABORT, EVENT_TOUCHDOWN, EVENT_BELOW_DECK = 1, 2, 3, 4


@dataclass
class RunRecord:
    """What a run produced: rows per topic, events and the outcome."""

    scenario: Scenario
    engine: str
    rows: dict[str, np.ndarray] = field(default_factory=dict)
    touchdown_time_s: float | None = None
    touchdown_offset_m: tuple[float, float] | None = None
    below_deck_outside_footprint: bool = False
    aborts: int = 0
    descents: int = 0
    diverged: bool = False
    diverged_time_s: float | None = None
    wall_s: float = 0.0
    end_time_s: float = 0.0


class _Normals:
    """Normals from a generator, drawn in blocks of rows of `width`, times `scale`.

    The stream of standard normals does not depend on the block size.
    """

    def __init__(self, rng: np.random.Generator | None, width: int, scale=1.0) -> None:
        self.rng, self.width = rng, width
        self.scale = np.asarray(scale, dtype=float)
        self._it = iter(())
        self._zero = (0.0,) * width

    def next(self) -> tuple:
        if self.rng is None:
            return self._zero
        row = next(self._it, None)
        if row is None:
            self._it = iter((self.rng.standard_normal((_BLOCK, self.width)) * self.scale).tolist())
            row = next(self._it)
        return row


def random_streams(seed: int) -> tuple[np.random.Generator, ...]:
    """(quadrotor noise, UGV noise, gusts) generators of a seed."""
    return tuple(np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))


class _Rows:
    """Flat per-topic row buffers, turned into arrays block by block."""

    def __init__(self, sink=None) -> None:
        self.sink = sink
        self.flat = {name: [] for name in TOPICS}
        self.blocks: dict[str, list[np.ndarray]] = {name: [] for name in TOPICS}

    def flush(self) -> None:
        for name, flat in self.flat.items():
            if not flat:
                continue
            ncol = len(TOPICS[name].columns)
            arr = np.fromiter(flat, dtype=np.float64, count=len(flat)).reshape(-1, ncol)
            flat.clear()
            self.blocks[name].append(arr)
            if self.sink is not None:
                self.sink.add_rows(name, arr)

    def arrays(self) -> dict[str, np.ndarray]:
        self.flush()
        return {
            name: np.concatenate(b) if b else np.empty((0, len(TOPICS[name].columns)))
            for name, b in self.blocks.items()
        }


def run_inprocess(
    scenario: Scenario,
    sink=None,
    flush_steps: int = 10_000,
    divergence_m: float = 1e3,
    progress=None,
) -> RunRecord:
    """Run the scenario, recording every step; stop early (diverged) past divergence_m.

    sink: anything with `add_rows(topic, array)` (a log writer), fed every flush_steps.
    progress: called as progress(t_s, duration_s) about a hundred times.
    """
    sc = scenario
    wall0 = time.perf_counter()
    dt = sc.dt_s
    ppc = sc.physics_per_control
    dtc = sc.control_dt_s
    K = sc.design.gain
    rq, ru, rw = random_streams(sc.seed)
    qn = _Normals(rq if sc.noise_on else None, 12, quad_sigmas(sc.noise))
    un = _Normals(ru if sc.noise_on else None, 3, ugv_sigmas(sc.noise))
    wn = _Normals(rw if sc.wind_on else None, 3)
    wind_p = sc.wind
    wcoeffs = dryden_coefficients(wind_p, dt)
    wstate = DrydenState()
    kdrag = sc.quad.drag_per_mass_1pm if sc.drag_on else 0.0
    mean_wind = wind_p.mean_wind_mps if sc.wind_on else (0.0, 0.0, 0.0)

    qs = sc.quad_initial_state()
    us = sc.ugv_initial_state()
    quad = QuadController(
        K, sc.delay_steps, dtc, sc.quad,
        z1_0=hover_thrust(sc.quad, qs[6], qs[8]), z_ref_0_m=qs[4],
        landing=sc.landing, deck=sc.deck, altitude=sc.altitude, yaw=sc.yaw,
        estimator=sc.estimator,
    )  # fmt: skip
    ugv = UgvController(K, sc.delay_steps, sc.ugv)
    q2u = DelayLine(sc.delay_steps)
    u2q = DelayLine(sc.delay_steps)
    rec = RunRecord(scenario=sc, engine="inprocess")
    rows = _Rows(sink)
    R = rows.flat
    r_qstate, r_qmeas, r_qcmd = R["/quad/state"], R["/quad/measured"], R["/quad/command"]
    r_ustate, r_umeas, r_ucmd = R["/ugv/state"], R["/ugv/measured"], R["/ugv/command"]
    r_joint, r_rel, r_env, r_radio, r_land = (
        R["/joint"], R["/relative"], R["/environment"], R["/radio"], R["/landing"]
    )  # fmt: skip
    deck = sc.deck
    deck_top = deck.top_m
    landed = False
    attach = None  # (body offset x, y, psi offset) once on the deck
    phase_seen = quad.phase
    u = (0.0, 0.0, 0.0, 0.0)
    vc = (0.0, 0.0)
    n = sc.n_steps
    tick = max(1, n // 100)
    for k in range(n + 1):
        t = k * dt
        # -- record the true state at t
        ex, ey = qs[0] - us[0], qs[2] - us[1]
        exy = math.hypot(ex, ey)
        r_qstate += (t, *qs, 1.0 if landed else 0.0)
        r_ustate += (t, *us)
        r_rel += (t, ex, ey, exy, qs[4] - deck_top)
        if k == n:
            break
        if not exy < divergence_m:  # also catches NaN
            rec.diverged, rec.diverged_time_s = True, t
            break
        # -- control step
        if k % ppc == 0:
            qm = [a + b for a, b in zip(qs, qn.next(), strict=True)]  # `measure_quad`, pre-scaled
            um = [a + b for a, b in zip(us, un.next(), strict=True)]
            q_in = u2q.due()
            u_in = q2u.due()
            u, qsample, qdiag = quad.step(t, qm, q_in)
            vc, usample, udiag = ugv.step(t, um, u_in)
            q2u.push(qsample)
            u2q.push(usample)
            r_qmeas += (t, *qm)
            r_qcmd += (t, *u, *qdiag[:3], qdiag[6], qdiag[5], _PHASE_CODE[quad.phase])
            r_umeas += (t, *um)
            r_ucmd += (t, vc[0], vc[1], udiag[0], udiag[1])
            r_joint += (t, qdiag[3], qdiag[4], qsample[3], qsample[4], qsample[7], qsample[8])
            if q_in is not None and u_in is not None:
                r_radio += (t, u_in[0], t - u_in[0], q_in[0], t - q_in[0])
            if quad.phase is not phase_seen:
                if quad.phase is LandingPhase.DESCENT:
                    r_land += (t, EVENT_DESCENT, exy, quad.supervisor.aborts)
                elif quad.phase is LandingPhase.APPROACH:
                    r_land += (t, EVENT_ABORT, exy, quad.supervisor.aborts)
                phase_seen = quad.phase
        # -- environment
        if wn.rng is not None:
            gust = dryden_euler_step(wstate, wind_p, wn.next(), wcoeffs)
        else:
            gust = mean_wind
        acc = drag_accel((qs[1], qs[3], qs[5]), gust, kdrag) if kdrag else (0.0, 0.0, 0.0)
        r_env += (t, *gust, *acc)
        # -- plants
        us_new = ugv_euler_step(us, vc, sc.ugv, dt)
        if attach is None:
            qs = quad_euler_step(qs, u, sc.quad, acc, dt)
        else:
            qs = _ride(us_new, attach, dt, us, deck_top)
        us = us_new
        if attach is None and qs[4] <= deck_top:
            dx, dy = qs[0] - us[0], qs[2] - us[1]
            if inside_footprint(dx, dy, us[2], deck):
                c, s = math.cos(us[2]), math.sin(us[2])
                attach = (c * dx + s * dy, -s * dx + c * dy, qs[10] - us[2])
                landed = True
                quad.touchdown()
                rec.touchdown_time_s = (k + 1) * dt
                rec.touchdown_offset_m = (dx, dy)
                qs = _ride(us, attach, dt, us, deck_top)
                r_land += ((k + 1) * dt, EVENT_TOUCHDOWN, math.hypot(dx, dy),
                           quad.supervisor.aborts)  # fmt: skip
            elif not rec.below_deck_outside_footprint:
                rec.below_deck_outside_footprint = True
                r_land += ((k + 1) * dt, EVENT_BELOW_DECK, math.hypot(dx, dy),
                           quad.supervisor.aborts)  # fmt: skip
        if k % flush_steps == flush_steps - 1:
            rows.flush()
        if progress is not None and k % tick == 0:
            progress(t, sc.duration_s)
    rec.rows = rows.arrays()
    rec.aborts = quad.supervisor.aborts
    rec.descents = quad.supervisor.descents
    rec.end_time_s = float(rec.rows["/quad/state"][-1, 0])
    rec.wall_s = time.perf_counter() - wall0
    return rec


def _ride(
    us: list[float], attach: tuple, dt: float, us_prev: list[float], deck_top_m: float
) -> list[float]:
    """Quadrotor state while it rides on the deck: fixed in the UGV body frame."""
    bx, by, dpsi = attach
    c, s = math.cos(us[2]), math.sin(us[2])
    x = us[0] + c * bx - s * by
    y = us[1] + s * bx + c * by
    cp, sp = math.cos(us_prev[2]), math.sin(us_prev[2])
    xp = us_prev[0] + cp * bx - sp * by
    yp = us_prev[1] + sp * bx + cp * by
    return [x, (x - xp) / dt, y, (y - yp) / dt, deck_top_m, 0.0, 0.0, 0.0, 0.0, 0.0,
            us[2] + dpsi, (us[2] - us_prev[2]) / dt]  # fmt: skip
