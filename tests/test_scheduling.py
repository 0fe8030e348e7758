"""The test session's own scheduling (tests/conftest.py): as root, the kernel's autogroups
are off while tests run, so that the niceness given to each test ranks its processes."""

import os
from pathlib import Path

import pytest

AUTOGROUP = Path("/proc/sys/kernel/sched_autogroup_enabled")


@pytest.mark.skipif(os.geteuid() != 0 or not os.access(AUTOGROUP, os.W_OK)
                    or os.environ.get("TANDEM_TEST_KEEP_AUTOGROUP"),
                    reason="needs root and a kernel with autogroups it may set")  # fmt: skip
def test_autogroups_are_off_while_the_tests_run():
    assert AUTOGROUP.read_text().strip() == "0"


@pytest.mark.skipif(os.geteuid() != 0, reason="niceness is only set as root")
def test_a_test_that_is_not_real_time_runs_at_niceness_10():
    assert os.getpriority(os.PRIO_PROCESS, 0) == 10
