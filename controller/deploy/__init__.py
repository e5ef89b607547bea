"""Deployment on the winch controller PC: the preflight (``preflight``, ``cablebot check``), the
systemd unit template and the example robot description for real drives, installed by
``cablebot service install`` (see controller/commands/service.py).

May import: ``protocol``, ``controller.mechanics`` and ``controller.loop`` (the real-time probe);
never ``offline``, ``report``, ``commands`` or ``winch_emulator``.
"""
