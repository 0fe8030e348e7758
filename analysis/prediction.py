"""What the delay analysis predicts for a gain design at a delay τ.

From the design K alone: A0, A1 of (11), the exact delay margin, the rightmost
characteristic roots at τ, stable ⇔ τ < margin, and when the faster modes have decayed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tandem.analysis.margin import delay_margin
from tandem.analysis.roots import rightmost_roots

__all__ = ["TRANSIENT_E_FOLDS", "Predicted", "predict"]

TRANSIENT_E_FOLDS = 5.0  # faster modes must have decayed e^5 relative to the slowest


@dataclass(frozen=True)
class Predicted:
    """What the analysis predicts for a design at delay τ.

    rightmost_root: the root with the largest real part (1/s; of a pair, the one with
    positive imaginary part); roots: the rightmost few, sorted by decreasing real part.
    """

    delay_s: float
    delay_margin_s: float  # math.inf when stable for every delay
    crossing_frequency_rad_s: float | None
    rightmost_root: complex
    roots: tuple[complex, ...]
    stable: bool
    transient_s: float  # when the faster modes have decayed (see `predict`)

    @property
    def period_s(self) -> float | None:
        """The rightmost root's period 2π/ω (s); None for a real root."""
        w = self.rightmost_root.imag
        return 2 * np.pi / w if w > 1e-12 else None


def predict(K: np.ndarray, delay_s: float) -> Predicted:
    """Margin, rightmost roots and stability of the delayed loop (13) with gain K (2, 4).

    transient_s: τ + 5 / gap, where gap is the distance in real part from the rightmost
    root to the next root that decays faster: by then the faster modes have shrunk e^5
    relative to the slowest (zero gap → no transient bound: 0).
    """
    from tandem.vehicles.joint import rfde_matrices

    A0, A1 = rfde_matrices(K)
    margin = delay_margin(A0, A1, method="exact")
    roots = tuple(r.root for r in rightmost_roots(A0, A1, delay_s, count=6))
    first = roots[0]
    slower = [r.real for r in roots if r.real < first.real - 1e-9]
    gap = first.real - slower[0] if slower else 0.0
    transient = delay_s + TRANSIENT_E_FOLDS / gap if gap > 0 else 0.0
    return Predicted(
        delay_s=float(delay_s),
        delay_margin_s=float(margin.delay_margin_s),
        crossing_frequency_rad_s=margin.crossing_frequency_rad_s,
        rightmost_root=complex(first.real, abs(first.imag)),
        roots=roots,
        stable=bool(delay_s < margin.delay_margin_s),
        transient_s=float(transient),
    )
