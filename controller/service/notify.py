"""systemd's notify protocol (sd_notify(3)) without libsystemd: one datagram to ``$NOTIFY_SOCKET``.

``READY=1`` when the service is up (the socket listens, the drives hold), ``WATCHDOG=1`` every half
of ``$WATCHDOG_USEC`` while the loop is healthy, ``STOPPING=1`` at the controlled stop, ``STATUS=``
a line for ``systemctl status``. Without ``$NOTIFY_SOCKET`` (not under systemd) it does nothing. A
datagram that cannot go out at once (the receiver's queue full) is dropped, never waited for.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        addr = env.get("NOTIFY_SOCKET", "")
        if addr.startswith("@"):
            addr = "\0" + addr[1:]  # the abstract namespace
        self.addr = addr or None
        try:
            usec = int(env.get("WATCHDOG_USEC", "0"))
            pid = int(env.get("WATCHDOG_PID", "0") or 0)
        except ValueError:
            usec, pid = 0, 0
        # (WATCHDOG_PID: the watchdog is this process's only when it names it, or names none)
        self.watchdog_s = usec / 1e6 if usec > 0 and pid in (0, os.getpid()) else 0.0
        self.sent: list[str] = []

    def send(self, msg: str) -> bool:
        if self.addr is None:
            return False
        try:
            s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            s.setblocking(False)  # (a receiver whose queue is full must not stall the control thread)
            try:
                s.connect(self.addr)
                s.send(msg.encode())
            finally:
                s.close()
        except OSError:
            return False
        self.sent.append(msg)
        return True

    def ready(self, status: str = "serving") -> bool:
        return self.send(f"READY=1\nSTATUS={status}")

    def watchdog(self) -> bool:
        return self.send("WATCHDOG=1")

    def stopping(self) -> bool:
        return self.send("STOPPING=1")

    def status(self, line: str) -> bool:
        return self.send(f"STATUS={line}")
