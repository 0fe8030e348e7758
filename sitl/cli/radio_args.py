"""Radio impairment options (`tandem radio`, `tandem run`): they replace the scenario's
`[radio]` table, key by key (an option not given keeps the scenario's value)."""

from __future__ import annotations

import argparse
import dataclasses

from tandem.comms.radio import Impairments
from tandem.sitl.scenario import ScenarioError

__all__ = ["add_radio_arguments", "radio_override", "radio_with"]


def _outage(text: str) -> tuple[float, float]:
    try:
        start, length = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START_S:LENGTH_S, got {text!r}") from None
    return start, length


def add_radio_arguments(p: argparse.ArgumentParser) -> None:
    """--loss, --jitter and --outage (sim time; every engine, seeded by the run's seed)."""
    g = p.add_argument_group("radio impairments (replace the scenario's [radio] values)")
    g.add_argument("--loss", type=float, metavar="P",
                   help="probability that a sample is dropped, in [0, 1)")  # fmt: skip
    g.add_argument("--jitter", type=float, metavar="S",
                   help="extra latency uniform in [0, S] s; late beyond τ")  # fmt: skip
    g.add_argument("--outage", type=_outage, action="append", metavar="START:LENGTH",
                   help="lose every sample stamped in [START, START + LENGTH) s "
                   "(repeatable)")  # fmt: skip


def radio_override(args: argparse.Namespace, base: Impairments) -> Impairments | None:
    """The impairments the options ask for over `base` (None: no option given).

    Raises ScenarioError naming the bad value (exit 2, one line).
    """
    outages = getattr(args, "outage", None)
    return radio_with(base, getattr(args, "loss", None), getattr(args, "jitter", None),
                      tuple(outages) if outages else None)  # fmt: skip


def radio_with(
    base: Impairments,
    loss: float | None,
    jitter_s: float | None,
    outages: tuple[tuple[float, float], ...] | None,
) -> Impairments | None:
    """`base` with the values given (None: kept); None when none is given.

    Raises ScenarioError naming the bad value (exit 2, one line).
    """
    changes = {k: v for k, v in (("loss", loss), ("jitter_s", jitter_s), ("outages", outages))
               if v is not None}  # fmt: skip
    if not changes:
        return None
    try:
        return dataclasses.replace(base, **changes)
    except ValueError as exc:
        raise ScenarioError(f"--loss/--jitter/--outage: {exc}") from None
