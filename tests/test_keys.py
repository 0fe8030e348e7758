"""comms/keys.py: the shared log topics are keyed by writer, and the table of what each
writer may put there (sitl/procs/options.writer_codes) covers exactly those topics and
the processes that write them."""

import pytest

from tandem.comms import keys
from tandem.sitl.procs.options import PROCESS_CODE, writer_codes


def test_a_shared_topic_is_keyed_by_its_writer_and_another_is_not():
    assert keys.log("/mavlink", "quad-sim") == "tandem/log/mavlink/quad-sim"
    assert keys.log("/quad/state") == "tandem/log/quad/state"
    with pytest.raises(ValueError, match="keyed by its writer"):
        keys.log("/failsafe")
    with pytest.raises(ValueError, match="has one writer"):
        keys.log("/quad/state", "quad-sim")
    assert keys.log_by("/failsafe", "ugv-ctrl") == "tandem/log/failsafe/ugv-ctrl"
    assert keys.log_by("/ugv/command", "ugv-ctrl") == "tandem/log/ugv/command"


def test_every_shared_topic_has_its_writers_codes():
    table = writer_codes()
    assert sorted(table) == sorted(keys.SHARED_LOG_TOPICS)
    # every port of the /mavlink table is some writer's, and only one's
    mav = [c for _, codes in table["/mavlink"].values() for c in codes]
    assert sorted(mav) == sorted(PROCESS_CODE.values())
    assert set(table["/failsafe"]) == {"quad-ctrl", "ugv-ctrl"}
    assert set(table["/params"]) == {"quad-sim", "ugv-sim", "quad-ctrl", "ugv-ctrl"}
