"""What runs on the rig's Raspberry Pis (stdlib, numpy and smbus2 only).

The controllers, the motion-capture client, the I2C drivers, the link and
the safety logic arrive with the rig issues; the segment model they use is
:mod:`softseg.plant_fmu.generated.segment_math`.
"""

__all__: list[str] = []
