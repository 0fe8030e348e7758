"""How numbers read in human output (tables of the CLI and the HTML report)."""

from __future__ import annotations

import math
from collections.abc import Iterable

__all__ = ["fmt_list", "fmt_value"]


def fmt_value(v: object) -> str:
    """A short text for a value: — for None, yes/no, 6 significant digits, ∞, a+bj.

    A complex number reads as Python writes it (and `complex()` reads it back): -1+2j,
    or its real part alone when the imaginary part is zero.
    """
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, complex):
        return fmt_value(v.real) if v.imag == 0.0 else f"{v.real:.6g}{v.imag:+.6g}j"
    if isinstance(v, float):
        return "∞" if math.isinf(v) else f"{v:.6g}"
    return str(v)


def fmt_list(values: Iterable[object]) -> str:
    """`fmt_value` of each value, comma-separated."""
    return ", ".join(fmt_value(v) for v in values)
