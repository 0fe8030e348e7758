"""An alternative quadrotor half of the joint law: predict where the UGV is now.

The paper's quadrotor half (13) uses the delayed error e1(t − τ) = x(t − τ) − X(t − τ),
its own position τ ago against the UGV's τ-old sample. This one uses the current error
instead, with the UGV's present position predicted from its τ-old sample and the
velocity it commanded then (v̄ of (8), carried in the sample):

    ê1(t) = x(t) − (X(t − τ) + h·τ·v̄(t − τ)),   h = params["horizon"] (default 1)

Everything else (feedback linearization, altitude, yaw, landing supervisor) is the
built-in controller's. The UGV keeps the paper's half. No delay margin is predicted for
this law (it is not of the form (13)); `tandem check` judges its runs on what it sees.

Use it from a scenario (examples/predictive-delay-1s.toml):

    [controller]
    quad = "predictive_quad.py:PredictiveQuadController"
    quad_params = { horizon = 1.0 }

or on the command line, from the repository's top folder:

    tandem run seed-delay-1s --quad-controller examples/predictive_quad.py:PredictiveQuadController
"""

from __future__ import annotations

from typing import Any

from tandem.vehicles.controller_api import UgvSample
from tandem.vehicles.controllers import QuadController

__all__ = ["PredictiveQuadController"]


class PredictiveQuadController(QuadController):
    """The built-in quadrotor controller with a predicted, undelayed joint error."""

    vehicle = "quad"

    def __init__(self, scenario: Any, params: dict[str, Any] | None = None) -> None:
        params = dict(params or {})
        horizon = params.pop("horizon", 1.0)
        if params:
            raise ValueError(f"unknown params {sorted(params)} (allowed: horizon)")
        if isinstance(horizon, bool) or not isinstance(horizon, int | float):
            raise ValueError(f"horizon must be a number, got {horizon!r}")
        super().__init__(scenario, None)
        self.horizon_s = float(horizon) * self.tau_s

    def joint_error(self, ugv: UgvSample, step: int, x_m: float, y_m: float) -> tuple[float, float]:
        """ê1: current position minus the UGV's predicted current position (m)."""
        h = self.horizon_s
        return x_m - (ugv.X_m + h * ugv.vbar_x_mps), y_m - (ugv.Y_m + h * ugv.vbar_y_mps)
