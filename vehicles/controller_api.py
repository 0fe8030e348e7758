"""The onboard-controller interface: what a vehicle's computer has at a control step, and
what it returns. Pure: no transport, no clocks; every engine drives it the same way.

A controller is one object per vehicle, built once per run as `Class(scenario, params)`
(the resolved scenario, `tandem.sitl.scenario.Scenario`, and the `params` table of the
scenario's `[controller]` section, a dict), with a class attribute `vehicle` ("quad" or
"ugv") and one method, `step(inp) -> output`, called at every control step j with
t_s = j·Δt_c. Its state (filters, histories, a landing supervisor) lives in the object.
Built-in: `tandem.vehicles.controllers.QuadController` and `.UgvController`, the paper's
halves of (13) with the feedback linearizations.

What the engines guarantee (the same in the in-process engine and the SITL processes):

- `measured` is the vehicle's own noisy measurement at t_s, in the paper's frame.
- `peer` holds the peer's radio samples delivered at this step (new since the previous
  step, oldest first). A sample stamped s is never delivered before s + τ. Lockstep and
  in-process: for j ≥ N = τ/Δt_c, exactly the sample stamped (j − N)·Δt_c, and none
  before j = N; with radio impairments (`tandem.comms.radio`) a lost sample is missing
  and a late one comes at a later step, beside that step's own. Real time: whatever the
  radio has delivered with a stamp ≤ t − τ (none, one, or several after a gap).
  `peer_latest` is the newest (highest seq) delivered so far: a late sample older than
  it is in `peer` but does not replace it.
- Its own history is the controller's to keep.

Records are `typing.NamedTuple`s: immutable, typed, read by field name. They are built
at every control step of both vehicles, where a NamedTuple costs 0.39 µs and a frozen
dataclass 1.48 µs (13 fields, measured on this machine).

The radio samples are what the vehicles exchange (the MAVLink messages TANDEM_QUAD_STATE
and TANDEM_UGV_STATE of the radio protocol); `seq` is the sender's control step, so the
stamp is exactly seq·Δt_c.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, NamedTuple, Protocol

__all__ = [
    "FAILSAFE_HOLD",
    "FAILSAFE_JOINT",
    "FAILSAFE_RESUMING",
    "NO_EVENT",
    "QuadCommand",
    "QuadControllerProtocol",
    "QuadInput",
    "QuadMeasurement",
    "QuadOutput",
    "QuadReport",
    "QuadSample",
    "UgvCommand",
    "UgvControllerProtocol",
    "UgvInput",
    "UgvMeasurement",
    "UgvOutput",
    "UgvReport",
    "UgvSample",
    "quad_report",
]

NAN = math.nan
NO_EVENT = 0  # QuadReport.event: nothing happened at this step (else a landing event code)
# QuadReport.failsafe / UgvReport.failsafe, logged on /failsafe when it changes
FAILSAFE_JOINT, FAILSAFE_HOLD, FAILSAFE_RESUMING = 0, 1, 2


class QuadMeasurement(NamedTuple):
    """The quadrotor's 12 measured states (2), paper frame (z up)."""

    x_m: float
    vx_mps: float
    y_m: float
    vy_mps: float
    z_m: float
    vz_mps: float
    phi_rad: float
    dphi_radps: float
    theta_rad: float
    dtheta_radps: float
    psi_rad: float
    dpsi_radps: float


class UgvMeasurement(NamedTuple):
    """The UGV's measured pose, paper frame."""

    X_m: float
    Y_m: float
    heading_rad: float


class QuadSample(NamedTuple):
    """Quadrotor → UGV radio sample: x, y with three derivatives each, height, landed."""

    seq: int  # sender's control step; stamp = seq·Δt_c
    t_s: float  # the stamp (sim time)
    x_m: float
    vx_mps: float
    ax_mps2: float
    jx_mps3: float
    y_m: float
    vy_mps: float
    ay_mps2: float
    jy_mps3: float
    z_m: float
    landed: bool


class UgvSample(NamedTuple):
    """UGV → quadrotor radio sample: measured pose and the commanded v̄ of (8)."""

    seq: int
    t_s: float
    X_m: float
    Y_m: float
    heading_rad: float
    vbar_x_mps: float
    vbar_y_mps: float


class QuadInput(NamedTuple):
    """What the quadrotor's computer has at control step j."""

    step: int  # j
    t_s: float  # j·Δt_c
    measured: QuadMeasurement
    on_deck: bool  # the vehicle reports contact with the deck (landed state)
    peer: tuple[UgvSample, ...]  # delivered at this step, oldest first
    peer_latest: UgvSample | None  # newest delivered so far (None before the first)


class UgvInput(NamedTuple):
    """What the UGV's computer has at control step j."""

    step: int
    t_s: float
    measured: UgvMeasurement
    peer: tuple[QuadSample, ...]
    peer_latest: QuadSample | None


class QuadCommand(NamedTuple):
    """The quadrotor's plant input u1..u4 of (1)."""

    u1_mps2: float  # thrust per unit mass
    u2_radps2: float
    u3_radps2: float
    u4_radps2: float


class UgvCommand(NamedTuple):
    """The UGV's plant input of (6)."""

    vx_mps: float
    omega_radps: float


class QuadReport(NamedTuple):
    """What the quadrotor's computer reports for the log (NaN: the law has no such term).

    /quad/command: v1..v3 of (3), w1 (dynamic extension input), z_ref_m, phase (0
    approach, 1 descent, 2 landed); /joint: e1(t − τ) per axis and the formed ÿ1, y1⁽³⁾;
    /landing (when event ≠ 0): the event code (1 descent, 2 abort, 3 touchdown seen),
    the controller's estimated horizontal error (m) and its abort count.
    """

    v1: float
    v2: float
    v3: float
    w1: float
    z_ref_m: float
    phase: int
    e1x_delayed_m: float
    e1y_delayed_m: float
    ax_mps2: float
    jx_mps3: float
    ay_mps2: float
    jy_mps3: float
    event: int
    est_error_m: float
    aborts: int
    failsafe: int = 0  # radio-loss failsafe state (/failsafe): 0 joint law, 1 hold, 2 resuming


class UgvReport(NamedTuple):
    """What the UGV's computer reports for the log: v̄ of (8) (NaN if none)."""

    vbar_x_mps: float
    vbar_y_mps: float
    failsafe: int = 0  # radio-loss failsafe state (/failsafe): 0 joint law, 1 hold, 2 resuming


class QuadOutput(NamedTuple):
    """The quadrotor's step result: its command, the radio sample it sends, its report."""

    command: QuadCommand
    sample: QuadSample
    report: QuadReport


class UgvOutput(NamedTuple):
    """The UGV's step result."""

    command: UgvCommand
    sample: UgvSample
    report: UgvReport


def quad_report(
    v=(NAN, NAN, NAN), w1: float = NAN, z_ref_m: float = NAN, phase: int = 0, **terms: Any
) -> QuadReport:
    """A QuadReport with NaN for what a law does not have (for user controllers)."""
    base = dict.fromkeys(QuadReport._fields, NAN)
    base.update(v1=v[0], v2=v[1], v3=v[2], w1=w1, z_ref_m=z_ref_m, phase=phase)
    base.update(event=NO_EVENT, aborts=0, failsafe=FAILSAFE_JOINT)
    base.update(terms)
    return QuadReport(**base)


class QuadControllerProtocol(Protocol):
    """The quadrotor's onboard controller.

    Optional: `retune(section: str, name: str, value: float) -> None` changes one scenario
    parameter from the next step on (a ground station's PARAM_SET in a real-time SITL run,
    forwarded by the sim: `tandem.sitl.procs.vehicle_params` names which); it raises
    ValueError for what it does not take, and then changes nothing. Without it the
    vehicle's controller-side parameters are read-only.
    """

    vehicle: ClassVar[str]  # "quad"

    def __init__(self, scenario: Any, params: dict[str, Any]) -> None: ...

    def step(self, inp: QuadInput) -> QuadOutput: ...


class UgvControllerProtocol(Protocol):
    """The UGV's onboard controller (optional `retune`: as QuadControllerProtocol)."""

    vehicle: ClassVar[str]  # "ugv"

    def __init__(self, scenario: Any, params: dict[str, Any]) -> None: ...

    def step(self, inp: UgvInput) -> UgvOutput: ...
