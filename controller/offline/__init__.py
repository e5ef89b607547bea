"""Offline: what never runs in the loop. The benchmarks (``bench``, ``bench_cycle``), the thesis'
studies (``studies``) and the SciPy thesis baseline they compare against (``baseline_scipy``).

May import: ``protocol``, ``controller.mechanics`` and ``controller.loop`` (to time the loop's own
code); never ``commands`` or ``winch_emulator`` (the study that needs the plant gets it passed in
by its command).
"""
