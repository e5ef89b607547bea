#!/usr/bin/env python3
"""Run the vcan hardware-in-loop suite (tests/hil, pytest marker ``vcan``) on a real SocketCAN stack.

Two ways, chosen automatically:

* **native**: ``vcan0`` exists, or ``ip link add dev vcan0 type vcan`` works here (a Linux PC with
  the vcan module, run as root). The suite runs directly: ``pytest -m vcan tests/hil``.
* **vm**: this kernel has no CAN (the development and CI machines). The runner installs what it
  needs once (Debian: qemu-system-x86, linux-image-amd64, busybox-static, can-utils; PyPI:
  virtme-ng into a tool venv), boots Debian's kernel under qemu with software emulation through
  virtme-ng (``vng --run /boot/vmlinuz-... --disable-kvm``), creates ``vcan0`` inside, and runs the
  same pytest command there with this interpreter (by absolute path). The guest sees the host's
  filesystem read-only; the results folder is shared writable (``--rwdir``) and carries back the
  JUnit XML, the pytest output and the test artefacts.

The exit status is the suite's (pytest's), so a test failing inside the guest fails the runner.
Where neither way is possible the runner says so and exits 3, unless told to skip
(``--allow-skip`` or ``CABLEBOT_HIL=skip``), then it exits 0 after saying it skipped.

Usage (from anywhere; run it with the project's interpreter, e.g. ``.venv/bin/python``)::

    .venv/bin/python tests/hil/run_suite.py [--mode auto|native|vm] [--results DIR]
                                            [--allow-skip] [--selftest-fail] [-- PYTEST ARGS]

``--selftest-fail`` adds a deliberately failing test (tests/hil/test_selftest_fail.py) to prove that a
failure inside the guest reaches the runner's exit status. Environment: ``CABLEBOT_HIL`` =
``auto`` (default) | ``native`` | ``vm`` | ``skip``; ``CABLEBOT_HIL_TOOLS`` = folder of the tool venv
holding virtme-ng (default ``~/.cache/cablebot-hil``); ``CABLEBOT_HIL_VM_TIMEOUT`` = seconds the
whole guest run may take (default 1500); ``CABLEBOT_HIL_VM_DEADLINE`` = the Unix time by which the
guest must have ended (CI's: its 90 minutes less the report), the guest's time then being what is left
of it after the runner's install.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
HIL_DIR = REPO / "tests" / "hil"

APT_PACKAGES = ("qemu-system-x86", "linux-image-amd64", "busybox-static", "can-utils")
# What each Debian package provides, to see whether it is already there (dpkg -s answers too,
# but a file is what the runner actually uses).
APT_PROBES = {
    "qemu-system-x86": lambda: shutil.which("qemu-system-x86_64") is not None,
    "linux-image-amd64": lambda: find_kernel() is not None,
    "busybox-static": lambda: Path("/bin/busybox").exists() or shutil.which("busybox") is not None,
    "can-utils": lambda: shutil.which("candump") is not None,
}
EXIT_UNAVAILABLE = 3


def log(msg: str) -> None:
    print(f"[hil] {msg}", flush=True)


# --------------------------------------------------------------------------------------------
# native SocketCAN
# --------------------------------------------------------------------------------------------

def kernel_has_can() -> bool:
    """True when this kernel opens a raw CAN socket (errno 97 EAFNOSUPPORT where CAN is absent)."""
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except (OSError, AttributeError):
        return False
    s.close()
    return True


def ensure_native_vcan(channel: str = "vcan0") -> tuple[bool, str]:
    """Make ``channel`` exist and be up on this kernel; (ok, why not)."""
    if not kernel_has_can():
        return False, "this kernel has no CAN (socket(AF_CAN) fails)"
    sysfs = Path("/sys/class/net") / channel
    if not sysfs.exists():
        ip = shutil.which("ip")
        if ip is None:
            return False, "no 'ip' command to create vcan0"
        subprocess.run(["modprobe", "vcan"], capture_output=True)  # may be built in or already loaded
        r = subprocess.run([ip, "link", "add", "dev", channel, "type", "vcan"], capture_output=True, text=True)
        if r.returncode != 0:
            return False, f"'ip link add dev {channel} type vcan' failed: {r.stderr.strip()}"
    r = subprocess.run(["ip", "link", "set", "up", channel], capture_output=True, text=True)
    if r.returncode != 0:
        return False, f"'ip link set up {channel}' failed: {r.stderr.strip()}"
    return True, ""


# --------------------------------------------------------------------------------------------
# VM tools
# --------------------------------------------------------------------------------------------

def find_kernel() -> Path | None:
    """Newest Debian kernel image in /boot that has its modules (vcan) installed."""
    def version_key(p: str) -> list:
        return [int(x) if x.isdigit() else x for x in re.split(r"[.\-+]", Path(p).name[len("vmlinuz-"):])]

    for path in sorted(glob.glob("/boot/vmlinuz-*"), key=version_key, reverse=True):
        ver = Path(path).name[len("vmlinuz-"):]
        if list(Path(f"/lib/modules/{ver}").glob("kernel/drivers/net/can/vcan.ko*")):
            return Path(path)
    return None


def tools_dir() -> Path:
    return Path(os.environ.get("CABLEBOT_HIL_TOOLS", Path.home() / ".cache" / "cablebot-hil"))


def vng_path() -> Path:
    return tools_dir() / "venv" / "bin" / "vng"


def install_vm_tools(timings: dict) -> None:
    """Install what the VM path needs, once: skip every piece already there."""
    missing = [pkg for pkg, probe in APT_PROBES.items() if not probe()]
    if missing:
        if os.geteuid() != 0:
            raise SystemExit(f"[hil] the VM path needs root to install {' '.join(missing)}")
        apt = shutil.which("apt-get")
        if apt is None:
            raise RuntimeError(f"no apt-get to install {' '.join(missing)}")
        log(f"installing {' '.join(APT_PACKAGES)} (missing: {' '.join(missing)})")
        t0 = time.monotonic()
        env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
        subprocess.run([apt, "update"], check=True, env=env, stdout=subprocess.DEVNULL)
        subprocess.run([apt, "install", "-y", "--no-install-recommends", *APT_PACKAGES],
                       check=True, env=env, stdout=subprocess.DEVNULL)
        timings["apt_install_s"] = round(time.monotonic() - t0, 1)
        log(f"apt install took {timings['apt_install_s']} s")
    if not vng_path().exists():
        venv = tools_dir() / "venv"
        log(f"installing virtme-ng into {venv}")
        t0 = time.monotonic()
        venv.parent.mkdir(parents=True, exist_ok=True)
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
        subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet", "virtme-ng"], check=True)
        timings["vng_install_s"] = round(time.monotonic() - t0, 1)
        log(f"virtme-ng install took {timings['vng_install_s']} s")
    if find_kernel() is None:
        raise RuntimeError("no /boot/vmlinuz-* with its vcan module after installing linux-image-amd64")


def vm_possible() -> tuple[bool, str]:
    if sys.platform != "linux" or os.uname().machine != "x86_64":
        return False, f"the VM path needs Linux on x86_64 (this is {sys.platform} {os.uname().machine})"
    if os.geteuid() != 0 and not all(p() for p in APT_PROBES.values()):
        return False, "the VM path needs root to install its packages"
    if shutil.which("apt-get") is None and not all(p() for p in APT_PROBES.values()):
        return False, "the VM path needs apt-get (Debian) to install qemu and a kernel"
    return True, ""


# --------------------------------------------------------------------------------------------
# the suite
# --------------------------------------------------------------------------------------------

def pytest_argv(results: Path, extra: list[str], basetemp: Path | None = None) -> list[str]:
    """The pytest command, identical natively and in the guest (``basetemp``: where the tests'
    folders go; default the results folder)."""
    # Test paths among the extra arguments (``run_suite.py -- tests/hil/test_x.py``) replace the
    # whole suite's folder; options alone (``-- -k name``) filter it.
    paths = [a for a in extra if not a.startswith("-") and (REPO / a.split("::")[0]).exists()]
    argv = [sys.executable, "-m", "pytest", "-m", "vcan", *([] if paths else [str(HIL_DIR)]),
            "-p", "no:cacheprovider",       # the checkout is read-only in the guest
            "-p", "no:hypothesispytest",    # unused here; its import costs seconds under emulation
            "-o", "console_output_style=classic",
            "-rA", "-v",
            "--durations=0",                # each test's time: where the guest's half hour goes
            f"--junitxml={results / 'junit.xml'}",
            # the tests' folders (run folders, captures, process output) go straight to the shared
            # folder: visible while the guest runs, and kept even if it is stopped by the time-out
            f"--basetemp={basetemp or results / 'tmp'}"]
    return argv + extra


def precompile() -> None:
    """Write the .pyc files on the host: in the guest the tree is read-only and compiling every
    module again under software emulation would cost a lot on each process start."""
    subprocess.run([sys.executable, "-m", "compileall", "-q",
                    *(str(REPO / d) for d in ("protocol", "controller", "winch_emulator", "tests/hil"))],
                   check=False, stdout=subprocess.DEVNULL)


def matplotlib_cache() -> str:
    """The host's matplotlib cache folder, with its font list built (cheap here, slow in the guest)."""
    r = subprocess.run([sys.executable, "-c", "import matplotlib, matplotlib.font_manager; print(matplotlib.get_cachedir())"],
                       capture_output=True, text=True)
    return r.stdout.strip().splitlines()[-1] if r.returncode == 0 and r.stdout.strip() else "/nonexistent"


def run_native(results: Path, selftest_fail: bool, extra: list[str]) -> int:
    env = dict(os.environ, CABLEBOT_HIL_MODE="native")
    if selftest_fail:
        env["CABLEBOT_HIL_SELFTEST_FAIL"] = "1"
    t0 = time.monotonic()
    rc = subprocess.run(pytest_argv(results, extra), cwd=REPO, env=env).returncode
    write_timings(results, {"mode": "native", "suite_s": round(time.monotonic() - t0, 1), "pytest_rc": rc})
    return rc


GUEST_SCRIPT = r"""#!/bin/sh
# Runs inside the virtme-ng guest (written by tests/hil/run_suite.py).
R={results}
echo "guest: $(uname -r), $(nproc) cpus" > $R/guest.log
t0=$(date +%s.%N)
modprobe vcan >>$R/guest.log 2>&1
for ch in vcan0 vcan1; do
  ip link add dev $ch type vcan >>$R/guest.log 2>&1
  ip link set up $ch >>$R/guest.log 2>&1 || {{ echo "$ch could not be set up" >>$R/guest.log; echo 4 > $R/rc; exit 4; }}
  ip -details link show $ch >>$R/guest.log 2>&1
done
# Python start-up cost under software emulation (reported in timings.json; --measure-imports).
{measure} && {py} -c "import time; t=time.perf_counter(); import numpy; a=time.perf_counter(); import scipy.optimize, scipy.linalg; b=time.perf_counter(); import can, canopen; c=time.perf_counter(); print('{{\"numpy_s\": %.2f, \"scipy_s\": %.2f, \"can_canopen_s\": %.2f}}' % (a-t, b-a, c-b))" > $R/guest_imports.json 2>>$R/guest.log
cd {repo}
export CABLEBOT_HIL_MODE=vm PYTHONDONTWRITEBYTECODE=1 HOME=/tmp {selftest_env} {passthrough}
# matplotlib (the run reports) needs a writable cache; without the host's font list it rebuilds it,
# which takes minutes under emulation.
mkdir -p /tmp/mplconfig && cp -r {mpl_cache}/. /tmp/mplconfig/ 2>/dev/null
export MPLCONFIGDIR=/tmp/mplconfig
# numba's JIT (controller/mechanics/kernels.py) would compile for about a minute per process under TCG, and
# the host's cache does not match the emulated CPU: run the IPK's pure-Python path (same results).
export CABLEBOT_NO_JIT=1
{pytest} > $R/pytest.out 2>&1
rc=$?
echo $rc > $R/rc
echo "guest: pytest exit $rc after $(echo "$(date +%s.%N) - $t0" | bc 2>/dev/null || echo '?') s" >>$R/guest.log
exit $rc
"""


def vm_timeout_s(now: float | None = None) -> float:
    """Seconds the guest may run: ``CABLEBOT_HIL_VM_TIMEOUT`` when set; else, when
    ``CABLEBOT_HIL_VM_DEADLINE`` (a Unix time) is set, what is left until it, counted after this
    runner's own install and precompile (their time differs from machine to machine: a few seconds
    where the tools are cached, minutes where apt must fetch them); else 1500 s. Never less than 1500 s,
    so that a deadline already spent still lets the suite try (and fail loudly) rather than not run."""
    if os.environ.get("CABLEBOT_HIL_VM_TIMEOUT"):
        return float(os.environ["CABLEBOT_HIL_VM_TIMEOUT"])
    deadline = os.environ.get("CABLEBOT_HIL_VM_DEADLINE")
    if deadline:
        left = float(deadline) - (time.time() if now is None else now)
        return max(1500.0, left)
    return 1500.0


def run_vm(results: Path, selftest_fail: bool, extra: list[str], timings: dict,
           measure_imports: bool = False) -> int:
    install_vm_tools(timings)
    kernel = find_kernel()
    assert kernel is not None
    precompile()
    script = results / "guest.sh"
    script.write_text(GUEST_SCRIPT.format(
        results=shlex.quote(str(results)), repo=shlex.quote(str(REPO)), py=shlex.quote(sys.executable),
        selftest_env="CABLEBOT_HIL_SELFTEST_FAIL=1" if selftest_fail else "",
        measure="true" if measure_imports else "false",
        mpl_cache=shlex.quote(matplotlib_cache()),
        # The suite's own settings (CABLEBOT_HIL_RATE, ...) and PYTHONPATH reach the guest as set here.
        passthrough=" ".join(f"{k}={shlex.quote(v)}" for k, v in sorted(os.environ.items())
                             if (k.startswith("CABLEBOT_") and k not in ("CABLEBOT_HIL_MODE", "CABLEBOT_HIL_SELFTEST_FAIL"))
                             or k == "PYTHONPATH"),
        pytest=" ".join(shlex.quote(a) for a in pytest_argv(results, extra))))
    script.chmod(0o755)
    (results / "rc").unlink(missing_ok=True)
    cmd = [str(vng_path()), "--run", str(kernel), "--disable-kvm", "--cpus", "2", "--memory", "2G",
           "--user", "root", "--rwdir", str(results), "--exec", str(script)]
    log(f"booting {kernel.name} under qemu (TCG): {' '.join(shlex.quote(c) for c in cmd)}")
    timeout = vm_timeout_s()
    log(f"the guest may take up to {timeout:.0f} s")
    t0 = time.monotonic()
    # vng calls virtme-run and friends by name: its venv's bin must be on PATH.
    env = dict(os.environ, PATH=f"{vng_path().parent}{os.pathsep}{os.environ.get('PATH', '')}")
    # Its own process group, so that a time-out ends qemu too (vng's child), not only vng.
    with open(results / "vng.log", "w") as vng_log:
        proc = subprocess.Popen(cmd, cwd=REPO, stdin=subprocess.DEVNULL, env=env, stdout=vng_log,
                                stderr=subprocess.STDOUT, start_new_session=True)
        try:
            vng_rc = proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            log(f"the guest did not finish within {timeout:.0f} s (CABLEBOT_HIL_VM_TIMEOUT): stopping it")
            for sig in (signal.SIGTERM, signal.SIGKILL):
                try:
                    os.killpg(proc.pid, sig)
                except ProcessLookupError:
                    break
                try:
                    proc.wait(timeout=10)
                    break
                except subprocess.TimeoutExpired:
                    continue
            vng_rc = 124
    timings["vm_total_s"] = round(time.monotonic() - t0, 1)
    rc_file = results / "rc"
    guest_rc = int(rc_file.read_text().strip()) if rc_file.exists() else None
    timings.update(vng_rc=vng_rc, pytest_rc=guest_rc)
    imports = results / "guest_imports.json"
    if imports.exists():
        try:
            timings["guest_imports_s"] = json.loads(imports.read_text())
        except json.JSONDecodeError:
            pass
    timings["suite_s"] = junit_time(results / "junit.xml")
    if timings["suite_s"] is not None:
        timings["boot_and_setup_s"] = round(timings["vm_total_s"] - timings["suite_s"], 1)
    write_timings(results, timings)
    out = results / "pytest.out"
    if out.exists():
        sys.stdout.write(out.read_text(errors="replace"))
    else:
        log("the guest wrote no pytest output; vng.log:")
        sys.stdout.write((results / "vng.log").read_text(errors="replace")[-4000:])
    log(f"vng exit {vng_rc}, pytest exit in the guest {guest_rc}, timings {json.dumps(timings)}")
    if guest_rc is None:
        return vng_rc if vng_rc != 0 else 1  # the guest never reached the end: that is a failure
    if vng_rc != guest_rc:
        log(f"vng's exit {vng_rc} differs from the guest's pytest exit {guest_rc}; taking the worse")
        return guest_rc if guest_rc != 0 else vng_rc
    return guest_rc


def junit_time(path: Path) -> float | None:
    if not path.exists():
        return None
    m = re.search(r'<testsuite [^>]*time="([0-9.]+)"', path.read_text(errors="replace"))
    return round(float(m.group(1)), 1) if m else None


def write_timings(results: Path, timings: dict) -> None:
    (results / "timings.json").write_text(json.dumps(timings, indent=2) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Run the vcan hardware-in-loop suite natively or in a VM.")
    ap.add_argument("--mode", choices=("auto", "native", "vm", "skip"), default=os.environ.get("CABLEBOT_HIL", "auto"))
    ap.add_argument("--results", type=Path, default=REPO / "logs" / "hil",
                    help="folder for junit.xml, pytest.out, timings.json and test artefacts (emptied first)")
    ap.add_argument("--allow-skip", action="store_true", help="exit 0 when no SocketCAN can be had")
    ap.add_argument("--selftest-fail", action="store_true",
                    help="add a deliberately failing test, to prove failures reach the exit status")
    ap.add_argument("--measure-imports", action="store_true",
                    help="in the guest, time the imports of numpy, scipy, can and canopen first")
    ap.add_argument("--install-only", action="store_true", help="install the VM tools and exit")
    ap.add_argument("pytest_args", nargs="*", help="extra pytest arguments (after --)")
    args = ap.parse_args(argv)
    allow_skip = args.allow_skip or os.environ.get("CABLEBOT_HIL") == "skip"

    results = args.results.resolve()
    if results.exists():
        shutil.rmtree(results)
    results.mkdir(parents=True)
    timings: dict = {}

    if args.install_only:
        install_vm_tools(timings)
        write_timings(results, timings)
        log(f"tools ready: kernel {find_kernel()}, vng {vng_path()}, timings {timings}")
        return 0
    if args.mode == "skip":
        log("vcan suite SKIPPED (CABLEBOT_HIL=skip / --mode skip)")
        return 0

    mode = args.mode
    if mode in ("auto", "native"):
        ok, why = ensure_native_vcan()
        if ok:
            ok, why = ensure_native_vcan("vcan1")   # the two-line test (test_two_lines_vcan.py)
        if ok:
            log("vcan0 and vcan1 are available natively: running the suite on this kernel")
            return run_native(results, args.selftest_fail, args.pytest_args)
        log(f"no native vcan0: {why}")
        if mode == "native":
            return EXIT_UNAVAILABLE if not allow_skip else 0
    ok, why = vm_possible()
    if not ok:
        log(f"cannot run the vcan suite: {why}")
        if allow_skip:
            log("vcan suite SKIPPED (allowed by --allow-skip / CABLEBOT_HIL=skip)")
            return 0
        return EXIT_UNAVAILABLE
    log("running the suite in a virtme-ng guest (Debian kernel, qemu TCG)")
    timings["mode"] = "vm"
    try:
        return run_vm(results, args.selftest_fail, args.pytest_args, timings, args.measure_imports)
    except (subprocess.CalledProcessError, RuntimeError) as exc:
        log(f"cannot run the vcan suite in a VM: {exc}")
        if allow_skip:
            log("vcan suite SKIPPED (allowed by --allow-skip / CABLEBOT_HIL=skip)")
            return 0
        return EXIT_UNAVAILABLE


if __name__ == "__main__":
    sys.exit(main())
