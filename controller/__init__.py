"""The winch controller firmware: mechanics and solvers, allocation, estimator, drive supervision,
the fixed-rate loop, recorder, reports, studies and the `cablebot` command line.

`controller` imports `protocol`, never `winch_emulator` (only the embedded-rig composition in
`controller.commands.run` may know both).
"""
