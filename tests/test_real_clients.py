"""Real ground stations against real runs: MAVSDK (its native core, `mavsdk` 4.x) and
MAVProxy (`mavproxy.py`), over real UDP, with `tandem run` in its own process group.

- MAVSDK, real time: `Param.get_all_params()` returns every parameter of each vehicle's
  table with the run's values, `Telemetry.health()` reports home, global and local
  position ok, and a PARAM_SET round trip changes the value the vehicle answers and the
  /params log.
- MAVProxy, lockstep slowed to ~0.2x real time by a slow user controller
  (tests/slow_controller.py) that also stalls for longer than MAVProxy's 5 s link
  timeout: `param show` lists both vehicles' parameters and the link never goes down
  (the sims' heartbeats run on the wall clock).

The MAVSDK client runs in a child process (this file run as a script), so that its C++
core can never take the test process down. Skipped only if a client is not installed.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if __name__ == "__main__":  # the MAVSDK child: `python tests/test_real_clients.py mavsdk ...`
    sys.path.insert(0, str(ROOT))

from tandem.sitl.procs.vehicle_params import PARAMS, VEHICLE_CODE, param_by_name  # noqa: E402

pytestmark = pytest.mark.timeout(120)

QUAD, UGV = 1, 2
VEHICLE = {QUAD: "quad", UGV: "ugv"}
# the PARAM_SET round trips: (sysid, name, new value), writable in real time
ROUND_TRIPS = ((QUAD, "LND_DESC_ERR", 0.3), (UGV, "FS_BLEND_S", 2.0))
HEALTH = ("is_home_position_ok", "is_global_position_ok", "is_local_position_ok")


# --- the MAVSDK child -------------------------------------------------------------------------


def mavsdk_client(port: int, out: Path) -> None:
    """Connect as a ground station on udpin port, query both vehicles, write JSON to out."""
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.param import Param
    from mavsdk.plugins.telemetry import Telemetry

    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
    t0 = time.monotonic()
    systems: dict[int, object] = {}
    while len(systems) < 2 and time.monotonic() - t0 < 30.0:
        systems = {s.get_system_id(): s for s in sdk.get_systems() if s.has_autopilot()}
        time.sleep(0.05)
    result: dict = {"discover_s": time.monotonic() - t0, "systems": sorted(systems)}
    for sysid, system in systems.items():
        param, tel = Param(system), Telemetry(system)
        t1 = time.monotonic()
        allp = param.get_all_params()
        took = time.monotonic() - t1
        values = {p.name: p.value for p in allp.float_params}
        values.update({p.name: p.value for p in allp.int_params})
        t1 = time.monotonic()
        health = tel.health()
        while not all(getattr(health, h) for h in HEALTH) and time.monotonic() - t1 < 10.0:
            time.sleep(0.1)
            health = tel.health()
        sets = {}
        for sid, name, value in ROUND_TRIPS:
            if sid == sysid:
                param.set_param_float(name, value)
                sets[name] = param.get_param_float(name)
        result[str(sysid)] = {"get_all_params_s": took, "params": values, "sets": sets,
                              "health": {h: bool(getattr(health, h)) for h in HEALTH},
                              "health_s": time.monotonic() - t1}  # fmt: skip
    out.write_text(json.dumps(result))


if __name__ == "__main__":
    if sys.argv[1] == "mavsdk":
        mavsdk_client(int(sys.argv[2]), Path(sys.argv[3]))
    sys.exit(0)

from tandem.analysis.logformat.reader import read_log  # noqa: E402
from tandem.analysis.logformat.schema import TOPICS  # noqa: E402
from tandem.sitl.scenario import load_scenario  # noqa: E402
from tests.conftest import free_udp_ports  # noqa: E402
from tests.gcs_helpers import RawGroundStation, TandemRun, reading_in_background  # noqa: E402
from tests.slow_controller import STALL_AT_S  # noqa: E402


def _has_mavsdk() -> bool:
    return importlib.util.find_spec("mavsdk") is not None


def _mavproxy() -> str | None:
    here = Path(sys.executable).with_name("mavproxy.py")
    return str(here) if here.exists() else shutil.which("mavproxy.py")


@pytest.mark.skipif(not _has_mavsdk(), reason="the mavsdk package is not installed "
                    "(pip install -e '.[test]')")  # fmt: skip
def test_mavsdk_gets_every_parameter_home_and_sets_one(tmp_path):
    sc = load_scenario("seed-delay-1s")
    port = free_udp_ports(1)[0]
    result_path = tmp_path / "mavsdk.json"
    with TandemRun(tmp_path / "run", "seed-delay-1s", "--realtime", "--duration", "20",
                   "--gcs-control", gcs_port=port) as run:  # fmt: skip
        client = subprocess.run(
            [sys.executable, __file__, "mavsdk", str(port), str(result_path)],
            check=False, capture_output=True, text=True, timeout=60, cwd=ROOT,
        )  # fmt: skip
        assert client.returncode == 0, client.stderr[-3000:]
        assert run.proc.poll() is None, "the run ended before the client was done"
        run.finish()
    got = json.loads(result_path.read_text())
    assert got["systems"] == [QUAD, UGV]
    for sysid, vehicle in VEHICLE.items():
        mine = got[str(sysid)]
        table = PARAMS[vehicle]
        assert sorted(mine["params"]) == sorted(p.name for p in table)
        changed = {name: value for sid, name, value in ROUND_TRIPS if sid == sysid}
        for p in table:  # fetched before the sets: the run's values
            assert mine["params"][p.name] == pytest.approx(p.value(sc), rel=1e-6, abs=1e-9)
        assert mine["health"] == dict.fromkeys(HEALTH, True)
        assert mine["sets"] == pytest.approx(changed)
        took = mine["get_all_params_s"]
        print(f"sysid {sysid}: {len(table)} params, get_all_params {took:.3f} s, "
              f"health ok after {mine['health_s']:.2f} s")  # fmt: skip
    rows = read_log(tmp_path / "run" / "run.mcap").rows["/params"]
    col = {c: i for i, c in enumerate(TOPICS["/params"].columns)}
    for sysid, name, value in ROUND_TRIPS:
        vehicle = VEHICLE[sysid]
        index, p = param_by_name(vehicle, name)
        mine = rows[(rows[:, col["vehicle"]] == VEHICLE_CODE[vehicle])
                    & (rows[:, col["param_index"]] == index)]  # fmt: skip
        assert mine.shape[0] == 1, name
        assert mine[0, col["old_value"]] == pytest.approx(p.value(sc))
        assert mine[0, col["new_value"]] == pytest.approx(value)


class _Lines:
    """A child's output lines, read by a thread, with their arrival time."""

    def __init__(self, stream) -> None:
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream) -> None:
        for line in stream:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, text: str, start: int = 0, timeout_s: float = 30.0) -> int:
        """The index of the first line from `start` containing text; AssertionError after
        timeout_s."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for i in range(start, len(self.lines)):
                if text in self.lines[i]:
                    return i
            time.sleep(0.05)
        raise AssertionError(f"no {text!r} within {timeout_s:g} s; output: {self.lines[-20:]}")


@pytest.mark.skipif(_mavproxy() is None, reason="mavproxy.py is not installed "
                    "(pip install -e '.[test]')")  # fmt: skip
def test_mavproxy_lists_params_and_keeps_the_link_of_a_slow_lockstep_run(tmp_path):
    """MAVProxy forwards what it hears (--out) to a raw ground station that timestamps it:
    proof that the run stalled (no telemetry for > 5 s of wall time) while heartbeats
    kept coming, and the moment the stall is over (MAVProxy is stopped then, before the
    run ends and the sims fall silent)."""
    port = free_udp_ports(1)[0]
    tap = RawGroundStation()
    mavproxy = subprocess.Popen(
        [sys.executable, _mavproxy(), f"--master=udpin:127.0.0.1:{port}",
         f"--out=udp:127.0.0.1:{tap.port}", "--no-state", "--mav20", "--source-system=255",
         "--default-modules=param,link,cmdlong"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        cwd=tmp_path, start_new_session=True,
    )  # fmt: skip
    out = _Lines(mavproxy.stdout)

    def say(cmd: str) -> int:
        mark = len(out.lines)
        mavproxy.stdin.write(cmd + "\n")
        mavproxy.stdin.flush()
        return mark

    def after_stall() -> bool:  # telemetry stamped past the stall's end (sim time)
        return any(m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcSystem() == QUAD
                   and m.time_boot_ms >= (STALL_AT_S + 0.5) * 1000
                   for _, m in list(tap.received))  # fmt: skip

    try:
        with reading_in_background(tap), TandemRun(
            tmp_path / "run", "seed-delay-1s", "--duration", "3",
            "--quad-controller", "tests/slow_controller.py:SlowQuadController",
            gcs_port=port, cwd=ROOT,
        ) as run:  # fmt: skip
            listed = {}
            for sysid in (QUAD, UGV):
                vehicle = VEHICLE[sysid]
                names = [p.name for p in PARAMS[vehicle]]
                say(f"vehicle {sysid}")
                out.wait_for(f"Received {len(names)} parameters")  # auto-fetched, or on switching
                mark = say("param show *")
                last = out.wait_for(max(names), mark)  # shown in alphabetical order
                listed[vehicle] = out.lines[mark : last + 1]
            deadline = time.monotonic() + 60.0
            while not after_stall():
                assert time.monotonic() < deadline, "the run never got past the stall"
                time.sleep(0.1)
            _stop(mavproxy)  # the stall is over, the run still going
            summary = run.finish(timeout_s=90)
    finally:
        _stop(mavproxy)
        tap.close()
    for vehicle, lines in listed.items():
        shown = {line.split()[-2] for line in lines if len(line.split()) >= 2}
        missing = [p.name for p in PARAMS[vehicle] if p.name not in shown]
        assert not missing, f"param show of the {vehicle} lacks {missing}: {lines[:5]}"
    speed = summary["end_time_s"] / summary["loop_wall_s"]
    assert speed < 0.3, f"the run was not slow: {speed:.2f}x real time"
    telemetry = [t for t, m in tap.received if m.get_type() == "GLOBAL_POSITION_INT"
                 and m.get_srcSystem() == QUAD]  # fmt: skip
    stall_s = max(np.diff(telemetry))
    assert stall_s > 5.0, f"no telemetry gap beyond MAVProxy's 5 s timeout ({stall_s:.1f} s)"
    for sysid in (QUAD, UGV):
        beats = [t for t, m in tap.received if m.get_type() == "HEARTBEAT"
                 and m.get_srcSystem() == sysid]  # fmt: skip
        assert max(np.diff(beats)) < 1.5, f"sysid {sysid}: heartbeat gap {max(np.diff(beats))}"
    text = "\n".join(out.lines)
    assert "link 1 down" not in text and "no link" not in text, text[-3000:]
    print(
        f"slow lockstep run at {speed:.2f}x real time, telemetry gap {stall_s:.1f} s, link kept up"
    )


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM a child's process group, SIGKILL after 5 s."""
    if proc.poll() is not None:
        return
    os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
