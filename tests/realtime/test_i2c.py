"""I2C drivers (softseg.realtime.i2c) on the register-level emulator (softseg.design.virtual.i2c_emulator).

Hand numbers, with CAL below: V_reg = 0.1 V + 0.2 V/psi * p, the op-amp gain is 2 and V_ref 5 V, so
p = 10 psi -> V_reg 2.1 V -> V_dac 1.05 V -> code round(1.05 / 5 * 4096) = round(860.16) = 860 -> 1.04980 V;
p_max = 30 psi -> V_reg 6.1 V -> V_dac 3.05 V -> code round(2498.56) = 2499.
Monitors: p = (V - 0.5 V) * 10 psi/V; the ADS1115 at +-4.096 V has 125 uV a count.
"""

from __future__ import annotations

import ast
import inspect
import math
import os
import subprocess
import sys
import weakref
from pathlib import Path

import pytest

from softseg.design.virtual.i2c_emulator import EmulatedBus, VirtualClock
from softseg.realtime import i2c
from softseg.realtime.i2c import (
    Calibration,
    I2CFault,
    LowLevelIO,
    ads1115_config,
    ads1115_volts,
    cycle_budget,
    mcp4725_fast_bytes,
)
from tests.support.blocked import PI_BLOCKED, run_blocked

CAL = {
    "p_max_psi": 30.0, "dac_vref_v": 5.0, "opamp_gain": 2.0, "reg_volts_per_psi": 0.2, "reg_offset_v": 0.1,
    "monitor_psi_per_volt": 10.0, "monitor_offset_v": 0.5, "adc_pga_fs_v": 4.096,
    "mux_address": 0x70, "dac_address": 0x60, "adc_address": 0x48, "dac_channels": [0, 1, 2], "adc_inputs": [0, 1, 2],
}
LSB_DAC = 5.0 / 4096
SRC = Path(__file__).resolve().parents[2] / "src"


def rig(cal=CAL, **kw):
    """A driver on an emulated bus with a virtual clock (the driver's sleeps advance it)."""
    c = Calibration.from_dict(cal)
    clock = VirtualClock()
    emu = EmulatedBus(mux_address=c.mux_address, dac_address=c.dac_address, adc_address=c.adc_address,
                      dac_channels=c.dac_channels, dac_vref_v=c.dac_vref_v, clock=clock, **kw)
    io = LowLevelIO(emu, c, sleep=clock.sleep, register_atexit=False)
    return io, emu, clock


def perfect_regulators(emu: EmulatedBus, c: Calibration):
    """analog(i): the monitor volts of a perfect regulator i fed by DAC i through the op-amp."""
    def analog(i):
        if i > 2:
            return 0.0
        v_reg = emu.dac_volts[c.adc_inputs.index(i)] * c.opamp_gain
        psi = (v_reg - c.reg_offset_v) / c.reg_volts_per_psi
        return c.monitor_offset_v + psi / c.monitor_psi_per_volt
    return analog


def dac_writes(emu):
    return [e for e in emu.log if e[0] == "write_i2c_block_data" and e[1] == 0x60]


# ---- out: psi -> DAC volts -----------------------------------------------------------------------
def test_pressures_give_the_hand_computed_dac_volts_on_the_right_channels():
    io, emu, _ = rig()
    codes = io.set_pressures((10.0, 20.0, 5.0))
    # 20 psi: V_reg 4.1, V_dac 2.05, round(1679.36) = 1679; 5 psi: V_reg 1.1, V_dac 0.55, round(450.56) = 451
    assert codes == (860, 1679, 451)
    assert emu.dac_volts == pytest.approx((5 * 860 / 4096, 5 * 1679 / 4096, 5 * 451 / 4096), abs=1e-12)
    assert emu.dac_volts == pytest.approx((1.05, 2.05, 0.55), abs=LSB_DAC / 2)
    # the regulators see the op-amp's output: 2 x V_dac = 0.1 + 0.2 p
    assert [2 * v for v in emu.dac_volts] == pytest.approx([2.1, 4.1, 1.1], abs=2 * LSB_DAC / 2)
    # the fast-write frame: address + 2 bytes, PD = 00
    assert dac_writes(emu)[0] == ("write_i2c_block_data", 0x60, (0x03, (0x5C,)))   # 860 = 0x35C


def test_channel_map_follows_the_calibration():
    cal = {**CAL, "dac_channels": [5, 2, 7]}
    io, emu, _ = rig(cal)
    io.set_pressures((10.0, 20.0, 5.0))
    assert emu.dacs[5].code == 860 and emu.dacs[2].code == 1679 and emu.dacs[7].code == 451
    assert emu.mux.control == 1 << 7


def test_clamping_to_p_max_and_never_above_its_code():
    io, emu, _ = rig()
    assert io.cal.code_max == 2499
    codes = io.set_pressures((-5.0, 1e6, math.nan))
    assert codes == (io.cal.dac_code(0.0), 2499, io.cal.dac_code(0.0))
    assert io.cal.dac_code(0.0) == round(0.1 / 2 / 5 * 4096)           # the regulator offset: 41
    io.set_pressures((30.0, 30.0001, math.inf))
    assert [d.code for d in emu.dacs.values()] == [2499, 2499, 2499]
    for _, _, (b0, (b1,)) in dac_writes(emu):
        assert ((b0 & 0x0F) << 8 | b1) <= 2499
    # a p_max beyond the DAC's range still caps at 4095
    big = Calibration.from_dict({**CAL, "p_max_psi": 100.0})
    assert big.code_max == 4095 and big.dac_code(100.0) == 4095


def test_mcp4725_fast_bytes():
    assert mcp4725_fast_bytes(0xABC) == (0x0A, 0xBC)
    assert mcp4725_fast_bytes(0, power_down=0b01) == (0x10, 0x00)
    with pytest.raises(ValueError):
        mcp4725_fast_bytes(4096)


# ---- in: ADC -> psi ------------------------------------------------------------------------------
def test_round_trip_psi_through_a_monitor_voltage():
    io, emu, _ = rig()
    emu.ain = [0.5 + 1.23, 0.5 + 2.5, 0.5, 0.0]                         # 12.3, 25, 0 psi
    assert io.read_pressures() == pytest.approx((12.3, 25.0, 0.0), abs=10 * 125e-6)


def test_round_trip_through_the_dacs_and_perfect_regulators():
    io, emu, _ = rig()
    emu.analog = perfect_regulators(emu, io.cal)
    p = io.cycle((5.0, 10.0, 20.0))
    # DAC step 5/4096 V * 2 / 0.2 V/psi = 0.0122 psi: within half of it, plus ADC counts
    assert p == pytest.approx((5.0, 10.0, 20.0), abs=0.0062 + 0.002)


def test_ads1115_config_bytes_and_big_endian_conversion():
    # OS | MUX=1xx | PGA 4.096 (001) | single shot | 860 SPS (111) | comparator off (11)
    assert ads1115_config(0) == (0xC3, 0xE3)
    assert ads1115_config(1) == (0xD3, 0xE3)
    assert ads1115_config(2, 2.048) == (0xE5, 0xE3)
    assert ads1115_volts(0x7F, 0xFF) == pytest.approx(4.096 * 32767 / 32768)    # +FS (minus 1 LSB)
    assert ads1115_volts(0x80, 0x00) == -4.096                                 # -FS
    assert ads1115_volts(0x00, 0x01) == pytest.approx(125e-6)
    assert ads1115_volts(0xFF, 0xFF) == pytest.approx(-125e-6)


def test_driver_reads_the_full_scale_codes_big_endian():
    io, emu, _ = rig()
    emu.ain = [10.0, -10.0, 0.0, 0.0]                                     # clip to 0x7FFF and 0x8000
    assert io.read_volts(0) == pytest.approx(4.096 * 32767 / 32768)
    assert emu.adc.conversion == 0x7FFF
    assert io.read_volts(1) == -4.096
    assert emu.adc.conversion & 0xFFFF == 0x8000
    cfg = [e for e in emu.log if e[0] == "write_i2c_block_data" and e[1] == 0x48]
    assert [e[2] for e in cfg] == [(0x01, (0xC3, 0xE3)), (0x01, (0xD3, 0xE3))]


def test_a_word_read_swaps_the_bytes_and_the_driver_never_does_one():
    io, emu, clock = rig()
    emu.ain = [0x1234 * 4.096 / 32768 + 1e-9, 0, 0, 0]
    assert io.read_volts(0) == pytest.approx(0x1234 * 4.096 / 32768)
    assert emu.read_word_data(0x48, 0x00) == 0x3412                       # what SMBus words do to the ADS1115
    io.cycle((1.0, 2.0, 3.0))
    io.safe()
    assert emu.calls["read_word_data"] == 1                               # only the test's own
    called = {n.attr for n in ast.walk(ast.parse(inspect.getsource(i2c))) if isinstance(n, ast.Attribute)}
    assert "read_i2c_block_data" in called and "write_i2c_block_data" in called
    assert not called & {"read_word_data", "write_word_data", "read_byte_data", "write_byte_data"}


def test_conversion_time_is_honoured():
    clock = VirtualClock()
    emu = EmulatedBus(clock=clock, ain=[1.0, 2.0, 0, 0])
    emu.write_i2c_block_data(0x48, 0x01, list(ads1115_config(0)))
    assert emu.read_i2c_block_data(0x48, 0x01, 2)[0] & 0x80 == 0           # busy
    assert emu.read_i2c_block_data(0x48, 0x00, 2) == [0, 0]                # the previous result
    clock.sleep(1 / 860 * 0.99)
    assert emu.read_i2c_block_data(0x48, 0x01, 2)[0] & 0x80 == 0
    clock.sleep(1 / 860 * 0.02)
    assert emu.read_i2c_block_data(0x48, 0x01, 2)[0] & 0x80
    assert ads1115_volts(*emu.read_i2c_block_data(0x48, 0x00, 2)) == pytest.approx(1.0, abs=125e-6)
    # the driver waits: three conversions take at least 3 / 860 s
    io = LowLevelIO(emu, CAL, sleep=clock.sleep, register_atexit=False)
    t0 = clock()
    io.read_pressures()
    assert clock() - t0 >= 3 / 860


def test_adc_that_never_finishes_raises_i2c_fault():
    clock = VirtualClock()
    emu = EmulatedBus(clock=clock)
    io = LowLevelIO(emu, CAL, sleep=lambda dt: None, register_atexit=False)   # time stands still
    with pytest.raises(I2CFault, match="OS never set"):
        io.read_volts(0)


# ---- the multiplexer -------------------------------------------------------------------------------
def test_mux_reselected_only_on_change():
    io, emu, _ = rig()
    io.write_dac(0, 100)
    io.write_dac(0, 200)
    io.write_dac(0, 300)
    assert emu.mux.writes == 1 and emu.calls["write_byte"] == 1
    io.set_pressures((1.0, 2.0, 3.0))                                     # 0 (cached), 1, 2
    assert emu.mux.writes == 3
    io.read_pressures()                                                   # the ADC is on the upstream bus
    assert emu.mux.writes == 3
    io.set_pressures((1.0, 2.0, 3.0))                                     # 2 -> 0 -> 1 -> 2
    assert emu.mux.writes == 6
    io.select(None)
    assert emu.mux.control == 0x00
    io.select(2)
    assert emu.mux.control == 0x04 and emu.mux.writes == 8


def test_cycle_counts_its_transactions():
    io, emu, _ = rig()
    io.cycle((1.0, 2.0, 3.0))
    # 3 mux + 3 DAC + 3 x (config + 1 poll + read)
    assert io.last_cycle.transactions == 15 == len(emu.log)
    assert io.last_cycle.bytes == 3 * 2 + 3 * 3 + 3 * (4 + 5 + 5) == 57
    io.cycle((1.0, 2.0, 3.0))
    assert io.last_cycle.transactions == 15


def test_emulated_mux_routes_writes_to_the_selected_dac():
    emu = EmulatedBus()
    emu.write_byte(0x70, 1 << 1)                                          # channel 1 selected
    emu.write_i2c_block_data(0x60, 0x08, [0x00])                          # meant for DAC 0
    assert emu.dacs[1].code == 0x800 and emu.dacs[0].code == 0
    emu.write_byte(0x70, 0x00)
    with pytest.raises(OSError):                                          # nobody behind the mux: NACK
        emu.write_i2c_block_data(0x60, 0x08, [0x00])
    emu.write_byte(0x70, 0b101)                                           # two at once both get it
    emu.write_i2c_block_data(0x60, 0x01, [0x23])
    assert emu.dacs[0].code == emu.dacs[2].code == 0x123
    # MCP4725 write-DAC-register command (010): 0x40, D11..D4, D3..D0 << 4
    emu.write_byte(0x70, 0b001)
    emu.write_i2c_block_data(0x60, 0x40, [0xAB, 0xC0])
    assert emu.dacs[0].code == 0xABC and emu.dacs[0].volts == pytest.approx(5 * 0xABC / 4096)


# ---- safe output ---------------------------------------------------------------------------------
def test_safe_and_close_write_the_safe_output_on_all_three():
    io, emu, _ = rig()
    io.set_pressures((20.0, 25.0, 30.0))
    io.safe(2.0)
    assert [d.code for d in emu.dacs.values()] == [io.cal.dac_code(2.0)] * 3
    io.close()                                                            # p_safe_psi = 0 by default
    assert [d.code for d in emu.dacs.values()] == [io.cal.dac_code(0.0)] * 3
    assert emu.closed and io.closed
    io.close()                                                            # a second close does nothing
    with pytest.raises(RuntimeError):
        io.set_pressures((1.0, 1.0, 1.0))


def test_close_with_power_down_gives_zero_volts():
    io, emu, _ = rig()
    io.set_pressures((20.0, 25.0, 30.0))
    io.close(power_down=True)
    assert emu.dac_volts == (0.0, 0.0, 0.0)
    assert all(d.power_down == 0b01 for d in emu.dacs.values())          # 1 kohm to ground


def test_context_manager_writes_the_safe_output_on_an_exception():
    io, emu, _ = rig()
    with pytest.raises(ZeroDivisionError), io:
        io.set_pressures((20.0, 25.0, 30.0))
        raise ZeroDivisionError
    assert [d.code for d in emu.dacs.values()] == [io.cal.dac_code(0.0)] * 3


def test_atexit_hook_writes_the_safe_output():
    c = Calibration.from_dict(CAL)
    emu = EmulatedBus()
    io = LowLevelIO(emu, c, register_atexit=False)
    io.set_pressures((20.0, 25.0, 30.0))
    i2c._atexit_safe(weakref.ref(io))
    assert [d.code for d in emu.dacs.values()] == [c.dac_code(0.0)] * 3 and io.closed


def test_sigterm_writes_the_safe_output():
    code = """
import atexit, os, signal
from softseg.realtime.i2c import LowLevelIO, install_sigterm_exit
from softseg.design.virtual.i2c_emulator import EmulatedBus
emu = EmulatedBus()
atexit.register(lambda: print([d.code for d in emu.dacs.values()]))   # runs after LowLevelIO's hook
io = LowLevelIO(emu, dict(p_max_psi=30, dac_vref_v=5, opamp_gain=2, reg_volts_per_psi=0.2, reg_offset_v=0.1,
                          monitor_psi_per_volt=10, monitor_offset_v=0.5))
install_sigterm_exit()
io.set_pressures((20.0, 25.0, 30.0))
print([d.code for d in emu.dacs.values()])
os.kill(os.getpid(), signal.SIGTERM)
signal.pause()
"""
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 128 + 15, r.stderr
    assert r.stdout.split("\n")[:2] == ["[1679, 2089, 2499]", "[41, 41, 41]"]


# ---- faults --------------------------------------------------------------------------------------
def test_short_burst_recovers_long_burst_raises_i2c_fault():
    io, emu, _ = rig()
    io.write_dac(0, 100)
    emu.fail_next(2)                                                      # attempts = 3: the third works
    io.write_dac(0, 200)
    assert emu.dacs[0].code == 200 and io.retries == 2
    emu.fail_next(3)
    with pytest.raises(I2CFault) as e:
        io.write_dac(0, 300)
    assert e.value.attempts == 3 and isinstance(e.value.cause, OSError) and e.value.address == 0x60
    assert emu.dacs[0].code == 200
    io.write_dac(0, 400)                                                  # the bus is back
    assert emu.dacs[0].code == 400


def test_a_fault_forgets_the_mux_cache():
    io, emu, _ = rig()
    io.write_dac(0, 100)
    assert emu.mux.writes == 1
    emu.fail_next(1)
    io.write_dac(0, 200)                                                  # fail, then re-select, then write
    assert emu.mux.writes == 2 and emu.dacs[0].code == 200


def test_fault_schedule_on_the_adc_and_safe_under_a_burst():
    io, emu, _ = rig()
    emu.ain = [1.5, 1.5, 1.5, 0.0]
    n = len(emu.log)
    emu.fault_at = {n + 1, n + 2}                                         # the first poll fails twice
    assert io.read_volts(0) == pytest.approx(1.5, abs=125e-6)
    io.set_pressures((20.0, 25.0, 30.0))
    emu.fail_next(3)                                                      # DAC 0 is lost, 1 and 2 are not
    with pytest.raises(I2CFault):
        io.safe()
    assert [d.code for d in emu.dacs.values()][1:] == [io.cal.dac_code(0.0)] * 2


# ---- calibration, budget, the Pi -----------------------------------------------------------------
def test_calibration_keys_are_checked():
    with pytest.raises(ValueError, match="p_max_ps"):
        Calibration.from_dict({**CAL, "p_max_ps": 1.0})
    missing = dict(CAL)
    del missing["opamp_gain"]
    with pytest.raises(ValueError, match="opamp_gain"):
        Calibration.from_dict(missing)
    with pytest.raises(ValueError, match="adc_pga_fs_v"):
        Calibration.from_dict({**CAL, "adc_pga_fs_v": 5.0})
    with pytest.raises(ValueError, match="dac_channels"):
        Calibration.from_dict({**CAL, "dac_channels": [0, 0, 1]})


def test_budget():
    b = cycle_budget()
    assert b["transactions"] == 15 and b["bytes"] == 57
    assert b["bus_s"] == pytest.approx(1.3725e-3)
    assert b["conversion_s"] == pytest.approx(3 / (860 * 0.9))
    assert 180 < b["max_rate_hz"] < 200                                    # bus-bound
    slow = cycle_budget(overhead_s=75e-6)                                  # with Linux + Python per transaction
    assert 150 < slow["max_rate_hz"] < 170


def test_realtime_i2c_imports_with_the_design_stack_and_numpy_blocked():
    code = """
from softseg.realtime.i2c import LowLevelIO, cycle_budget
from softseg.design.virtual.i2c_emulator import EmulatedBus, VirtualClock
clock = VirtualClock()
io = LowLevelIO(EmulatedBus(clock=clock, ain=[1.0, 1.0, 1.0, 0]), dict(
    p_max_psi=30, dac_vref_v=5, opamp_gain=2, reg_volts_per_psi=0.2, reg_offset_v=0.1,
    monitor_psi_per_volt=10, monitor_offset_v=0.5), sleep=clock.sleep)
print(io.cycle((1.0, 2.0, 3.0))[0], io.last_cycle.transactions)
io.close()
"""
    r = run_blocked(code, PI_BLOCKED | {"numpy", "smbus2"})
    assert r.returncode == 0, r.stderr
    p, n = r.stdout.split()
    assert float(p) == pytest.approx(5.0, abs=0.002) and n == "15"
