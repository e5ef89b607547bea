"""The viewer gateway: the live service in Foxglove, from a process of its own.

``python -m controller.viewer --socket PATH --listen [HOST:]PORT`` connects to the control socket of
``cablebot serve`` as a client, subscribes to its state stream (cli.md, "Added for the service":
``subscribe``), and serves what it receives over the Foxglove WebSocket protocol
(``foxglove.websocket.v1``) with the channels and schemas of run.mcap
(:mod:`controller.loop.foxglove`). The real-time process opens no IP socket and does no viewer work:
this process draws the cables' catenaries, encodes, and serves however many viewers connect; a
viewer that does not read loses messages, never delays the subscription (which the controller would
drop), and the controller's loop never waits on it.

Modules: ``subscription`` (the control socket's JSON lines, on the service's codec,
controller/service/codec.py), ``messages`` (state lines to channel messages),
``wsproto`` (the foxglove.websocket.v1 frames), ``gateway`` (the asyncio composition), ``__main__``.

May import: ``protocol``, ``controller.mechanics``, ``controller.loop.foxglove`` (the channels and
message builders: no I/O, no clock, no threads) and the service's codec (which imports nothing of
the controller); never the loop's runner, the cycle, the rest of the service, or ``commands``.

``cablebot serve --foxglove`` starts it as a child (controller/service/viewer_process.py);
``cablebot service install --foxglove`` writes its unit (controller/deploy/cablebot-viewer.service).
"""
