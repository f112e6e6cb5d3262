"""Live and interactive views in the browser (Bokeh): ``softseg rig watch``, ``--watch`` replays, ``report --html``.

Bokeh is an optional dependency (``pip install softseg[live]``); it is imported only by the functions that
serve or write a page, never by :mod:`softseg.realtime` (the Pis do not need it).

* :mod:`softseg.live.stream` -- the watcher's side of the stream: a UDP receiver that decodes the high
  level's datagrams (:mod:`softseg.realtime.watch`) into a rolling :class:`~softseg.live.stream.WatchBuffer`
  with the events derived from it, and a replay of a finished run's trace into the same buffer.
* :mod:`softseg.live.server` -- the Bokeh server application of the page.
* :mod:`softseg.live.html` -- the self-contained interactive HTML of the report.
"""

from __future__ import annotations

from softseg.errors import SoftsegError

__all__ = ["require_bokeh"]


def require_bokeh(what: str):
    """Import bokeh or raise a one-line SoftsegError saying how to install it."""

    try:
        import bokeh
    except ImportError:
        raise SoftsegError(f"{what} needs Bokeh: pip install 'softseg[live]' (or pip install bokeh)") from None
    return bokeh
