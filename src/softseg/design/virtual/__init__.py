"""The virtual rig: the unchanged rig programs run against the FMU on this machine.

``virtual_rig`` (the high level as its own process against the FMU), ``lockstep`` (both levels on one simulated
clock, for tests and identification trials) and ``i2c_emulator`` (the DACs and the ADC on an emulated bus).
"""

__all__: list[str] = []
