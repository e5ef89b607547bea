"""Progress of the long commands (run, study all, bench) on stderr, for a person at a terminal.

Shown only when stderr is a terminal and the command was not asked for ``--json``; nothing at all
otherwise (a pipe, a log file, the service's journal, a test). tqdm draws one updating line and
removes it when the work is done (``leave=False``), so the command's own output stays as it was.

Nothing here runs on the real-time loop's thread: :class:`RunFollower` reads the controller's
cycle counter from a plain thread of its own (default scheduling, never raised to the loop's
class), a few times a second; the loop itself never prints.
"""

from __future__ import annotations

import sys
import threading
from typing import Any

from tqdm import tqdm


class _Bar(tqdm):
    monitor_interval = 0  # no tqdm monitor thread: the bars are updated often enough


def wanted(args: Any) -> bool:
    """Progress for this command line: stderr is a terminal and no --json."""
    if getattr(args, "json", False):
        return False
    try:
        return bool(sys.stderr.isatty())
    except (AttributeError, ValueError):  # (a replaced or closed stderr)
        return False


class Progress:
    """One progress line on stderr, or nothing (every method a no-op) when ``enabled`` is False."""

    def __init__(self, enabled: bool, desc: str, total: int | None = None, unit: str = "it"):
        self._bar = (_Bar(total=total, desc=desc, unit=" " + unit, file=sys.stderr, leave=False, mininterval=0.2,
                          dynamic_ncols=True) if enabled else None)

    def step(self, note: str | None = None, n: int = 1) -> None:
        """n more done; ``note`` (what runs now) after the counts."""
        if self._bar is not None:
            if note is not None:
                self._bar.set_postfix_str(note, refresh=False)
            self._bar.update(n)

    def note(self, text: str) -> None:
        if self._bar is not None:
            self._bar.set_postfix_str(text)

    def set(self, done: int, total: int | None = None, note: str | None = None) -> None:
        """``done`` of ``total`` (an absolute count, for a follower that polls a counter)."""
        if self._bar is not None:
            if note is not None:
                self._bar.set_postfix_str(note, refresh=False)
            if total is not None and total != self._bar.total:
                self._bar.total = total
            self._bar.n = done
            self._bar.refresh()

    def clear(self) -> None:
        """Take the line off the terminal before the command writes its own output (the next
        update draws it again)."""
        if self._bar is not None:
            self._bar.clear()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class RunFollower:
    """The cycles of a running controller, polled every ``period_s`` from this object's own thread.

    :meth:`start` with the controller (before its run), :meth:`stop` after it. The controller's
    ``loop.cycles`` and ``stop_after_s`` (motion time until the controlled stop, s) are read, never
    written; until the cyclic loop starts the line says that the drives are being configured. The
    line also ends by itself once the controller has its ``summary`` (its run ended, however).
    """

    def __init__(self, enabled: bool, rate_hz: float, period_s: float = 0.25):
        self.enabled = enabled
        self.rate_hz = float(rate_hz)
        self.period_s = period_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self, controller: Any) -> None:
        if not self.enabled or self._thread is not None:
            return
        self._thread = threading.Thread(target=self._poll, args=(controller,), name="cablebot-progress", daemon=True)
        self._thread.start()

    def rig_hook(self, _rig: Any, _adapter: Any, controller: Any) -> None:
        """:meth:`start` in the form of run_embedded's ``rig_hooks``."""
        self.start(controller)

    def _poll(self, ctl: Any) -> None:
        # Everything the line writes is written from this thread.
        with Progress(True, "run", unit="cycle") as prog:
            prog.note("configuring the drives")
            while not self._stop.wait(self.period_s):
                if getattr(ctl, "summary", None):  # (set, non-empty, when its run has ended)
                    break
                loop, stop_after = getattr(ctl, "loop", None), getattr(ctl, "stop_after_s", None)
                if loop is None or stop_after is None:
                    continue
                total = max(1, int(round(stop_after * self.rate_hz)))
                cycles = int(loop.cycles)
                prog.set(min(cycles, total), total, note=f"t {cycles / self.rate_hz:.1f} s")

    def stop(self) -> None:
        """End the line (the thread closes it) and wait for the thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
