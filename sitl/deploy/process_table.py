"""The one table of the SITL processes: what `tandem run` starts, and docker compose too.

Each row is a `tandem` subcommand with its arguments, the processes it needs
started (and ready) before it, and whether it ends by itself with the run.
`tandem run` starts the rows in order on loopback; `docker/docker-compose.yml` is
checked against this table.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from tandem.sitl.procs.options import SitlOptions

__all__ = ["ProcessSpec", "process_table"]


@dataclass(frozen=True)
class ProcessSpec:
    """One SITL process."""

    name: str  # also the tandem subcommand
    args: tuple[str, ...]  # after `tandem <name>`
    depends_on: tuple[str, ...]  # started and ready before this one
    role: str  # what it is, for humans

    def command(self) -> list[str]:
        """The command line that starts it with this Python."""
        return [sys.executable, "-m", "tandem.sitl.cli", self.name, *self.args]


def process_table(
    opts: SitlOptions,
    out_dir: Path,
    embedded_router: bool = True,
    force: bool = False,
    foxglove: str | None = None,
) -> list[ProcessSpec]:
    """The processes of a run, in start order.

    embedded_router: the radio hosts the Zenoh endpoint (the default of `tandem run`);
    False when a separate Zenoh router runs (docker compose).
    foxglove: HOST:PORT of the recorder's live view (`tandem recorder --foxglove`), if any.
    """
    common = tuple(opts.as_args())
    radio_args = common + (("--listen", opts.endpoint) if embedded_router else ())
    rec_args = (
        *common, "--out", str(out_dir), *(("--force",) if force else ()),
        *(("--foxglove", foxglove) if foxglove else ()),
    )  # fmt: skip
    return [
        ProcessSpec("radio", radio_args, (), "Zenoh radio: constant delay τ each way"),
        ProcessSpec("recorder", rec_args, ("radio",), "writes run.mcap and summary.json"),
        ProcessSpec("quad-sim", common, ("radio", "recorder"), "quadrotor plant, MAVLink vehicle"),
        ProcessSpec("ugv-sim", common, ("radio", "recorder"), "UGV plant, MAVLink vehicle"),
        ProcessSpec(
            "quad-ctrl", common, ("radio", "recorder", "quad-sim"), "quadrotor onboard controller"
        ),
        ProcessSpec("ugv-ctrl", common, ("radio", "recorder", "ugv-sim"), "UGV onboard controller"),
    ]
