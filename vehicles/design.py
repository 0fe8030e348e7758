"""Gain design for the joint system (9): pole placement (python-control) and LQR.

A `GainDesign` keeps the method, its inputs (poles, or Q and R; for a delay-aware
design its `DelayAwareSpec`) and the resulting K together, so a log can say exactly
which design it ran. The delay-aware optimization itself lives in
`tandem.analysis.delay_design` (it needs the delay analysis); scenarios resolve it
(`tandem.sitl.scenario`, `tandem.sitl.design_cache`) and record it here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from tandem.vehicles.joint import JOINT_A, JOINT_B, rfde_matrices, validate_gain

__all__ = [
    "DEFAULT_LQR_Q_DIAG",
    "DEFAULT_LQR_R_DIAG",
    "DelayAwareSpec",
    "DesignError",
    "GainDesign",
    "delay_aware_gains",
    "design_from_dict",
    "from_gains",
    "lqr_design",
    "place_design",
    "solve_care",
]

# Default design of section IV. The paper's LQR weights are garbled in its text; these
# are ours (see DESIGN.md): Q = I4, R = 1000·I2, whose delay margin (≈ 6.64 s) exceeds
# the 6.2 s the paper simulates as stable.
DEFAULT_LQR_Q_DIAG = (1.0, 1.0, 1.0, 1.0)
DEFAULT_LQR_R_DIAG = (1000.0, 1000.0)


class DesignError(ValueError):
    """A gain design that cannot be built or does not stabilize (9) without delay."""


@dataclass(frozen=True)
class DelayAwareSpec:
    """What a "delay-aware" design was asked for, and what it achieved.

    Asked: delay_s, the τ designed for (s); delay_from "run" (the scenario's run.delay_s,
    so a --delay override re-designs) or "design" (given in the [design] table: pinned);
    robustness R (margin ≥ R·τ); objective ("decay", "wander", "balanced"); the start:
    start_method "lqr" (start_q_diag, start_r_diag) or "place" (start_poles).
    Achieved (not compared): margin_s, rightmost_per_s (at delay_s), predicted_wander_m
    (the scenario's noise, gusts and drag; None if not computed), objective_value,
    wall_time_s of the optimization (the run that filled the cache), cache_key (the
    hash of every input, `tandem.sitl.design_cache`).
    """

    delay_s: float
    robustness: float = 1.5
    objective: str = "balanced"
    delay_from: Literal["run", "design"] = "run"
    start_method: Literal["lqr", "place"] = "lqr"
    start_q_diag: tuple[float, ...] | None = None
    start_r_diag: tuple[float, ...] | None = None
    start_poles: tuple[complex, ...] | None = None
    margin_s: float | None = field(default=None, compare=False)
    rightmost_per_s: float | None = field(default=None, compare=False)
    predicted_wander_m: float | None = field(default=None, compare=False)
    objective_value: float | None = field(default=None, compare=False)
    wall_time_s: float | None = field(default=None, compare=False)
    cache_key: str | None = field(default=None, compare=False)

    def start_dict(self) -> dict:
        """The start as a design table: {"method": "lqr", "q_diag", "r_diag"} or poles."""
        if self.start_method == "place":
            return {"method": "place", "poles": [[p.real, p.imag] for p in self.start_poles or ()]}
        out: dict = {"method": "lqr"}
        if self.start_q_diag is not None:
            out["q_diag"] = list(self.start_q_diag)
        if self.start_r_diag is not None:
            out["r_diag"] = list(self.start_r_diag)
        return out

    def to_dict(self) -> dict:
        """JSON-ready: the options, the start and the figures."""
        return {
            "delay_s": self.delay_s,
            "delay_from": self.delay_from,
            "robustness": self.robustness,
            "objective": self.objective,
            "start": self.start_dict(),
            "margin_s": self.margin_s,
            "rightmost_per_s": self.rightmost_per_s,
            "predicted_wander_m": self.predicted_wander_m,
            "objective_value": self.objective_value,
            "wall_time_s": self.wall_time_s,
            "cache_key": self.cache_key,
        }

    @classmethod
    def from_dict(cls, d: dict) -> DelayAwareSpec:
        """Inverse of `to_dict` (DesignError if malformed)."""
        try:
            start = d.get("start") or {"method": "lqr"}
            poles = start.get("poles")

            def opt(key):
                v = d.get(key)
                return None if v is None else float(v)

            return cls(
                delay_s=float(d["delay_s"]),
                robustness=float(d.get("robustness", 1.5)),
                objective=str(d.get("objective", "balanced")),
                delay_from=d.get("delay_from", "run"),
                start_method=start.get("method", "lqr"),
                start_q_diag=None if start.get("q_diag") is None else tuple(start["q_diag"]),
                start_r_diag=None if start.get("r_diag") is None else tuple(start["r_diag"]),
                start_poles=None if poles is None else tuple(complex(a, b) for a, b in poles),
                margin_s=opt("margin_s"),
                rightmost_per_s=opt("rightmost_per_s"),
                predicted_wander_m=opt("predicted_wander_m"),
                objective_value=opt("objective_value"),
                wall_time_s=opt("wall_time_s"),
                cache_key=d.get("cache_key"),
            )
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise DesignError(f"delay-aware design record is malformed: {exc}") from None


@dataclass(frozen=True)
class GainDesign:
    """One gain matrix K (2×4) of (10) and how it was obtained.

    method: "lqr", "place", "given" or "delay-aware"; poles for "place"; q_diag, r_diag
    for "lqr"; delay_aware (the options, start and figures) for "delay-aware".
    """

    method: Literal["lqr", "place", "given", "delay-aware"]
    K: tuple[tuple[float, ...], ...]
    poles: tuple[complex, ...] | None = None
    q_diag: tuple[float, ...] | None = None
    r_diag: tuple[float, ...] | None = None
    closed_loop_poles: tuple[complex, ...] = field(default=(), compare=False)
    delay_aware: DelayAwareSpec | None = None

    @property
    def gain(self) -> np.ndarray:
        """K as a fresh (2, 4) float array."""
        return np.array(self.K, dtype=float)

    def rfde(self) -> tuple[np.ndarray, np.ndarray]:
        """A0, A1 of the delayed closed loop (see `tandem.vehicles.joint.rfde_matrices`)."""
        return rfde_matrices(self.gain)

    def to_dict(self) -> dict:
        """JSON-ready description (complex poles as [re, im] pairs)."""
        out: dict = {"method": self.method, "K": [list(row) for row in self.K]}
        if self.poles is not None:
            out["poles"] = [[p.real, p.imag] for p in self.poles]
        if self.q_diag is not None:
            out["q_diag"] = list(self.q_diag)
        if self.r_diag is not None:
            out["r_diag"] = list(self.r_diag)
        if self.delay_aware is not None:
            out["delay_aware"] = self.delay_aware.to_dict()
        out["closed_loop_poles"] = [[p.real, p.imag] for p in self.closed_loop_poles]
        return out


def _checked(method: str, K: np.ndarray, **inputs) -> GainDesign:
    K = validate_gain(K)
    A0, A1 = rfde_matrices(K)
    eig = np.linalg.eigvals(A0 + A1)
    if np.max(eig.real) >= 0.0:
        raise DesignError(
            "gain matrix K does not stabilize the joint system without delay "
            f"(rightmost closed-loop eigenvalue {max(eig, key=lambda z: z.real):.6g})"
        )
    eig = sorted((complex(z) for z in eig), key=lambda z: (z.real, z.imag))
    return GainDesign(
        method=method,  # type: ignore[arg-type]
        K=tuple(tuple(float(v) for v in row) for row in K),
        closed_loop_poles=tuple(eig),
        **inputs,
    )


def place_design(poles) -> GainDesign:
    """K placing the eigenvalues of A − BK at `poles` (4 values) with `control.place`.

    A two-input placement is not unique; `control.place` (Tits–Yang / scipy
    `place_poles`) picks the most robust one, which is not the paper's (unknown) K.
    """
    p = np.asarray(poles, dtype=complex).ravel()
    if p.size != 4:
        raise DesignError(f"pole placement needs 4 poles, got {p.size}")
    if not np.all(np.isfinite(p)):
        raise DesignError("poles contain NaN or infinite values")
    if np.any(p.real >= 0.0):
        shown = ", ".join(f"{z.real:g}" if z.imag == 0 else f"{z:g}" for z in p)
        raise DesignError(f"poles must have negative real parts, got [{shown}]")
    import control  # lazy: python-control takes ~1 s to import (matplotlib, scipy.signal)

    try:
        K = np.asarray(control.place(JOINT_A, JOINT_B, p), dtype=float)
    except Exception as exc:  # python-control raises several types for bad pole sets
        raise DesignError(f"pole placement failed: {exc}") from None
    return _checked("place", K, poles=tuple(complex(z) for z in p))


def solve_care(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The stabilizing solution P of AᵀP + PA − PBR⁻¹BᵀP + Q = 0 (n×n), NumPy only.

    The stable invariant subspace of the Hamiltonian [[A, −BR⁻¹Bᵀ], [−Q, −Aᵀ]] gives a
    first P = U2 U1⁻¹; Newton–Kleinman steps (each a Lyapunov equation solved through
    its Kronecker form, n² unknowns) then refine it to rounding. For the joint system
    (n = 4) its Riccati residual is 1e-13 where SciPy's `solve_continuous_are` leaves
    2e-11, and K agrees with SciPy's to 1e-13 relative (tests/test_vehicles.py).
    ValueError when there is no stabilizing solution.
    """
    n = A.shape[0]
    S = B @ np.linalg.solve(R, B.T)
    w, V = np.linalg.eig(np.block([[A, -S], [-Q, -A.T]]))
    order = np.argsort(w.real)
    if not w.real[order[n - 1]] < 0.0 < w.real[order[n]]:
        raise ValueError("the Hamiltonian has eigenvalues on the imaginary axis")
    U = V[:, order[:n]]
    P = np.real(U[n:] @ np.linalg.inv(U[:n]))
    P = 0.5 * (P + P.T)
    eye = np.eye(n)
    for _ in range(8):  # Newton–Kleinman: (A − SP)ᵀ P' + P' (A − SP) = −(Q + PSP)
        Ac = A - S @ P
        lyap = np.kron(eye, Ac.T) + np.kron(Ac.T, eye)
        rhs = -(Q + P @ S @ P)
        nxt = np.linalg.solve(lyap, rhs.reshape(-1, order="F")).reshape(n, n, order="F")
        nxt = 0.5 * (nxt + nxt.T)
        step = np.max(np.abs(nxt - P))
        P = nxt
        if step <= 4.0 * np.finfo(float).eps * max(1.0, np.max(np.abs(P))):
            break
    if np.max(np.linalg.eigvals(A - S @ P).real) >= 0.0:
        raise ValueError("no stabilizing solution")
    return P


def lqr_design(q_diag=DEFAULT_LQR_Q_DIAG, r_diag=DEFAULT_LQR_R_DIAG) -> GainDesign:
    """K of the LQR with diagonal weights Q = diag(q_diag) (4), R = diag(r_diag) (2)."""
    q = np.asarray(q_diag, dtype=float).ravel()
    r = np.asarray(r_diag, dtype=float).ravel()
    if q.size != 4:
        raise DesignError(f"LQR Q diagonal needs 4 entries, got {q.size}")
    if r.size != 2:
        raise DesignError(f"LQR R diagonal needs 2 entries, got {r.size}")
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(r))):
        raise DesignError("LQR weights contain NaN or infinite values")
    if np.any(q < 0.0):
        raise DesignError("LQR Q diagonal must be non-negative")
    if np.any(r <= 0.0):
        raise DesignError("LQR R diagonal must be positive")
    try:
        # K = R⁻¹ Bᵀ P with P the stabilizing solution of the CARE: what python-control's
        # lqr computes, without its ~1 s import (nor SciPy's 0.17 s) in every process
        P = solve_care(JOINT_A, JOINT_B, np.diag(q), np.diag(r))
        K = np.linalg.solve(np.diag(r), JOINT_B.T @ P)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise DesignError(f"LQR design failed: {exc}") from None
    return _checked(
        "lqr",
        np.asarray(K, dtype=float),
        q_diag=tuple(float(v) for v in q),
        r_diag=tuple(float(v) for v in r),
    )


def from_gains(K) -> GainDesign:
    """A design from a given K (2×4), checked to stabilize (9) without delay."""
    try:
        K = validate_gain(K)
    except ValueError as exc:
        raise DesignError(str(exc)) from None
    return _checked("given", K)


def delay_aware_gains(K, spec: DelayAwareSpec) -> GainDesign:
    """The record of a delay-aware design: K (2×4, from `tandem.analysis.delay_design`),
    checked to stabilize (9) without delay, with its options and figures."""
    try:
        K = validate_gain(K)
    except ValueError as exc:
        raise DesignError(str(exc)) from None
    return _checked("delay-aware", K, delay_aware=spec)


def design_from_dict(d: dict) -> GainDesign:
    """Rebuild a design from `GainDesign.to_dict()` output (e.g. read from a log).

    The stored K is used as is (it is what ran), whatever the method.
    """
    try:
        method = d["method"]
        K = np.asarray(d["K"], dtype=float)
    except (KeyError, TypeError, ValueError) as exc:
        raise DesignError(f"design record is malformed: {exc}") from None
    design = from_gains(K)
    poles = d.get("poles")
    spec = d.get("delay_aware")
    return GainDesign(
        method=method,
        K=design.K,
        poles=None if poles is None else tuple(complex(a, b) for a, b in poles),
        q_diag=None if d.get("q_diag") is None else tuple(d["q_diag"]),
        r_diag=None if d.get("r_diag") is None else tuple(d["r_diag"]),
        closed_loop_poles=design.closed_loop_poles,
        delay_aware=None if spec is None else DelayAwareSpec.from_dict(spec),
    )
