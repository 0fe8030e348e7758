"""The in-process engine: both vehicles, both controllers and an exact radio in one loop.

Explicit Euler at the physics rate (1 kHz by default, section IV); controllers run
every `physics_per_control` steps and hold their inputs in between; the radio is
an exact delay line of τ/Δt_control samples each way. Same `vehicles/` code as
the SITL processes. Records every step of every topic (columns in the order of
`tandem.analysis.logformat.schema.TOPICS`) into flat lists; every `flush_steps` they become
arrays, handed to the optional `sink` (a log writer, e.g. in another process)
and kept for the summary and plots.

The plants (state, environment, sensors, deck contact) are `tandem.sitl.sim.plants`, shared
with the SITL sim processes.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from tandem.analysis.logformat.schema import (
    EVENT_ABORT,
    EVENT_BELOW_DECK,
    EVENT_DESCENT,
    EVENT_TOUCHDOWN,
    PHASE_APPROACH,
    PHASE_DESCENT,
    PHASE_LANDED,
    TOPICS,
)
from tandem.comms.delay_line import DelayLine
from tandem.sitl.scenario import Scenario
from tandem.sitl.sim.plants import QuadPlant, UgvPlant
from tandem.vehicles.controllers import QuadController, UgvController
from tandem.vehicles.landing import LandingPhase

__all__ = ["PHASE_CODE", "RunRecord", "run_inprocess"]

PHASE_CODE = {
    LandingPhase.APPROACH: PHASE_APPROACH,
    LandingPhase.DESCENT: PHASE_DESCENT,
    LandingPhase.LANDED: PHASE_LANDED,
}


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
    K = sc.design.gain
    qp, up = QuadPlant(sc), UgvPlant(sc)
    quad = QuadController(
        K, sc.delay_steps, sc.control_dt_s, sc.quad,
        z1_0=qp.initial_thrust, z_ref_0_m=qp.state[4],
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
    deck_top = sc.deck.top_m
    phase_seen = quad.phase
    u = (0.0, 0.0, 0.0, 0.0)
    vc = (0.0, 0.0)
    n = sc.n_steps
    tick = max(1, n // 100)
    for k in range(n + 1):
        t = k * dt
        qs, us = qp.state, up.state
        # -- record the true state at t
        ex, ey = qs[0] - us[0], qs[2] - us[1]
        exy = math.hypot(ex, ey)
        r_qstate += (t, *qs, 1.0 if qp.landed else 0.0)
        r_ustate += (t, *us)
        r_rel += (t, ex, ey, exy, qs[4] - deck_top)
        if k == n:
            break
        if not exy < divergence_m:  # also catches NaN
            rec.diverged, rec.diverged_time_s = True, t
            break
        # -- control step
        if k % ppc == 0:
            qm = qp.measure()
            um = up.measure()
            q_in = u2q.due()
            u_in = q2u.due()
            u, qsample, qdiag = quad.step(t, qm, q_in)
            vc, usample, udiag = ugv.step(t, um, u_in)
            q2u.push(qsample)
            u2q.push(usample)
            r_qmeas += (t, *qm)
            r_qcmd += (t, *u, *qdiag[:3], qdiag[6], qdiag[5], PHASE_CODE[quad.phase])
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
        # -- plants
        up.step(vc)
        event = qp.step(u, us, up.state)
        r_env += (t, *qp.gust, *qp.drag)
        if event == "touchdown":
            quad.touchdown()
            rec.touchdown_time_s = (k + 1) * dt
            rec.touchdown_offset_m = qp.touchdown_offset_m
            r_land += ((k + 1) * dt, EVENT_TOUCHDOWN, math.hypot(*qp.touchdown_offset_m),
                       quad.supervisor.aborts)  # fmt: skip
        elif event == "below_deck":
            rec.below_deck_outside_footprint = True
            r_land += ((k + 1) * dt, EVENT_BELOW_DECK, math.hypot(*qp.below_offset_m),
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
