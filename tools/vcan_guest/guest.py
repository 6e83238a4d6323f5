"""Run commands inside the vcan_guest QEMU guest (real SocketCAN `vcan0`).

Stdlib-only helper around ``run_in_guest.sh`` for pytest::

    import sys, pathlib
    sys.path.insert(0, str(pathlib.Path(__file__).parents[1] / "tools" / "vcan_guest"))
    from guest import guest_available, run_in_guest

    ok, why = guest_available()
    if not ok:
        pytest.skip(why)
    r = run_in_guest([sys.executable, "-m", "pytest", "-q", "test/guest_only"], timeout=240)
    assert r.returncode == 0, r.stdout

The command's stdout and stderr arrive merged in ``CompletedProcess.stdout``
(they share the guest's serial console); ``CompletedProcess.stderr`` holds the
script's own messages (build progress, timeout, setup errors).  Exit codes:
the command's, 124 on timeout, 125 when the guest could not be had or set up.
"""

from __future__ import annotations

import functools
import os
import signal
import subprocess
from pathlib import Path

SCRIPT = Path(__file__).resolve().with_name("run_in_guest.sh")

__all__ = ["SCRIPT", "guest_available", "run_in_guest"]


def _run(argv: list[str], timeout: float) -> subprocess.CompletedProcess:
    # Own session, so that on our timeout the whole tree (script, timeout,
    # qemu) is stopped, not just the script.
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, errors="replace",
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                out, err = proc.communicate(timeout=15)
                break
            except subprocess.TimeoutExpired:
                continue
        else:
            out, err = proc.communicate()
        err = (err or "") + f"vcan_guest: killed after {timeout:.0f}s (helper timeout)\n"
        return subprocess.CompletedProcess(argv, 124, out or "", err)
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


def run_in_guest(command: list[str], *, timeout: float = 300, workdir: str | None = None,
                 env: dict | None = None) -> subprocess.CompletedProcess:
    """Boot the guest, run ``command`` in ``workdir`` (default: the current
    directory) with the safe environment plus ``env``, and return the result.

    ``timeout`` covers the whole guest run including the ~5 s boot; the first
    call on a fresh machine also builds the cache (about 20 s more), which is
    not counted against ``timeout``: call :func:`guest_available` first.
    """
    if not command:
        raise ValueError("command must not be empty")
    argv = [str(SCRIPT), "--timeout", str(int(max(1, timeout)))]
    argv += ["--workdir", str(workdir or os.getcwd())]
    for name, value in (env or {}).items():
        argv += ["--env", f"{name}={value}"]
    argv += ["--", *map(str, command)]
    # Outer limit: the script's own timeout plus room for a cache build.
    return _run(argv, timeout + 180)


@functools.lru_cache(maxsize=None)
def guest_available() -> tuple[bool, str]:
    """Whether the guest can be had: installs qemu/busybox and fetches and
    builds the kernel/initramfs when missing (nothing is downloaded when the
    cache is warm).  Returns ``(True, "ready: ...")`` or ``(False, reason)``.
    The answer is cached for the life of the process."""
    if not SCRIPT.is_file():
        return False, f"{SCRIPT} is missing"
    try:
        r = _run([str(SCRIPT), "--prepare"], 600)
    except OSError as e:
        return False, f"cannot run {SCRIPT.name}: {e}"
    text = r.stdout if r.returncode == 0 else r.stderr + r.stdout
    lines = [ln for ln in text.splitlines() if ln.strip()]
    reason = lines[-1] if lines else f"{SCRIPT.name} --prepare exited {r.returncode}"
    return r.returncode == 0, reason
