"""The web servers softseg starts on this machine answer to local names only (Tornado; the live page, Dask's dashboard).

A server bound to 127.0.0.1 is still reachable from a web page elsewhere through DNS rebinding: the page's
name (``evil.example``) is made to resolve to 127.0.0.1, and the browser then sends ``Host: evil.example:PORT``
and, for a websocket, ``Origin: http://evil.example:PORT``.  Tornado lets a websocket whose Origin equals its
Host through without asking the application, and Bokeh serves a page to any Host, so the page got a session
token and the websocket.  :func:`local_only` puts a router in front of the application that answers any
other Host with 403 before the application sees the request (docs/rig.md, "Threat model and limits").
Tornado is imported when a server is made (it comes with Bokeh and Dask, the ``live`` extra).

Examples
--------
>>> local_host_pattern(("127.0.0.1", "localhost"))
'(127\\\\.0\\\\.0\\\\.1|localhost)$'
"""

from __future__ import annotations

import re
import socket
from collections.abc import Sequence
from typing import Any

__all__ = ["LOCAL_HOSTS", "local_only", "guard_application", "local_host_pattern", "free_tcp_port", "REFUSED"]

#: The host names softseg's servers answer to (the Host header, without the port).
LOCAL_HOSTS = ("127.0.0.1", "localhost")
#: The body of the 403 answer.
REFUSED = b"softseg: this server answers to 127.0.0.1 and localhost only (Host refused)\n"


def free_tcp_port() -> int:
    """A TCP port free on 127.0.0.1 now (for a server whose origins must name its port before it starts)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def local_host_pattern(hosts: Sequence[str]) -> str:
    """The regular expression of Tornado's ``HostMatches`` for exactly these host names (no port)."""
    return "(" + "|".join(re.escape(h.lower()) for h in hosts) + ")$"


def _refuse(request: Any) -> None:
    """Answer 403 on the request's connection (a Tornado callable route target)."""
    from tornado import httputil

    request.connection.write_headers(
        httputil.ResponseStartLine("HTTP/1.1", 403, "Forbidden"),
        httputil.HTTPHeaders({"Content-Type": "text/plain; charset=utf-8", "Content-Length": str(len(REFUSED))}),
        REFUSED)
    request.connection.finish()


def local_only(app: Any, hosts: Sequence[str]) -> Any:
    """A Tornado router that hands ``app`` the requests whose Host is one of ``hosts`` and refuses the rest.

    Parameters
    ----------
    app : tornado.web.Application (or any HTTPServerConnectionDelegate)
    hosts : sequence of str
        Host names without port (``127.0.0.1``, ``localhost``); compared case-insensitively.

    Returns
    -------
    tornado.routing.RuleRouter
        To pass to ``tornado.httpserver.HTTPServer`` in place of ``app``.
    """
    from tornado.routing import AnyMatches, HostMatches, Rule, RuleRouter

    return RuleRouter([Rule(HostMatches(local_host_pattern(hosts)), app), Rule(AnyMatches(), _refuse)])


def guard_application(app: Any, hosts: Sequence[str]) -> None:
    """Refuse other Hosts on an application already served (``app.default_router``: Dask's dashboard, whose
    HTTP server softseg does not make): the 403 rule goes first."""
    from tornado.routing import Matcher, Rule
    from tornado.web import RequestHandler

    pattern = re.compile(local_host_pattern(hosts))

    class OtherHost(Matcher):
        def match(self, request: Any) -> dict | None:
            return None if pattern.match(request.host_name) else {}

    class Refused(RequestHandler):
        def prepare(self) -> None:
            self.set_status(403)
            self.set_header("Content-Type", "text/plain; charset=utf-8")
            self.finish(REFUSED)

    app.default_router.rules.insert(0, Rule(OtherHost(), Refused))
