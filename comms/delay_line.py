"""The exact delay buffer: a sample pushed at step k is due at step k + N.

Used by the in-process engine as the radio (τ = N control steps, exact), and by
the controllers' own histories. Pure bookkeeping, no clocks.
"""

from __future__ import annotations

from collections import deque
from typing import Any

__all__ = ["DelayLine"]


class DelayLine:
    """FIFO of the last N samples; `due()` is the one pushed N pushes ago."""

    def __init__(self, steps: int) -> None:
        if steps < 1:
            raise ValueError(f"delay line needs at least one step, got {steps}")
        self.steps = steps
        self._buf: deque = deque(maxlen=steps)

    def due(self) -> Any | None:
        """The sample pushed exactly `steps` pushes ago (None while fewer were pushed)."""
        return self._buf[0] if len(self._buf) == self.steps else None

    def push(self, sample: Any) -> None:
        """Add this step's sample (evicting the one that was due)."""
        self._buf.append(sample)
