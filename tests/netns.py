"""Network namespaces for integration tests: two hosts joined by an impaired link.

`TwoHosts` makes namespaces ``a`` and ``b`` (addresses A_IP and B_IP on one /24) joined
by a link that adds a one-way latency ``delay_s`` ± ``jitter_s`` (uniform) and drops each
packet with probability ``loss``, in both directions:

- **netem** where the kernel has sch_netem: one veth pair a ↔ b, a netem qdisc on each
  end (``tc qdisc add dev D root netem delay … loss …``; netem's jitter may reorder);
- **relay** where it refuses it ("Specified qdisc kind is unknown"): a ↔ m ↔ b, two veth
  pairs and, in namespace m, a userspace Ethernet bridge (`relay`, this file run as a
  script) that reads every frame of one side with a packet socket and writes it to the
  other after the latency, or drops it. It works on frames, so TCP sees real loss and
  real delay (retransmissions, its own RTT estimate); PACKET_VNET_HDR carries the
  kernel's checksum-offload and segmentation metadata across, so nothing is
  re-checksummed. Its jitter keeps each direction in order (a frame never leaves before
  the one before it: hold = max(delay ± jitter, the previous frame's release)).

`ping` measures the round-trip time across (ICMP echo from a raw socket: no `ping`
binary needed). `unavailable()` is the reason to skip: not root, no `ip`, or a kernel
that refuses network namespaces or veth.

Run as a script: ``python tests/netns.py relay IF1 IF2 --delay S --jitter S --loss P``
(the bridge; prints READY, then on SIGTERM its counts as JSON) or ``python tests/netns.py
ping HOST --count N`` (round-trip times in seconds as JSON).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import random
import re
import select
import shutil
import signal
import socket
import struct
import subprocess
import sys
import time
from collections import deque
from pathlib import Path

__all__ = ["A_IP", "B_IP", "TwoHosts", "link_counts", "ping_rtts", "radio_figures", "sh",
           "unavailable"]  # fmt: skip

A_IP, B_IP, PREFIX = "10.214.0.1", "10.214.0.2", 24
HERE = Path(__file__).resolve()
_COUNTER = itertools.count()

# packet sockets (linux/if_packet.h, linux/if_ether.h)
ETH_P_ALL, SOL_PACKET, PACKET_VNET_HDR, PACKET_OUTGOING = 0x0003, 263, 15, 4


def sh(*cmd: str, check: bool = True, timeout_s: float = 30.0) -> subprocess.CompletedProcess:
    """Run a command; RuntimeError with its stderr when it fails (check)."""
    p = subprocess.run(list(cmd), check=False, capture_output=True, text=True, timeout=timeout_s)
    if check and p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: {p.stderr.strip()}")
    return p


def unavailable() -> str | None:
    """Why namespaces cannot be made here (None: they can): root, `ip`, the kernel."""
    if os.geteuid() != 0:
        return "needs root to create network namespaces and veth pairs"
    if shutil.which("ip") is None:
        return "needs the `ip` command (iproute2)"
    tag = f"tnp{os.getpid() % 100000:05d}{next(_COUNTER) % 100:02d}"
    try:
        sh("ip", "netns", "add", tag)
        sh("ip", "-n", tag, "link", "add", "tvp0", "type", "veth", "peer", "name", "tvp1")
    except RuntimeError as exc:
        return f"the kernel refuses network namespaces or veth: {exc}"
    finally:
        sh("ip", "netns", "del", tag, check=False)
    return None


class TwoHosts:
    """Namespaces a and b joined by an impaired link (netem, else the userspace relay).

    delay_s, jitter_s: one-way latency and its uniform half-width (s), each direction;
    loss: probability a packet is dropped, each direction. `mode` says which ran:
    "netem" or "relay" ("netem" too for an unimpaired link: a plain veth pair).
    log_dir: where the relay's stderr goes. Everything is removed on exit.
    """

    def __init__(self, delay_s: float = 0.0, jitter_s: float = 0.0, loss: float = 0.0,
                 log_dir: Path | None = None, seed: int = 1) -> None:  # fmt: skip
        tag = f"{os.getpid() % 100000:05d}{next(_COUNTER) % 100:02d}"
        self.a, self.b, self.m = f"tna{tag}", f"tnb{tag}", f"tnm{tag}"
        self.tag = tag
        self.delay_s, self.jitter_s, self.loss, self.seed = delay_s, jitter_s, loss, seed
        self.log_dir = Path(log_dir) if log_dir is not None else None
        self.mode: str | None = None
        self.netem_error: str | None = None  # why netem was refused, if it was
        self.relay: subprocess.Popen | None = None
        self.relay_counts: dict | None = None

    # --- set up and tear down -------------------------------------------------------------

    def __enter__(self) -> TwoHosts:
        try:
            for ns in (self.a, self.b):
                sh("ip", "netns", "add", ns)
                self.ex(ns, "ip", "link", "set", "lo", "up")
            va, vb = f"tv{self.tag}a", f"tv{self.tag}b"
            self._veth(self.a, va, self.b, vb)
            self._address(self.a, va, A_IP)
            self._address(self.b, vb, B_IP)
            if self._netem([(self.a, va), (self.b, vb)]):
                self.mode = "netem"
            else:
                self.ex(self.a, "ip", "link", "del", va)  # the peer end goes with it
                self._relay_path()
                self.mode = "relay"
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.stop_relay()
        for ns in (self.a, self.b, self.m):  # a namespace takes its veth ends with it
            sh("ip", "netns", "del", ns, check=False)

    def _veth(self, ns1: str, dev1: str, ns2: str, dev2: str) -> None:
        sh("ip", "link", "add", dev1, "netns", ns1, "type", "veth", "peer", "name", dev2,
           "netns", ns2)  # fmt: skip

    def _address(self, ns: str, dev: str, ip: str) -> None:
        self.ex(ns, "ip", "addr", "add", f"{ip}/{PREFIX}", "dev", dev)
        self.ex(ns, "ip", "link", "set", dev, "up")

    def _netem(self, ends: list[tuple[str, str]]) -> bool:
        """netem on every end (True), or nothing and the kernel's refusal kept (False)."""
        if not (self.delay_s or self.jitter_s or self.loss):
            return True
        if shutil.which("tc") is None:
            self.netem_error = "no `tc` command"
            return False
        args = ["delay", f"{self.delay_s * 1e3:g}ms"]
        if self.jitter_s:
            args.append(f"{self.jitter_s * 1e3:g}ms")
        if self.loss:
            args += ["loss", f"{self.loss * 100:g}%"]
        try:
            for ns, dev in ends:
                self.ex(ns, "tc", "qdisc", "add", "dev", dev, "root", "netem", *args)
        except RuntimeError as exc:
            self.netem_error = str(exc).rsplit(": ", 1)[-1]
            for ns, dev in ends:
                self.ex(ns, "tc", "qdisc", "del", "dev", dev, "root", check=False)
            return False
        return True

    def _relay_path(self) -> None:
        sh("ip", "netns", "add", self.m)
        ma, mb = f"tv{self.tag}c", f"tv{self.tag}d"
        va, vb = f"tv{self.tag}a", f"tv{self.tag}b"
        self._veth(self.a, va, self.m, ma)
        self._veth(self.b, vb, self.m, mb)
        self._address(self.a, va, A_IP)
        self._address(self.b, vb, B_IP)
        for dev in (ma, mb):
            self.ex(self.m, "ip", "link", "set", dev, "promisc", "on", "up")
        cmd = [sys.executable, str(HERE), "relay", ma, mb, "--delay", repr(self.delay_s),
               "--jitter", repr(self.jitter_s), "--loss", repr(self.loss),
               "--seed", str(self.seed)]  # fmt: skip
        err = open(self.log_dir / "relay.log", "w") if self.log_dir else subprocess.DEVNULL  # noqa: SIM115
        try:
            self.relay = subprocess.Popen(["ip", "netns", "exec", self.m, *cmd],
                                          stdout=subprocess.PIPE, stderr=err, text=True,
                                          start_new_session=True)  # fmt: skip
        finally:
            if err is not subprocess.DEVNULL:
                err.close()
        line = self.relay.stdout.readline().strip()
        if line != "READY":
            raise RuntimeError(f"the relay did not start: {line!r}")

    def stop_relay(self) -> dict | None:
        """End the relay (SIGTERM) and keep its counts (None without a relay)."""
        p, self.relay = self.relay, None
        if p is not None:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            try:
                out = p.communicate(timeout=10)[0]
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                out = p.communicate()[0]
            lines = [x for x in out.splitlines() if x.startswith("{")]
            self.relay_counts = json.loads(lines[-1]) if lines else None
        return self.relay_counts

    # --- use ------------------------------------------------------------------------------

    def ex(self, ns: str, *cmd: str, check: bool = True) -> subprocess.CompletedProcess:
        """Run a command in namespace ns."""
        return sh("ip", "netns", "exec", ns, *cmd, check=check)

    def popen(self, ns: str, cmd: list[str], log_path: Path,
              stdout=subprocess.DEVNULL, env: dict | None = None) -> subprocess.Popen:  # fmt: skip
        """Start cmd in namespace ns in its own process group, stderr to log_path (env:
        variables added to ours)."""
        env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
        with open(log_path, "w") as err:
            return subprocess.Popen(["ip", "netns", "exec", ns, *cmd], stdout=stdout,
                                    stderr=err, text=True, start_new_session=True,
                                    env=env)  # fmt: skip

    def ping(self, count: int = 20, interval_s: float = 0.05) -> list[float]:
        """Round-trip times (s) of ICMP echoes from b to a across the link (lost ones left
        out). One echo goes first and is not counted: it waits for ARP."""
        p = self.ex(self.b, sys.executable, str(HERE), "ping", A_IP, "--count",
                    str(count + 1), "--interval", repr(interval_s))  # fmt: skip
        return json.loads(p.stdout)[1:]

    def run_sitl(self, opts, out: Path, timeout_s: float,
                 radio_lead_s: float | None = None) -> dict[str, int]:  # fmt: skip
        """The SITL processes of `tandem.sitl.deploy.process_table` split as the two-host
        recipe does: the radio (hosting the Zenoh router on opts.endpoint, which must be
        on A_IP), the recorder, quad-sim and quad-ctrl in a; ugv-sim and ugv-ctrl in b.
        radio_lead_s: the radio's release lead ($TANDEM_RADIO_LEAD_S; None: its default).
        Waits for the recorder (at most timeout_s, else TimeoutError after ending them
        all), then for the rest; returns each process' exit status. stderr of each in
        out/NAME.log."""
        from tandem.sitl.deploy.process_table import process_table

        specs = process_table(opts, out, embedded_router=True, force=True)
        where = {"ugv-sim": self.b, "ugv-ctrl": self.b}
        procs: dict[str, subprocess.Popen] = {}
        late = None
        try:
            for spec in specs:
                env = None
                if spec.name == "radio" and radio_lead_s is not None:
                    env = {"TANDEM_RADIO_LEAD_S": repr(radio_lead_s)}
                procs[spec.name] = self.popen(where.get(spec.name, self.a), spec.command(),
                                              out / f"{spec.name}.log", env=env)  # fmt: skip
            for name in ("recorder", *(n for n in procs if n != "recorder")):
                late = name
                procs[name].wait(timeout=timeout_s if name == "recorder" else 30)
            late = None
        except subprocess.TimeoutExpired:
            pass
        finally:
            from tests.conftest import reap  # (lazy: this file also runs as a script)

            reap(procs)
        if late is not None:
            raise TimeoutError(f"{late} still running after the run's time: see {out}/*.log")
        return {name: p.returncode for name, p in procs.items()}

    def describe(self) -> str:
        """Which impairment ran, in one line."""
        asked = (f"{self.delay_s * 1e3:g} ms ± {self.jitter_s * 1e3:g} ms one way, loss "
                 f"{self.loss:g}")  # fmt: skip
        if self.mode == "relay":
            return (f"{asked}: userspace relay in namespace {self.m} (the kernel refused "
                    f"netem: {self.netem_error})")  # fmt: skip
        return f"{asked}: tc netem on both veth ends"


def link_counts(hosts: TwoHosts) -> dict:
    """What the link did, before teardown: the relay's counts (it is stopped), or each
    netem qdisc's sent and dropped packets (`tc -s qdisc`)."""
    if hosts.mode == "relay":
        return hosts.stop_relay() or {}
    out = {}
    for ns in (hosts.a, hosts.b):
        text = hosts.ex(ns, "tc", "-s", "qdisc", "show", check=False).stdout
        m = re.search(r"qdisc netem .*?Sent \d+ bytes (\d+) pkt \(dropped (\d+)", text, re.S)
        if m:
            out[ns] = {"sent": int(m.group(1)), "dropped": int(m.group(2))}
    return out


def radio_figures(run_dir: Path) -> dict:
    """The radio figures of a run (run_dir/run.mcap and summary.json):

    steps: control steps at t ≥ τ; rows: /radio rows (steps that used a peer sample);
    err_q2u_s / err_u2q_s: max |used − stamp − τ| over the /radio rows of each direction
    (s: the realized delay error; the controller uses a sample at its control step, so it
    is a whole number of control periods); late_steps_q2u / _u2q: steps that used an
    older sample than the one stamped t − τ (`tandem.analysis.radio_stats`); link_late_q2u
    / _u2q: samples the radio got after their due time (/radio/link status 1);
    radio_counts, real_time_factor, ended_by, completed: the summary's.
    """
    import numpy as np

    from tandem.analysis.logformat.reader import read_log
    from tandem.analysis.radio_stats import check_radio

    summary = json.loads((run_dir / "summary.json").read_text())
    tau, dtc = summary["delay_s"], summary["control_dt_s"]
    rows = read_log(run_dir / "run.mcap").rows
    radio = rows["/radio"]
    rc = check_radio(rows, tau, dtc)
    link = rows.get("/radio/link", np.empty((0, 5)))

    def err(col: int) -> float | None:
        return float(np.max(np.abs(radio[:, col] - tau))) if radio.shape[0] else None

    return {
        "tau_s": tau, "steps": rc.expected_steps, "rows": int(radio.shape[0]),
        "err_q2u_s": err(2), "err_u2q_s": err(4),
        "late_steps_q2u": rc.q2u.late, "late_steps_u2q": rc.u2q.late,
        "max_delay_q2u_s": rc.q2u.max_s, "max_delay_u2q_s": rc.u2q.max_s,
        "link_late_q2u": int(np.count_nonzero((link[:, 1] == 0) & (link[:, 4] == 1))),
        "link_late_u2q": int(np.count_nonzero((link[:, 1] == 1) & (link[:, 4] == 1))),
        "link_carried": int(link.shape[0]),
        "radio_counts": summary.get("radio_counts"), "ended_by": summary.get("ended_by"),
        "real_time_factor": summary.get("real_time_factor"),
        "completed": summary.get("completed"),
    }  # fmt: skip


# --- the userspace relay and ping (run in a namespace as a script) -------------------------


def _checksum(data: bytes) -> int:
    if len(data) % 2:
        data += b"\0"
    s = sum(struct.unpack(f"!{len(data) // 2}H", data))
    while s >> 16:
        s = (s & 0xFFFF) + (s >> 16)
    return ~s & 0xFFFF


def ping_rtts(host: str, count: int, interval_s: float, timeout_s: float = 2.0) -> list[float]:
    """ICMP echo round-trip times to host (s), from a raw socket (root); lost ones omitted."""
    ident = os.getpid() & 0xFFFF
    out = []
    with socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_ICMP) as s:
        for seq in range(count):
            body = struct.pack("!d", time.monotonic()) + b"tandem-netns" * 4
            hdr = struct.pack("!BBHHH", 8, 0, 0, ident, seq)
            pkt = struct.pack("!BBHHH", 8, 0, _checksum(hdr + body), ident, seq) + body
            t0 = time.monotonic()
            s.sendto(pkt, (host, 0))
            deadline = t0 + timeout_s
            while (left := deadline - time.monotonic()) > 0:
                r, _, _ = select.select([s], [], [], left)
                if not r:
                    break
                data = s.recv(2048)
                ihl = (data[0] & 0x0F) * 4
                typ, _, _, rid, rseq = struct.unpack("!BBHHH", data[ihl : ihl + 8])
                if typ == 0 and rid == ident and rseq == seq:
                    out.append(time.monotonic() - t0)
                    break
            time.sleep(max(0.0, interval_s - (time.monotonic() - t0)))
    return out


def relay(if1: str, if2: str, delay_s: float, jitter_s: float, loss: float, seed: int) -> dict:
    """Bridge two interfaces: every frame received on one is sent on the other after
    delay_s ± jitter_s (uniform; in order per direction), or dropped with probability
    loss. Runs until SIGTERM; returns the counts."""
    socks = []
    for dev in (if1, if2):
        s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
        s.setsockopt(SOL_PACKET, PACKET_VNET_HDR, 1)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        s.bind((dev, 0))
        s.setblocking(False)
        socks.append(s)
    rng = random.Random(seed)
    queues: list[deque] = [deque(), deque()]  # by direction: (release time, frame)
    last = [0.0, 0.0]
    c = {"frames": [0, 0], "dropped": [0, 0], "send_errors": [0, 0], "hold_min_s": None,
         "hold_max_s": None, "late_max_s": 0.0}  # fmt: skip
    holds: list[float] = []
    stop: list[int] = []
    signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
    print("READY", flush=True)
    while not stop:
        now = time.monotonic()
        nxt = min((q[0][0] for q in queues if q), default=now + 0.2)
        try:
            ready, _, _ = select.select(socks, [], [], max(0.0, min(nxt - now, 0.2)))
        except InterruptedError:
            continue
        for d, s in enumerate(socks):
            if s not in ready:
                continue
            while True:
                try:
                    data, addr = s.recvfrom(1 << 18)
                except BlockingIOError:
                    break
                if addr[2] == PACKET_OUTGOING:
                    continue
                c["frames"][d] += 1
                if loss and rng.random() < loss:
                    c["dropped"][d] += 1
                    continue
                t = time.monotonic()
                hold = delay_s + (rng.uniform(-jitter_s, jitter_s) if jitter_s else 0.0)
                release = max(t + hold, last[d])
                last[d] = release
                holds.append(release - t)
                queues[d].append((release, data))
        now = time.monotonic()
        for d, q in enumerate(queues):
            while q and q[0][0] <= now:
                release, data = q.popleft()
                c["late_max_s"] = max(c["late_max_s"], now - release)
                try:
                    socks[1 - d].send(data)
                except OSError:
                    c["send_errors"][d] += 1
        if len(holds) > 100_000:
            holds = [min(holds), max(holds)]
    if holds:
        c["hold_min_s"], c["hold_max_s"] = min(holds), max(holds)
    for s in socks:
        s.close()
    return c


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tests/netns.py")
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("relay", help="bridge IF1 and IF2 with latency, jitter and loss")
    r.add_argument("if1")
    r.add_argument("if2")
    r.add_argument("--delay", type=float, default=0.0, help="one-way latency (s)")
    r.add_argument("--jitter", type=float, default=0.0, help="uniform half-width (s)")
    r.add_argument("--loss", type=float, default=0.0, help="drop probability per frame")
    r.add_argument("--seed", type=int, default=1)
    g = sub.add_parser("ping", help="ICMP echo round-trip times (s) as JSON")
    g.add_argument("host")
    g.add_argument("--count", type=int, default=20)
    g.add_argument("--interval", type=float, default=0.05, help="s between echoes")
    a = p.parse_args(argv)
    if a.cmd == "relay":
        print(json.dumps(relay(a.if1, a.if2, a.delay, a.jitter, a.loss, a.seed)), flush=True)
    else:
        print(json.dumps(ping_rtts(a.host, a.count, a.interval)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
