"""The browser views (softseg.live) in a real headless Chromium (Debian's package; skipped when absent).

* ``softseg rig watch`` (a subprocess, as a lab runs it) serves the page while the lockstep virtual rig,
  paced at twice real time, streams the high level's datagrams to its UDP port on 127.0.0.1.  Read from the
  page (Bokeh's document model, over the DevTools protocol): the θ plot gains points over time, the mode
  shading appears, and only after the plant's contact with the plate (the FMU's ``in_contact`` in the run's
  trace: an independent witness), and the page logs no console error.  The screenshot goes to the test's
  folder, or with ``SOFTSEG_UPDATE_SCREENSHOT=1`` to ``docs/img/rig-watch.png`` (docs/rig.md shows it): a test
  run leaves the checkout as it found it.
* The page's data are the stream's: after the run the θ source holds as many points as datagrams were sent.

Every wait is an "eventually within N s" poll; nothing asserts a duration.
"""

from __future__ import annotations

import csv
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest

from tests.support.browser import Chromium, find_chromium

ROOT = Path(__file__).resolve().parents[2]
pytest.importorskip("bokeh", reason="the live views need Bokeh (pip install 'softseg[live]'; the test extra has it)")
pytestmark = pytest.mark.skipif(find_chromium() is None,
                                reason="no chromium on PATH: apt-get install chromium (.ci/run installs it)")

# the tip meets a plate at 4 deg on the way up (about 1.8 s), the plate goes at 6 s: the whole story in 6.5 s
DEMO = """
name = "watch-demo"
duration_s = 6.5
[reference]
start_deg = 0.0
peak_deg = 8.0
rate_deg_s = 3.0
t_start_s = 0.5
hold_s = 5.0
[obstacle]
angle_deg = 4.0
remove_at_s = 6.0
"""
THETA_POINTS = "(() => { const m = Bokeh.documents[0].get_model_by_name('theta'); return m ? m.data.t.length : -1 })()"
MODES = ("(() => { const m = Bokeh.documents[0].get_model_by_name('modes');"
         " return m ? {x0: Array.from(m.data.x0), mode: Array.from(m.data.mode)} : null })()")


def _free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_http(url: str, proc, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"rig watch exited with {proc.returncode}: {proc.stderr.read()}")
        try:
            if urllib.request.urlopen(url, timeout=2).status == 200:
                return
        except OSError:
            time.sleep(0.2)
    raise AssertionError(f"{url} did not answer within {timeout_s} s")


@pytest.fixture
def watch_rig(tmp_path):
    """``softseg rig watch --rig rig.toml --port P`` running; yields (url, udp_port)."""
    from softseg.design.virtual.virtual_rig import rig_toml_text

    udp, http = _free_port(socket.SOCK_DGRAM), _free_port()
    rig = tmp_path / "rig.toml"
    rig.write_text(rig_toml_text(tmp_path, low_port=9, mocap_port=9, data_port=9, controller="smcwndos", gains=None,
                                 duration_s=10.0, watch_port=udp))
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    proc = subprocess.Popen([sys.executable, "-m", "softseg.cli", "rig", "watch", "--rig", str(rig), "--port",
                             str(http)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    url = f"http://127.0.0.1:{http}/"
    try:
        _wait_http(url, proc)
        yield url, udp
    finally:
        proc.send_signal(2)   # SIGINT: what Ctrl-C does
        try:
            out, err = proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
        assert proc.returncode == 0, err
        assert url in out


def test_rig_watch_page_follows_the_virtual_rig(watch_rig, tmp_path, fmu2):
    from softseg.design.virtual.lockstep import run_lockstep_rig
    from softseg.realtime.watch import WatchPublisher

    url, udp = watch_rig
    scenario = tmp_path / "demo.toml"
    scenario.write_text(DEMO)
    with Chromium() as browser:
        browser.navigate(url)
        assert browser.wait_for(f"typeof Bokeh !== 'undefined' && Bokeh.documents.length > 0 && {THETA_POINTS} >= 0",
                                timeout_s=20), "the page did not build its Bokeh document"
        assert browser.evaluate(THETA_POINTS) == 0          # nothing streamed yet

        pub = WatchPublisher(("127.0.0.1", udp), 30.0, p_max_psi=25.0, delta_th1_nm=0.04, delta_th2_nm=0.015)
        result: dict = {}

        def run():
            result["res"] = run_lockstep_rig(scenario, out_dir=tmp_path / "run", fmu=fmu2, watch=pub, speed=2.0)

        rig = threading.Thread(target=run)
        rig.start()
        try:
            n1 = browser.wait_for(f"{THETA_POINTS} > 0 && {THETA_POINTS}", timeout_s=15)
            assert n1, "no θ point reached the page"
            n2 = browser.wait_for(f"{THETA_POINTS} > {n1} && {THETA_POINTS}", timeout_s=15)
            assert n2 and n2 > n1, f"the θ plot stopped at {n1} points"
            modes = browser.wait_for(f"{MODES} && {MODES}.x0.length > 0 && {MODES}", timeout_s=20)
            assert modes, "no mode shading appeared"
        finally:
            rig.join(timeout=60)
        res = result["res"]
        trace = list(csv.DictReader(open(res["trace"])))
        t_contact = next(float(r["t_s"]) for r in trace if float(r["in_contact"]) > 0)
        assert modes["mode"][0] == "compliant"
        assert modes["x0"][0] >= t_contact, (modes, t_contact)   # the shading follows the contact, never leads it
        # every datagram of the run reaches the page (loopback, a few hundred datagrams)
        n_end = browser.wait_for(f"{THETA_POINTS} >= {pub.sent} && {THETA_POINTS}", timeout_s=10)
        assert n_end == pub.sent, (n_end, pub.sent)
        assert browser.console_errors() == []
        folder = ROOT / "docs" / "img" if os.environ.get("SOFTSEG_UPDATE_SCREENSHOT") == "1" else tmp_path
        shot = folder / "rig-watch.png"
        shot.parent.mkdir(exist_ok=True)
        browser.screenshot(shot)
        assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cosim_watch_replays_the_run_on_the_page(tmp_path, fmu2):
    """``softseg cosim ... --watch --speed 8``: the page replays the finished run's trace, every sample of it."""
    from softseg.live.stream import trace_samples

    scenario = tmp_path / "demo.toml"
    scenario.write_text(DEMO)
    http = _free_port()
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    proc = subprocess.Popen([sys.executable, "-m", "softseg.cli", "cosim", "--controller", "smcwndos", "--scenario",
                             str(scenario), "--fmu", str(fmu2), "--out", str(tmp_path / "run"), "--watch", "--port",
                             str(http), "--speed", "8"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    url = f"http://127.0.0.1:{http}/"
    try:
        _wait_http(url, proc, timeout_s=60)
        n_samples = len(trace_samples(tmp_path / "run" / "trace.csv"))
        assert n_samples == 196     # 6.5 s at 30 Hz, both ends: 6.5 * 30 + 1
        with Chromium() as browser:
            browser.navigate(url)
            n1 = browser.wait_for(f"typeof Bokeh !== 'undefined' && Bokeh.documents.length > 0 && {THETA_POINTS}",
                                  timeout_s=20)
            assert n1, "no θ point on the page"
            n_end = browser.wait_for(f"{THETA_POINTS} >= {n_samples} && {THETA_POINTS}", timeout_s=20)
            assert n_end == n_samples
            modes = browser.evaluate(MODES)
            assert modes["mode"][:1] == ["compliant"]
            assert browser.console_errors() == []
    finally:
        proc.send_signal(2)
        out, err = proc.communicate(timeout=15)
    assert proc.returncode == 0, err
    assert "live view: " + url in out


def test_report_html_opens_without_errors_and_shows_its_table(tmp_path, sim):
    """write_report_html on two runs: self-contained, no console error, the table's values are the rows'."""
    import json

    from softseg.design.simulation.scenario import load_scenario
    from softseg.live.html import write_report_html
    from softseg.realtime.gains import Gains
    from tests.support.browser import SHOW_TAB, TABLE2_PROBE

    (tmp_path / "demo.toml").write_text(DEMO)
    sc = load_scenario(tmp_path / "demo.toml")
    runs, rows = [], []
    for name in ("smc", "smcwndos"):
        res = sim.run(name, sc, Gains())
        runs.append((name, res))
        m = res.metrics
        rows.append({"controller": name, "scenario": sc.name, "np": m["np"], "mpo_deg": m["mpo_deg"],
                     "rmse_deg": m["rmse_deg"], "contact_onset_s": m["contact_onset_s"],
                     "contact_detected_s": m["contact_detected_s"], "status": res.status})
    (tmp_path / "metrics.json").write_text(json.dumps({"table2": rows}))
    samples = [{"index": i, "k": 0.5 + i, "d": 1.0, "alpha": 0.02, "np": 0.1 * i, "mpo_deg": 0.2, "status": "ok"}
               for i in range(3)]
    path = write_report_html(tmp_path / "report.html", runs={sc.name: runs}, table2=rows, samples=samples,
                             p_max_psi=25.0, thresholds=(0.04, 0.015))
    assert "cdn.bokeh.org" not in path.read_text()
    expected = json.loads((tmp_path / "metrics.json").read_text())["table2"]
    with Chromium() as browser:
        browser.navigate(path.as_uri())
        assert browser.wait_for("typeof Bokeh !== 'undefined' && Bokeh.documents.length > 0", timeout_s=20)
        browser.evaluate(SHOW_TAB.format("Table 2"))
        shown = browser.wait_for(TABLE2_PROBE, timeout_s=15)
        browser.evaluate(SHOW_TAB.format("robustness"))
        assert browser.evaluate("Bokeh.documents[0].get_model_by_name('robustness').data.k.length") == 3
        assert browser.console_errors() == []
    assert [(p["c"], p["s"]) for p in shown] == [(r["controller"], r["scenario"]) for r in expected]
    for row, page in zip(expected, shown):
        for key in ("np", "mpo_deg", "rmse_deg", "contact_onset_s", "contact_detected_s"):
            value, text = page["cells"][key]
            if row[key] is None:
                assert (value, text) == (None, "–")
            else:
                assert value == row[key] and text == format(row[key], ".4g"), key
