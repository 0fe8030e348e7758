"""A deliberately slow quadrotor controller for the ground-station link tests.

The built-in controller, whose `step` sleeps `STEP_SLEEP_S` of wall time every control
step and once, at sim time `STALL_AT_S`, stalls for `STALL_S` (longer than MAVProxy's 5 s
link timeout). A lockstep run with it goes at about 0.2x real time and is blocked for
STALL_S in one stretch, with no sim time passing: a ground station then hears only what
the sims send on the wall clock. Pass it as

    tandem run SCENARIO --quad-controller tests/slow_controller.py:SlowQuadController

`GatedQuadController` instead runs at that slow pace only until the file named by
$TANDEM_TEST_GATE exists, then at full speed: a test keeps a lockstep run going for as
long as its ground station talks to it (however loaded the machine), then opens the gate
and lets it finish quickly, instead of guessing a run long enough.

Their results are the built-in controller's (sleeping changes nothing it computes).
"""

from __future__ import annotations

import os
import time
from typing import Any

from tandem.vehicles.controller_api import QuadInput, QuadOutput
from tandem.vehicles.controllers import QuadController

__all__ = ["GATE_ENV", "GatedQuadController", "SlowQuadController"]

STEP_SLEEP_S = 0.003  # s of wall time per control step (1 kHz control: ~0.25x real time)
STALL_AT_S = 1.0  # s of sim time
STALL_S = 6.5  # s of wall time, > MAVProxy's default link timeout (5 s)
GATE_ENV = "TANDEM_TEST_GATE"  # the gate file's path (GatedQuadController)
GATE_CHECK_STEPS = 50  # the gated controller looks for its file every this many steps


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


class GatedQuadController(QuadController):
    """The built-in quadrotor controller, sleeping `STEP_SLEEP_S` every control step
    until the file $TANDEM_TEST_GATE exists (looked for every `GATE_CHECK_STEPS` steps),
    then at full speed. Without the variable it is the built-in controller."""

    vehicle = "quad"

    def __init__(self, scenario: Any, params: dict[str, Any] | None = None) -> None:
        super().__init__(scenario, params)
        self._gate = os.environ.get(GATE_ENV)

    def step(self, inp: QuadInput) -> QuadOutput:
        """The built-in step, after sleeping while the gate is closed."""
        if self._gate is not None:
            if inp.step % GATE_CHECK_STEPS == 0 and os.path.exists(self._gate):
                self._gate = None
            else:
                time.sleep(STEP_SLEEP_S)
        return super().step(inp)
