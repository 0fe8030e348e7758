"""The SITL processes as `tandem` subcommands (what `tandem run` and docker compose start)."""

from __future__ import annotations

import argparse
from pathlib import Path

from tandem.sitl.cli.main import CliError
from tandem.sitl.procs.options import add_common_arguments, options_from_args

__all__ = ["register"]

_HELP = {
    "radio": "the Zenoh radio emulator (constant delay τ each way)",
    "recorder": "record every process's rows into one MCAP file",
    "quad-sim": "the quadrotor simulator (MAVLink vehicle)",
    "ugv-sim": "the UGV simulator (MAVLink vehicle)",
    "quad-ctrl": "the quadrotor's onboard controller",
    "ugv-ctrl": "the UGV's onboard controller",
}


def register(sub: argparse._SubParsersAction) -> None:
    """Add one subcommand per SITL process."""
    for name, text in _HELP.items():
        p = sub.add_parser(name, help=text, description=text)
        add_common_arguments(p)
        if name == "radio":
            p.add_argument(
                "--listen",
                metavar="ENDPOINT",
                help="host the Zenoh endpoint here (router mode; embedded default)",
            )
            p.add_argument(
                "--release-lead",
                type=float,
                metavar="S",
                help="real time: pass each sample on S before stamp + τ (0 ≤ S ≤ τ; the "
                "receiver still uses it at stamp + τ): cover the one-way network latency "
                "to a controller on another host (default: $TANDEM_RADIO_LEAD_S, else 0.02)",
            )
        if name == "recorder":
            p.add_argument("--out", type=Path, required=True, help="output folder")
            p.add_argument("--force", action="store_true", help="overwrite an existing log")
            p.add_argument(
                "--foxglove",
                metavar="HOST:PORT",
                help="serve the run live over the Foxglove WebSocket protocol here "
                "(an IPv6 host in brackets: [::1]:8765)",
            )
        p.set_defaults(func=_main, process=name)


def _main(args: argparse.Namespace) -> int:
    import os

    prof_dir = os.environ.get("TANDEM_PROFILE_DIR")  # benchmarks: one cProfile per process
    if prof_dir:
        import cProfile

        prof = cProfile.Profile()
        try:
            return prof.runcall(_run, args)
        finally:
            prof.dump_stats(os.path.join(prof_dir, f"{args.process}.prof"))
    return _run(args)


def _run(args: argparse.Namespace) -> int:
    opts = options_from_args(args)
    name = args.process
    if opts.realtime:  # before any thread starts: they inherit the policy
        _claim_realtime(name)
    if name == "radio":
        from tandem.sitl.procs.radio import radio_main, release_lead_s

        try:
            lead_s = release_lead_s(args.release_lead, opts.resolve().delay_s)
        except ValueError as exc:
            raise CliError(str(exc)) from None
        # impairments: opts (common arguments)
        return radio_main(opts, args.listen, None, lead_s=lead_s)
    if name == "recorder":
        from tandem.sitl.procs.recorder import recorder_main

        return recorder_main(opts, args.out, args.force, foxglove=args.foxglove)
    from tandem.sitl.procs import controller, sims

    return {
        "quad-sim": sims.quad_sim_main,
        "ugv-sim": sims.ugv_sim_main,
        "quad-ctrl": controller.quad_ctrl_main,
        "ugv-ctrl": controller.ugv_ctrl_main,
    }[name](opts)


def _claim_realtime(name: str) -> None:
    """SCHED_FIFO for a real-time run's process (tandem.sitl.procs.priority), or one line."""
    import logging

    from tandem.sitl.procs.priority import claim_realtime, rt_priority

    try:
        priority = rt_priority()
        if name == "recorder" and priority > 1:  # the vehicles and the radio preempt it
            priority -= 1
        why = claim_realtime(priority)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if why:
        logging.getLogger(__name__).warning("%s: %s", name, why)
