"""comms/address.py: the one HOST:PORT and Zenoh-locator parser of the command lines."""

import pytest

from tandem.comms.address import (
    AddressError,
    NotHostPortError,
    PortOutOfRangeError,
    locator_address,
    split_host_port,
)


@pytest.mark.parametrize(
    ("text", "want"),
    [
        ("127.0.0.1:14550", ("127.0.0.1", 14550)),
        ("radio.local:1", ("radio.local", 1)),
        ("[::1]:8765", ("::1", 8765)),
        ("[fe80::1%eth0]:65535", ("fe80::1%eth0", 65535)),
    ],
)
def test_host_port_is_split_and_brackets_dropped(text, want):
    assert split_host_port(text, "--x") == want


@pytest.mark.parametrize(
    "text",
    ["14550", ":14550", "host:", "host:x", "::1:8765", "h:-1", "", "h:²", "h:١٢٣",
     "h:" + "9" * 5000, "[::1]]:80", "[[::1]:80"],
)  # fmt: skip
def test_what_is_not_host_port_is_named(text):
    with pytest.raises(
        NotHostPortError, match=r"^--x must be HOST:PORT \(\[HOST\]:PORT for IPv6\), got"
    ):
        split_host_port(text, "--x")


def test_a_port_out_of_range_names_the_range_allowed():
    with pytest.raises(
        PortOutOfRangeError, match=r"^--x h:0: port 0 is out of range \(1\.\.65535\)$"
    ):
        split_host_port("h:0", "--x")
    with pytest.raises(PortOutOfRangeError) as e:
        split_host_port("h:65536", "--x", min_port=0)
    assert (e.value.port, e.value.min_port) == (65536, 0)
    assert split_host_port("h:0", "--x", min_port=0) == ("h", 0)


@pytest.mark.parametrize(
    ("endpoint", "want"),
    [
        ("tcp/127.0.0.1:7447", ("tcp", "127.0.0.1:7447")),
        ("tls/[::1]:7447#iface=lo", ("tls", "[::1]:7447")),
        ("quic/h:1?prio=1#x=y", ("quic", "h:1")),
        ("unixsock-stream/tmp/zenoh.sock", ("unixsock-stream", "tmp/zenoh.sock")),
    ],
)
def test_a_locator_is_split_without_its_metadata_and_config(endpoint, want):
    assert locator_address(endpoint) == want


@pytest.mark.parametrize("endpoint", ["garbage", "/127.0.0.1:7447", "tcp/", "tcp/#x=y"])
def test_what_is_not_a_locator_is_refused(endpoint):
    with pytest.raises(AddressError, match="expected PROTO/ADDRESS"):
        locator_address(endpoint)
