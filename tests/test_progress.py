"""Progress of `cablebot run`, `study` and `bench` on stderr: only when stderr is a terminal and no
--json; for `run`, written from its own thread, never from the loop's."""

import fcntl
import io
import os
import pty
import select
import struct
import subprocess
import sys
import termios
import threading

import pytest

from controller.cli import main


class FakeTerminal(io.StringIO):
    """A stderr that says it is a terminal, and records which threads wrote to it."""

    def __init__(self):
        super().__init__()
        self.threads = set()

    def isatty(self):
        return True

    def write(self, s):
        self.threads.add(threading.current_thread().name)
        return super().write(s)


RUN = ["run", "--lockstep", "--duration", "2", "--no-report"]


def test_run_writes_nothing_on_stderr_that_is_not_a_terminal(capsys, tmp_path):
    assert main([*RUN, "--log-dir", str(tmp_path)]) == 0
    out, err = capsys.readouterr()
    assert err == "" and "tracking error rms" in out


def test_run_shows_its_cycles_on_a_terminal_from_its_own_thread(capsys, monkeypatch, tmp_path):
    tty = FakeTerminal()
    monkeypatch.setattr(sys, "stderr", tty)
    assert main([*RUN, "--log-dir", str(tmp_path)]) == 0
    text = tty.getvalue()
    assert "run:" in text and "cycle" in text and "configuring the drives" in text
    assert tty.threads == {"cablebot-progress"}  # never the loop's (main) thread
    assert "tracking error rms" in capsys.readouterr().out  # the summary is unchanged, on stdout


def test_bad_input_on_a_terminal_still_ends_with_one_clear_line(monkeypatch, tmp_path):
    """A trajectory refused once the run has started: the progress line is taken off the terminal
    before the one-line error (the error starts a line of its own)."""
    path = tmp_path / "far.csv"
    path.write_text("0,0,0\n200,0,0\n")
    tty = FakeTerminal()
    monkeypatch.setattr(sys, "stderr", tty)
    assert main(["run", "--lockstep", "--trajectory", str(path), "--log-dir", str(tmp_path)]) == 2
    text = tty.getvalue()
    assert "run:" in text
    last = text.rsplit("\r", 1)[-1]
    assert last.startswith("cablebot run: error: ") and last.count("\n") == 1 and last.endswith("\n")


def test_run_with_json_on_a_terminal_shows_no_progress(capsys, monkeypatch, tmp_path):
    tty = FakeTerminal()
    monkeypatch.setattr(sys, "stderr", tty)
    assert main([*RUN, "--json", "--log-dir", str(tmp_path)]) == 0
    assert tty.getvalue() == ""


@pytest.mark.parametrize("argv,expect", [
    (["study", "snapshot", "--quick"], ["study:", "pose", "snapshot (1/1)"]),
    (["bench", "--quick", "--samples", "50"], ["bench:", "measurement"]),
])
def test_study_and_bench_show_progress_only_on_a_terminal(capsys, monkeypatch, tmp_path, argv, expect):
    if argv[0] == "study":
        argv = [*argv, "--out", str(tmp_path)]
    assert main(argv) == 0
    plain = capsys.readouterr()
    assert plain.err == ""
    tty = FakeTerminal()
    monkeypatch.setattr(sys, "stderr", tty)
    assert main(argv) == 0
    assert all(e in tty.getvalue() for e in expect), tty.getvalue()
    out = capsys.readouterr().out
    assert "\r" not in out and len(out.splitlines()) == len(plain.out.splitlines())  # stdout as without progress


def test_run_in_a_real_pseudo_terminal(tmp_path):
    """The command as a person starts it: stderr a pty (80 columns), stdout a pipe."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 80, 0, 0))
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (os.getcwd(), env.get("PYTHONPATH", "")) if p)
    proc = subprocess.Popen([sys.executable, "-m", "controller", *RUN, "--log-dir", str(tmp_path)],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=slave, env=env)
    os.close(slave)
    seen = b""
    while True:
        ready, _, _ = select.select([master], [], [], 1.0)
        if ready:
            try:
                chunk = os.read(master, 4096)
            except OSError:  # (the child closed the pty)
                break
            if not chunk:
                break
            seen += chunk
        elif proc.poll() is not None:
            break
    out = proc.communicate(timeout=120)[0].decode()
    os.close(master)
    assert proc.returncode == 0
    assert b"run:" in seen and b"cycle" in seen
    assert "tracking error rms" in out and "\r" not in out
