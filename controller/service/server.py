"""The control socket: one thread, ``selectors``, non-blocking sockets, bounded buffers.

A UNIX stream socket (mode 0660) at ``path``. Each connection has a :class:`~controller.service.codec.LineBuffer`
(a line over 64 KiB: ``bad-request``, then the connection is closed) and an output buffer of at most
:data:`MAX_OUTPUT` bytes: a client that does not read what it is sent (its replies, its subscription)
is dropped, never waited for. At most :data:`MAX_CONNECTIONS` connections; one more is answered
``busy`` and closed. A client that goes away mid-line loses the partial line with its buffer.

The thread also drains the loop's ``outbox`` (job outcomes, faults to the subscribers; a reference
or a rope calibration to persist: the file I/O is this thread's, never the loop's), sends the
subscribers their state lines at their rate (at most 100 Hz; the state object built once per tick
from the loop's snapshot), and pings systemd (controller/service/notify.py): READY=1 once the
socket listens and the service left ``starting``, WATCHDOG=1 from then on while the loop's last cycle is recent.
"""

from __future__ import annotations

import errno
import os
import selectors
import socket
import stat
import threading
import time
from pathlib import Path
from typing import Any

from controller.service import codec
from controller.service.codec import BAD_REQUEST, BUSY, Error, LineBuffer, encode, parse_request

MAX_CONNECTIONS = 64
MAX_OUTPUT = 256 * 1024
RECV_BYTES = 65536
#: The loop counts as alive for the watchdog while its last cycle is this recent, s.
HEALTHY_S = 1.0


class _Conn:
    __slots__ = ("sock", "buf", "out", "rate_hz", "next_s", "closing", "name")

    def __init__(self, sock: socket.socket, name: str) -> None:
        self.sock = sock
        self.buf = LineBuffer()
        self.out = bytearray()
        self.rate_hz = 0.0       # a subscriber: > 0
        self.next_s = 0.0
        self.closing = False     # close once the output is sent
        self.name = name


class ControlServer:
    """The control socket's thread (see the module docstring)."""

    def __init__(self, path: str | os.PathLike, control: Any, persist: Any = None, notifier: Any = None) -> None:
        self.path = Path(path)
        self.control = control
        self.persist = persist           # persist(kind, payload) for "persist" / "rope" items
        self.notifier = notifier
        self.sel = selectors.DefaultSelector()
        self.conns: dict[int, _Conn] = {}
        self.listener: socket.socket | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.dropped = {"slow": 0, "overflow": 0, "full": 0, "gone": 0}
        self.requests = 0
        self.ready_sent = False
        self._next_wd = 0.0
        self._n = 0
        self.errors: list[str] = []
        # Woken by the loop right after a cycle (ServiceLoop.want_tick / tick_fd): the periodic work
        # (subscriptions, the outbox, the watchdog) runs in the loop's idle time, not in its compute.
        self._tick_r, self._tick_w = os.pipe()
        os.set_blocking(self._tick_r, False)
        os.set_blocking(self._tick_w, False)
        control.svc.tick_fd = self._tick_w
        self.sel.register(self._tick_r, selectors.EVENT_READ, "tick")

    # ---- life ---------------------------------------------------------------------------------------------
    def listen(self) -> None:
        """Bind and listen (mode 0660); a stale socket file from a dead service is replaced, a live one refused."""
        p = self.path
        p.parent.mkdir(parents=True, exist_ok=True)
        if p.exists() or p.is_symlink():
            if not stat.S_ISSOCK(os.lstat(p).st_mode):
                raise OSError(errno.EEXIST, f"{p} exists and is not a socket")
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                probe.connect(str(p))
            except OSError:
                p.unlink()  # nobody listens: a stale file
            else:
                probe.close()
                raise OSError(errno.EADDRINUSE, f"another service listens at {p}")
            finally:
                probe.close()
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o117)  # created 0660 (no window in which others could connect)
        try:
            s.bind(str(p))
        finally:
            os.umask(old)
        os.chmod(p, 0o660)
        s.listen(16)
        s.setblocking(False)
        self.listener = s
        self.sel.register(s, selectors.EVENT_READ, None)

    def start(self) -> None:
        if self.listener is None:
            self.listen()
        self._thread = threading.Thread(target=self._run, name="cablebot-control", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self._drain_outbox()  # (what the loop left: the last job events, a reference to persist)
        for c in list(self.conns.values()):
            self._close(c)
        if self.listener is not None:
            try:
                self.sel.unregister(self.listener)
            except (KeyError, ValueError):
                pass
            self.listener.close()
            self.listener = None
            try:
                self.path.unlink()
            except OSError:
                pass
        self.sel.close()
        self.control.svc.tick_fd = None  # (before the close: the loop must not write to a reused fd number)
        time.sleep(0.05)                 # (a write the loop had begun is over within a cycle)
        for fd in (self._tick_r, self._tick_w):
            try:
                os.close(fd)
            except OSError:
                pass

    # ---- the thread -----------------------------------------------------------------------------------------
    def _run(self) -> None:
        svc = self.control.svc
        while not self._stop.is_set():
            now = time.monotonic()
            due = [c.next_s for c in self.conns.values() if c.rate_hz > 0]
            loop_alive = now - svc.last_cycle_mono < 0.1
            if due and min(due) <= now and loop_alive:
                svc.want_tick = True   # wait for the end of the loop's next cycle (a byte on the pipe)
                timeout = 0.05
            else:
                timeout = 0.02 if not due else max(0.0, min(min(due) - now, 0.02))
            try:
                events = self.sel.select(timeout)
            except OSError as exc:  # (EINTR is retried by Python; anything else: note it, go on)
                self.errors.append(str(exc))
                events = []
            ticked = False
            for key, mask in events:
                if key.data is None:
                    self._accept()
                    continue
                if key.data == "tick":
                    try:
                        os.read(self._tick_r, 256)
                    except OSError:
                        pass
                    ticked = True
                    continue
                c = key.data
                if mask & selectors.EVENT_READ:
                    self._read(c)
                if mask & selectors.EVENT_WRITE and c.sock.fileno() >= 0:
                    self._flush(c)
            now = time.monotonic()
            if ticked or not loop_alive or not svc.want_tick:
                # (right after a cycle; or the loop is not cycling: then on the thread's own clock)
                self._drain_outbox()
                self._subscriptions(now)
            self._notify(now)

    def _accept(self) -> None:
        try:
            sock, _ = self.listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self.errors.append(str(exc))
            return
        sock.setblocking(False)
        self._n += 1
        c = _Conn(sock, f"client {self._n}")
        if len(self.conns) >= MAX_CONNECTIONS:
            self.dropped["full"] += 1
            try:
                sock.send(encode(codec.error_reply(None, BUSY, f"{MAX_CONNECTIONS} clients already connected")))
            except OSError:
                pass
            sock.close()
            return
        self.conns[sock.fileno()] = c
        self.sel.register(sock, selectors.EVENT_READ, c)

    def _read(self, c: _Conn) -> None:
        try:
            data = c.sock.recv(RECV_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self.dropped["gone"] += 1
            self._close(c)   # (a partial line goes with the buffer)
            return
        if c.closing:
            return
        for line in c.buf.feed(data):
            if not line.strip():
                continue
            self.requests += 1
            req = parse_request(line)
            if isinstance(req, Error):
                self._send(c, req.reply())
                continue
            if req.cmd == "subscribe":
                c.rate_hz = float(req.args["rate_hz"])
                c.next_s = time.monotonic()
                self._send(c, codec.ok_reply(req.id, {"rate_hz": c.rate_hz}))
                continue
            self._send(c, self.control.handle(req))
        if c.buf.overflow and not c.closing:
            self.dropped["overflow"] += 1
            self._send(c, codec.error_reply(None, BAD_REQUEST, f"a line over {codec.MAX_LINE} bytes; closing"))
            c.closing = True
            self._flush(c)

    def _send(self, c: _Conn, obj: dict[str, Any] | bytes) -> None:
        if c.sock.fileno() < 0:
            return
        c.out += obj if isinstance(obj, (bytes, bytearray)) else encode(obj)
        if len(c.out) > MAX_OUTPUT:
            self.dropped["slow"] += 1
            self._close(c)
            return
        self._flush(c)

    def _flush(self, c: _Conn) -> None:
        if c.sock.fileno() < 0:
            return
        while c.out:
            try:
                n = c.sock.send(c.out)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self.dropped["gone"] += 1
                self._close(c)
                return
            del c.out[:n]
        try:
            want = selectors.EVENT_READ | (selectors.EVENT_WRITE if c.out else 0)
            self.sel.modify(c.sock, want, c)
        except (KeyError, ValueError, OSError):
            pass
        if c.closing and not c.out:
            self._close(c)

    def _close(self, c: _Conn) -> None:
        fd = c.sock.fileno()
        if fd < 0:
            return
        try:
            self.sel.unregister(c.sock)
        except (KeyError, ValueError):
            pass
        self.conns.pop(fd, None)
        try:
            c.sock.close()
        except OSError:
            pass

    def _broadcast(self, obj: dict[str, Any]) -> None:
        line = encode(obj)
        for c in list(self.conns.values()):
            if c.rate_hz > 0:
                self._send(c, line)

    def _drain_outbox(self) -> None:
        box = self.control.svc.outbox
        while box:
            kind, payload = box.popleft()
            if kind == "job":
                self.control.job_ended(payload["job"])
                self._broadcast(codec.job_event(payload.pop("job"), payload.pop("outcome"), **payload))
            elif kind == "fault":
                self._broadcast(codec.fault_event(payload))
            elif kind in ("persist", "rope") and self.persist is not None:
                try:
                    self.persist(kind, payload)
                except OSError as exc:
                    self.errors.append(f"persist {kind}: {exc}")

    def _subscriptions(self, now: float) -> None:
        line = None
        for c in list(self.conns.values()):
            if c.rate_hz > 0 and now >= c.next_s:
                if line is None:
                    line = encode(codec.state_event(self.control.status()))
                self._send(c, line)
                c.next_s = max(c.next_s + 1.0 / c.rate_hz, now - 0.5 / c.rate_hz)

    def _notify(self, now: float) -> None:
        n = self.notifier
        if n is None:
            return
        svc = self.control.svc
        if not self.ready_sent and svc.snapshot[2] not in ("starting",):
            n.ready()
            self.ready_sent = True
        # The watchdog from READY on: systemd arms it once the start-up is complete (systemd.service,
        # WatchdogSec=), and a ping before READY=1 would only race it out of order.
        if n.watchdog_s and self.ready_sent and now >= self._next_wd:
            if now - svc.last_cycle_mono < HEALTHY_S:
                n.watchdog()
            self._next_wd = now + n.watchdog_s / 2.0
