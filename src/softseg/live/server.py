"""The live page of ``softseg rig watch``: a Bokeh server application on 127.0.0.1.

One page session per browser tab reads the shared :class:`~softseg.live.stream.WatchBuffer` every :data:`TICK_MS`
and sets the whole window of θ, reference and target with the mode shaded, the pressures, Δ̂, the counters and the
last events.  What it shows, Pause, why Bokeh (and why not ``ColumnDataSource.stream``) and the models a script
reads from JavaScript: docs/rig.md, "The live view" ("Decisions" and "The live page").
"""

from __future__ import annotations

import html
import math

from softseg.design.localweb import LOCAL_HOSTS, free_tcp_port, local_only
from softseg.design.style import MODE_COLOURS, PRESSURE_COLOURS, mode_spans
from softseg.errors import SoftsegError
from softseg.live import require_bokeh

__all__ = ["TICK_MS", "LOCAL_HOSTS", "free_tcp_port", "make_document", "serve"]

TICK_MS = 200


def _deg(x: float) -> float:
    return math.degrees(x) if x is not None and math.isfinite(x) else math.nan


def mode_intervals(rows: list[dict]) -> dict:
    """The intervals of the rows' non-normal modes: {"x0", "x1", "mode", "color"} (columns)."""
    spans = mode_spans([d["t_s"] for d in rows], [d.get("mode") for d in rows])
    return {"x0": [a for a, _, _ in spans], "x1": [b for _, b, _ in spans], "mode": [m for _, _, m in spans],
            "color": [MODE_COLOURS[m] for _, _, m in spans]}


def _columns(rows: list[dict]) -> tuple[dict, dict, dict]:
    theta = {"t": [d["t_s"] for d in rows], "theta": [_deg(d["theta_rad"]) for d in rows],
             "ref": [_deg(d["theta_ref_rad"]) for d in rows], "target": [_deg(d["theta_target_rad"]) for d in rows]}
    p = {"t": theta["t"]}
    for i in (1, 2, 3):
        p[f"cmd{i}"] = [d[f"p_cmd_{i}_psi"] for d in rows]
        p[f"meas{i}"] = [d[f"p_{i}_psi"] for d in rows]
    dh = {"t": theta["t"], "delta_hat": [d["delta_hat_nm"] for d in rows],
          "evidence": [d["evidence_nm"] for d in rows]}
    return theta, p, dh


def _counters_html(buf, source: str) -> str:
    d = buf.last
    if d is None:
        return f"<b>waiting for the stream</b> on {html.escape(source)} (junk datagrams: {buf.junk})"
    cells = [("t", f"{d['t_s']:.2f} s"), ("high", d["state"] or "?"), ("mode", d["mode"] or "?"),
             ("low", d["low_state"] or "no reports"), ("frames", d["n_frames"]), ("invalid", d["n_invalid"]),
             ("sent", d["n_sent"]), ("hold", d["n_hold"]), ("safe", d["n_safe"]), ("send errors", d["n_send_errors"]),
             ("non-finite", d["n_nonfinite"]), ("bad stamp", d["n_bad_timestamp"]),
             ("implausible", d["n_implausible"]), ("reports", d["n_reports"]),
             ("step", f"{d['step_us']:.0f} µs" if math.isfinite(d["step_us"]) else "-"),
             ("samples", buf.n), ("lost", buf.lost), ("junk", buf.junk)]
    row = "".join(f"<td style='padding:0 8px'><small>{html.escape(k)}</small><br><b>{html.escape(str(v))}</b></td>"
                  for k, v in cells)
    return f"<small>{html.escape(source)}</small><table><tr>{row}</tr></table>"


def _events_html(buf) -> str:
    ev = buf.events_list()[-12:]
    if not ev:
        return "<b>events</b><br><small>none yet</small>"
    lines = "".join(f"<li><code>{t:8.2f} s</code> {html.escape(msg)}</li>" for t, msg in reversed(ev))
    return f"<b>events</b><ul style='margin:0'>{lines}</ul>"


def make_document(doc, buf, *, window_s: float = 30.0, rate_hz: float = 30.0, source: str = "",
                  title: str = "softseg rig watch") -> None:
    """Fill one Bokeh document (a page session) with the live view of ``buf``."""
    from bokeh.layouts import column, row
    from bokeh.models import ColumnDataSource, DataRange1d, Div, HoverTool, Range1d, Span, Toggle
    from bokeh.plotting import figure

    maxlen = int(window_s * rate_hz * 1.2) + 10
    n0, rows = buf.since(0)
    th, pr, dh = _columns(rows[-maxlen:])
    theta_src = ColumnDataSource(th, name="theta")
    p_src = ColumnDataSource(pr, name="pressures")
    d_src = ColumnDataSource(dh, name="delta_hat")
    mode_src = ColumnDataSource(mode_intervals(rows[-maxlen:]), name="modes")
    x = DataRange1d(follow="end", follow_interval=window_s, range_padding=0.0, only_visible=True)
    tools = "xpan,xwheel_zoom,box_zoom,reset,save"
    # fixed sizes: a stretching column inside a row collapses to nothing in some browsers
    kw = {"height": 250, "width": 900, "x_range": x, "tools": tools}
    f_theta = figure(title="θ, reference and target [deg]; mode shaded", y_axis_label="deg", **kw)
    f_theta.vstrip(x0="x0", x1="x1", source=mode_src, fill_color="color", fill_alpha=0.18, line_alpha=0.0,
                   legend_field="mode")
    f_theta.y_range = DataRange1d(renderers=[
        f_theta.line("t", "theta", source=theta_src, line_width=2, legend_label="θ"),
        f_theta.line("t", "ref", source=theta_src, line_dash="dashed", color="black", legend_label="reference"),
        f_theta.line("t", "target", source=theta_src, color="#8c564b", legend_label="target")])
    f_p = figure(title="pressures [psi]: commanded (solid), measured (dashed), p_max (red)", y_axis_label="psi", **kw)
    for i, c in zip((1, 2, 3), PRESSURE_COLOURS):
        f_p.line("t", f"cmd{i}", source=p_src, color=c, legend_label=f"p{i}")
        f_p.line("t", f"meas{i}", source=p_src, color=c, line_dash="dashed")
    f_d = figure(title="contact evidence D against Δ_th1 (dashed), Δ_th2 (dotted); Δ̂ [N·m]", y_axis_label="N·m",
                 **kw)
    f_d.line("t", "delta_hat", source=d_src, color="#17becf", line_width=1, legend_label="Δ̂")
    f_d.line("t", "evidence", source=d_src, color="black", line_width=2, legend_label="evidence D")
    for f in (f_theta, f_p, f_d):
        f.add_tools(HoverTool(tooltips=[("t", "@t{0.00} s"), ("value", "$y{0.000}")], mode="vline"))
        f.legend.location = "top_left"
        f.legend.click_policy = "hide"
    f_d.xaxis.axis_label = "t [s]"
    spans: dict = {}

    def limit_spans(d) -> None:
        if spans or d is None:
            return
        p_max, th1, th2 = d["p_max_psi"], d["delta_th1_nm"], d["delta_th2_nm"]
        if math.isfinite(p_max):
            # a scope's pressures are read against the limit: 0..p_max always in view
            f_p.y_range = Range1d(-0.02 * p_max, 1.05 * p_max)
            f_p.add_layout(Span(location=p_max, dimension="width", line_color="red", line_dash="dotted",
                                line_width=2))
        for v, dash in ((th1, "dashed"), (th2, "dotted")):
            if math.isfinite(v):   # D is signed: positive opposes the motion towards the path (a contact)
                f_d.add_layout(Span(location=v, dimension="width", line_color="gray", line_dash=dash))
        spans["done"] = True

    counters = Div(text=_counters_html(buf, source), width=1280)
    events = Div(text=_events_html(buf), width=360)
    pause = Toggle(label="Pause", button_type="default", width=100)
    pause.on_change("active", lambda attr, old, new: setattr(pause, "label", "Resume" if new else "Pause"))
    state = {"n": n0, "rows": rows[-maxlen:]}
    limit_spans(buf.last)

    def tick() -> None:
        counters.text = _counters_html(buf, source)
        events.text = _events_html(buf)
        limit_spans(buf.last)
        if pause.active:
            return
        n, new = buf.since(state["n"])
        state["n"] = n
        if not new:
            return
        # the whole window is set, not streamed: a streamed page once showed 216 points for 196 samples under
        # load (most likely a stream event crossing the page's first pull of the document); a replaced window
        # cannot hold more than the buffer; at 5 Hz and at most `maxlen` rows it is a few hundred kB/s on loopback
        window = (state["rows"] + new)[-maxlen:]
        state["rows"] = window
        theta_src.data, p_src.data, d_src.data = _columns(window)
        mode_src.data = mode_intervals(window)

    doc.title = title
    doc.add_root(column(row(Div(text=f"<h3 style='margin:4px'>{html.escape(title)}</h3>"), pause),
                        counters, row(column(f_theta, f_p, f_d), events)))
    doc.add_periodic_callback(tick, TICK_MS)


def serve(buf, *, port: int = 5006, window_s: float = 30.0, rate_hz: float = 30.0, source: str = "",
          title: str = "softseg rig watch", hosts: tuple[str, ...] = ()):
    """A started (not yet running) Bokeh server of the page on 127.0.0.1:``port``; run ``server.io_loop.start()``.

    Only requests whose Host is 127.0.0.1, localhost or one of ``hosts`` (a name configured to reach this
    machine, e.g. through an ssh tunnel) are answered; any other gets 403 before Bokeh sees it
    (:func:`softseg.design.localweb.local_only`).
    """
    require_bokeh("softseg rig watch")
    from bokeh.application import Application
    from bokeh.application.handlers.function import FunctionHandler
    from bokeh.server.server import BaseServer
    from bokeh.server.tornado import BokehTornado
    from bokeh.server.util import bind_sockets
    from tornado.httpserver import HTTPServer
    from tornado.ioloop import IOLoop

    def app(doc):
        make_document(doc, buf, window_s=window_s, rate_hz=rate_hz, source=source, title=title)

    try:
        sockets, port = bind_sockets("127.0.0.1", int(port))
    except OSError as e:
        raise SoftsegError(f"rig watch: cannot serve on 127.0.0.1:{port} ({e.strerror})") from None
    names = (*LOCAL_HOSTS, *hosts)
    tornado_app = BokehTornado({"/": Application(FunctionHandler(app))},
                               extra_websocket_origins=[f"{h}:{port}" for h in names])
    http = HTTPServer(local_only(tornado_app, names))
    http.add_sockets(sockets)
    server = BaseServer(IOLoop.current(), tornado_app, http)
    server.start()
    return server


def run_until_interrupted(server, say=print, url: str = "") -> int:
    """Run the server's IO loop until SIGINT/SIGTERM; 0."""
    import signal

    loop = server.io_loop

    def _stop(signum, frame):
        loop.add_callback_from_signal(loop.stop)

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    if url:
        say(f"live view: {url} (Ctrl-C to stop)")
    try:
        loop.start()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        server.stop()
    return 0
