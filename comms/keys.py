"""The Zenoh key expressions of a run: the one place they are spelled.

Protocol version `PROTOCOL_VERSION`, specified in docs/wire-protocol.md (payloads,
batching, handshakes, timing). Version 3: the log topics several processes write
(`SHARED_LOG_TOPICS`) are keyed by their writer, so that an access-control list can
confine each process to its own rows; version 2: the radio keys carry MAVLink 2 frames
of the tandem dialect (comms/dialect/tandem.xml: TANDEM_QUAD_STATE, TANDEM_UGV_STATE);
version 1 carried raw float64 rows. Keys:

    tandem/radio/tx/{quad,ugv}              samples a vehicle sends over the radio
    tandem/radio/rx/{quad,ugv}              samples the radio delivers to a vehicle
    tandem/log/<topic>                      log rows (topic as in analysis/logformat/schema.py)
    tandem/log/<topic>/<process>            log rows of a topic in SHARED_LOG_TOPICS
                                            written by that process (its own rows only)
    tandem/log_internal/radio_used/{quad,ugv}  a controller's use of radio samples
    tandem/ctl/radio_ready/{quad,ugv}       query: "yes" once the radio heard both controllers
    tandem/ctl/epoch                        query: the run's wall-clock start (real time)
    tandem/ctl/params/{quad,ugv}            a ground station's accepted PARAM_SET of a
                                            controller-side parameter, forwarded by the sim
                                            to that vehicle's controller (real time only):
                                            JSON {"name", "index", "old", "new"}
    tandem/ctl/recorder_ready               query: "yes" once the recorder subscribed
    tandem/ctl/recorder_complete            query: "yes" once every announced row arrived
    tandem/ctl/done/<process>               a process's end, JSON with its row counts
    tandem/ctl/alive/<process>              liveliness token of a process, declared when it
                                            is ready; its disappearance before the process's
                                            done message means the process died (the recorder
                                            records how the run ended from it)
    tandem/ctl/stopping/<process>           a process stopped by a signal says so at once,
                                            JSON {"signal": NUMBER} (before its cleanup)
    tandem/ctl/abort                        the recorder's word that the run was cut short,
                                            JSON {"ended_by", "detail"}: every process ends

Per-run prefix: with a run id (`--run-id ID` of every SITL process; `tandem run` picks
a short random hex id) every key starts `tandem/<ID>/` instead of `tandem/`, so runs
sharing a Zenoh network never see each other. Without one (docker compose, the
protocol document's default) the keys are as above. `set_run_id` is called once at a
process's start, before any key is asked for; read the constants as `keys.NAME` (not
`from ... import NAME`), they change with it.
"""

from __future__ import annotations

import re

__all__ = [
    "ABORT",
    "ALIVE",
    "DONE",
    "EPOCH",
    "LOG_ALL",
    "LOG_INTERNAL_ALL",
    "PROTOCOL_VERSION",
    "RECORDER_COMPLETE",
    "RECORDER_READY",
    "SHARED_LOG_TOPICS",
    "STOPPING",
    "alive",
    "check_run_id",
    "done",
    "log",
    "log_by",
    "params",
    "radio_ready",
    "radio_rx",
    "radio_tx",
    "radio_used",
    "run_id",
    "set_run_id",
    "stopping",
]

PROTOCOL_VERSION = 3  # 3: shared log topics keyed by writer; 2: MAVLink 2 radio payload
# the log topics more than one process writes: keyed tandem/log/<topic>/<process>
SHARED_LOG_TOPICS = ("/mavlink", "/params", "/failsafe")

_RUN_ID_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
_run_id: str | None = None
_PREFIX = "tandem"
# without a run id; set_run_id rewrites them
DONE = "tandem/ctl/done"
ALIVE = "tandem/ctl/alive"
ABORT = "tandem/ctl/abort"
STOPPING = "tandem/ctl/stopping"
EPOCH = "tandem/ctl/epoch"
RECORDER_READY = "tandem/ctl/recorder_ready"
RECORDER_COMPLETE = "tandem/ctl/recorder_complete"
LOG_ALL = "tandem/log/**"
LOG_INTERNAL_ALL = "tandem/log_internal/**"
_RADIO_USED = "tandem/log_internal/radio_used"


def check_run_id(run_id: str) -> str:
    """run_id if it is 1–64 letters, digits, `_` or `-` (one key chunk); else ValueError."""
    if not _RUN_ID_RE.fullmatch(run_id):
        raise ValueError(f"a run id is 1-64 letters, digits, '_' or '-', got {run_id!r}")
    return run_id


def set_run_id(run_id: str | None) -> None:
    """Prefix every key with `tandem/<run_id>/` (None: plain `tandem/`); ValueError for an
    id that is not 1–64 letters, digits, `_` or `-`."""
    if run_id is not None:
        check_run_id(run_id)
    p = "tandem" if run_id is None else f"tandem/{run_id}"
    globals().update(
        _run_id=run_id,
        _PREFIX=p,
        DONE=f"{p}/ctl/done",
        ALIVE=f"{p}/ctl/alive",
        ABORT=f"{p}/ctl/abort",
        STOPPING=f"{p}/ctl/stopping",
        EPOCH=f"{p}/ctl/epoch",
        RECORDER_READY=f"{p}/ctl/recorder_ready",
        RECORDER_COMPLETE=f"{p}/ctl/recorder_complete",
        LOG_ALL=f"{p}/log/**",
        LOG_INTERNAL_ALL=f"{p}/log_internal/**",
        _RADIO_USED=f"{p}/log_internal/radio_used",
    )


def run_id() -> str | None:
    """The run id the keys are prefixed with (None: none)."""
    return _run_id


def radio_tx(vehicle: str) -> str:
    """Where `vehicle` ("quad" or "ugv") publishes the samples it sends."""
    return f"{_PREFIX}/radio/tx/{vehicle}"


def radio_rx(vehicle: str) -> str:
    """Where the radio delivers the peer's samples to `vehicle`."""
    return f"{_PREFIX}/radio/rx/{vehicle}"


def radio_used(vehicle: str) -> str:
    """Where `vehicle`'s controller records the radio samples it used."""
    return f"{_RADIO_USED}/{vehicle}"


def radio_ready(vehicle: str) -> str:
    """The radio's readiness query for `vehicle`'s controller ("*" for the queryable)."""
    return f"{_PREFIX}/ctl/radio_ready/{vehicle}"


def params(vehicle: str) -> str:
    """Where a sim forwards its ground station's parameter changes to `vehicle`'s
    ("quad" or "ugv") controller."""
    return f"{_PREFIX}/ctl/params/{vehicle}"


def done(process: str) -> str:
    """A process's done message ("*" for a subscriber to all)."""
    return f"{DONE}/{process}"


def alive(process: str) -> str:
    """A process's liveliness token ("*" for a liveliness subscriber to all)."""
    return f"{ALIVE}/{process}"


def stopping(process: str) -> str:
    """Where a process says it was stopped by a signal ("*" for a subscriber to all)."""
    return f"{STOPPING}/{process}"


def log(topic: str, writer: str | None = None) -> str:
    """The key of a log topic: /quad/state → tandem/log/quad/state; a topic of
    SHARED_LOG_TOPICS is keyed by the process writing it: ("/mavlink", "quad-sim") →
    tandem/log/mavlink/quad-sim ("*" for a subscriber to all writers). ValueError for a
    shared topic without a writer or another topic with one."""
    if (topic in SHARED_LOG_TOPICS) != (writer is not None):
        raise ValueError(
            f"log topic {topic}: " + ("keyed by its writer" if writer is None else "has one writer")
        )
    return f"{_PREFIX}/log{topic}" + ("" if writer is None else f"/{writer}")


def log_by(topic: str, process: str) -> str:
    """The key `process` puts its rows of `topic` on: its own writer key for a topic of
    SHARED_LOG_TOPICS, the topic's key otherwise."""
    return log(topic, process if topic in SHARED_LOG_TOPICS else None)
