"""The virtual rig's I2C bus at register level: TCA9548A + 3 x MCP4725 (same address) + ADS1115.

:class:`EmulatedBus` has the subset of ``smbus2.SMBus``'s API that :mod:`softseg.realtime.i2c` uses; every call
becomes the raw I2C frames the devices see, and the devices interpret them as their datasheets say, with
settable analog inputs, injected faults, a call log and an optional :class:`VirtualClock`.  What each device
does and how faults are injected: docs/rig.md, "The emulated I2C bus"; the real devices: "The I2C devices".
"""

from __future__ import annotations

import errno
import math
import time
from collections import Counter

__all__ = ["ADS1115", "MCP4725", "TCA9548A", "EmulatedBus", "RigDevices", "VirtualClock"]

_ADS_SPS = (8, 16, 32, 64, 128, 250, 475, 860)
_ADS_FS = (6.144, 4.096, 2.048, 1.024, 0.512, 0.256, 0.256, 0.256)


def _nack(addr: int) -> OSError:
    return OSError(errno.EREMOTEIO, f"Remote I/O error (no ACK from 0x{addr:02x})")


def _wired_and(values) -> int:
    """Several devices answering at once: the open-drain bus ANDs their bits."""
    out = 0xFF
    for v in values:
        out &= v
    return out


class VirtualClock:
    """A clock for the emulator whose ``sleep`` advances time instantly."""

    def __init__(self, t0: float = 0.0):
        self.t = float(t0)

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += max(0.0, float(dt))


class TCA9548A:
    def __init__(self):
        self.control = 0x00
        self.writes = 0

    def write(self, data: list[int]) -> None:
        if data:
            self.control = data[-1] & 0xFF
            self.writes += 1

    def read(self, n: int) -> list[int]:
        return [self.control] * n


class MCP4725:
    """One 12-bit DAC; ``volts`` is its output."""

    def __init__(self, vref: float = 5.0):
        self.vref = float(vref)
        self.code = 0
        self.power_down = 0
        self.eeprom_code = 0
        self.eeprom_pd = 0
        self.writes = 0

    @property
    def volts(self) -> float:
        return 0.0 if self.power_down else self.vref * self.code / 4096.0

    def write(self, data: list[int]) -> None:
        if not data:
            return
        cmd = data[0]
        if cmd >> 6 == 0b00:                         # fast mode: pairs, the last complete pair wins
            for k in range(0, len(data) - 1, 2):
                b0, b1 = data[k], data[k + 1]
                if b0 >> 6:                          # a following pair must be fast mode too
                    break
                self.power_down = (b0 >> 4) & 0b11
                self.code = ((b0 & 0x0F) << 8) | (b1 & 0xFF)
                self.writes += 1
        elif cmd >> 5 in (0b010, 0b011) and len(data) >= 3:
            self.power_down = (cmd >> 1) & 0b11
            self.code = ((data[1] & 0xFF) << 4) | ((data[2] >> 4) & 0x0F)
            self.writes += 1
            if cmd >> 5 == 0b011:
                self.eeprom_code, self.eeprom_pd = self.code, self.power_down
        # other commands (and incomplete frames) change nothing

    def read(self, n: int) -> list[int]:
        status = 0x80 | 0x40 | (self.power_down << 1)   # RDY, POR, PD1 PD0
        out = [status, self.code >> 4, (self.code & 0x0F) << 4,
               (self.eeprom_pd << 5) | (self.eeprom_code >> 8), self.eeprom_code & 0xFF]
        return (out * (n // 5 + 1))[:n]


class ADS1115:
    """The 16-bit ADC; ``voltage(index)`` gives the input volts (index 0..3)."""

    def __init__(self, voltage, clock):
        self.voltage = voltage
        self.clock = clock
        self.pointer = 0
        self.config = 0x8583                         # power-on default: single shot, idle, AIN0-AIN1, 2.048, 128 SPS
        self.lo_thresh, self.hi_thresh = 0x8000, 0x7FFF
        self.conversion = 0
        self._pending: int | None = None
        self._done_at = 0.0
        self.conversions = 0

    def _update(self) -> None:
        if self._pending is not None and self.clock() >= self._done_at:
            self.conversion, self._pending = self._pending, None
        if not (self.config >> 8) & 1 and self.clock() >= self._done_at:   # continuous mode
            self.conversion = self._sample()
            self._done_at = self.clock() + 1.0 / _ADS_SPS[(self.config >> 5) & 7]

    @property
    def busy(self) -> bool:
        self._update()
        return self._pending is not None

    def _sample(self) -> int:
        mux = (self.config >> 12) & 7
        if mux >= 4:
            v = self.voltage(mux - 4)
        else:
            p, n = ((0, 1), (0, 3), (1, 3), (2, 3))[mux]
            v = self.voltage(p) - self.voltage(n)
        fs = _ADS_FS[(self.config >> 9) & 7]
        if v != v:
            return 0
        return max(-32768, min(32767, math.floor(v / fs * 32768.0)))

    def write(self, data: list[int]) -> None:
        if not data:
            return
        self._update()
        self.pointer = data[0] & 0b11
        if len(data) < 3:
            return                                    # pointer only (or an incomplete register write)
        word = ((data[1] & 0xFF) << 8) | (data[2] & 0xFF)   # MSB first on the wire
        if self.pointer == 1:
            start = bool(word & 0x8000) and bool(word & 0x0100) and self._pending is None
            self.config = word & 0x7FFF
            if start:
                self._pending = self._sample()
                self._done_at = self.clock() + 1.0 / _ADS_SPS[(word >> 5) & 7]
                self.conversions += 1
            elif not word & 0x0100:
                self._done_at = self.clock() + 1.0 / _ADS_SPS[(word >> 5) & 7]
        elif self.pointer == 2:
            self.lo_thresh = word
        elif self.pointer == 3:
            self.hi_thresh = word
        # the conversion register is read-only

    def read(self, n: int) -> list[int]:
        self._update()
        if self.pointer == 0:
            word = self.conversion & 0xFFFF
        elif self.pointer == 1:
            word = self.config | (0 if self._pending is not None else 0x8000)
        else:
            word = self.lo_thresh if self.pointer == 2 else self.hi_thresh
        out = [word >> 8, word & 0xFF]                # MSB first on the wire
        return (out * (n // 2 + 1))[:n]


class EmulatedBus:
    """An ``smbus2.SMBus`` stand-in with the rig's devices on it."""

    def __init__(self, *, mux_address: int = 0x70, dac_address: int = 0x60, adc_address: int = 0x48,
                 dac_channels=(0, 1, 2), adc_channel: int | None = None, dac_vref_v: float = 5.0,
                 ain=(0.0, 0.0, 0.0, 0.0), analog=None, clock=None):
        self.clock = clock if clock is not None else time.monotonic
        self.ain = list(ain)
        self.analog = analog
        self.mux_address, self.dac_address, self.adc_address = mux_address, dac_address, adc_address
        self.dac_channels = tuple(dac_channels)
        self.adc_channel = adc_channel
        self.mux = TCA9548A()
        self.dacs = {ch: MCP4725(dac_vref_v) for ch in self.dac_channels}
        self.adc = ADS1115(self._voltage, self.clock)
        self.log: list[tuple] = []
        self.calls: Counter = Counter()
        self.fault_at: set[int] = set()
        self._fail_next = 0
        self.closed = False

    # ---- the rig's side -----------------------------------------------------------------------
    def _voltage(self, index: int) -> float:
        return float(self.analog(index)) if self.analog is not None else float(self.ain[index])

    @property
    def dac_volts(self) -> tuple[float, ...]:
        """The DAC output volts in ``dac_channels`` order (what the op-amps and regulators see)."""
        return tuple(self.dacs[ch].volts for ch in self.dac_channels)

    def fail_next(self, n: int) -> None:
        self._fail_next = int(n)

    # ---- the bus ------------------------------------------------------------------------------
    def _devices(self, addr: int) -> list:
        found = []
        if addr == self.mux_address:
            found.append(self.mux)
        if addr == self.adc_address and (self.adc_channel is None or self.mux.control >> self.adc_channel & 1):
            found.append(self.adc)
        if addr == self.dac_address:
            found += [d for ch, d in self.dacs.items() if self.mux.control >> ch & 1]
        return found

    def _call(self, method: str, addr: int, *args) -> list:
        if self.closed:
            raise OSError(errno.EBADF, "bus closed")
        index = len(self.log)
        self.log.append((method, addr, args))
        self.calls[method] += 1
        if self._fail_next > 0 or index in self.fault_at:
            self._fail_next = max(0, self._fail_next - 1)
            raise OSError(errno.EREMOTEIO, f"Remote I/O error (injected fault, call {index})")
        devices = self._devices(addr)
        if not devices:
            raise _nack(addr)
        return devices

    def _write(self, method, addr, data, *args):
        for d in self._call(method, addr, *args):
            d.write(list(data))

    def _write_read(self, method, addr, reg, n, *args) -> list[int]:
        devices = self._call(method, addr, *args)
        for d in devices:
            d.write([reg])
        reads = [d.read(n) for d in devices]
        return [_wired_and(col) for col in zip(*reads)]

    def write_byte(self, i2c_addr: int, value: int, force=None) -> None:
        self._write("write_byte", i2c_addr, [value & 0xFF], value)

    def read_byte(self, i2c_addr: int, force=None) -> int:
        devices = self._call("read_byte", i2c_addr)
        return _wired_and([d.read(1)[0] for d in devices])

    def write_byte_data(self, i2c_addr: int, register: int, value: int, force=None) -> None:
        self._write("write_byte_data", i2c_addr, [register, value], register, value)

    def read_byte_data(self, i2c_addr: int, register: int, force=None) -> int:
        return self._write_read("read_byte_data", i2c_addr, register, 1, register)[0]

    def write_i2c_block_data(self, i2c_addr: int, register: int, data, force=None) -> None:
        data = [int(b) & 0xFF for b in data]
        self._write("write_i2c_block_data", i2c_addr, [register, *data], register, tuple(data))

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int, force=None) -> list[int]:
        return self._write_read("read_i2c_block_data", i2c_addr, register, length, register, length)

    def read_word_data(self, i2c_addr: int, register: int, force=None) -> int:
        lo, hi = self._write_read("read_word_data", i2c_addr, register, 2, register)
        return lo | (hi << 8)                         # SMBus words are little-endian: first byte is the low one

    def write_word_data(self, i2c_addr: int, register: int, value: int, force=None) -> None:
        self._write("write_word_data", i2c_addr, [register, value & 0xFF, (value >> 8) & 0xFF], register, value)

    def close(self) -> None:
        self.closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


class RigDevices:
    """The rig's analog side around an :class:`EmulatedBus`, built from a rig.toml calibration.

    The DAC volts become regulator commands (DAC volts x op-amp gain -> regulator volts -> psi,
    :meth:`dac_psi`), and the chamber pressures set with :meth:`set_chamber_pressures` become the
    ADS1115's monitor volts.  Both virtual rigs (real time and lockstep) put the FMU on this.
    """

    def __init__(self, calibration, clock=None):
        cal = self.cal = calibration
        self._ain_to_chamber = {a: i for i, a in enumerate(cal.adc_inputs)}
        self._p = [1.0, 1.0, 1.0]          # chamber pressures seen by the monitors [psi]
        self.bus = EmulatedBus(mux_address=cal.mux_address, dac_address=cal.dac_address,
                               adc_address=cal.adc_address, dac_channels=cal.dac_channels,
                               adc_channel=cal.adc_mux_channel, dac_vref_v=cal.dac_vref_v, analog=self._analog,
                               clock=clock)

    def set_chamber_pressures(self, p_psi) -> None:
        self._p[:] = p_psi

    def _analog(self, ain: int) -> float:
        i = self._ain_to_chamber.get(ain)
        if i is None:
            return 0.0
        return self._p[i] / self.cal.monitor_psi_per_volt + self.cal.monitor_offset_v

    def dac_psi(self) -> tuple[float, float, float]:
        """The three regulator commands [psi] the DACs ask for now."""
        c = self.cal
        return tuple((v * c.opamp_gain - c.reg_offset_v) / c.reg_volts_per_psi for v in self.bus.dac_volts)

    def dacs_at_code(self, code: int) -> bool:
        return all(d.code == code for d in self.bus.dacs.values())
