"""Platform actuator service: safety envelope, H3 kinematics, SMC3 codec, emulator, serial link, core.

A real rig needs a hardwired emergency stop that cuts motor power without any software, and stock
SMC3 firmware holds its last target (for 15 s at full power, then at reduced power) and never parks
by itself. This package is an additional safety layer, not the safety function.
"""
