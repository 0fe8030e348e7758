"""The two simulated plants, as both engines step them: state, environment, sensors.

`QuadPlant` and `UgvPlant` hold a vehicle's true state, its random streams and
its environment, and advance one physics step at a time with the `vehicles/`
equations. The in-process engine and the SITL sim processes both use them, so
the physics, the noise draws and the deck contact are one piece of code.

Random streams (seeded from the scenario's seed through numpy's SeedSequence,
spawned in this order): quadrotor measurement noise, UGV measurement noise,
Dryden gusts. Each is drawn only when its effect is on, in blocks, so one
effect's switch does not change another's numbers, and the block size does not
change the numbers either.
"""

from __future__ import annotations

import math
from operator import add

import numpy as np

from tandem.sitl.scenario import Scenario
from tandem.vehicles.controller_api import QuadMeasurement, UgvMeasurement
from tandem.vehicles.landing import EVENT_BELOW_DECK, EVENT_TOUCHDOWN, inside_footprint
from tandem.vehicles.quadrotor import hover_thrust, quad_euler_step
from tandem.vehicles.sensors import quad_sigmas, ugv_sigmas
from tandem.vehicles.ugv import ugv_euler_step
from tandem.vehicles.wind import DrydenState, drag_accel, dryden_coefficients, dryden_euler_step

__all__ = ["Normals", "QuadPlant", "UgvPlant", "contact_row", "random_streams"]

_BLOCK = 4096


def random_streams(seed: int) -> tuple[np.random.Generator, ...]:
    """(quadrotor noise, UGV noise, gusts) generators of a seed."""
    return tuple(np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))


class Normals:
    """Normals from a generator, drawn in blocks of rows of `width`, times `scale`.

    The stream of standard normals does not depend on the block size. With no
    generator (the effect is off) every row is zeros.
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


class QuadPlant:
    """The quadrotor: model (1), drag in Dryden gusts, noisy sensors, deck contact."""

    def __init__(self, sc: Scenario) -> None:
        rq, _, rw = random_streams(sc.seed)
        self.sc = sc
        self.state = sc.quad_initial_state()
        self.noise = Normals(rq if sc.noise_on else None, 12, quad_sigmas(sc.noise))
        self.gust_noise = Normals(rw if sc.wind_on else None, 3)
        self.wind_on = sc.wind_on
        self.wind = sc.wind
        self.wind_coeffs = dryden_coefficients(sc.wind, sc.dt_s)
        self.wind_state = DrydenState()
        self.kdrag = sc.quad.drag_per_mass_1pm if sc.drag_on else 0.0
        self.still_air = sc.wind.mean_wind_mps if sc.wind_on else (0.0, 0.0, 0.0)
        self.gust = self.still_air
        self.drag = (0.0, 0.0, 0.0)
        self.landed = False
        self.attach = None  # (body offset x, y, ψ offset) once on the deck
        self.below_deck_outside = False

    @property
    def initial_thrust(self) -> float:
        """u1 at the start: the vertical hover thrust at the initial attitude (m/s²)."""
        s = self.sc.quad_initial_state()
        return hover_thrust(self.sc.quad, s[6], s[8])

    def measure(self) -> QuadMeasurement:
        """The noisy measurement of the current state (draws one noise row)."""
        return QuadMeasurement._make(map(add, self.state, self.noise.next()))

    def needs_ugv(self) -> bool:
        """Whether the next `step` needs the UGV's pose (contact possible or riding)."""
        return self.attach is not None or self.state[4] <= self.sc.deck.top_m + 0.05

    def step(self, u, ugv_now, ugv_next) -> str | None:
        """Advance one physics step with input u (4,); return "touchdown"/"below_deck"/None.

        ugv_now, ugv_next: the UGV's true [X, Y, θ] at this step and the next one,
        needed only when `needs_ugv()` (else may be None).
        """
        qs = self.state
        if self.gust_noise.rng is not None:
            self.gust = dryden_euler_step(
                self.wind_state, self.wind, self.gust_noise.next(), self.wind_coeffs
            )
        k = self.kdrag
        self.drag = drag_accel((qs[1], qs[3], qs[5]), self.gust, k) if k else (0.0, 0.0, 0.0)
        dt = self.sc.dt_s
        if self.attach is not None:
            self.state = _ride(ugv_next, self.attach, dt, ugv_now, self.sc.deck.top_m)
            return None
        self.state = quad_euler_step(qs, u, self.sc.quad, self.drag, dt)
        deck = self.sc.deck
        if self.state[4] > deck.top_m:
            return None
        dx, dy = self.state[0] - ugv_next[0], self.state[2] - ugv_next[1]
        if inside_footprint(dx, dy, ugv_next[2], deck):
            c, s = math.cos(ugv_next[2]), math.sin(ugv_next[2])
            self.attach = (c * dx + s * dy, -s * dx + c * dy, self.state[10] - ugv_next[2])
            self.landed = True
            self.touchdown_offset_m = (dx, dy)
            self.state = _ride(ugv_next, self.attach, dt, ugv_next, deck.top_m)
            return "touchdown"
        if not self.below_deck_outside:
            self.below_deck_outside = True
            self.below_offset_m = (dx, dy)
            return "below_deck"
        return None


class UgvPlant:
    """The UGV: kinematic model (6) and its noisy pose sensor."""

    def __init__(self, sc: Scenario) -> None:
        _, ru, _ = random_streams(sc.seed)
        self.sc = sc
        self.state = sc.ugv_initial_state()
        self.noise = Normals(ru if sc.noise_on else None, 3, ugv_sigmas(sc.noise))

    def measure(self) -> UgvMeasurement:
        """The noisy measurement [X, Y, θ] (draws one noise row)."""
        return UgvMeasurement._make(map(add, self.state, self.noise.next()))

    def step(self, vc) -> None:
        """Advance one physics step with [v_x, ω]."""
        self.state = ugv_euler_step(self.state, vc, self.sc.ugv, self.sc.dt_s)


def contact_row(event: str, t_s: float, plant: QuadPlant) -> tuple:
    """The /contact row of a `QuadPlant.step` event ("touchdown" or "below_deck") at t_s."""
    if event == "touchdown":
        code, (dx, dy) = EVENT_TOUCHDOWN, plant.touchdown_offset_m
    else:
        code, (dx, dy) = EVENT_BELOW_DECK, plant.below_offset_m
    return (t_s, code, dx, dy, math.hypot(dx, dy))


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
