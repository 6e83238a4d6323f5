"""Drive-layer scenarios over udp_multicast (``netns_drive_scenarios.py``), each inside a private
network namespace this test makes with ``unshare -n``: only its own loopback exists there (plus
a multicast route on it), so neither the CAN-over-UDP frames nor DDS reach any other process."""
import os
import pathlib
import shutil
import signal
import subprocess
import sys

import pytest
from ros_helpers import new_domain_id, ros_env

pytestmark = pytest.mark.timeout(240)
SCENARIOS = pathlib.Path(__file__).resolve().parent / 'scenarios' / 'netns_drive_scenarios.py'


def run_in_netns(*args: str) -> str:
    for tool in ('unshare', 'ip'):
        if shutil.which(tool) is None:
            pytest.fail(f'`{tool}` not found on PATH: this test needs util-linux `unshare` and '
                        f'iproute2 `ip` to make a private network namespace', pytrace=False)
    shell = ('ip link set lo up && ip route add 224.0.0.0/4 dev lo && '
             f'exec "{sys.executable}" "{SCENARIOS}" {" ".join(args)}')
    # own process group, so a hung scenario is killed together with its children
    process = subprocess.Popen(['unshare', '-n', 'sh', '-c', shell], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True,
                               env=ros_env(new_domain_id()), cwd=str(SCENARIOS.parents[2]),
                               start_new_session=True)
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
    output = f'--- stdout ---\n{stdout}\n--- stderr ---\n{stderr}'
    results = [line for line in stdout.splitlines() if line.startswith('RESULT ')]
    assert results, f'no RESULT line (exit status {process.returncode})\n{output}'
    assert results[-1].startswith('RESULT ok'), f'{results[-1]}\n{output}'
    assert process.returncode == 0, f'exit status {process.returncode}\n{output}'
    return results[-1]


def test_undecodable_datagrams_do_not_hold_back_the_frames_behind_them():
    """Issue 8 item 13: 50 garbage datagrams/s faulted the CiA 402 driver (10 ms each)."""
    run_in_netns('garbage')


@pytest.mark.parametrize('protocol', ['cia402', 'vesc'])
def test_a_driver_stopped_for_a_second_faults_and_waits_for_recover(protocol):
    """Issue 8 item 1: SIGSTOP 1 s, SIGCONT: 0 V until ~/recover, whatever the backlog says."""
    run_in_netns('stall', protocol)
