"""The Zenoh key expressions of a run: the one place they are spelled.

Protocol version `PROTOCOL_VERSION`, specified in docs/wire-protocol.md (payloads,
batching, handshakes, timing). Version 2: the radio keys carry MAVLink 2 frames of the
tandem dialect (comms/dialect/tandem.xml: TANDEM_QUAD_STATE, TANDEM_UGV_STATE);
version 1 carried raw float64 rows. Keys:

    tandem/radio/tx/{quad,ugv}              samples a vehicle sends over the radio
    tandem/radio/rx/{quad,ugv}              samples the radio delivers to a vehicle
    tandem/log/<topic>                      log rows (topic as in analysis/logformat/schema.py)
    tandem/log_internal/radio_used/{quad,ugv}  a controller's use of radio samples
    tandem/ctl/radio_ready/{quad,ugv}       query: "yes" once the radio heard both controllers
    tandem/ctl/epoch                        query: the run's wall-clock start (real time)
    tandem/ctl/recorder_ready               query: "yes" once the recorder subscribed
    tandem/ctl/recorder_complete            query: "yes" once every announced row arrived
    tandem/ctl/done/<process>               a process's end, JSON with its row counts
"""

from __future__ import annotations

__all__ = [
    "DONE",
    "EPOCH",
    "LOG_ALL",
    "LOG_INTERNAL_ALL",
    "PROTOCOL_VERSION",
    "RECORDER_COMPLETE",
    "RECORDER_READY",
    "done",
    "log",
    "radio_ready",
    "radio_rx",
    "radio_tx",
    "radio_used",
]

PROTOCOL_VERSION = 2  # 2: MAVLink 2 radio payload (1: float64 rows)

DONE = "tandem/ctl/done"
EPOCH = "tandem/ctl/epoch"
RECORDER_READY = "tandem/ctl/recorder_ready"
RECORDER_COMPLETE = "tandem/ctl/recorder_complete"
LOG_ALL = "tandem/log/**"
LOG_INTERNAL_ALL = "tandem/log_internal/**"
_RADIO_USED = "tandem/log_internal/radio_used"


def radio_tx(vehicle: str) -> str:
    """Where `vehicle` ("quad" or "ugv") publishes the samples it sends."""
    return f"tandem/radio/tx/{vehicle}"


def radio_rx(vehicle: str) -> str:
    """Where the radio delivers the peer's samples to `vehicle`."""
    return f"tandem/radio/rx/{vehicle}"


def radio_used(vehicle: str) -> str:
    """Where `vehicle`'s controller records the radio samples it used."""
    return f"{_RADIO_USED}/{vehicle}"


def radio_ready(vehicle: str) -> str:
    """The radio's readiness query for `vehicle`'s controller ("*" for the queryable)."""
    return f"tandem/ctl/radio_ready/{vehicle}"


def done(process: str) -> str:
    """A process's done message ("*" for a subscriber to all)."""
    return f"{DONE}/{process}"


def log(topic: str) -> str:
    """The key of a log topic: /quad/state → tandem/log/quad/state."""
    return "tandem/log" + topic
