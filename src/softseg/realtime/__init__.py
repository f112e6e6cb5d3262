"""What runs on the rig's Raspberry Pis: the standard library, numpy and smbus2 only.

The controllers (``controllers``: SMC, SMCNDO, SMCWNDOS), the pressure allocation, sensing and the reference
path; the motion-capture client (``natnet``), the I2C drivers (``i2c``), the authenticated link (``link``), the
fixed-rate scheduler, telemetry and the live stream (``watch``); the rig's files (``rigconfig``, ``params``,
``gains``); the two programs (``lowlevel``, ``highlevel``), their status files, the unit supervisor and the check
deploy runs on a Pi (``install_check``).  The segment model they use is
:mod:`softseg.plant_fmu.generated.segment_math`.  The workstation's rig tooling is :mod:`softseg.deploy`.
"""

__all__: list[str] = []
