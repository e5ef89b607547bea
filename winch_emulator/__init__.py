"""The emulated hardware: CiA 402 winch drives with their servos, the plant (the physical robot:
elastic catenary statics, solved independently of the controller's solvers), sensors, fault
injection, and the CAN adapter. Imports `protocol`, never `controller`.
"""
