"""How numbers read in human output (tables of the CLI and the HTML report)."""

from __future__ import annotations

import math

__all__ = ["fmt_value"]


def fmt_value(v) -> str:
    """A short text for a value: — for None, yes/no, 6 significant digits, ∞, a + bj."""
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, complex):
        return f"{v.real:.6g} {'+' if v.imag >= 0 else '−'} {abs(v.imag):.6g}j"
    if isinstance(v, float):
        return "∞" if math.isinf(v) else f"{v:.6g}"
    return str(v)
