"""A deliberately slow quadrotor controller for the ground-station link tests.

The built-in controller, whose `step` sleeps `STEP_SLEEP_S` of wall time every control
step and once, at sim time `STALL_AT_S`, stalls for `STALL_S` (longer than MAVProxy's 5 s
link timeout). A lockstep run with it goes at about 0.2x real time and is blocked for
STALL_S in one stretch, with no sim time passing: a ground station then hears only what
the sims send on the wall clock. Pass it as

    tandem run SCENARIO --quad-controller tests/slow_controller.py:SlowQuadController

Its results are the built-in controller's (sleeping changes nothing it computes).
"""

from __future__ import annotations

import time
from typing import Any

from tandem.vehicles.controller_api import QuadInput, QuadOutput
from tandem.vehicles.controllers import QuadController

__all__ = ["SlowQuadController"]

STEP_SLEEP_S = 0.003  # s of wall time per control step (1 kHz control: ~0.25x real time)
STALL_AT_S = 1.0  # s of sim time
STALL_S = 6.5  # s of wall time, > MAVProxy's default link timeout (5 s)


class SlowQuadController(QuadController):
    """The built-in quadrotor controller, slowed down in wall time."""

    vehicle = "quad"

    def __init__(self, scenario: Any, params: dict[str, Any] | None = None) -> None:
        super().__init__(scenario, params)
        self._stall_step = round(STALL_AT_S / scenario.control_dt_s)

    def step(self, inp: QuadInput) -> QuadOutput:
        """The built-in step, after sleeping (see the module docstring)."""
        time.sleep(STALL_S if inp.step == self._stall_step else STEP_SLEEP_S)
        return super().step(inp)
