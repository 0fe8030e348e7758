"""Real-time scheduling for the processes of a real-time run: SCHED_FIFO where permitted.

A real-time run paces its sims to the wall clock, so on a loaded host a fair share of the
CPU is not enough: beside 8 busy loops, each in a session of its own (with the kernel's
autogroups on, as in Debian, each session weighs as much as the whole run), a 30 s run
fell to 0.50x real time with half its radio samples late. Real-time robotics software
asks the kernel for a real-time policy instead: PX4 on Linux runs its work queues
SCHED_FIFO when permitted, and ROS 2's real-time guide does the same. So each process of
a real-time run (and `tandem router`) asks for SCHED_FIFO at priority `rt_priority()`
for every one of its threads (threads started later inherit it; the processes start
no children). Its threads sleep between steps, so they take only what the run needs
(about one core in all); the kernel's real-time throttling (sched_rt_runtime_us, 95 % by
default) keeps the rest of the machine alive even if one spun.

Permitted to root (CAP_SYS_NICE) in a cpu cgroup with a real-time budget (the root
cgroup has one; a container's usually has none), or to any user whose RLIMIT_RTPRIO
(`ulimit -r`, `rtprio` in /etc/security/limits.conf) reaches the priority. Elsewhere the
process says so in one line and carries on at normal priority.

TANDEM_RT_PRIORITY: the SCHED_FIFO priority, 1-99 (default 10: above every normal task,
below the kernel's own real-time threads); 0 keeps normal scheduling. The recorder takes
one less, so that the vehicles and the radio preempt it, and goes back to normal
scheduling once the run is over, before it computes the summary.
"""

from __future__ import annotations

import os

__all__ = [
    "DEFAULT_RT_PRIORITY",
    "RT_PRIORITY_ENV",
    "claim_realtime",
    "fifo_refusal",
    "release_realtime",
    "rt_priority",
]

RT_PRIORITY_ENV = "TANDEM_RT_PRIORITY"
DEFAULT_RT_PRIORITY = 10


def rt_priority() -> int:
    """The SCHED_FIFO priority asked for ($TANDEM_RT_PRIORITY, default 10; 0: none);
    ValueError naming the variable if it is not an integer 0-99."""
    text = os.environ.get(RT_PRIORITY_ENV, "").strip()
    if not text:
        return DEFAULT_RT_PRIORITY
    if not text.isdigit() or not 0 <= int(text) <= 99:
        raise ValueError(f"{RT_PRIORITY_ENV}={text!r}: a SCHED_FIFO priority 1-99, or 0 for none")
    return int(text)


def _why_not(priority: int, exc: OSError) -> str:
    return (f"real time at normal priority: SCHED_FIFO {priority} not permitted ({exc.strerror}; "
            "needs root in a cpu cgroup with a real-time budget, or `ulimit -r` >= "
            f"{priority}): a loaded host can make this run late")  # fmt: skip


def claim_realtime(priority: int) -> str | None:
    """Put every thread of this process under SCHED_FIFO `priority`; None when done (or
    priority 0, or a platform without it), else the one line that says why not."""
    if priority == 0 or not hasattr(os, "sched_setscheduler"):
        return None
    param = os.sched_param(priority)
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    for i, tid in enumerate(tids):
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, param)
        except ProcessLookupError:  # a thread that ended meanwhile
            continue
        except OSError as exc:
            if i == 0:
                return _why_not(priority, exc)
    return None


def release_realtime() -> None:
    """Every thread of this process back to normal scheduling (the recorder's end-of-run
    work, which computes for a second or more without sleeping: under SCHED_FIFO it would
    keep a same-priority thread from running on its CPU)."""
    if not hasattr(os, "sched_setscheduler"):
        return
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    for tid in tids:
        try:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except OSError:  # (back to normal needs no privilege; a thread that ended)
            continue


def fifo_refusal(priority: int) -> str | None:
    """Whether this process's children may claim SCHED_FIFO `priority` (a probe on the
    calling thread, put back at once); None if they may, else the one line why not."""
    if priority == 0 or not hasattr(os, "sched_setscheduler"):
        return None
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        return _why_not(priority, exc)
    os.sched_setscheduler(0, policy, param)
    return None
