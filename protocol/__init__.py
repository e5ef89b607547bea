"""The contract every side agrees on: CAN frames, the drive's object dictionary, units, robot description.

`protocol` imports neither `controller` nor `winch_emulator`.
"""
