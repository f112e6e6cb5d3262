"""Golden NatNet packets, written byte by byte from the SDK's layout (not by build_frame).

Both carry frame 123456, one rigid body id 7 at (1, 2, 3) m, identity
quaternion (0, 0, 0, 1), mean error 0.5, params 1 (tracking valid), all other
sections empty, timecode 0x01020304 / sub 5, timestamp 1.5 s, camera stamps
1, 0xFFFFFFFFFFFFFFFE and 2**40, frame params 0x0001 (recording), EOD 0.
"""

from __future__ import annotations

import re


def _hex(text: str) -> bytes:
    return bytes.fromhex(re.sub(r"#.*", "", text))


_RIGID_BODY = """
07 00 00 00                 # id 7
00 00 80 3f 00 00 00 40 00 00 40 40   # x y z = 1.0 2.0 3.0
00 00 00 00 00 00 00 00 00 00 00 00 00 00 80 3f   # qx qy qz qw = 0 0 0 1
00 00 00 3f                 # mean error 0.5
01 00                       # params: tracking valid
"""

_SUFFIX = """
04 03 02 01                 # timecode 0x01020304
05 00 00 00                 # timecode sub 5
00 00 00 00 00 00 f8 3f     # timestamp 1.5 (double)
01 00 00 00 00 00 00 00     # camera mid-exposure 1
fe ff ff ff ff ff ff ff     # data received 0xFFFFFFFFFFFFFFFE
00 00 00 00 00 01 00 00     # transmit 2**40
"""

#: NatNet 3.0 (also the 4.0 layout): 116-byte payload.
FRAME_3_0 = _hex(
    """
07 00 74 00                 # NAT_FRAMEOFDATA, 116 payload bytes
40 e2 01 00                 # frame number 123456
00 00 00 00                 # marker sets: 0
00 00 00 00                 # other markers: 0
01 00 00 00                 # rigid bodies: 1
"""
    + _RIGID_BODY
    + """
00 00 00 00                 # skeletons: 0
00 00 00 00                 # labeled markers: 0
00 00 00 00                 # force plates: 0
00 00 00 00                 # devices: 0
"""
    + _SUFFIX
    + """
01 00                       # frame params: recording
00 00 00 00                 # end of data
"""
)

#: NatNet 4.1: byte counts after every count, assets, precision timestamp; 160-byte payload.
FRAME_4_1 = _hex(
    """
07 00 a0 00                 # NAT_FRAMEOFDATA, 160 payload bytes
40 e2 01 00                 # frame number 123456
00 00 00 00 00 00 00 00     # marker sets: 0, 0 bytes
00 00 00 00 00 00 00 00     # other markers: 0, 0 bytes
01 00 00 00 26 00 00 00     # rigid bodies: 1, 38 bytes
"""
    + _RIGID_BODY
    + """
00 00 00 00 00 00 00 00     # skeletons
00 00 00 00 00 00 00 00     # assets
00 00 00 00 00 00 00 00     # labeled markers
00 00 00 00 00 00 00 00     # force plates
00 00 00 00 00 00 00 00     # devices
"""
    + _SUFFIX
    + """
0a 00 00 00                 # precision timestamp seconds 10
0b 00 00 00                 # precision timestamp fraction 11
01 00                       # frame params: recording
00 00 00 00                 # end of data
"""
)

#: NAT_SERVERINFO from a 4.1 Motive: "Motive", app 3.1.0.0, NatNet 4.1.0.0, no 4.x stream fields.
SERVERINFO_4_1 = _hex("01 00 08 01") + b"Motive" + bytes(250) + _hex("03 01 00 00  04 01 00 00")
