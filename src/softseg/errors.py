"""The one exception type the command line turns into a one-line error."""

__all__ = ["SoftsegError"]


class SoftsegError(Exception):
    """A user-facing failure: bad input, a missing tool, a failed check.

    The message is one line and names the file, key or value at fault.
    """
