"""Acceptance figure (issue 10): 100k random and forged datagrams on every UDP port of a
lockstep run leave its trajectory bit-identical to an undisturbed run of the same seed.

Run by hand:  python tests/benchmarks/flood.py [--datagrams N] [--duration S] [--seed N]
(defaults: 100 000 datagrams, the whole 120 s seed-delay-1s, its seed). Runs the
scenario once undisturbed (default options), then once with explicit ports and run id
while a sender floods every UDP socket of the run's vehicle processes (found in /proc
from the launcher down: the two sim links, the sims' two GCS endpoints, the two
controllers' ephemeral ports) with the datagrams of tests/test_link_interference.py
(random bytes, truncated frames, forged states, answers and heartbeats with the right
and wrong ids), from the moment the links are up until N are sent or the run ends.
Prints the datagrams sent per port; what each port's owner dropped, from its done
message (link counters: foreign address/ids, bad, stale, duplicates, future; GCS
endpoint: bad, foreign, ignored, and how many it read at all), the last /mavlink row
of the log, the kernel's drops of each socket (/proc/net/udp, sampled while it is
open), and summary.json's radio counts and per-port drops; and whether /quad/state and
/ugv/state are identical. Exit 0 if identical and N were sent, 1 otherwise. Not collected
by pytest.

`--realtime`: the same flood on a real-time run (no quiet run: real-time trajectories are
not reproducible); exit 0 if the run completed (summary `completed`) and N were sent.
"""

from __future__ import annotations

import argparse
import json
import random
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository: tests.*

from tests.conftest import udp_ports
from tests.test_fault_injection import VEHICLES, Net, Watch, started
from tests.test_link_interference import _junk

LO = "127.0.0.1"


class Sender(threading.Thread):
    """Floods every UDP port of the run's vehicle processes; counts per port."""

    def __init__(self, run, total: int) -> None:
        super().__init__(daemon=True)
        self.run_, self.total = run, total
        self.stop = threading.Event()
        self.sent: dict[int, int] = {}
        self.owner: dict[int, str] = {}  # port -> process
        self.kernel_drops: dict[int, int] = {}  # port -> the socket's drops, last seen
        self.t_first = self.t_last = 0.0

    def scan(self) -> None:
        for role, (pid, _) in self.run_.children().items():
            if role in VEHICLES:
                for port, drops in udp_ports([pid]).items():
                    self.owner.setdefault(port, role)
                    self.sent.setdefault(port, 0)
                    self.kernel_drops[port] = max(drops, self.kernel_drops.get(port, 0))

    def run(self) -> None:
        rng = random.Random(7)
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        last_scan = 0.0
        self.t_first = time.monotonic()
        while not self.stop.is_set() and sum(self.sent.values()) < self.total:
            if time.monotonic() - last_scan > 0.1:
                self.scan()
                last_scan = time.monotonic()
            for port in sorted(self.sent):
                for data in _junk(rng):
                    try:
                        s.sendto(data, (LO, port))
                        self.sent[port] += 1
                    except OSError:
                        pass
            time.sleep(0.002)
        self.t_last = time.monotonic()
        s.close()
        while not self.stop.is_set():  # keep sampling the kernel's drops until the end
            self.scan()
            time.sleep(0.1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--datagrams", type=int, default=100_000)
    ap.add_argument("--duration", type=float, default=None, help="sim seconds (default 120)")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--realtime", action="store_true", help="flood a real-time run")
    args = ap.parse_args()
    extra = [] if args.seed is None else ["--seed", str(args.seed)]
    if args.realtime:
        extra.append("--realtime")
    duration = 120.0 if args.duration is None else args.duration
    tmp = Path(tempfile.mkdtemp(prefix="tandem-flood-"))

    t0 = time.monotonic()
    quiet = None
    if not args.realtime:
        with started(tmp / "quiet", *extra, duration_s=duration) as quiet:
            if quiet.finish(600) != 0:
                print(quiet.stderr()[-3000:], file=sys.stderr)
                return 1
    quiet_wall = time.monotonic() - t0

    net = Net.free()
    t0 = time.monotonic()
    with started(tmp / "flooded", *extra, *net.args(), duration_s=duration) as run, \
            Watch(net) as w:  # fmt: skip
        w.wait_sim_time(0.5, run)
        sender = Sender(run, args.datagrams)
        sender.scan()
        sender.start()
        code = run.finish(900)
        if code == 0:
            w.wait(lambda: len(w.done) >= 6, "every done message", run, 10)
        sender.stop.set()
        sender.join(5)
        done = dict(w.done)
    flood_wall = time.monotonic() - t0
    if code != 0:
        print(run.stderr()[-3000:], file=sys.stderr)
        return 1

    b = run.rows()
    if quiet is not None:
        a = quiet.rows()
        same = {t: a[t].shape == b[t].shape and a[t].tobytes() == b[t].tobytes()
                for t in ("/quad/state", "/ugv/state")}  # fmt: skip
    else:  # real time: the run must complete; steps are not reproducible
        same = {"completed": run.summary().get("completed") is True}
    total = sum(sender.sent.values())
    span = sender.t_last - sender.t_first
    print(f"scenario {run.summary()['scenario']} {duration:g} s, seed {run.summary()['seed']}: "
          f"quiet run {quiet_wall:.1f} s wall, flooded run {flood_wall:.1f} s wall")  # fmt: skip
    print(f"sent {total} datagrams to {len(sender.sent)} ports in {span:.1f} s "
          f"({total / max(span, 1e-9):.0f}/s)")  # fmt: skip
    mav = b["/mavlink"]  # t, process, tx, rx, rx_bad, rx_stale, rx_foreign
    code_of = {"quad-sim": 1, "ugv-sim": 2, "quad-ctrl": 3, "ugv-ctrl": 4}
    sims = {"quad-sim": net.quad, "ugv-sim": net.ugv}
    for port in sorted(sender.sent):
        role = sender.owner[port]
        info = done.get(role, {})
        if role in sims and port != sims[role]:
            kind, c = "GCS endpoint", info.get("gcs", {})
            keep = ("rx_datagrams", "rx_bad", "rx_foreign", "rx_ignored", "rx_messages")
        else:
            kind, c = "vehicle link", info.get("counters", {})
            keep = ("rx_foreign_addr", "rx_foreign_id", "rx_bad", "rx_stale", "rx_dup",
                    "rx_future", "rx_other", "tx_resend")  # fmt: skip
        print(f"  port {port:5d} {role:9s} {kind:12s} sent {sender.sent[port]:6d}  "
              f"kernel drops {sender.kernel_drops.get(port, 0):6d}  "
              + "  ".join(f"{k} {c.get(k, 0)}" for k in keep))  # fmt: skip
    for role, n in code_of.items():
        rows = mav[mav[:, 1] == n]
        if len(rows):
            r = rows[-1]
            print(f"  /mavlink last row {role:9s} t {r[0]:g} s: tx {r[2]:.0f} rx {r[3]:.0f} "
                  f"rx_bad {r[4]:.0f} rx_stale {r[5]:.0f} rx_foreign {r[6]:.0f}")  # fmt: skip
    for key in ("radio_counts", "port_drops"):  # port_drops: summaries from 53e66cf on
        if key in run.summary():
            print(f"  summary.json {key} {json.dumps(run.summary()[key])}")
    for topic, ok in same.items():
        if topic == "completed":
            s = run.summary()
            print(f"real-time run completed: {ok} (ended_by {s.get('ended_by')}, "
                  f"{b['/quad/state'].shape[0]} /quad/state rows)")  # fmt: skip
        else:
            print(f"{topic}: {'identical' if ok else 'DIFFERENT'} ({b[topic].shape[0]} rows)")
    print(f"logs in {tmp}")
    return 0 if all(same.values()) and total >= args.datagrams else 1


if __name__ == "__main__":
    sys.exit(main())
