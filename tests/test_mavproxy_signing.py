"""Real MAVProxy (`mavproxy.py`, 1.8.x) against a real signed run (issue 11, item 1):
`tandem run seed-delay-1s --realtime --signing-key FILE --gcs 127.0.0.1:PORT`, and three
MAVProxy sessions one after the other on PORT:

1. another passphrase (`signing key OTHER`; MAVProxy's default `allow_unsigned` is on,
   so it still hears the vehicles): both vehicles' heartbeats arrive, its signed
   requests (`param fetch`, `long REQUEST_AUTOPILOT_CAPABILITIES 1`) get no PARAM_VALUE
   and no COMMAND_ACK;
2. no passphrase: both vehicles' signed heartbeats arrive (a receiver without a key
   does not check signatures), its unsigned requests get no answer;
3. the run's passphrase as a user types it (`signing setup PASSPHRASE`, then `set
   allow_unsigned 0`: it accepts only frames signed with its key): both vehicles'
   heartbeats arrive, `param fetch` gets every parameter of each vehicle and
   REQUEST_AUTOPILOT_CAPABILITIES a COMMAND_ACK ACCEPTED that MAVProxy prints (it hides
   REQUEST_MESSAGE's ACKs); heartbeats injected on its port signed with another key or
   unsigned do not get through, one signed with the key does.

The completed run's summary counts the rejections per reason on both vehicles'
ground-station ports (`port_drops`: `rx_bad_signature` from session 1, `rx_unsigned`
from session 2), none replayed, and its /mavlink rows carry them in `rx_bad`. (Session
3's `signing setup` also sends SETUP_SIGNING, unsigned, but before MAVProxy has heard
anyone, so its udpin link sends it nowhere; the vehicles' key comes from the file.)
MAVProxy's udpin link (pymavlink 2.4.50) writes to every address it has heard, so each
request reaches both vehicles: the one it is not for ignores it, or rejects it first.

What MAVProxy accepted is seen on a tap: MAVProxy forwards every message it accepted
(`--out`) to a raw ground station (tests/gcs_helpers.py) that timestamps it. The
passphrase has spaces: MAVProxy takes it in double quotes (its command line is split by
shlex with '"' as the only quote); unquoted it would use the first word only.

Real time, because the sessions need wall time while the run goes; the run is 25 s of
sim time, so at most 1x real time the sessions (about 15 s) fit. Skipped only if
mavproxy.py is not installed.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tandem.analysis.logformat.reader import read_log
from tandem.analysis.logformat.schema import TOPICS
from tandem.comms.signing import key_from_passphrase, wall_timestamp
from tandem.sitl.procs.vehicle_params import PARAMS
from tests.conftest import free_udp_ports
from tests.gcs_helpers import RawGroundStation, TandemRun, mavlink2, reading_in_background
from tests.test_real_clients import QUAD, UGV, VEHICLE, _Lines, _mavproxy

pytestmark = pytest.mark.timeout(150)

ROOT = Path(__file__).resolve().parents[1]
PASSPHRASE = "correct horse battery staple"
OTHER = "incorrect donkey battery staple"
RUN_S = 25.0  # the run's duration (sim s; at most 1x real time, so >= 25 s of wall time)
ASK_S = 3.0  # how long a rejected session keeps asking (wall s)
PORT_DROPS = {QUAD: "quad-sim/gcs", UGV: "ugv-sim/gcs"}  # the summary's port_drops keys
GCS_PROCESS = {QUAD: 5, UGV: 6}  # /mavlink process codes of the sims' GCS ports
CAPABILITIES = mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
SHOWN_ACK = "Got COMMAND_ACK: REQUEST_AUTOPILOT_CAPABILITIES: ACCEPTED"
REASONS = ("rx_unsigned", "rx_bad_signature", "rx_replayed")
NO_ANSWER = {QUAD: (0, 0), UGV: (0, 0)}  # (PARAM_VALUEs, COMMAND_ACKs) through MAVProxy


class _MavProxy:
    """One MAVProxy session: udpin on the run's GCS port, forwarding what it accepts to
    the tap, `cmds` run at start (--cmd); `say` writes a command line on its stdin."""

    def __init__(self, port: int, tap_port: int, home: Path, cmds: str) -> None:
        cmd = [sys.executable, _mavproxy(), f"--master=udpin:127.0.0.1:{port}",
               f"--out=udp:127.0.0.1:{tap_port}", "--no-state", "--mav20",
               "--source-system=255", "--default-modules=signing,param,link,cmdlong"]  # fmt: skip
        if cmds:
            cmd.append(f"--cmd={cmds}")
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, cwd=home, start_new_session=True,
            env=dict(os.environ, HOME=str(home)),  # not the user's ~/.mavproxy/signing.keys
        )  # fmt: skip
        self.out = _Lines(self.proc.stdout)

    def say(self, line: str) -> int:
        """Send a command line; the index of the next output line."""
        mark = len(self.out.lines)
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        return mark

    def stop(self) -> None:
        """SIGKILL its process group (MAVProxy ignores SIGTERM while it waits for a link)."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()


def _since(tap: RawGroundStation, start: int, mtype: str, sysid: int) -> list:
    """The messages of type mtype from sysid that reached the tap after index start."""
    return [m for _, m in list(tap.received)[start:]
            if m.get_type() == mtype and m.get_srcSystem() == sysid]  # fmt: skip


def _acks(tap: RawGroundStation, start: int, sysid: int) -> list:
    return [m for m in _since(tap, start, "COMMAND_ACK", sysid) if m.command == CAPABILITIES]


def _heard(tap: RawGroundStation, start: int, timeout_s: float = 15.0) -> float:
    """Wall s until heartbeats of both vehicles reached the tap after index start."""
    t0 = time.monotonic()
    while not all(_since(tap, start, "HEARTBEAT", s) for s in (QUAD, UGV)):
        assert time.monotonic() - t0 < timeout_s, f"no heartbeats of both within {timeout_s:g} s"
        time.sleep(0.05)
    return time.monotonic() - t0


def _asked(mp: _MavProxy, tap: RawGroundStation, start: int) -> dict:
    """Ask both vehicles for their parameters and capabilities for ASK_S; how many
    PARAM_VALUEs and COMMAND_ACKs of each got through MAVProxy."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < ASK_S:
        for sysid in (QUAD, UGV):
            mp.say(f"vehicle {sysid}")
            mp.say("param fetch")
            mp.say("long REQUEST_AUTOPILOT_CAPABILITIES 1")
        time.sleep(0.5)
    return {sysid: (len(_since(tap, start, "PARAM_VALUE", sysid)), len(_acks(tap, start, sysid)))
            for sysid in (QUAD, UGV)}  # fmt: skip


def _inject(port: int, tap: RawGroundStation) -> dict[int, bool]:
    """Heartbeats of systems 3 (signed with another key), 4 (unsigned) and 5 (signed with
    the run's key) sent to MAVProxy's port: which reached the tap within 2 s."""
    start = len(tap.received)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for sysid, key in ((3, key_from_passphrase(OTHER)), (4, None),
                           (5, key_from_passphrase(PASSPHRASE))):  # fmt: skip
            mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
            if key is not None:
                mav.signing.secret_key, mav.signing.link_id = key, 1
                mav.signing.sign_outgoing, mav.signing.timestamp = True, wall_timestamp()
            beat = mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR,
                                        mavlink2.MAV_AUTOPILOT_GENERIC, 0, 0, 0)  # fmt: skip
            for _ in range(3):
                sock.sendto(beat.pack(mav), ("127.0.0.1", port))
                mav.seq = (mav.seq + 1) % 256
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline and not _since(tap, start, "HEARTBEAT", 5):
        time.sleep(0.05)
    return {s: bool(_since(tap, start, "HEARTBEAT", s)) for s in (3, 4, 5)}


@pytest.mark.skipif(_mavproxy() is None, reason="mavproxy.py is not installed "
                    "(pip install -e '.[test]')")  # fmt: skip
def test_mavproxy_with_the_passphrase_sees_both_vehicles_and_gets_answers(tmp_path):
    key_file = tmp_path / "passphrase.txt"
    key_file.write_text(f"  {PASSPHRASE}\n")  # surrounding white space is stripped
    port = free_udp_ports(1)[0]
    tap = RawGroundStation()
    found: dict[str, dict] = {}
    wall: dict[str, float] = {}  # when each step ended (wall s since the run started)
    mp = None
    t_start = time.monotonic()
    try:
        with reading_in_background(tap), TandemRun(
            tmp_path / "run", "seed-delay-1s", "--realtime", "--duration", f"{RUN_S:g}",
            "--signing-key", str(key_file), gcs_port=port, cwd=ROOT,
        ) as run:  # fmt: skip
            # 1. another passphrase: hears the vehicles, its requests are not answered
            start = len(tap.received)
            mp = _MavProxy(port, tap.port, tmp_path, f'signing key "{OTHER}"')
            mp.out.wait_for("Setup signing key")
            heard_s = _heard(tap, start, timeout_s=40.0)  # the run is starting too
            found["other"] = {"heard_s": heard_s, "answers": _asked(mp, tap, start)}
            assert found["other"]["answers"] == NO_ANSWER, found["other"]
            mp.stop()
            wall["other"] = time.monotonic() - t_start
            # 2. no passphrase: hears the signed vehicles, its requests are not answered
            start = len(tap.received)
            mp = _MavProxy(port, tap.port, tmp_path, "")
            found["none"] = {"heard_s": _heard(tap, start), "answers": _asked(mp, tap, start)}
            assert found["none"]["answers"] == NO_ANSWER, found["none"]
            mp.stop()
            wall["none"] = time.monotonic() - t_start
            # 3. the run's passphrase, signed frames only: every parameter, ACKs
            start = len(tap.received)
            mp = _MavProxy(port, tap.port, tmp_path,
                           f'signing setup "{PASSPHRASE}"; set allow_unsigned 0')  # fmt: skip
            mp.out.wait_for("Setup signing key")
            same: dict = {"heard_s": _heard(tap, start)}
            for sysid in (QUAD, UGV):
                t0 = time.monotonic()
                mark = mp.say(f"vehicle {sysid}")
                mp.say("param fetch")
                mp.out.wait_for(f"Received {len(PARAMS[VEHICLE[sysid]])} parameters", mark,
                                timeout_s=15.0)  # fmt: skip
                params_s = time.monotonic() - t0
                while not _acks(tap, start, sysid):  # UDP: ask again until answered
                    assert time.monotonic() - t0 < 20.0, f"sysid {sysid}: no COMMAND_ACK"
                    mp.say(f"vehicle {sysid}")
                    mp.say("long REQUEST_AUTOPILOT_CAPABILITIES 1")
                    time.sleep(0.3)
                same[sysid] = {
                    "params_s": params_s, "ack_s": time.monotonic() - t0,
                    "params": {m.param_id for m in _since(tap, start, "PARAM_VALUE", sysid)},
                    "ack": _acks(tap, start, sysid)[0].result,
                }  # fmt: skip
            mp.out.wait_for(SHOWN_ACK, timeout_s=5.0)
            same["injected"] = _inject(port, tap)
            found["same"] = same
            mp.stop()
            wall["same"] = time.monotonic() - t_start
            assert run.proc.poll() is None, "the run ended before the sessions were done"
            summary = run.finish(timeout_s=120)
            wall["finished"] = time.monotonic() - t_start
    finally:
        if mp is not None:
            mp.stop()
        tap.close()
    print(f"wall s: {wall}")
    for session in ("other", "none"):
        print(f"{session}: heard both in {found[session]['heard_s']:.2f} s, "
              f"(PARAM_VALUE, COMMAND_ACK) through: {found[session]['answers']}")  # fmt: skip
    same = found["same"]
    for sysid in (QUAD, UGV):
        mine = same[sysid]
        print(f"same, sysid {sysid}: {len(mine['params'])} params in {mine['params_s']:.2f} s, "
              f"ACK {mine['ack']} after {mine['ack_s']:.2f} s")  # fmt: skip
        assert mine["params"] == {p.name for p in PARAMS[VEHICLE[sysid]]}, sysid
        assert mine["ack"] == mavlink2.MAV_RESULT_ACCEPTED, sysid
    assert same["injected"] == {3: False, 4: False, 5: True}, same["injected"]
    rows = read_log(tmp_path / "run" / "run.mcap").rows["/mavlink"]
    cols = TOPICS["/mavlink"].columns
    for sysid, name in PORT_DROPS.items():
        detail = summary["port_drops"][name]
        assert detail["source"] == "done", detail  # the sim's final counts, with reasons
        why = {**detail.get("detail", {}), **detail.get("reasons", {})}
        counts = {r: why[r] for r in REASONS}
        print(f"{name}: {counts}")
        assert counts["rx_bad_signature"] > 0 and counts["rx_unsigned"] > 0, (name, counts)
        assert counts["rx_replayed"] == 0, (name, counts)
        last = rows[rows[:, cols.index("process")] == GCS_PROCESS[sysid]][-1]
        assert last[cols.index("rx_bad")] == detail["rx_bad"], (name, last, detail)
        assert detail["rx_bad"] >= counts["rx_bad_signature"] + counts["rx_unsigned"], detail
