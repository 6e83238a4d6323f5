"""Driver node, drive emulator and PID controller in three processes over udp_multicast.

The whole scenario (``netns_driver_scenario.py``) runs in a private network namespace this test
makes with ``unshare -n``: only its own loopback exists there (plus a multicast route on it), so
neither the CAN-over-UDP frames nor DDS can reach any other host or process.
"""
import os
import pathlib
import shutil
import signal
import subprocess
import sys

import pytest
from ros_helpers import new_domain_id, ros_env

pytestmark = pytest.mark.timeout(240)
HERE = pathlib.Path(__file__).resolve().parent
SCENARIO = HERE / 'scenarios' / 'netns_driver_scenario.py'


def _require(tool: str) -> None:
    if shutil.which(tool) is None:
        pytest.fail(f'`{tool}` not found on PATH: this test needs util-linux `unshare` and '
                    f'iproute2 `ip` to make a private network namespace', pytrace=False)


@pytest.mark.parametrize('protocol', ['cia402', 'vesc'])
def test_driver_pid_and_emulator_in_private_netns(protocol):
    _require('unshare')
    _require('ip')
    env = ros_env(new_domain_id())
    # lo up and a multicast route on it: the namespace's only network
    shell = ('ip link set lo up && ip route add 224.0.0.0/4 dev lo && '
             f'exec "{sys.executable}" "{SCENARIO}" {protocol}')
    # own process group, so a hung scenario is killed together with its children
    process = subprocess.Popen(['unshare', '-n', 'sh', '-c', shell], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=env,
                               cwd=str(HERE.parent), start_new_session=True)
    try:
        stdout, stderr = process.communicate(timeout=180)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        stdout, stderr = process.communicate()
        pytest.fail(f'scenario did not finish within 180 s\n--- stdout ---\n{stdout}\n'
                    f'--- stderr ---\n{stderr}', pytrace=False)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    done = subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)
    output = f'--- stdout ---\n{done.stdout}\n--- stderr ---\n{done.stderr}'
    results = [line for line in done.stdout.splitlines() if line.startswith('RESULT ')]
    assert results, f'no RESULT line (exit status {done.returncode})\n{output}'
    assert results[-1].startswith('RESULT ok'), f'{results[-1]}\n{output}'
    assert done.returncode == 0, f'exit status {done.returncode}\n{output}'
