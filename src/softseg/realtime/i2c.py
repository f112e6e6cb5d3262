"""smbus2 drivers for the low-level Pi: TCA9548A mux, 3 x MCP4725 DAC, ADS1115 ADC.

Runs on the rig's low-level Raspberry Pi: stdlib and ``smbus2`` only (and
``smbus2`` only when :meth:`LowLevelIO.open` is used), plain floats.

The TCA9548A mux, the three MCP4725 DACs (fast-write; they keep their last output if this process dies, so the
safe output is written on every way out that software can catch) and the ADS1115 (single shot, read as two
big-endian bytes, never ``read_word_data``); the calibration, the bus budget and the faults are in docs/rig.md,
"The I2C devices", "Calibration" and "I2C budget".
"""

from __future__ import annotations

import atexit
import math
import signal
import time
import weakref
from dataclasses import dataclass

from softseg.errors import SoftsegError

__all__ = [
    "ADS1115_DR",
    "CALIBRATION_RANGES",
    "ADS1115_PGA",
    "Calibration",
    "CycleStats",
    "I2CFault",
    "LowLevelIO",
    "ads1115_config",
    "ads1115_volts",
    "cycle_budget",
    "install_sigterm_exit",
    "mcp4725_fast_bytes",
]

#: ADS1115 full-scale volts -> PGA bits (config bits 11:9).
ADS1115_PGA = {6.144: 0b000, 4.096: 0b001, 2.048: 0b010, 1.024: 0b011, 0.512: 0b100, 0.256: 0b101}
#: ADS1115 samples per second -> DR bits (config bits 7:5).
ADS1115_DR = {8: 0b000, 16: 0b001, 32: 0b010, 64: 0b011, 128: 0b100, 250: 0b101, 475: 0b110, 860: 0b111}
ADS_CONVERSION = 0x00
ADS_CONFIG = 0x01
ADS_SPS = 860
#: The ADS1115's internal oscillator is good to +-10 %: wait this long before the first poll.
ADS_WAIT_S = 1.0 / (ADS_SPS * 0.9)
ADS_POLL_S = 100e-6
ADS_MAX_POLLS = 20


class I2CFault(SoftsegError, RuntimeError):
    """A bus transaction still failed after its retries: go to the safe state.

    A :class:`~softseg.errors.SoftsegError` (one line naming the device's address); still a ``RuntimeError``
    for code that caught it as one.
    """

    def __init__(self, what: str, address: int, attempts: int, cause: BaseException | None = None):
        super().__init__(f"I2C {what} at 0x{address:02x} failed after {attempts} attempt(s): {cause!r}")
        self.what = what
        self.address = address
        self.attempts = attempts
        self.cause = cause


#: ``[i2c.calibration]`` key -> inclusive (low, high) range; docs/rig.md "Threat model and limits" explains each.
CALIBRATION_RANGES: dict[str, tuple] = {
    "p_max_psi": (0.1, 200.0),             # the regulators' range; safety.p_max_psi is checked against it
    "dac_vref_v": (2.7, 5.5),              # MCP4725 supply (V_ref = V_DD) range
    "opamp_gain": (1.0, 20.0),             # a non-inverting stage has a gain >= 1
    "reg_volts_per_psi": (0.001, 10.0),
    "reg_offset_v": (-1.0, 1.0),           # the regulator's command at 0 psi (0 V on ITV-type regulators)
    "monitor_psi_per_volt": (0.01, 1000.0),
    "monitor_offset_v": (-6.144, 6.144),   # within the ADS1115's widest input range
    "adc_pga_fs_v": (0.256, 6.144),        # and one of ADS1115_PGA
    "mux_address": (0x70, 0x77),           # TCA9548A A2..A0
    "dac_address": (0x60, 0x67),           # MCP4725 (A2 A1 factory-set, A0 pin)
    "adc_address": (0x48, 0x4B),           # ADS1115 ADDR pin
    "dac_channels": (0, 7),                # TCA9548A channels, three distinct
    "adc_inputs": (0, 3),                  # ADS1115 AIN0..AIN3, three distinct
    "adc_mux_channel": (0, 7),             # or absent: the upstream bus
}
_FLOAT_KEYS = ("p_max_psi", "dac_vref_v", "opamp_gain", "reg_volts_per_psi", "reg_offset_v",
               "monitor_psi_per_volt", "monitor_offset_v", "adc_pga_fs_v")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _show(v) -> str:
    t = repr(v).replace("\n", " ")
    return t if len(t) <= 40 else t[:37] + "..."


@dataclass(frozen=True)
class Calibration:
    """The I/O chain's parameters; :meth:`from_dict` takes rig.toml's table (unit-suffixed keys)."""

    p_max_psi: float
    dac_vref_v: float
    opamp_gain: float
    reg_volts_per_psi: float
    reg_offset_v: float
    monitor_psi_per_volt: float
    monitor_offset_v: float
    adc_pga_fs_v: float = 4.096
    mux_address: int = 0x70
    dac_address: int = 0x60
    adc_address: int = 0x48
    dac_channels: tuple[int, int, int] = (0, 1, 2)
    adc_inputs: tuple[int, int, int] = (0, 1, 2)
    adc_mux_channel: int | None = None

    @classmethod
    def from_dict(cls, d: dict) -> Calibration:
        """The calibration of rig.toml's ``[i2c.calibration]`` table; ValueError names the key and value.

        Types are strict (a number is not a bool or a string, a channel is an integer) and every value
        must lie in :data:`CALIBRATION_RANGES`; see :meth:`__post_init__` for the relations.
        """
        if not isinstance(d, dict):
            raise ValueError("the calibration must be a table")
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown I2C calibration key(s): {', '.join(map(str, unknown))}")
        missing = [k for k in _FLOAT_KEYS[:7] if k not in d]
        if missing:
            raise ValueError(f"missing key {missing[0]}")
        kw = dict(d)
        for k in ("dac_channels", "adc_inputs"):
            if k in kw:
                v = kw[k]
                if not isinstance(v, list | tuple) or len(v) != 3 or not all(_is_int(c) for c in v):
                    raise ValueError(f"{k} = {_show(v)} must be a list of three integers")
                kw[k] = tuple(v)
        for k in ("mux_address", "dac_address", "adc_address", "adc_mux_channel"):
            if k in kw and not _is_int(kw[k]):
                raise ValueError(f"{k} = {_show(kw[k])} must be an integer")
        for k in _FLOAT_KEYS:
            if k in kw:
                if not _is_number(kw[k]):
                    raise ValueError(f"{k} = {_show(kw[k])} must be a number")
                kw[k] = float(kw[k])
        return cls(**kw)

    def __post_init__(self):
        for k, (lo, hi) in CALIBRATION_RANGES.items():
            v = getattr(self, k)
            if k in ("dac_channels", "adc_inputs"):
                if len(v) != 3 or not all(_is_int(c) and lo <= c <= hi for c in v) or len(set(v)) != 3:
                    raise ValueError(f"{k} = {_show(list(v))} must be 3 distinct integers {lo}..{hi}")
                continue
            if v is None and k == "adc_mux_channel":
                continue
            if not _is_number(v) or not math.isfinite(v):
                raise ValueError(f"{k} = {_show(v)} must be a finite number")
            if not lo <= v <= hi:
                raise ValueError(f"{k} = {_show(v)} must be in {_show(lo)}..{_show(hi)}")
        if self.adc_pga_fs_v not in ADS1115_PGA:
            raise ValueError(f"adc_pga_fs_v = {self.adc_pga_fs_v!r} must be one of {sorted(ADS1115_PGA)}")
        # the safe side must be inside the DAC's range: 0 psi has a code below that of p_max (with
        # reg_offset_v = 10 on a 3.3 V DAC "0 psi" would be the full-scale code, and so the safe output)
        if self.dac_code_unclamped(0.0) >= self.code_max:
            raise ValueError(f"reg_offset_v = {self.reg_offset_v!r}: the code of 0 psi "
                             f"({self.dac_code_unclamped(0.0)}) is not below that of p_max_psi ({self.code_max}); "
                             "check reg_offset_v, reg_volts_per_psi, opamp_gain, dac_vref_v")

    # ---- conversions ------------------------------------------------------------------------
    def dac_code_unclamped(self, psi: float) -> int:
        v_dac = (self.reg_offset_v + psi * self.reg_volts_per_psi) / self.opamp_gain
        return round(v_dac / self.dac_vref_v * 4096.0)

    @property
    def code_max(self) -> int:
        """The highest code ever written: that of p_max_psi (and at most 4095)."""
        return max(0, min(4095, self.dac_code_unclamped(self.p_max_psi)))

    def clamp_psi(self, psi: float) -> float:
        if psi != psi:   # NaN: the safe side
            return 0.0
        return min(max(float(psi), 0.0), self.p_max_psi)

    def dac_code(self, psi: float) -> int:
        """Code for ``psi`` after clamping to [0, p_max]; never above :attr:`code_max`."""
        return max(0, min(self.code_max, self.dac_code_unclamped(self.clamp_psi(psi))))

    def dac_volts(self, code: int) -> float:
        return self.dac_vref_v * code / 4096.0

    def monitor_psi(self, volts: float) -> float:
        return (volts - self.monitor_offset_v) * self.monitor_psi_per_volt


# ---- register encodings -------------------------------------------------------------------------
def mcp4725_fast_bytes(code: int, power_down: int = 0) -> tuple[int, int]:
    """The fast-write frame's two bytes: [(PD1 PD0 << 4) | D11..D8, D7..D0]."""
    if not 0 <= code <= 4095 or not 0 <= power_down <= 3:
        raise ValueError(f"MCP4725 code {code} / power-down {power_down} out of range")
    return ((power_down << 4) | (code >> 8), code & 0xFF)


def ads1115_config(ain: int, pga_fs_v: float = 4.096, sps: int = ADS_SPS) -> tuple[int, int]:
    """Config word for one single-shot single-ended conversion, as (msb, lsb) big-endian bytes.

    OS=1 (start), MUX=0b100+ain (AINx vs GND), PGA, MODE=1 (single shot), DR, comparator off (QUE=11).
    """
    word = (1 << 15) | ((0b100 | ain) << 12) | (ADS1115_PGA[pga_fs_v] << 9) | (1 << 8) | (ADS1115_DR[sps] << 5) | 0b11
    return (word >> 8) & 0xFF, word & 0xFF


def ads1115_volts(msb: int, lsb: int, pga_fs_v: float = 4.096) -> float:
    """Signed volts from the conversion register's big-endian bytes: 0x7FFF -> +FS(1-2^-15), 0x8000 -> -FS."""
    raw = (msb << 8) | lsb
    if raw & 0x8000:
        raw -= 0x10000
    return raw * pga_fs_v / 32768.0


def cycle_budget(bus_hz: float = 400e3, sps: int = ADS_SPS, polls: int = 1, overhead_s: float = 0.0) -> dict:
    """One set+read cycle's I2C budget: transactions, bytes, bus time, conversion time, total, max rate."""
    # (bytes, extra START/STOP bits) per transaction
    tx = {"mux": (2, 2), "dac": (3, 2), "adc_config": (4, 2), "adc_poll": (5, 3), "adc_read": (5, 3)}
    n = {"mux": 3, "dac": 3, "adc_config": 3, "adc_poll": 3 * polls, "adc_read": 3}
    nbytes = sum(n[k] * tx[k][0] for k in tx)
    bits = sum(n[k] * (9 * tx[k][0] + tx[k][1]) for k in tx)
    bus_s = bits / bus_hz
    conv_s = 3.0 / (sps * 0.9)                 # worst case of the +-10 % oscillator, polled or not
    ntx = sum(n.values())
    total = bus_s + conv_s + ntx * overhead_s
    return {"transactions": ntx, "bytes": nbytes, "bits": bits, "bus_s": bus_s, "conversion_s": conv_s,
            "cycle_s": total, "max_rate_hz": 1.0 / total}


@dataclass
class CycleStats:
    transactions: int = 0
    bytes: int = 0
    seconds: float = 0.0


def install_sigterm_exit() -> None:
    """Turn SIGTERM into SystemExit, so ``finally`` blocks, context managers and atexit write the safe output."""
    def _handler(signum, frame):
        raise SystemExit(128 + signum)
    signal.signal(signal.SIGTERM, _handler)


def _atexit_safe(ref):
    io = ref()
    if io is not None and not io.closed:
        try:
            io.close()
        except Exception:  # noqa: BLE001 - last chance, nothing to report to
            pass


class LowLevelIO:
    """Three regulator commands out, three pressure monitors in.

    ``bus`` is an ``smbus2.SMBus`` (or :class:`softseg.design.virtual.i2c_emulator.EmulatedBus`).
    ``sleep`` and ``clock`` may be replaced (the emulator's virtual clock in tests).
    """

    def __init__(self, bus, calibration: Calibration | dict, *, attempts: int = 3, p_safe_psi: float = 0.0,
                 sleep=time.sleep, register_atexit: bool = True):
        self.cal = calibration if isinstance(calibration, Calibration) else Calibration.from_dict(calibration)
        if attempts < 1:
            raise ValueError("attempts must be >= 1")
        self.bus = bus
        self.attempts = int(attempts)
        self.p_safe_psi = float(p_safe_psi)
        self.sleep = sleep
        self.closed = False
        self._channel: int | None = None       # cached mux selection; None = unknown
        self.transactions = 0                   # successful transactions since start
        self.bytes = 0                          # bytes on the bus (address bytes included) since start
        self.retries = 0                        # failed attempts since start
        self.last_cycle = CycleStats()
        self.codes: list[int | None] = [None, None, None]         # last written DAC codes
        self._cfg = [ads1115_config(a, self.cal.adc_pga_fs_v) for a in self.cal.adc_inputs]
        if register_atexit:
            atexit.register(_atexit_safe, weakref.ref(self))

    @classmethod
    def open(cls, bus_number: int, calibration, **kw) -> LowLevelIO:
        """Open ``/dev/i2c-<bus_number>`` with smbus2 (imported here only)."""
        from smbus2 import SMBus
        return cls(SMBus(bus_number), calibration, **kw)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    # ---- transactions -----------------------------------------------------------------------
    def _xfer(self, what: str, address: int, nbytes: int, channel: int | None, fn, *args):
        """One transaction with retries; selects ``channel`` first (when given and not selected)."""
        last = None
        for _ in range(self.attempts):
            try:
                if channel is not None and self._channel != channel:
                    self._channel = None
                    self.bus.write_byte(self.cal.mux_address, 1 << channel)
                    self._count(2)
                    self._channel = channel
                if fn is None:
                    return None
                out = fn(*args)
                self._count(nbytes)
                return out
            except OSError as e:
                last = e
                self.retries += 1
                self._channel = None            # the mux state is unknown after an error
        raise I2CFault(what, address, self.attempts, last)

    def _count(self, nbytes: int):
        self.transactions += 1
        self.bytes += nbytes

    def select(self, channel: int | None):
        """Select a mux channel (None = none, control byte 0x00); re-written only on change."""
        if channel is None:
            self._xfer("mux deselect", self.cal.mux_address, 2, None, self.bus.write_byte, self.cal.mux_address, 0)
            self._channel = -1
        else:
            self._xfer("mux select", self.cal.mux_address, 0, channel, None)

    def write_dac(self, i: int, code: int, power_down: int = 0):
        b0, b1 = mcp4725_fast_bytes(code, power_down)
        a = self.cal.dac_address
        self._xfer(f"DAC {i} fast write", a, 3, self.cal.dac_channels[i], self.bus.write_i2c_block_data, a, b0, [b1])
        self.codes[i] = code if power_down == 0 else 0

    def read_volts(self, i: int) -> float:
        """One single-shot conversion of monitor ``i``: config write, wait, poll OS, read big-endian."""
        a, ch = self.cal.adc_address, self.cal.adc_mux_channel
        self._xfer(f"ADC {i} config", a, 4, ch, self.bus.write_i2c_block_data, a, ADS_CONFIG, list(self._cfg[i]))
        self.sleep(ADS_WAIT_S)
        for _ in range(ADS_MAX_POLLS):
            msb, _lsb = self._xfer(f"ADC {i} poll", a, 5, ch, self.bus.read_i2c_block_data, a, ADS_CONFIG, 2)
            if msb & 0x80:                      # OS = 1: not converting
                break
            self.sleep(ADS_POLL_S)
        else:
            raise I2CFault(f"ADC {i} conversion (OS never set)", a, ADS_MAX_POLLS)
        msb, lsb = self._xfer(f"ADC {i} read", a, 5, ch, self.bus.read_i2c_block_data, a, ADS_CONVERSION, 2)
        return ads1115_volts(msb, lsb, self.cal.adc_pga_fs_v)

    # ---- the API ------------------------------------------------------------------------------
    def set_pressures(self, p) -> tuple[int, int, int]:
        """Command three regulator pressures [psi], clamped to [0, p_max]; returns the codes written."""
        if self.closed:
            raise RuntimeError("LowLevelIO is closed")
        codes = tuple(self.cal.dac_code(x) for x in p)
        if len(codes) != 3:
            raise ValueError("set_pressures takes three pressures")
        for i, c in enumerate(codes):
            self.write_dac(i, c)
        return codes

    def read_pressures(self) -> tuple[float, float, float]:
        """The three monitored pressures [psi]."""
        psi = self.cal.monitor_psi
        return psi(self.read_volts(0)), psi(self.read_volts(1)), psi(self.read_volts(2))

    def cycle(self, p) -> tuple[float, float, float]:
        """set_pressures then read_pressures; :attr:`last_cycle` gets its transactions, bytes and seconds."""
        n0, b0, t0 = self.transactions, self.bytes, time.perf_counter()
        self.set_pressures(p)
        out = self.read_pressures()
        self.last_cycle = CycleStats(self.transactions - n0, self.bytes - b0, time.perf_counter() - t0)
        return out

    def safe(self, p_safe_psi: float | None = None, power_down: bool = False):
        """Write the safe output to all three DACs, trying each even if another fails.

        ``power_down`` uses MCP4725 power-down mode 01 (1 kohm to ground: 0 V) instead of a code.
        Raises :class:`I2CFault` (the first) after trying all three if any failed.
        """
        p = self.p_safe_psi if p_safe_psi is None else p_safe_psi
        code = 0 if power_down else self.cal.dac_code(p)
        first = None
        for i in range(3):
            try:
                self.write_dac(i, code, 0b01 if power_down else 0)
            except I2CFault as e:
                first = first or e
        if first is not None:
            raise first

    def close(self, p_safe_psi: float | None = None, power_down: bool = False):
        """Write the safe output, then release the bus (also if the write failed); a second call does nothing."""
        if self.closed:
            return
        try:
            self.safe(p_safe_psi, power_down)
        finally:
            self.closed = True
            try:
                self.bus.close()
            except OSError:
                pass
