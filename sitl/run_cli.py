"""`tandem run` and `tandem scenarios`."""

from __future__ import annotations

import argparse

__all__ = ["register"]


def register(sub: argparse._SubParsersAction) -> None:
    """Add the run and scenarios subcommands."""
