"""`tandem check`, `tandem log info/export`, `tandem sweep` (to be written)."""

from __future__ import annotations

import argparse

__all__ = ["register"]


def register(sub: argparse._SubParsersAction) -> None:
    """Add the log-analysis subcommands."""
