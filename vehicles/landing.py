"""Landing: the deck, touchdown, and the descent supervisor run by the quadrotor.

Deck (ours; the paper's descent ends at 1 m): a flat rectangle whose top is 1 m
above the ground, centred on the UGV's centre of mass and aligned with its body
frame, 1.0 m long (body x) and 0.8 m wide (body y): a landing plate on a
Husky-class UGV. Touchdown: the quadrotor's true height reaches the deck top
while its centre is inside the footprint. After touchdown it rides on the deck.

Supervisor (the quadrotor's altitude command; the paper's z law (4) tracks it
through the reference filter):

- timed: the paper's run: hold the approach altitude, and command the descent at
  `descent_time_s` (25 s) whatever the horizontal error.
- safe (default, the rule the paper recommends): descend only once the estimated
  horizontal error and relative speed have stayed under thresholds for
  `settle_s`; during the descent, abort (climb back to the approach altitude) as
  soon as the estimated relative position comes within `abort_margin_m` of the
  footprint's edge; retry. On an abort the quadrotor's reference filter is
  re-seeded at rest at its current value, so the descent stops at once instead
  of coasting on the filter's momentum.

The quadrotor estimates the relative position from its own current measurement
and the UGV's latest (τ-old) sample advanced by the UGV's commanded velocity over
τ, low-passed with time constant `filter_s`. The descent commands a target
`press_m` below the deck top, so that contact happens in finite time.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from math import cos, hypot, sin

__all__ = [
    "EVENT_ABORT",
    "EVENT_BELOW_DECK",
    "EVENT_DESCENT",
    "EVENT_TOUCHDOWN",
    "PHASE_CODE",
    "DeckParams",
    "LandingParams",
    "LandingPhase",
    "LandingSupervisor",
    "inside_footprint",
]


@dataclass(frozen=True)
class DeckParams:
    """The landing deck on the UGV (ours, see the module docstring)."""

    top_m: float = 1.0  # deck top above ground; the paper's descent ends at 1 m
    length_m: float = 1.0  # along the UGV body x axis
    width_m: float = 0.8  # along the UGV body y axis

    def __post_init__(self) -> None:
        for name in ("top_m", "length_m", "width_m"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"deck parameter {name} must be positive")


@dataclass(frozen=True)
class LandingParams:
    """Descent supervisor parameters (ours unless stated)."""

    trigger: str = "safe"  # "safe" or "timed"
    approach_altitude_m: float = 5.0  # section IV initial height
    descent_time_s: float = 25.0  # timed trigger, section IV
    descend_error_m: float = 0.15  # safe: estimated horizontal error below this ...
    descend_speed_mps: float = 0.10  # ... and relative speed below this ...
    settle_s: float = 1.0  # ... for this long
    abort_margin_m: float = 0.1  # abort once the estimate is this close to the deck edge
    filter_s: float = 1.0  # time constant of the estimate's low-pass
    press_m: float = 0.1  # the descent aims this far below the deck top

    def __post_init__(self) -> None:
        if self.trigger not in ("safe", "timed"):
            raise ValueError(f"landing trigger must be 'safe' or 'timed', got {self.trigger!r}")
        for name in ("approach_altitude_m", "descend_error_m", "descend_speed_mps", "filter_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"landing parameter {name} must be positive")
        for name in ("settle_s", "descent_time_s", "press_m", "abort_margin_m"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"landing parameter {name} must be non-negative")


class LandingPhase(Enum):
    """Where the landing is."""

    APPROACH = "approach"
    DESCENT = "descent"
    LANDED = "landed"


# The codes the log carries (/quad/command phase; /landing and /contact event), defined once
# here and re-exported by the log schema.
PHASE_CODE = {LandingPhase.APPROACH: 0, LandingPhase.DESCENT: 1, LandingPhase.LANDED: 2}
EVENT_DESCENT, EVENT_ABORT, EVENT_TOUCHDOWN, EVENT_BELOW_DECK = 1, 2, 3, 4
_APPROACH, _LANDED = LandingPhase.APPROACH, LandingPhase.LANDED  # bound once for `update`


def inside_footprint(
    dx_m: float, dy_m: float, heading_rad: float, deck: DeckParams, margin_m: float = 0.0
) -> bool:
    """Whether the inertial offset (dx, dy) from the UGV centre lies on the deck.

    margin_m shrinks the deck on every side (a point closer than it to an edge is out).
    """
    c, s = cos(heading_rad), sin(heading_rad)
    bx = c * dx_m + s * dy_m
    by = -s * dx_m + c * dy_m
    return abs(bx) <= 0.5 * deck.length_m - margin_m and abs(by) <= 0.5 * deck.width_m - margin_m


class LandingSupervisor:
    """Chooses the raw altitude command (m) each control step; counts aborts."""

    def __init__(self, params: LandingParams, deck: DeckParams, dt_s: float) -> None:
        self.params = params
        self.deck = deck
        self.dt_s = dt_s
        self.phase = LandingPhase.APPROACH
        self.aborts = 0
        self.descents = 0
        self.descent_start_s: float | None = None
        self._err = None  # filtered (dx, dy) estimate, m
        self._vel = (0.0, 0.0)  # filtered relative velocity estimate, m/s
        self._settled_s = 0.0
        self.just_aborted = False  # set by `update` on the step that aborts

    @property
    def command_m(self) -> float:
        """Raw altitude command for the reference filter."""
        if self.phase is LandingPhase.APPROACH:
            return self.params.approach_altitude_m
        return self.deck.top_m - self.params.press_m

    @property
    def estimate_m(self) -> tuple[float, float] | None:
        """The filtered relative-position estimate (dx, dy) (m); None before any sample."""
        return self._err

    def touchdown(self) -> None:
        """The plant reported contact with the deck."""
        self.phase = LandingPhase.LANDED

    def update(
        self,
        t_s: float,
        rel_pos_m: tuple[float, float] | None,
        rel_vel_mps: tuple[float, float] | None,
        ugv_heading_rad: float,
    ) -> float:
        """Advance one control step; rel_* are None before the first UGV sample."""
        p = self.params
        self.just_aborted = False
        if self.phase is _LANDED:
            return self.command_m
        if p.trigger == "timed":
            if self.phase is _APPROACH and t_s >= p.descent_time_s:
                self._start_descent(t_s)
            return self.command_m
        if rel_pos_m is None or rel_vel_mps is None:
            return self.command_m
        a = self.dt_s / p.filter_s
        if not a < 1.0:  # a = min(1.0, dt / filter_s)
            a = 1.0
        if self._err is None:  # both estimates start at the first sample
            self._err = err = rel_pos_m
            self._vel = vel = rel_vel_mps
        else:
            ex, ey = self._err
            vx, vy = self._vel
            self._err = err = (ex + a * (rel_pos_m[0] - ex), ey + a * (rel_pos_m[1] - ey))
            self._vel = vel = (vx + a * (rel_vel_mps[0] - vx), vy + a * (rel_vel_mps[1] - vy))
        ex, ey = err
        if self.phase is _APPROACH:
            if hypot(ex, ey) < p.descend_error_m and hypot(*vel) < p.descend_speed_mps:
                self._settled_s += self.dt_s
                if self._settled_s >= p.settle_s:
                    self._start_descent(t_s)
            else:
                self._settled_s = 0.0
            # the phase may have changed: the descent's command (as `command_m`)
            return p.approach_altitude_m if self.phase is _APPROACH else self.deck.top_m - p.press_m
        if not inside_footprint(ex, ey, ugv_heading_rad, self.deck, p.abort_margin_m):
            self.phase = _APPROACH
            self.aborts += 1
            self._settled_s = 0.0
            self.just_aborted = True
            return p.approach_altitude_m
        return self.deck.top_m - p.press_m

    def abort(self) -> bool:
        """Abort a descent from outside (the radio-loss hold); True if one was going."""
        if self.phase is not LandingPhase.DESCENT:
            return False
        self.phase = _APPROACH
        self.aborts += 1
        self._settled_s = 0.0
        return True

    def _start_descent(self, t_s: float) -> None:
        self.phase = LandingPhase.DESCENT
        self.descents += 1
        if self.descent_start_s is None:
            self.descent_start_s = t_s
