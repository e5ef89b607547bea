"""``python -m controller.viewer [--socket PATH] [--listen [HOST:]PORT] [--robot FILE] [--set K=V] [--rate HZ]``.

Bad input (a listen address that is not [HOST:]PORT, an unreadable robot description) exits 2 with
one line on stderr; SIGTERM and SIGINT stop it (exit 0).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import sys

from protocol.errors import InputError

DEFAULT_PORT = 8765   # Foxglove's default for a WebSocket connection


def parse_listen(text: str, flag: str = "--listen") -> tuple[str, int]:
    """``PORT``, ``HOST:PORT`` or ``[IPv6]:PORT``; the host defaults to 127.0.0.1 (loopback only).

    ``flag`` names the option in the error (``cablebot serve --foxglove`` checks its value here too)."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = "127.0.0.1", text
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise InputError(f"{flag} {text!r}: expected [HOST:]PORT with a port 0..65535")
    if sep and not host:
        raise InputError(f"{flag} {text!r}: empty host")
    return host or "127.0.0.1", int(port)


def _end_with_parent(pid: int) -> None:
    """SIGTERM to this process when its parent dies, even by SIGKILL (Linux's PR_SET_PDEATHSIG); the
    parent's own stop (SIGTERM, then wait) is the normal path, this covers the paths it cannot run."""
    import ctypes

    PR_SET_PDEATHSIG = 1
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != pid:   # it died before the request was in place
        sys.exit(0)


def main(argv: list[str] | None = None) -> int:
    from .gateway import Gateway, default_socket

    p = argparse.ArgumentParser(prog="python -m controller.viewer",
                                description="Serve cablebot serve's state stream to Foxglove (foxglove.websocket.v1).")
    p.add_argument("--socket", default=None, metavar="PATH", help="the control socket (default: as cablebot serve's)")
    p.add_argument("--listen", default=str(DEFAULT_PORT), metavar="[HOST:]PORT",
                   help=f"where to serve (default 127.0.0.1:{DEFAULT_PORT}; a host must be named to leave loopback)")
    p.add_argument("--robot", default=None, metavar="FILE", help="the robot description (default: the packaged one)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a value of the description")
    p.add_argument("--rate", type=float, default=20.0, metavar="HZ", help="subscription rate, Hz (default 20, at most 100)")
    p.add_argument("--parent", type=int, default=None, metavar="PID",
                   help="exit when process PID ends (cablebot serve --foxglove starts the gateway so)")
    args = p.parse_args(argv)
    if args.parent is not None:
        _end_with_parent(args.parent)
    try:
        host, port = parse_listen(args.listen)
        if not 0.0 < args.rate <= 100.0:
            raise InputError(f"--rate {args.rate:g}: must be in (0, 100] Hz")
        from controller.loop.foxglove import SceneGeometry
        from protocol.robot import load_robot

        robot = load_robot(args.robot, args.set)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    gw = Gateway(args.socket or default_socket(), host, port, SceneGeometry.from_raw(robot.raw), rate_hz=args.rate)

    async def run() -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, gw.stop)
        await gw.run()

    try:
        asyncio.run(run())
    except OSError as exc:
        print(f"error: --listen {args.listen}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
