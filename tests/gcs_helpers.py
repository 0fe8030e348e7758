"""Test helpers for ground-station tests: a raw MAVLink 2 ground station on a real UDP
socket (one address per system id: `mavutil`'s udpin answers only the last sender) and
a `tandem run` started in its own process group with free loopback ports."""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

from tests.conftest import free_tcp_port, free_udp_ports

__all__ = ["RawGroundStation", "TandemRun", "mavlink2", "reading_in_background"]

REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32


class RawGroundStation:
    """A ground station: a UDP socket bound where the sims send (`--gcs`), its own
    MAVLink 2 parser (system 255, component 190), and every message it received."""

    def __init__(self, port: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.mav.robust_parsing = True
        self.address: dict[int, tuple[str, int]] = {}  # sysid -> its GCS port
        self.received: list[tuple[float, mavlink2.MAVLink_message]] = []  # (monotonic, msg)

    def send(self, sysid: int, msg: mavlink2.MAVLink_message) -> None:
        """Send msg to the vehicle sysid (whose address must be known: `wait_for`)."""
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.sock.sendto(buf, self.address[sysid])

    def read(self, timeout_s: float = 0.05) -> list[mavlink2.MAVLink_message]:
        """Whatever arrives within timeout_s (all of it is also kept in `received`)."""
        out = []
        select.select([self.sock], [], [], timeout_s)
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except BlockingIOError:
                return out
            for msg in self.mav.parse_buffer(data) or []:
                if msg.get_type() == "BAD_DATA":
                    continue
                self.address[msg.get_srcSystem()] = addr
                self.received.append((time.monotonic(), msg))
                out.append(msg)

    def wait_for(
        self, done: Callable[[mavlink2.MAVLink_message], bool], timeout_s: float = 15.0
    ) -> mavlink2.MAVLink_message:
        """The first message for which done(msg) holds; AssertionError after timeout_s."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for msg in self.read():
                if done(msg):
                    return msg
        raise AssertionError(f"no matching message within {timeout_s:g} s")

    def all_params(
        self, sysid: int, timeout_s: float = 15.0
    ) -> dict[str, mavlink2.MAVLink_message]:
        """PARAM_REQUEST_LIST to sysid; its PARAM_VALUEs by name once param_count arrived."""
        self.send(sysid, self.mav.param_request_list_encode(sysid, 1))
        got: dict[str, mavlink2.MAVLink_message] = {}

        def complete(m) -> bool:
            if m.get_type() == "PARAM_VALUE" and m.get_srcSystem() == sysid:
                got[m.param_id] = m
                return len(got) == m.param_count
            return False

        self.wait_for(complete, timeout_s)
        return got

    def param_set(
        self, sysid: int, name: str, value: float, timeout_s: float = 10.0,
        param_type: int = REAL32,
    ) -> tuple[mavlink2.MAVLink_message, list[str]]:  # fmt: skip
        """PARAM_SET; (the PARAM_VALUE answer, the STATUSTEXTs received up to it and 0.5 s
        after, joined by chunk)."""
        start = len(self.received)
        self.send(sysid, self.mav.param_set_encode(sysid, 1, name.encode(), value, param_type))
        answer = self.wait_for(
            lambda m: m.get_type() == "PARAM_VALUE" and m.get_srcSystem() == sysid
            and m.param_id == name, timeout_s,
        )  # fmt: skip
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            self.read()
        return answer, self.statustexts(sysid, start)

    def statustexts_within(self, sysid: int, start: int, timeout_s: float) -> list[str]:
        """The STATUSTEXTs of sysid received since index `start`, once one arrived and 0.5 s
        more passed (or after timeout_s)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not self.statustexts(sysid, start):
            self.read()
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            self.read()
        return self.statustexts(sysid, start)

    def statustexts(self, sysid: int, start: int = 0) -> list[str]:
        """The STATUSTEXTs of sysid received since index `start`, chunks joined."""
        texts: dict[int, str] = {}
        order = []
        for _, m in self.received[start:]:
            if m.get_type() == "STATUSTEXT" and m.get_srcSystem() == sysid:
                key = m.id if m.id else -len(order) - 1
                if key not in texts:
                    texts[key] = ""
                    order.append(key)
                texts[key] += m.text
        return [texts[k] for k in order]

    def command(self, sysid: int, command: int, param1: float = 0.0) -> mavlink2.MAVLink_message:
        """COMMAND_LONG to sysid; its COMMAND_ACK."""
        self.send(sysid, self.mav.command_long_encode(sysid, 1, command, 0, param1,
                                                      0, 0, 0, 0, 0, 0))  # fmt: skip
        return self.wait_for(lambda m: m.get_type() == "COMMAND_ACK"
                             and m.get_srcSystem() == sysid and m.command == command)  # fmt: skip

    def close(self) -> None:
        self.sock.close()


class TandemRun:
    """`tandem run SCENARIO ARGS` (SITL) in its own process group, on free loopback ports,
    sending ground-station traffic to `gcs_port` (`env`: variables added to the run's
    environment); `finish()` waits and returns the JSON summary; `close()` kills the group
    if it still runs."""

    def __init__(self, out: Path, scenario: str, *extra: str, gcs_port: int,
                 cwd: Path | None = None, env: dict[str, str] | None = None) -> None:  # fmt: skip
        q, u = free_udp_ports(2)
        self.out = out
        self.cmd = [
            sys.executable, "-m", "tandem.sitl.cli", "run", scenario, "--out", str(out),
            "--quiet", "--json", "--force", "--zenoh", f"tcp/127.0.0.1:{free_tcp_port()}",
            "--ports", f"{q},{u}", "--gcs", f"127.0.0.1:{gcs_port}", *extra,
        ]  # fmt: skip
        run_env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, start_new_session=True, cwd=cwd,
                                     env=run_env)  # fmt: skip

    def finish(self, timeout_s: float = 120.0) -> dict:
        out, err = self.proc.communicate(timeout=timeout_s)
        assert self.proc.returncode == 0, f"tandem run exited {self.proc.returncode}: {err[-3000:]}"
        return json.loads(out)

    def close(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.communicate()

    def __enter__(self) -> TandemRun:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@contextlib.contextmanager
def reading_in_background(gs: RawGroundStation, period_s: float = 0.05) -> Iterator[None]:
    """While the block runs, a thread reads gs every period_s (what arrives is kept in
    `gs.received`, and the socket's buffer never fills); stopped and joined at the end."""
    stop = threading.Event()

    def loop() -> None:
        while not stop.is_set():
            gs.read(period_s)

    reader = threading.Thread(target=loop, name="gcs-reader")
    reader.start()
    try:
        yield
    finally:
        stop.set()
        reader.join(5)
