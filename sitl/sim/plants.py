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
from itertools import chain, repeat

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
_NO_DRAG = (0.0, 0.0, 0.0)
# The measurements are built with tuple.__new__, as the controllers build their records
# (no namedtuple._make or __new__ Python frame; the tuples have the field count).
_new = tuple.__new__


def random_streams(seed: int) -> tuple[np.random.Generator, ...]:
    """(quadrotor noise, UGV noise, gusts) generators of a seed."""
    return tuple(np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))


class Normals:
    """Normals from a generator, drawn in blocks of rows of `width`, times `scale`.

    The stream of standard normals does not depend on the block size. With no
    generator (the effect is off) every row is zeros.

    `next()` returns the next row (a list, or the zero tuple). It is the bound
    `__next__` of a C iterator over the blocks' rows (one call per physics step, no
    Python frame); a block is drawn when the previous one runs out.
    """

    def __init__(self, rng: np.random.Generator | None, width: int, scale=1.0) -> None:
        self.rng, self.width = rng, width
        self.scale = np.asarray(scale, dtype=float)
        self._zero = (0.0,) * width
        if rng is None:
            rows = repeat(self._zero)
        else:
            rows = chain.from_iterable(_blocks(rng, width, self.scale))
        self.next = rows.__next__


def _blocks(rng: np.random.Generator, width: int, scale: np.ndarray):
    """Blocks of normals, each a list of `_BLOCK` rows of `width`, drawn one at a time."""
    while True:
        yield (rng.standard_normal((_BLOCK, width)) * scale).tolist()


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
        # bound once for `step`, which runs every physics step (the scenario is frozen)
        self._gusts = self.gust_noise.rng is not None
        self._quad, self._deck, self._dt = sc.quad, sc.deck, sc.dt_s
        self._near_deck_m = sc.deck.top_m + 0.05

    @property
    def initial_thrust(self) -> float:
        """u1 at the start: the vertical hover thrust at the initial attitude (m/s²)."""
        s = self.sc.quad_initial_state()
        return hover_thrust(self.sc.quad, s[6], s[8])

    def measure(self) -> QuadMeasurement:
        """The noisy measurement of the current state (draws one noise row)."""
        # the state (2) plus the row, entry by entry (written out: twice as fast as map(add))
        s0, s1, s2, s3, s4, s5, s6, s7, s8, s9, s10, s11 = self.state
        n0, n1, n2, n3, n4, n5, n6, n7, n8, n9, n10, n11 = self.noise.next()
        m = (s0 + n0, s1 + n1, s2 + n2, s3 + n3, s4 + n4, s5 + n5,
             s6 + n6, s7 + n7, s8 + n8, s9 + n9, s10 + n10, s11 + n11)  # fmt: skip
        return _new(QuadMeasurement, m)

    def needs_ugv(self) -> bool:
        """Whether the next `step` needs the UGV's pose (contact possible or riding)."""
        return self.attach is not None or self.state[4] <= self._near_deck_m

    def step(self, u, ugv_now, ugv_next) -> str | None:
        """Advance one physics step with input u (4,); return "touchdown"/"below_deck"/None.

        ugv_now, ugv_next: the UGV's true [X, Y, θ] at this step and the next one,
        needed only when `needs_ugv()` (else may be None).
        """
        qs = self.state
        if self._gusts:
            self.gust = dryden_euler_step(
                self.wind_state, self.wind, self.gust_noise.next(), self.wind_coeffs
            )
        k = self.kdrag
        self.drag = drag = drag_accel((qs[1], qs[3], qs[5]), self.gust, k) if k else _NO_DRAG
        dt = self._dt
        deck = self._deck
        if self.attach is not None:
            self.state = _ride(ugv_next, self.attach, dt, ugv_now, deck.top_m)
            return None
        self.state = s = quad_euler_step(qs, u, self._quad, drag, dt)
        if s[4] > deck.top_m:
            return None
        dx, dy = s[0] - ugv_next[0], s[2] - ugv_next[1]
        if inside_footprint(dx, dy, ugv_next[2], deck):
            c, sn = math.cos(ugv_next[2]), math.sin(ugv_next[2])
            self.attach = (c * dx + sn * dy, -sn * dx + c * dy, s[10] - ugv_next[2])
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
        self._ugv, self._dt = sc.ugv, sc.dt_s  # bound once for `step`

    def measure(self) -> UgvMeasurement:
        """The noisy measurement [X, Y, θ] (draws one noise row)."""
        X, Y, th = self.state
        nX, nY, nth = self.noise.next()
        return _new(UgvMeasurement, (X + nX, Y + nY, th + nth))

    def step(self, vc) -> None:
        """Advance one physics step with [v_x, ω]."""
        self.state = ugv_euler_step(self.state, vc, self._ugv, self._dt)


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
