"""The MCAP topic schema of a run: the one definition the writer and the reader share.

Every message is a flat JSON object whose first field is `t_s` (the sim time it
was produced at, also the MCAP log time in ns); every other field is a number
(booleans and codes are written as numbers, 0/1 for booleans) or null. Each
topic's JSON Schema is generated from this table, so Foxglove can plot any field
against time. Frames: the paper's inertial
frame (x, y horizontal, z up), in metres, seconds and radians.

Metadata records: `scenario` (the resolved scenario, JSON in key "json"),
`design` (the gain design including K), `engine` (which engine wrote the log), and
`outcome` (how the run ended, written last, just before the file is closed): JSON in key
"json", {"completed": bool, "ended_by": str, "end_time_s": float, "detail": str | null},
and the same values as strings under their own keys ("completed": "true"/"false",
"ended_by", "end_time_s", "detail" when there is one), for MCAP tools that show metadata as
text. `completed` is true when the run ran its course (ended_by "duration", or "diverged":
the in-process engine stops past 1 km of error); otherwise ended_by says what cut it short
("interrupted", "process_died:NAME", "peer_silent:NAME", "bus_lost", "not_ready:NAME",
"no_data"; see `tandem.sitl.sim.summary.ENDED_BY`). A log without it predates the record,
or its writer was killed before it finished the file.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from tandem.vehicles.landing import (
    EVENT_ABORT,
    EVENT_BELOW_DECK,
    EVENT_DESCENT,
    EVENT_TOUCHDOWN,
    PHASE_CODE,
    LandingPhase,
)

__all__ = [
    "EVENT_ABORT",
    "EVENT_BELOW_DECK",
    "EVENT_DESCENT",
    "EVENT_TOUCHDOWN",
    "METADATA_DESIGN",
    "METADATA_ENGINE",
    "METADATA_OUTCOME",
    "METADATA_SCENARIO",
    "NUMBER_DECIMALS",
    "NUMBER_WIDTH",
    "PHASE_APPROACH",
    "PHASE_DESCENT",
    "PHASE_LANDED",
    "TOPICS",
    "Topic",
]

METADATA_SCENARIO = "scenario"
METADATA_DESIGN = "design"
METADATA_ENGINE = "engine"
METADATA_OUTCOME = "outcome"

# Numbers are written in fixed point: NUMBER_DECIMALS decimals, right-aligned in
# NUMBER_WIDTH characters (sign included, padded with spaces); magnitudes must be
# below 1e9, anything else (and NaN, ±inf) is written as null.
NUMBER_WIDTH = 20
NUMBER_DECIMALS = 9

# codes written in /landing's and /contact's `event` and /quad/command's `phase`
PHASE_APPROACH = PHASE_CODE[LandingPhase.APPROACH]
PHASE_DESCENT = PHASE_CODE[LandingPhase.DESCENT]
PHASE_LANDED = PHASE_CODE[LandingPhase.LANDED]


@dataclass(frozen=True)
class Topic:
    """One channel: its name, fields (after t_s) and what they mean."""

    name: str
    fields: tuple[str, ...]
    description: str

    @property
    def columns(self) -> tuple[str, ...]:
        """All fields in message order, t_s first."""
        return ("t_s", *self.fields)

    def json_schema(self) -> bytes:
        """JSON Schema (draft 2020-12) of the messages."""
        props = {name: {"type": ["number", "null"]} for name in self.columns}
        schema = {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": self.name,
            "description": self.description,
            "type": "object",
            "properties": props,
            "required": list(self.columns),
        }
        return json.dumps(schema).encode()


_QUAD_STATE = (
    "x_m", "vx_mps", "y_m", "vy_mps", "z_m", "vz_mps",
    "phi_rad", "dphi_radps", "theta_rad", "dtheta_radps", "psi_rad", "dpsi_radps",
)  # fmt: skip

TOPICS: dict[str, Topic] = {
    t.name: t
    for t in (
        Topic(
            "/quad/state",
            (*_QUAD_STATE, "landed"),
            "Quadrotor true state (2), every physics step; landed = 1 once on the deck",
        ),
        Topic("/quad/measured", _QUAD_STATE, "Quadrotor noisy measurement, every control step"),
        Topic(
            "/quad/command",
            ("u1_mps2", "u2", "u3", "u4_radps2", "v1", "v2", "v3", "w1", "z_ref_m", "phase"),
            "Quadrotor plant input [u1..u4] of (1), auxiliary inputs v of (3) and the filtered "
            "altitude reference; phase 0 approach, 1 descent, 2 landed",
        ),
        Topic("/ugv/state", ("X_m", "Y_m", "heading_rad"), "UGV true state, every physics step"),
        Topic("/ugv/measured", ("X_m", "Y_m", "heading_rad"), "UGV noisy measurement"),
        Topic(
            "/ugv/command",
            ("vx_mps", "omega_radps", "vbar_x_mps", "vbar_y_mps"),
            "UGV plant input [v_x, ω] of (6) and the linearized input v̄ of (8)",
        ),
        Topic(
            "/joint",
            ("e1x_delayed_m", "e1y_delayed_m", "ax_mps2", "jx_mps3", "ay_mps2", "jy_mps3"),
            "Joint-law states: e1(t − τ) per axis as both vehicles use it in (13), and the "
            "quadrotor's formed ÿ1, y1⁽³⁾ per axis",
        ),
        Topic(
            "/relative",
            ("ex_m", "ey_m", "exy_m", "height_above_deck_m"),
            "True relative position quadrotor − UGV (paper frame), every physics step",
        ),
        Topic(
            "/environment",
            ("gust_x_mps", "gust_y_mps", "gust_z_mps", "drag_x_mps2", "drag_y_mps2", "drag_z_mps2"),
            "Dryden gust velocity and the drag acceleration on the quadrotor",
        ),
        Topic(
            "/radio",
            ("q2u_stamp_s", "q2u_delay_s", "u2q_stamp_s", "u2q_delay_s"),
            "Radio samples used at this control step: each direction's sample stamp and its "
            "realized delay (use time − stamp); from the first sample due on",
        ),
        Topic(
            "/radio/link",
            ("direction", "due_s", "forward_wall_s", "status"),
            "SITL radio: every sample it carried, t_s = the sample's stamp; direction 0 "
            "quadrotor→UGV, 1 UGV→quadrotor; due_s = stamp + τ; forward_wall_s = wall time "
            "since the run's start when it was passed on (NaN in lockstep impairments of the "
            "in-process engine, which has no wall clock); status 0 delivered, 1 late "
            "(delivered after stamp + τ), 2 dropped (random loss), 3 lost in an outage",
        ),
        Topic(
            "/mavlink",
            ("process", "tx", "rx", "rx_bad", "rx_stale", "rx_foreign"),
            "SITL MAVLink traffic counters of each port, every sim second and at a sim's end "
            "(running totals); process 1 quad-sim, 2 ugv-sim, 3 quad-ctrl, 4 ugv-ctrl (the "
            "sim↔controller link ends), 5 quad-gcs, 6 ugv-gcs (the sims' ground-station "
            "ports: tx messages sent, rx accepted, rx_bad datagrams or frames that are not "
            "MAVLink, rx_stale 0, rx_foreign messages ignored: another system or component, "
            "our own system id, an unknown message id). Every rx_bad, rx_stale and "
            "rx_foreign was dropped",
        ),
        Topic(
            "/failsafe",
            ("vehicle", "state", "peer_age_s"),
            "The controllers' radio-loss failsafe, at each control step its state changes: "
            "vehicle 1 quadrotor, 2 UGV; state 1 hold (the newest peer sample is older than "
            "τ + the grace time), 2 resuming (samples back, blending into the joint law), "
            "0 joint law; peer_age_s = the age of the newest peer sample (NaN if none)",
        ),
        Topic(
            "/landing",
            ("event", "est_error_m", "aborts"),
            "The quadrotor controller's landing events, at the control step it took them: "
            "1 descent started, 2 aborted, 3 touchdown seen; est_error_m = its estimated "
            "horizontal error (NaN if it has none), aborts = its abort count",
        ),
        Topic(
            "/params",
            ("step", "vehicle", "param_index", "old_value", "new_value"),
            "A ground station's parameter change (PARAM_SET, real time only), at the control "
            "step it was applied: vehicle 1 quadrotor, 2 UGV; param_index = the parameter's "
            "index in that vehicle's table (its PARAM_VALUE param_index, "
            "tandem.sitl.procs.vehicle_params); old and new value in the parameter's unit",
        ),
        Topic(
            "/contact",
            ("event", "dx_m", "dy_m", "offset_m"),
            "The plant's contact events, at the physics step they happen: 3 touchdown on the "
            "deck, 4 below deck height outside the footprint; true offset quadrotor − UGV "
            "centre (paper frame)",
        ),
    )
}
