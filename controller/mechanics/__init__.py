"""Mechanics: the robot model and the pure mechanics of the cables.

What lives here: the constant robot model built once from the description (``model``), the
elastic catenary (``catenary``: its notation and scalar functions) and the loop's arithmetic written
once (``kernels``: those functions and the IPK's per-cycle steps, compiled by numba for the loop or
run as plain Python), the inverse and forward kinematics of the three methods (``ipk``, ``fpk``;
``thesis``, ``straight``), the results they return (``results``) and the tension allocators
(``allocation/``, one module per solver), and, for the planning side, the static workspace on the
remaining cables after a break (``remaining``) and the recovery target in it (``recovery_target``). SI
units, frame {A}.

May import: ``protocol`` and third-party libraries only; nothing else of ``controller``. No bus, no
clock, no files: functions of a model and preallocated buffers.
"""
