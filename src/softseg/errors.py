"""The one exception type the command line turns into a one-line error."""

import re

__all__ = ["SoftsegError", "MAX_MESSAGE_CHARS"]

#: The longest message a SoftsegError shows [characters]; a longer one is cut with "...".
MAX_MESSAGE_CHARS = 4000
# line breaks and other control characters (C0, DEL, C1, U+2028/U+2029), in runs
_BREAKS = re.compile("[\x00-\x1f\x7f-\x9f\u2028\u2029]+")


class SoftsegError(Exception):
    """A user-facing failure: bad input, a missing tool, a failed check.

    The message is one line and names the file, key or value at fault.  By construction: ``str()`` of the
    error turns line breaks and control characters into a space and cuts the message at
    :data:`MAX_MESSAGE_CHARS`, so a value quoted from a hostile file (a CSV header cell holding newlines)
    cannot make it two lines.
    """

    def __str__(self) -> str:
        text = _BREAKS.sub(" ", super().__str__())
        return text if len(text) <= MAX_MESSAGE_CHARS else text[:MAX_MESSAGE_CHARS - 3] + "..."
