"""``softseg rig watch``, ``rig virtual --watch`` and ``cosim --watch``: the live page on its three sources.

Each serves the page of :mod:`softseg.live.server` on ``127.0.0.1:port`` until Ctrl-C (SIGINT/SIGTERM):

* :func:`watch_rig` -- listens for the high level's stream on rig.toml's ``[watch] host:port``;
* :func:`watch_virtual` -- runs the virtual rig (lockstep, paced at ``speed`` times real time, or the
  process rig) with the stream on a loopback port, and keeps the page up after the run;
* :func:`watch_replay` -- replays a finished co-simulation's ``trace.csv`` at ``speed`` times real time.
"""

from __future__ import annotations

import math
import threading

from softseg.design.virtual.lockstep import run_lockstep_rig
from softseg.design.virtual.virtual_rig import run_virtual_rig
from softseg.errors import SoftsegError
from softseg.live.server import free_tcp_port, run_until_interrupted, serve
from softseg.live.stream import UdpWatchReceiver, WatchBuffer, replay_trace, trace_samples
from softseg.realtime.gains import load_gains
from softseg.realtime.watch import WatchPublisher

__all__ = ["watch_replay", "watch_rig", "watch_virtual"]


def _check_port(port) -> int:
    if port is None:
        return free_tcp_port()
    if not (isinstance(port, int) and 1 <= port <= 65535):
        raise SoftsegError(f"--port {port!r} must be an integer in 1..65535")
    return port


def _url(port: int) -> str:
    return f"http://127.0.0.1:{port}/"


def watch_rig(config, *, port: int | None = 5006, say=print, ready=None) -> int:
    """Serve the live view of the rig whose rig.toml is ``config`` (a RigConfig); 0 when stopped."""
    w = config.watch
    port = _check_port(port)
    if not w.enabled:
        say(f"note: {config.source} has [watch] enabled = false: the high level publishes nothing until it is true")
    buf = WatchBuffer(maxlen=int(w.window_s * w.rate_hz * 1.2) + 10)
    rx = UdpWatchReceiver(buf, (w.host, w.port)).start()
    try:
        server = serve(buf, port=port, window_s=w.window_s, rate_hz=w.rate_hz,
                       source=f"UDP {w.host}:{w.port} ({config.source})", title=f"softseg rig watch: {config.name}")
        if ready is not None:
            ready(server)
        return run_until_interrupted(server, say, _url(port))
    finally:
        rx.stop()


def _limits(gains, p_max_psi: float) -> dict:
    g = load_gains(gains)
    return {"p_max_psi": p_max_psi, "delta_th1_nm": g.modes.delta_th1_nm, "delta_th2_nm": g.modes.delta_th2_nm}


def watch_virtual(scenario, *, port: int | None = 5006, lockstep: bool = True, speed: float = 1.0,
                  rate_hz: float = 30.0, window_s: float = 30.0, say=print, ready=None, run_kwargs=None) -> int:
    """Run the virtual rig streaming on loopback and serve its live view; 0 after Ctrl-C if the run was ok.

    ``run_kwargs`` go to :func:`~softseg.design.virtual.lockstep.run_lockstep_rig` (or ``run_virtual_rig``).
    """

    port = _check_port(port)
    if not (math.isfinite(speed) and speed > 0):
        raise SoftsegError(f"--speed {speed!r} must be a finite number > 0")
    if not lockstep and speed != 1.0:
        raise SoftsegError("--speed paces the lockstep rig; the process rig runs in real time (add --lockstep)")
    kw = dict(run_kwargs or {})
    buf = WatchBuffer(maxlen=int(window_s * rate_hz * 1.2) + 10)
    rx = UdpWatchReceiver(buf, ("127.0.0.1", 0)).start()
    udp = rx.address[1]
    outcome: dict = {}

    def run() -> None:
        try:
            if lockstep:

                pub = WatchPublisher(("127.0.0.1", udp), rate_hz, **_limits(kw.get("gains"), 25.0))
                try:
                    res = run_lockstep_rig(scenario, watch=pub, speed=speed, **kw)
                finally:
                    pub.close()
            else:
                res = run_virtual_rig(scenario, watch_port=udp, **kw)
            m = res["metrics"]
            outcome["status"] = m.get("status", "ok")
            say(f"virtual rig on {res['scenario']}: wrote {res['trace']}; rmse {m.get('rmse_deg', math.nan):.3f} deg"
                f"; the page stays up (Ctrl-C to stop)")
        except Exception as e:   # noqa: BLE001 -- the page stays up and says why; the exit status tells
            outcome["error"] = e
            say(f"softseg: the virtual rig failed: {e}")

    worker = threading.Thread(target=run, name="softseg-virtual-rig", daemon=True)
    try:
        server = serve(buf, port=port, window_s=window_s, rate_hz=rate_hz, source=f"virtual rig, UDP 127.0.0.1:{udp}",
                       title="softseg rig watch: virtual rig")
        worker.start()
        if ready is not None:
            ready(server)
        run_until_interrupted(server, say, _url(port))
    finally:
        rx.stop()
    if "error" in outcome:
        err = outcome["error"]
        if isinstance(err, SoftsegError):
            raise err
        return 1
    return 0 if outcome.get("status", "ok") == "ok" else 1


def watch_replay(trace_csv, *, port: int | None = 5006, speed: float = 1.0, rate_hz: float = 30.0,
                 window_s: float = 30.0, gains=None, p_max_psi: float = math.nan, say=print, ready=None) -> int:
    """Replay a finished run's ``trace.csv`` on the live page at ``speed`` times real time; 0 when stopped."""
    port = _check_port(port)
    if not (math.isfinite(speed) and speed > 0):
        raise SoftsegError(f"--speed {speed!r} must be a finite number > 0")
    samples = trace_samples(trace_csv, rate_hz=rate_hz, **_limits(gains, p_max_psi))
    buf = WatchBuffer(maxlen=int(window_s * rate_hz * 1.2) + 10)
    stop = threading.Event()
    worker = threading.Thread(target=replay_trace, args=(buf, samples), kwargs={"speed": speed, "stop": stop},
                              name="softseg-replay", daemon=True)
    server = serve(buf, port=port, window_s=window_s, rate_hz=rate_hz, source=f"replay of {trace_csv} at {speed:g}x",
                   title="softseg cosim replay")
    worker.start()
    if ready is not None:
        ready(server)
    try:
        return run_until_interrupted(server, say, _url(port))
    finally:
        stop.set()
