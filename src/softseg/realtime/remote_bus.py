"""An smbus2-like bus whose calls go over loopback UDP to a bus server (the virtual rig's emulator).

Only for the virtual rig: ``[i2c] virtual_bus = "127.0.0.1:PORT"`` in rig.toml makes
``softseg rig low`` use :class:`RemoteBus` instead of ``smbus2.SMBus``, so the low-level program
runs unchanged as its own process while the register-level emulator lives in the virtual rig.
One request, one reply: JSON ``{"id", "m", "a"}`` -> ``{"id", "r"}`` or ``{"id", "errno", "msg"}``;
a lost reply is an ``OSError(ETIMEDOUT)`` (the low level's retries and I2C fault handling see it as
a bus error, as on the hardware).  Stdlib only.
"""

from __future__ import annotations

import errno
import json
import socket

from softseg.errors import SoftsegError
from softseg.files import parse_json

__all__ = ["METHODS", "RemoteBus", "serve_request"]

METHODS = ("write_byte", "read_byte", "write_byte_data", "read_byte_data", "write_i2c_block_data",
           "read_i2c_block_data", "read_word_data", "write_word_data")


class RemoteBus:
    """The client: the subset of ``smbus2.SMBus`` that :mod:`softseg.realtime.i2c` uses."""

    def __init__(self, address: str, timeout_s: float = 0.2):
        host, _, port = address.rpartition(":")
        self.address = (host or "127.0.0.1", int(port))
        self.timeout_s = float(timeout_s)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.settimeout(self.timeout_s)
        try:   # connected: replies only from the server, and a closed port is ECONNREFUSED at once, not a timeout
            self._sock.connect(self.address)
        except OSError as e:
            self._sock.close()
            raise OSError(e.errno, f"virtual bus {self.address[0]}:{self.address[1]}: {e.strerror}") from None
        self._id = 0
        self.closed = False

    def _call(self, method: str, *args):
        if self.closed:
            raise OSError(errno.EBADF, "bus closed")
        self._id += 1
        where = f"virtual bus {self.address[0]}:{self.address[1]}"
        try:
            self._sock.send(json.dumps({"id": self._id, "m": method, "a": list(args)}).encode())
        except ConnectionRefusedError:
            raise OSError(errno.ECONNREFUSED, f"{where}: nothing listens there") from None
        for _ in range(8):  # bounded: skip late replies to earlier (timed-out) requests
            try:
                data = self._sock.recv(65536)
            except TimeoutError:
                raise OSError(errno.ETIMEDOUT, f"{where}: no reply") from None
            except ConnectionRefusedError:
                raise OSError(errno.ECONNREFUSED, f"{where}: nothing listens there") from None
            try:   # the bounded parser: a reply nested 10 000 deep is junk, not a RecursionError in the loop
                rep = parse_json(data, where)
            except SoftsegError:
                continue
            if not isinstance(rep, dict) or rep.get("id") != self._id:
                continue
            if "errno" in rep:
                raise OSError(int(rep["errno"]), str(rep.get("msg", "")))
            return rep.get("r")
        raise OSError(errno.EPROTO, "virtual bus: no matching reply")

    def write_byte(self, i2c_addr, value, force=None):
        self._call("write_byte", i2c_addr, value)

    def read_byte(self, i2c_addr, force=None):
        return self._call("read_byte", i2c_addr)

    def write_byte_data(self, i2c_addr, register, value, force=None):
        self._call("write_byte_data", i2c_addr, register, value)

    def read_byte_data(self, i2c_addr, register, force=None):
        return self._call("read_byte_data", i2c_addr, register)

    def write_i2c_block_data(self, i2c_addr, register, data, force=None):
        self._call("write_i2c_block_data", i2c_addr, register, [int(b) for b in data])

    def read_i2c_block_data(self, i2c_addr, register, length, force=None):
        return self._call("read_i2c_block_data", i2c_addr, register, length)

    def read_word_data(self, i2c_addr, register, force=None):
        return self._call("read_word_data", i2c_addr, register)

    def write_word_data(self, i2c_addr, register, value, force=None):
        self._call("write_word_data", i2c_addr, register, value)

    def close(self):
        if not self.closed:
            self.closed = True
            self._sock.close()


def serve_request(bus, data: bytes) -> bytes | None:
    """The server side of one request: call ``bus`` (e.g. an EmulatedBus); the reply datagram (None: ignore)."""
    try:
        req = parse_json(data, "virtual bus request")
        rid, method, args = req["id"], req["m"], req["a"]
    except (SoftsegError, KeyError, TypeError):
        return None
    if method not in METHODS or not isinstance(args, list):
        return json.dumps({"id": rid, "errno": errno.EINVAL, "msg": f"unknown method {method!r}"}).encode()
    try:
        r = getattr(bus, method)(*args)
    except OSError as e:
        return json.dumps({"id": rid, "errno": e.errno or errno.EIO, "msg": str(e)}).encode()
    except (TypeError, ValueError) as e:
        return json.dumps({"id": rid, "errno": errno.EINVAL, "msg": str(e)}).encode()
    return json.dumps({"id": rid, "r": r}).encode()
