"""A scenario script in a private network namespace (``unshare -n``): only its own loopback
exists there, with a multicast route on it, so neither python-can's udp_multicast frames nor DDS
reach any other process. The scenario prints ``RESULT ok|fail: ...`` lines."""
from __future__ import annotations

import os
import pathlib
import shutil
import signal
import subprocess
import sys

import pytest
from ros_helpers import new_domain_id, ros_env

TIMEOUT = 180  # s, a whole scenario


def run_in_netns(script: pathlib.Path, *args: str) -> str:
    """Run ``script args`` with Python in a new network namespace (its own ROS domain too);
    fail unless its last RESULT line is ok and it exits 0. Returns that line."""
    for tool in ('unshare', 'ip'):
        if shutil.which(tool) is None:
            pytest.fail(f'`{tool}` not found on PATH: this test needs util-linux `unshare` and '
                        f'iproute2 `ip` to make a private network namespace', pytrace=False)
    shell = ('ip link set lo up && ip route add 224.0.0.0/4 dev lo && '
             f'exec "{sys.executable}" "{script}" {" ".join(args)}')
    # own process group, so a hung scenario is killed together with its children
    process = subprocess.Popen(['unshare', '-n', 'sh', '-c', shell], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True,
                               env=ros_env(new_domain_id()), cwd=str(script.parents[2]),
                               start_new_session=True)
    try:
        stdout, stderr = process.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        stdout, stderr = process.communicate()
        pytest.fail(f'scenario did not finish within {TIMEOUT} s\n--- stdout ---\n{stdout}\n'
                    f'--- stderr ---\n{stderr}', pytrace=False)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    output = f'--- stdout ---\n{stdout}\n--- stderr ---\n{stderr}'
    results = [line for line in stdout.splitlines() if line.startswith('RESULT ')]
    assert results, f'no RESULT line (exit status {process.returncode})\n{output}'
    assert results[-1].startswith('RESULT ok'), f'{results[-1]}\n{output}'
    assert process.returncode == 0, f'exit status {process.returncode}\n{output}'
    return results[-1]
