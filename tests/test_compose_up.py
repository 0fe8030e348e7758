"""docker compose brought up for real, on a Docker engine: the image built from this
checkout (on a Debian base made with debootstrap: Docker Hub may be out of reach), the
deployment run by docker/run.sh as README.md gives it, with `tandem router` as the Zenoh
router (TLS, client certificates, passwords, the access-control list).

- lockstep: bit-identical to `tandem run` on the host;
- real time beside 8 busy loops (each in a session of its own): no late sample, the
  landing of the quiet host, `tandem check` consistent;
- a killed service ends the deployment (the others within 5 s) and the recorder's exit,
  the deployment's, is non-zero; `down` mid-run is recorded as interrupted;
- a refused recorder (an existing run.mcap) ends the deployment with its one line.

Skipped, with the reason, without root, a running engine or a compose client. The image
is built once per test session (about a minute from scratch, seconds when cached).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from tandem.analysis.logformat.reader import read_log
from tests.conftest import free_udp_ports

REPO = Path(__file__).resolve().parent.parent
DOCKER = REPO / "docker"
RUN_SH = DOCKER / "run.sh"
IMAGE = "tandem:pytest"  # not tandem:latest: a test run must not replace the user's image
BASE = "tandem-base:bookworm"
SERVICES = ("radio", "recorder", "quad-sim", "ugv-sim", "quad-ctrl", "ugv-ctrl")
TOUCHDOWN_QUIET_S = 51.235  # seed-delay-1s's touchdown in lockstep (and on a quiet host)


def _compose_cmd() -> list[str] | None:
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        if subprocess.run(["docker", "compose", "version"], capture_output=True,
                          timeout=30, check=False).returncode == 0:  # fmt: skip
            return ["docker", "compose"]
    exe = shutil.which("docker-compose")
    return [exe] if exe else None


def _why_skip() -> str | None:
    if os.geteuid() != 0:
        return "needs root (the Docker engine, debootstrap)"
    if shutil.which("docker") is None:
        return "no docker command"
    try:
        r = subprocess.run(["docker", "info"], capture_output=True, timeout=60, check=False)
    except (OSError, subprocess.SubprocessError) as exc:
        return f"docker info failed: {exc}"
    if r.returncode != 0:
        return "no Docker engine running (docker info failed)"
    if _compose_cmd() is None:
        return "no compose client (docker compose or docker-compose)"
    return None


_SKIP = _why_skip()
pytestmark = [
    pytest.mark.skipif(_SKIP is not None, reason=_SKIP or ""),
    pytest.mark.slow,
    # one after the other, on the worker of the real-time tests (these are real time too)
    pytest.mark.xdist_group("realtime"),
]


def _docker(*args: str, timeout: float = 120, check: bool = True) -> str:
    r = subprocess.run(["docker", *args], capture_output=True, text=True, timeout=timeout,
                       check=False)  # fmt: skip
    if check and r.returncode != 0:
        raise AssertionError(f"docker {' '.join(args)}: {r.stderr.strip()[-1000:]}")
    return r.stdout.strip()


@pytest.fixture(scope="session")
def image() -> str:
    """tandem:pytest, built from this checkout on a base made from Debian packages."""
    build = [sys.executable, "-m", "tandem.sitl.deploy.image"]
    r = subprocess.run([*build, "base", "--if-missing", "--tag", BASE], capture_output=True,
                       text=True, timeout=900, check=False)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    r = subprocess.run([*build, "build", "--tag", IMAGE, "--base", BASE, "--quiet"],
                       capture_output=True, text=True, timeout=900, check=False)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    return IMAGE


class Deployment:
    """One compose project of its own (name, secrets, runs folder, GCS port), as
    docker/run.sh runs it; `down()` removes it whatever happened."""

    def __init__(self, tmp_path: Path, image: str) -> None:
        self.project = f"tandem-pytest-{uuid.uuid4().hex[:8]}"
        self.secrets = tmp_path / "secrets"
        r = subprocess.run([str(DOCKER / "make-secrets.sh"), "-d", str(self.secrets)],
                           capture_output=True, text=True, timeout=120, check=False)  # fmt: skip
        assert r.returncode == 0, r.stderr
        self.runs = tmp_path / "runs"
        self.runs.mkdir()
        driver = _docker("info", "--format", "{{.CgroupDriver}}")
        (gcs,) = free_udp_ports(1)
        self.env = dict(
            os.environ,
            COMPOSE_PROJECT_NAME=self.project,
            TANDEM_IMAGE=image,
            TANDEM_SECRETS=str(self.secrets),
            TANDEM_RUNS=str(self.runs),
            TANDEM_RUN="run",
            TANDEM_UID=str(os.getuid()),
            TANDEM_GID=str(os.getgid()),
            TANDEM_ZENOH_PUBLISH="127.0.0.1:",  # a free host port: runs side by side
            TANDEM_GCS=f"host.docker.internal:{gcs}",
            # as docker/make-env.sh writes it
            TANDEM_CGROUP_PARENT="/" if driver == "cgroupfs" else "",
        )  # fmt: skip
        self.compose = [*(_compose_cmd() or []), "-f", str(DOCKER / "docker-compose.yml")]
        self.out = self.runs / "run"

    def start(self, **env: str) -> subprocess.Popen:
        """docker/run.sh in the background (its exit status: the deployment's)."""
        self.env.update(env)
        return subprocess.Popen(
            [str(RUN_SH)], env=self.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True, start_new_session=True,
        )  # fmt: skip

    def run(self, timeout_s: float, **env: str) -> tuple[int, str]:
        p = self.start(**env)
        try:
            _, err = p.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            _, err = p.communicate()
            raise AssertionError(f"docker/run.sh running after {timeout_s} s: {err}") from None
        return p.returncode, err

    def dc(self, *args: str, timeout: float = 120) -> str:
        r = subprocess.run([*self.compose, *args], env=self.env, capture_output=True,
                           text=True, timeout=timeout, check=False)  # fmt: skip
        assert r.returncode == 0, f"{' '.join(args)}: {r.stderr[-2000:]}"
        return r.stdout

    def container(self, service: str) -> str:
        return self.dc("ps", "-aq", service).strip()

    def state(self, service: str) -> dict:
        return json.loads(_docker("inspect", "--format", "{{json .State}}",
                                  self.container(service)))  # fmt: skip

    def wait_running(self, services, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            states = {s: self.state(s) if self.container(s) else {} for s in services}
            if all(st.get("Health", {}).get("Status") == "healthy" for st in states.values()):
                return
            time.sleep(0.5)
        raise AssertionError(f"not all healthy after {timeout_s} s: {self.dc('ps')}")

    def summary(self) -> dict:
        return json.loads((self.out / "summary.json").read_text())

    def down(self) -> None:
        with contextlib.suppress(AssertionError, subprocess.SubprocessError):
            self.dc("down", "--remove-orphans", timeout=180)


@pytest.fixture
def deployment(tmp_path, image):
    d = Deployment(tmp_path, image)
    try:
        yield d
    finally:
        d.down()


def _tandem(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tandem.sitl.cli", *args], capture_output=True,
                          text=True, timeout=timeout, check=False, cwd=REPO)  # fmt: skip


@pytest.mark.timeout(900)
def test_lockstep_under_compose_is_bit_identical_to_tandem_run(deployment, tmp_path):
    """TANDEM_CLOCK=--no-realtime: the log's trajectories equal `tandem run`'s, byte for
    byte; the summary names its log relative to its folder; exit status 0."""
    code, err = deployment.run(600, TANDEM_CLOCK="--no-realtime", TANDEM_DURATION="20")
    assert code == 0, err
    s = deployment.summary()
    assert s["completed"] is True and s["ended_by"] == "duration" and s["log"] == "run.mcap"
    ref = tmp_path / "host"
    r = _tandem("run", "seed-delay-1s", "--duration", "20", "--out", str(ref), "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    a, b = read_log(deployment.out / "run.mcap").rows, read_log(ref / "run.mcap").rows
    for topic in ("/quad/state", "/ugv/state", "/quad/command", "/ugv/command", "/relative",
                  "/radio", "/joint", "/quad/measured", "/ugv/measured"):  # fmt: skip
        assert a[topic].shape == b[topic].shape and len(a[topic]) > 0, topic
        assert a[topic].tobytes() == b[topic].tobytes(), topic


@pytest.mark.timeout(900)
def test_real_time_under_compose_holds_beside_8_busy_loops(deployment):
    """The compose default (real time), 60 s beside 8 busy loops in sessions of their
    own: every radio sample on time, the quiet host's touchdown, `tandem check`
    consistent (the services' CPU weight and cgroup: sitl/deploy/compose.py)."""
    loop = [sys.executable, "-c", "while True: pass"]
    loops = [subprocess.Popen(loop, start_new_session=True) for _ in range(8)]
    try:
        code, err = deployment.run(600, TANDEM_DURATION="60")
    finally:
        for p in loops:
            p.kill()
            p.wait()
    assert code == 0, err
    s = deployment.summary()
    assert s["completed"] is True, s
    assert s["radio_counts"]["late"] == 0, s["radio_counts"]
    assert s["landed"] is True
    assert abs(s["touchdown_time_s"] - TOUCHDOWN_QUIET_S) < 0.05, s["touchdown_time_s"]
    assert abs(s["loop_real_time_factor"] - 1.0) < 0.01, s["loop_real_time_factor"]
    r = _tandem("check", str(deployment.out / "run.mcap"), "--json")
    assert json.loads(r.stdout)["verdict"] == "consistent", r.stdout[-2000:]


@pytest.mark.timeout(600)
def test_a_killed_service_ends_the_deployment_with_a_non_zero_status(deployment):
    """docker kill of quad-ctrl mid-run: every other tandem service ends within 5 s, the
    recorder closes the log (process_died:quad-ctrl) and exits 1, and so does run.sh."""
    run = deployment.start(TANDEM_DURATION="120")
    try:
        deployment.wait_running(SERVICES, 180)
        time.sleep(3)  # the run is under way
        _docker("kill", deployment.container("quad-ctrl"))
        killed = time.time()
        _, err = run.communicate(timeout=120)
    finally:
        if run.poll() is None:
            run.kill()
    assert run.returncode == 1, err
    assert "exited with status 1" in err  # run.sh: the recorder's status and last lines
    s = deployment.summary()
    assert s["completed"] is False and s["ended_by"] == "process_died:quad-ctrl", s
    assert read_log(deployment.out / "run.mcap").rows["/quad/state"].shape[0] > 0
    # (run.sh took the deployment down: the containers' ends are in its output instead)
    assert "process_died:quad-ctrl" in err
    assert time.time() - killed < 60


@pytest.mark.timeout(600)
def test_others_end_within_5_s_of_a_killed_service(deployment):
    """The same without run.sh: `up -d`, kill quad-ctrl, and read each container's end."""
    deployment.env.update(TANDEM_DURATION="120")
    deployment.dc("up", "-d")
    deployment.wait_running(SERVICES, 180)
    time.sleep(3)
    _docker("kill", deployment.container("quad-ctrl"))
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        states = {s: deployment.state(s) for s in SERVICES}
        if not any(st["Running"] for st in states.values()):
            break
        time.sleep(0.2)
    killed = _finished(states["quad-ctrl"])
    for name, st in states.items():
        assert not st["Running"], f"{name} still running"
        assert _finished(st) - killed < 5.0, f"{name} ended {_finished(st) - killed:.1f} s after"
    assert states["recorder"]["ExitCode"] == 1
    assert deployment.summary()["ended_by"] == "process_died:quad-ctrl"


def _finished(state: dict) -> float:
    """A container's FinishedAt as UNIX seconds (Docker: RFC 3339 with nanoseconds)."""
    from datetime import datetime

    text = state["FinishedAt"]
    head, _, frac = text.rstrip("Z").partition(".")
    return datetime.fromisoformat(head + "+00:00").timestamp() + float("0." + (frac or "0"))


@pytest.mark.timeout(600)
def test_down_mid_run_is_recorded_as_interrupted(deployment):
    run = deployment.start(TANDEM_DURATION="120")
    try:
        deployment.wait_running(SERVICES, 180)
        time.sleep(3)
        deployment.dc("down")
        _, err = run.communicate(timeout=120)
    finally:
        if run.poll() is None:
            run.kill()
    assert run.returncode == 1, err
    s = deployment.summary()
    assert s["completed"] is False and s["ended_by"] == "interrupted", s
    assert "stopped by SIGTERM" in s["ended_detail"]


@pytest.mark.timeout(600)
def test_a_refused_recorder_ends_the_deployment_with_its_one_line(deployment):
    """An existing run.mcap: the recorder refuses in one line; run.sh shows it and exits
    2, and nothing is left running."""
    deployment.out.mkdir()
    (deployment.out / "run.mcap").write_bytes(b"not to be overwritten")
    code, err = deployment.run(300, TANDEM_DURATION="30")
    assert code == 2, err
    assert "run.mcap already exists (use --force to overwrite it)" in err
    assert (deployment.out / "run.mcap").read_bytes() == b"not to be overwritten"
    assert deployment.dc("ps", "-q").strip() == ""  # taken down
