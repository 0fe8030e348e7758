"""A SITL process subcommand ends even when an error kept its Zenoh session from closing.

Zenoh's callback threads are not daemon threads and live as long as their session: the
interpreter, waiting for them at exit, never ended a process whose error skipped the
close (a recorder bug this session hung every run until the launcher's timeout). The
`tandem` program ends such a process PROCESS_EXIT_GRACE_S after its subcommand, with its
status. Here a real subcommand (the recorder) is replaced by one that opens a real
session with a subscriber and raises; with the grace made very long, the same process
is still there (the premise)."""

from __future__ import annotations

import subprocess
import sys
import time

from tests.conftest import free_tcp_port

_CHILD = """
import sys, zenoh
import tandem.sitl.cli.main as m
import tandem.sitl.cli.procs as procs
m.PROCESS_EXIT_GRACE_S = float(sys.argv[1])
port = sys.argv[2]
def broken(args):
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:%s"]' % port)
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    session.declare_subscriber("tandem/test/**", lambda s: None)
    raise RuntimeError("a bug after the session opened")
procs._run = broken
sys.argv = ["tandem", "recorder", "seed-delay-1s", "--out", sys.argv[3]]
sys.exit(m.main())
"""


def _start(grace_s: float, out) -> subprocess.Popen:
    args = [str(grace_s), str(free_tcp_port()), str(out)]
    return subprocess.Popen([sys.executable, "-c", _CHILD, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip


def test_a_process_whose_error_left_a_session_open_still_ends_with_status_1(tmp_path):
    t0 = time.monotonic()
    proc = _start(1.0, tmp_path)
    try:
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 1, err
    assert "RuntimeError: a bug after the session opened" in err
    assert time.monotonic() - t0 < 25


def test_without_the_grace_the_same_process_does_not_end(tmp_path):
    proc = _start(3600.0, tmp_path)
    try:
        proc.communicate(timeout=8)
        ended = True
    except subprocess.TimeoutExpired:
        ended = False
    finally:
        proc.kill()
        proc.communicate()
    assert not ended
