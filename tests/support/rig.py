"""Stand-ins for the rig's programs' surroundings: a rig.toml of test values, a receiver, the I/O, a clock, a sender."""

from __future__ import annotations

import time

from softseg.realtime.link import Command
from softseg.realtime.rigconfig import rig_config_from_dict

__all__ = ["KEY", "CAL", "rig_config", "FakeRx", "FakeIO", "Clock", "FakeSender"]

KEY = bytes(range(32))
CAL = {"p_max_psi": 25.0, "dac_vref_v": 3.3, "opamp_gain": 3.0303, "reg_volts_per_psi": 0.2, "reg_offset_v": 0.0,
       "monitor_psi_per_volt": 25.0, "monitor_offset_v": 0.5}


def rig_config(**tables):
    """A rig configuration of test values, each table's keys given over them."""
    d = {"i2c": {"calibration": dict(CAL)}, "safety": {"p_max_psi": 25.0, "p_safe_psi": 0.0, "watchdog_ms": 25.0,
                                                       "slew_psi_s": 100.0, "safe_slew_psi_s": 1000.0,
                                                       "mocap_timeout_ms": 100.0},
         "low": {"rate_hz": 120.0}}
    for k, v in tables.items():
        d.setdefault(k, {}).update(v)
    return rig_config_from_dict(d, "test-rig.toml")


class FakeRx:
    def __init__(self):
        self.cmd = None

    def poll(self, timeout_s=0.0):
        return 0

    def latest(self):
        return None if self.cmd is None else (self.cmd, 0.0)

    def give(self, p, flags=0):
        seq = (self.cmd.seq + 1) if self.cmd else 1
        self.cmd = Command(seq, time.time(), tuple(p), flags, time.time())


class FakeIO:
    def __init__(self):
        self.written = []
        self.meas = (1.0, 1.0, 1.0)
        self.safes = []

    def set_pressures(self, p):
        self.written.append(tuple(p))

    def read_pressures(self):
        return self.meas

    def safe(self, p_safe_psi=None, power_down=False):
        self.safes.append(p_safe_psi)


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


class FakeSender:
    def __init__(self, clock):
        self.sent = []
        self.clock = clock

    def send(self, p, flags=0):
        self.sent.append((self.clock(), tuple(p), flags))
        return len(self.sent)
