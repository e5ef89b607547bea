"""The controller as a service (`cablebot serve`): the room above :mod:`controller.loop`.

- :mod:`.codec`: the control socket's messages (parse, validate, encode), no I/O;
- :mod:`.states`: the service's state machine as a table;
- :mod:`.motion`: online, jerk-limited motion from the current state (ruckig);
- :mod:`.reference`: the persisted counts-to-lengths reference and rope calibration (state directory);
- :mod:`.jobs`: the loop side: commands from the queue, the state machine, the motion, the snapshot;
- :mod:`.server`: the socket thread (selectors): requests in, replies, state and events out;
- :mod:`.notify`: systemd's notify protocol (READY=1, WATCHDOG=1);
- :mod:`.host`: the composition of them with the loop's runner.

May import :mod:`controller.loop` and :mod:`controller.mechanics` (never :mod:`controller.commands`);
:mod:`.codec` imports nothing of the controller, so a client needs only it.
"""
