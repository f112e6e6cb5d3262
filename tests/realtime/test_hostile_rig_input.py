"""Hostile or broken input to rig.toml, the calibration, the key file, scenarios, gains and the rig's set-up.

Each test is one probe and checks the defence: a one-line SoftsegError (exit 2 in the CLI) naming the key, or a
value that lands where it should.  The references are independent of the code under test: hand-computed
entropies, the emulated DACs' codes, the files left on disk, and the limits table of docs/rig.md.
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from softseg.deploy.units import unit_text
from softseg.errors import SoftsegError
from softseg.realtime.link import KEY_MIN_ENTROPY_BITS, Command, LinkError, create_key_file, key_entropy_bits, load_key
from softseg.realtime.rigconfig import rig_config_from_dict
from tests.support.hostile_rig import BusServer, base_rig, closed_port, rig_file
from tests.support.hostile_rig import cfg as _cfg
from tests.support.hostile_rig import cli as _cli
from tests.support.hostile_rig import one_line_exit_2 as _one_line_exit_2
from tests.support.rig import CAL

ROOT = Path(__file__).resolve().parents[2]
SRC = ROOT / "src"


@pytest.fixture
def bus_server():
    s = BusServer()
    yield s
    s.close()


# ---- calibration NaN/inf and wrong types ----------------------------------------------------------

@pytest.mark.parametrize("key, value", [
    ("reg_offset_v", math.nan), ("reg_offset_v", math.inf), ("reg_offset_v", 10.0),
    ("dac_channels", ["0", "1", "2"]), ("dac_channels", [0, 1, 2.9]), ("adc_mux_channel", True),
    ("adc_inputs", [0, 0, 0]), ("mux_address", 5000), ("dac_vref_v", -math.inf), ("opamp_gain", "3"),
    ("dac_channels", [0, 1]), ("monitor_offset_v", math.nan), ("p_max_psi", True),
])
def test_bad_calibration_is_exit_2_naming_the_key_and_rig_safe_still_vents(tmp_path, bus_server, key, value):
    """Reference: the emulated DACs -- after ``rig safe`` on a broken calibration all three are in power-down."""
    rig = rig_file(tmp_path, i2c={"virtual_bus": bus_server.address})
    text = rig.read_text()
    from softseg.files import toml_value

    bad = (f"{key} = nan" if isinstance(value, float) and math.isnan(value) else
           f"{key} = {'-inf' if value == -math.inf else 'inf'}" if isinstance(value, float) and math.isinf(value)
           else f"{key} = {toml_value(value)}")
    text = re.sub(rf"^{key} = .*$", bad, text, flags=re.M) if re.search(rf"^{key} = ", text, re.M) else \
        text.replace("[i2c.calibration]\n", f"[i2c.calibration]\n{bad}\n")
    rig.write_text(text)
    r = _cli("rig", "safe", "--rig", rig)
    if key in ("dac_channels", "mux_address"):       # where the DACs are is itself unknown: nothing to write to
        _one_line_exit_2(r, key, "nothing was written")
        assert all(d.code == 4000 and not d.power_down for d in bus_server.bus.dacs.values())
    else:
        _one_line_exit_2(r, key, "power-down", "instead")
        assert all(d.power_down == 0b01 and d.code == 0 for d in bus_server.bus.dacs.values())


def test_rig_safe_on_a_good_rig_writes_the_code_of_p_safe(tmp_path, bus_server):
    """Reference: D = round((offset + p_safe k) / gain / vref * 4096) by hand, p_safe = 1 psi."""
    rig = rig_file(tmp_path, i2c={"virtual_bus": bus_server.address})
    r = _cli("rig", "safe", "--rig", rig)
    assert r.returncode == 0, r.stderr
    want = round((0.0 + 1.0 * 0.2) / 3.0303 / 3.3 * 4096)
    assert [d.code for d in bus_server.bus.dacs.values()] == [want] * 3


# ---- safety limits ---------------------------------------------------------------------------------

@pytest.mark.parametrize("table, key, value", [
    ("safety", "watchdog_ms", 1e12), ("link", "max_age_ms", 1e15), ("link", "future_tolerance_ms", 1e15),
    ("low", "rate_hz", 1e5), ("low", "rate_hz", 1e-300), ("high", "rate_hz", 1e-300),
    ("mocap", "connect_timeout_s", 1e300), ("i2c", "bus", 10**30), ("safety", "slew_psi_s", 1e308),
])
def test_unbounded_safety_limits_are_refused(table, key, value):
    with pytest.raises(SoftsegError) as e:
        _cfg(**{table: {key: value}})
    msg = str(e.value)
    assert "\n" not in msg and f"{table}.{key}" in msg and "must be in" in msg


def test_replay_window_is_shorter_than_a_restart():
    """Reference: RestartSec=1 in the units; the widest replay window the limits allow is under it."""
    from softseg.realtime.rigconfig import SCHEMA

    widest_ms = SCHEMA["link"]["max_age_ms"][1][1] + SCHEMA["link"]["future_tolerance_ms"][1][1]
    assert "RestartSec=1" in unit_text("low", "/opt/softseg", _cfg()).split("\n")
    assert widest_ms < 1000.0


def test_a_command_sent_before_the_low_level_started_is_never_used():
    """A replay recorded before a restart, fresh enough for the receiver's window, stays at the safe output."""
    from softseg.realtime.lowlevel import LowLevel

    class Rx:
        def __init__(self, cmd):
            self.cmd = cmd

        def poll(self, timeout_s=0.0):
            return 0

        def latest(self):
            return self.cmd, 0.0

    class IO:
        def set_pressures(self, p):
            self.p = tuple(p)

        def read_pressures(self):
            return (1.0, 1.0, 1.0)

    cfg = _cfg()
    start = 1000.0
    old = Command(7, start - 0.010, (20.0, 20.0, 20.0), 0, start + 0.001)   # 10 ms before the start
    io = IO()
    low = LowLevel(cfg, io, Rx(old), clock=lambda: 5.0, not_before=start)
    for _ in range(3):
        low.step()
    assert low.state == "wait" and io.p == (1.0, 1.0, 1.0) and low.before_start == 1
    new = Command(8, start + 0.010, (20.0, 20.0, 20.0), 0, start + 0.011)
    low.rx.cmd = new
    low.step()
    assert low.state == "run"


# ---- the key file ----------------------------------------------------------------------------------

def test_a_fifo_key_file_is_refused_without_being_opened(tmp_path, monkeypatch):
    fifo = tmp_path / "link.key"
    os.mkfifo(fifo, 0o600)
    opened = []
    real_open = os.open

    def watch(path, *a, **kw):
        opened.append(os.fspath(path))
        if os.fspath(path) == str(fifo):
            raise AssertionError("load_key opened the FIFO")
        return real_open(path, *a, **kw)

    monkeypatch.setattr(os, "open", watch)
    with pytest.raises(LinkError, match="FIFO"):
        load_key(fifo)
    assert str(fifo) not in opened


@pytest.mark.parametrize("kind", ["symlink", "folder", "device"])
def test_other_non_regular_key_files_are_refused(tmp_path, kind):
    good = create_key_file(tmp_path / "good.key")
    p = tmp_path / "link.key"
    if kind == "symlink":
        p.symlink_to(good)
    elif kind == "folder":
        p.mkdir(mode=0o700)
    else:
        p = Path("/dev/zero")
    with pytest.raises(LinkError, match="not a regular file"):
        load_key(p)


def _write_key(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    os.chmod(path, 0o600)
    return path


@pytest.mark.parametrize("data, bits", [
    (bytes(32), 0.0),                       # one value: no entropy
    (b"ab" * 16, 32.0),                     # two values, equally often: 1 bit a byte
    (bytes(range(32)), 160.0),              # 32 distinct values: log2(32) = 5 bits a byte, nothing repeats
])
def test_key_entropy_estimate_by_hand(data, bits):
    assert key_entropy_bits(data) == pytest.approx(bits, abs=1e-9)


@pytest.mark.parametrize("data", [bytes(32), b"\xff" * 64, b"ab" * 32, b"password" * 32, b"0123456789" * 10])
def test_keys_without_entropy_are_refused(tmp_path, data):
    with pytest.raises(LinkError, match="entropy"):
        load_key(_write_key(tmp_path / "k.key", data))


def test_keys_of_keygen_and_of_common_tools_pass(tmp_path, monkeypatch):
    import base64
    import random
    import secrets

    rnd = random.Random(16)
    for i in range(200):
        assert load_key(create_key_file(tmp_path / f"k{i}.key")) is not None
    for _ in range(2000):                   # what openssl rand -hex 32 / -base64 32 / head -c 32 would write
        raw = rnd.randbytes(32)
        for data in (raw.hex().encode() + b"\n", base64.b64encode(raw) + b"\n"):
            assert key_entropy_bits(data) >= KEY_MIN_ENTROPY_BITS
    # a (vanishingly rare) poor draw is drawn again: create_key_file never writes a key load_key refuses
    draws = iter([bytes(32), b"ab" * 16, bytes(range(100, 132))])
    monkeypatch.setattr(secrets, "token_bytes", lambda n: next(draws))
    assert load_key(create_key_file(tmp_path / "retry.key")) == bytes(range(100, 132))


# ---- scenario and gains sizes ---------------------------------------------------------------------

@pytest.mark.parametrize("text, word", [
    ("[sensor]\nlatency_s = 1e9", "latency_s"), ("duration_s = 1e12", "duration_s"),
    ("controller_rate_hz = 1e7", "controller_rate_hz"), ('name = "../../.."', "name"),
    ('name = "a/b"', "name"), ('name = ".."', "name"), ("[plant]\nk = 1e300", "k"),
    ("duration_s = 3600.0\ncontroller_rate_hz = 2000.0", "controller periods"),
])
def test_scenario_sizes_and_names_are_bounded(tmp_path, text, word):
    from softseg.design.simulation.scenario import load_scenario

    p = tmp_path / "sc.toml"
    p.write_text(text + "\n")
    with pytest.raises(SoftsegError) as e:
        load_scenario(p)
    assert word in str(e.value) and "\n" not in str(e.value)


def test_scenario_name_cannot_leave_the_output_folder_from_the_cli(tmp_path):
    p = tmp_path / "sc.toml"
    p.write_text('name = "../../.."\nduration_s = 1.0\n')
    _one_line_exit_2(_cli("cosim", "--controller", "smc", "--scenario", p, cwd=tmp_path), "name")
    assert sorted(os.listdir(tmp_path)) == ["sc.toml"]


@pytest.mark.parametrize("text, word", [
    ("[smcndo]\nk_sf = 1e308", "k_sf"), ("[sensing]\np_pre_psi = 1e9", "p_pre_psi"),
    ("controller_rate_hz = 1e7", "controller_rate_hz"), ("[smc]\nlambda_s = 1e300", "lambda_s"),
])
def test_gains_are_bounded(tmp_path, text, word):
    from softseg.realtime.gains import load_gains

    p = tmp_path / "controller.toml"
    p.write_text(text + "\n")
    with pytest.raises(SoftsegError) as e:
        load_gains(p)
    assert word in str(e.value) and "must be in" in str(e.value)


def test_gains_that_do_not_fit_the_plant_are_one_line():
    import dataclasses

    from softseg.plant_fmu import Parameters
    from softseg.realtime.controllers import make_controller
    from softseg.realtime.gains import Gains

    g = Gains()
    g = dataclasses.replace(g, sensing=dataclasses.replace(g.sensing, p_pre_psi=8.0))
    with pytest.raises(SoftsegError, match="p_pre_psi"):
        make_controller("smcndo", Parameters(p_max_psi=5.0), g)


def test_high_level_scenario_reader_is_bounded(tmp_path):
    from softseg.realtime.highlevel import reference_from_toml

    for text, word in [("duration_s = 1e12", "duration_s"), ("[reference]\nrate_deg_s = 1e-300", "rate_deg_s"),
                       ("[reference]\npeak_deg = 1e9", "peak_deg"), ("reference = 3", "table")]:
        p = tmp_path / "s.toml"
        p.write_text(text + "\n")
        with pytest.raises(SoftsegError, match=word):
            reference_from_toml(p)


# ---- telemetry after a restart --------------------------------------------------------------------

def test_fixed_telemetry_name_rotates_to_the_next_free_number(tmp_path):
    cfg = _cfg(telemetry={"low": str(tmp_path / "low.csv")})
    assert cfg.telemetry_path("low") == tmp_path / "low.csv"
    (tmp_path / "low.csv").write_text("first run\n")
    assert cfg.telemetry_path("low") == tmp_path / "low.1.csv"
    (tmp_path / "low.1.csv").write_text("second run\n")
    (tmp_path / "low.3.csv").write_text("someone else's\n")
    assert cfg.telemetry_path("low") == tmp_path / "low.2.csv"
    assert (tmp_path / "low.csv").read_text() == "first run\n"          # nothing renamed or overwritten
    stamped = _cfg(telemetry={"high": str(tmp_path / "h_{stamp}.csv")})
    (tmp_path / "h_20260101-000000.csv").write_text("x")
    assert stamped.telemetry_path("high", "20260101-000000") == tmp_path / "h_20260101-000000.1.csv"


def test_a_restarted_low_level_writes_a_new_file_beside_the_old_one(tmp_path):
    from softseg.design.virtual.i2c_emulator import EmulatedBus
    from softseg.realtime.lowlevel import run_low
    from softseg.realtime.telemetry import read_telemetry

    class Rx:
        counters: dict = {}

        def poll(self, timeout_s=0.0):
            return 0

        def latest(self):
            return None

    cfg = _cfg(telemetry={"low": str(tmp_path / "low.csv")})
    for _ in range(2):                       # the first run, then what Restart=on-failure starts
        st = run_low(cfg, EmulatedBus(dac_vref_v=3.3), receiver=Rx(), n_periods=3, realtime=False,
                     handle_signals=False, log=lambda m: None)
        assert st["stopped_by"] == "n_periods"
    for name in ("low.csv", "low.1.csv"):
        header, rows, _ = read_telemetry(tmp_path / name)
        assert header[0] == "t_s" and len(rows) == 3


# ---- set-up failures ------------------------------------------------------------------------------

def test_rig_low_with_a_bus_nobody_serves_is_one_line_and_leaves_nothing(tmp_path):
    rig = rig_file(tmp_path, i2c={"virtual_bus": f"127.0.0.1:{closed_port()}"})
    _one_line_exit_2(_cli("rig", "low", "--rig", rig, "--no-realtime"), "I2C bus", "did not start")
    assert not (tmp_path / "low.csv").exists()


def test_rig_low_with_a_bus_number_that_cannot_exist_is_one_line(tmp_path):
    rig = rig_file(tmp_path, i2c={"bus": 1023})
    _one_line_exit_2(_cli("rig", "low", "--rig", rig, "--no-realtime"), "i2c-1023")
    assert not (tmp_path / "low.csv").exists()


def test_rig_low_link_and_telemetry_errors_are_one_line(tmp_path, bus_server):
    rig = rig_file(tmp_path, i2c={"virtual_bus": bus_server.address})
    os.chmod(tmp_path / "link.key", 0o644)
    _one_line_exit_2(_cli("rig", "low", "--rig", rig, "--no-realtime"), "chmod 600")
    os.chmod(tmp_path / "link.key", 0o600)
    (tmp_path / "taken.csv").write_text("keep me\n")
    _one_line_exit_2(_cli("rig", "low", "--rig", rig, "--no-realtime", "--telemetry", tmp_path / "taken.csv"),
                     "already exists")
    assert (tmp_path / "taken.csv").read_text() == "keep me\n"
    want = round((0.0 + 1.0 * 0.2) / 3.0303 / 3.3 * 4096)        # left at the safe output (p_safe = 1 psi)
    assert [d.code for d in bus_server.bus.dacs.values()] == [want] * 3


@pytest.mark.parametrize("value", ["-1", "0", "nan", "inf", "1e300"])
def test_rig_virtual_and_high_durations_are_checked_before_anything_is_written(tmp_path, value):
    out = tmp_path / "out"
    _one_line_exit_2(_cli("rig", "virtual", "--scenario", "object", "--duration-s", value, "--out", out,
                          cwd=tmp_path), "--duration")
    assert not out.exists() and not (tmp_path / "softseg-out").exists()
    rig = rig_file(tmp_path)
    _one_line_exit_2(_cli("rig", "high", "--rig", rig, "--duration-s", value, "--no-realtime"), "--duration")
    assert not (tmp_path / "high.csv").exists()


# ---- the fuzz test of rig.toml and the documented limits --------------------------------------------------

def _documented_limits() -> dict[str, tuple[float, float]]:
    """``| `table.key` | lo .. hi | ...`` rows of docs/rig.md's limits table."""
    text = (ROOT / "docs" / "rig.md").read_text()
    rows = re.findall(r"^\| `([a-z0-9_.]+)` \| (-?[0-9.e+]+) \.\. (-?[0-9.e+]+) \|", text, re.M)
    return {k: (float(lo), float(hi)) for k, lo, hi in rows}


def test_every_number_of_rig_toml_has_a_documented_range_equal_to_the_code():
    from softseg.realtime.i2c import CALIBRATION_RANGES
    from softseg.realtime.rigconfig import SCHEMA

    doc = _documented_limits()
    code = {f"{t}.{k}": rule for t, keys in SCHEMA.items() for k, (kind, rule, _) in keys.items()
            if kind in ("int", "float")}
    code.update({f"i2c.calibration.{k}": r for k, r in CALIBRATION_RANGES.items()})
    assert set(code) <= set(doc), sorted(set(code) - set(doc))
    for key, (lo, hi) in code.items():
        assert doc[key] == pytest.approx((lo, hi), rel=1e-12), key


def test_fuzzed_rig_toml_is_a_one_line_error_or_within_every_documented_limit():
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    from softseg.realtime.i2c import CALIBRATION_RANGES
    from softseg.realtime.rigconfig import SCHEMA, control_character

    doc = _documented_limits()
    keys = [(t, k) for t, rules in SCHEMA.items() for k in rules if k != "calibration"] + \
        [("i2c.calibration", k) for k in CALIBRATION_RANGES] + [("", "name")]
    hostile = st.one_of(
        st.text(max_size=30), st.text(alphabet="\n\r\x00\x1b\x7f\u2028[]=\"'-%$ ;/.", max_size=12),
        st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 1e-300, 0.0, -1.0, 5000, -1, 2**70]),
        st.floats(allow_nan=True, allow_infinity=True), st.integers(-2**40, 2**40), st.booleans(),
        st.lists(st.one_of(st.integers(-3, 10), st.floats(-1, 10), st.text(max_size=2)), max_size=5),
        st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))


    def near(key):
        """Values around the documented range (inside, at the ends, a little outside) and plausible text."""
        table, name = key
        rng = doc.get(f"{table}.{name}")
        if rng is None:
            return st.one_of(st.from_regex(r"[a-z0-9.-]{1,12}", fullmatch=True), st.just("/opt/soft seg/100%"))
        lo, hi = rng
        span = hi - lo
        values = st.one_of(st.floats(lo - 0.1 * span, hi + 0.1 * span), st.sampled_from([lo, hi]),
                           st.integers(math.floor(lo - 1), math.ceil(min(hi, lo + 1000)) + 1))
        if name in ("dac_channels", "adc_inputs"):
            return st.lists(st.integers(int(lo) - 1, int(hi) + 1), min_size=2, max_size=4)
        return values

    change = st.sampled_from(keys).flatmap(lambda k: st.tuples(st.just(k), st.sampled_from([0, 1, 2]).flatmap(
        lambda i: hostile if i == 0 else near(k))))

    @settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
    @given(st.lists(change, min_size=1, max_size=3))
    def check(changes):
        d = base_rig()
        d["i2c"]["calibration"] = dict(CAL)
        for (table, key), value in changes:
            if not table:
                d[key] = value
            elif table == "i2c.calibration":
                d["i2c"]["calibration"][key] = value
            else:
                d.setdefault(table, {})[key] = value
        try:
            cfg = rig_config_from_dict(d, "fuzz.toml")
        except SoftsegError as e:
            msg = str(e)
            assert msg.startswith("fuzz.toml: ") and "\n" not in msg and control_character(msg) is None
            return
        for t, rules in SCHEMA.items():
            for k, (kind, _, _) in rules.items():
                v = getattr(getattr(cfg, t), k)
                if kind in ("int", "float"):
                    lo, hi = doc[f"{t}.{k}"]
                    assert isinstance(v, int | float) and not isinstance(v, bool) and lo <= v <= hi, (t, k, v)
                elif kind in ("str", "path"):
                    assert control_character(str(v)) is None
        for k in CALIBRATION_RANGES:
            v = getattr(cfg.calibration, k)
            lo, hi = doc[f"i2c.calibration.{k}"]
            for x in (v if isinstance(v, tuple) else () if v is None else (v,)):
                assert not isinstance(x, bool) and lo <= x <= hi, (k, v)
        cal = cfg.calibration
        assert 0 <= cal.dac_code(0.0) < cal.code_max     # 0 psi (vented) is a code below the top
        assert cfg.safety.p_safe_psi <= cfg.safety.p_max_psi <= cal.p_max_psi
        assert control_character(cfg.name) is None
        for role in ("low", "high"):        # and every accepted config writes a unit systemd reads as written
            text = unit_text(role, cfg.deploy.low_root, cfg)
            sections = [ln for ln in text.split("\n") if ln.startswith("[")]
            assert sections == ["[Unit]", "[Service]", "[Install]"]

    check()


def test_a_slow_key_read_never_blocks_a_test(tmp_path):
    """The FIFO probe end to end, guarded: load_key in a child process must answer (not hang)."""
    fifo = tmp_path / "link.key"
    os.mkfifo(fifo, 0o600)
    code = textwrap.dedent(f"""
        from softseg.realtime.link import LinkError, load_key
        try:
            load_key({str(fifo)!r})
        except LinkError as e:
            print("refused:", e)
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "PYTHONPATH": str(SRC)})
    assert "refused:" in r.stdout and "FIFO" in r.stdout, (r.stdout, r.stderr)
