"""HOST:PORT addresses and Zenoh locators as tandem's command lines take them: the one
parser (`--gcs`, `--foxglove`, `--peer-link`, `--zenoh`, a Dask scheduler's tcp://).

An IPv6 host is written in brackets (`[::1]:14550`); the host returned is without them.
Errors are `AddressError` (a ValueError) with a one-line message naming the option and
what is wrong; each caller raises its own error type from it.
"""

from __future__ import annotations

__all__ = [
    "AddressError",
    "NotHostPortError",
    "PortOutOfRangeError",
    "locator_address",
    "split_host_port",
]


class AddressError(ValueError):
    """An address that cannot be used (one line)."""


class NotHostPortError(AddressError):
    """Not of the form HOST:PORT."""


class PortOutOfRangeError(AddressError):
    """HOST:PORT with a port outside the range allowed (`port`, `min_port`)."""

    def __init__(self, message: str, port: int, min_port: int) -> None:
        super().__init__(message)
        self.port, self.min_port = port, min_port


def split_host_port(text: str, what: str, *, min_port: int = 1) -> tuple[str, int]:
    """HOST:PORT → (host without brackets, port), the port in min_port..65535.

    NotHostPortError: "WHAT must be HOST:PORT ([HOST]:PORT for IPv6), got 'TEXT'";
    PortOutOfRangeError: "WHAT TEXT: port N is out of range (MIN..65535)".
    """
    host, _, port = text.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    elif ":" in host:
        host = ""  # an IPv6 address without brackets: its port is ambiguous
    if (not host or "[" in host or "]" in host
            or not (port.isascii() and port.isdigit() and len(port) <= 5)):  # fmt: skip
        raise NotHostPortError(f"{what} must be HOST:PORT ([HOST]:PORT for IPv6), got {text!r}")
    n = int(port)
    if not min_port <= n < 65536:
        raise PortOutOfRangeError(
            f"{what} {text}: port {n} is out of range ({min_port}..65535)", n, min_port
        )
    return host, n


def locator_address(endpoint: str) -> tuple[str, str]:
    """A Zenoh locator PROTO/ADDRESS[?METADATA][#CONFIG] → (proto, address): the address
    without its metadata and configuration parts (for tcp/, udp/, tls/, quic/, ws/ a
    HOST:PORT, for unixsock-stream/ a path). AddressError if there is no PROTO/ADDRESS."""
    proto, slash, rest = endpoint.partition("/")
    address = rest.split("#", 1)[0].split("?", 1)[0]
    if not slash or not proto or not address:
        raise AddressError(f"{endpoint}: expected PROTO/ADDRESS, e.g. tcp/127.0.0.1:7447")
    return proto, address
