"""The transport package's one error type for expected failures."""

__all__ = ["CommsError"]


class CommsError(OSError):
    """An expected transport failure the user can act on: an address in use, a peer
    gone silent, an endpoint closed. The message is one line naming the address."""
