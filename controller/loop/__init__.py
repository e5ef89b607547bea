"""The real-time side: everything that runs in, or drives, the fixed-rate loop.

What lives here: the cycle (``cycle``: read / estimate / plan / allocate / IPK / write), the
fixed-rate clock (``clock``), the bus I/O (``can_io``), the CiA 402 master and drive supervision
(``supervision``), the safety supervision of cables and sensors (``safety``), the estimator
(``estimator``), the trajectories (``trajectory``,
``trajectories_data``), the recorder and the record layouts (``recorder``, ``records``), the
real-time settings (``realtime``) and the runner that composes them (``runner``).

May import: ``protocol``, ``controller.mechanics`` and third-party libraries; never
``controller.offline``, ``report``, ``deploy``, ``commands`` or ``winch_emulator``.
"""
