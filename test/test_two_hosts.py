"""Driver and controller must work on two hosts joined by nothing but a network link: the rig host
runs `drive_emulator` and `driver` (config/drive_cia402.yaml at 200 Hz), the controller host
`state_feedback_controller` (the design for the driver) and `conveyorctl status`.

The two hosts are two private network namespaces (``unshare -n``) that this test makes, joined by
a veth pair the rig host creates (``test/scenarios/two_hosts_scenario.py``): ``va`` 10.231.7.1/24
on the rig host, ``vb`` 10.231.7.2/24 on the controller host, DDS discovery across it with
``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` (a multicast route on the link) and the test's own
``ROS_DOMAIN_ID``; the CAN frames (python-can's udp_multicast) stay on the rig host's loopback.
No other address exists in either namespace, so nothing leaves them; both, and the veth pair,
vanish with their processes. Asserted: the load held within 1 cm of the 0.3 m setpoint for 2 s of
the driver's own stamps, as a probe on the controller host received them; `conveyorctl status`
there names `/conveyor_driver`, its drive and its health; the controller host has no link but
``lo`` and ``vb`` and its counters carried every message its probe got and the commands back;
no CAN frame reached the link; every process exited as it should.
"""
from __future__ import annotations

import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import pytest
from ros_helpers import ROOT, ros_env

pytestmark = pytest.mark.timeout(300)
SCENARIO = pathlib.Path(__file__).resolve().parent / 'scenarios' / 'two_hosts_scenario.py'
#: the README's design for the driver (200 Hz, what it measures, 12 V, the 0.3 m setpoint), for
#: the driver's io_delay (2 periods: the controller warns at start when it reports another) and
#: with the gentler weighting the suite's other driver rigs use (docs/control.md): delay margin
#: 40 ms instead of 18. The controller runs at normal scheduling on a shared 2-core machine, and
#: its latency adds to the loop's delay: with the README's design as it stands (for 0 periods,
#: default weights) the loop did not settle in 4 of 9 runs (3 of 4 at load average 9-19),
#: ringing about +-0.3 m at the 12 V limit; with these every run held, at load average up to 24.
DESIGN = ['design', '--model', 'linear', '--rate-hz', '200', '--measure',
          'motor_position,motor_velocity,motor_effort', '--voltage-limit', '12',
          '--setpoint', '0.3', '--input-delay', '2', '--weights', 'voltage=10',
          '--process-noise', 'force=0.3']
START_TIMEOUT = 30.0  # s, until the controller host's namespace exists
TIMEOUT = 200.0  # s, the controller host's whole run (its own limits are tighter)
RATE_HZ = 200.0


def require_tools() -> None:
    """A failure with the reason, never a skip: the suite's netns tests need both tools."""
    for tool in ('unshare', 'ip'):
        if shutil.which(tool) is None:
            pytest.fail(f'`{tool}` not found on PATH: this test needs util-linux `unshare` and '
                        f'iproute2 `ip` to make two private network namespaces joined by a veth '
                        f'pair (as root)', pytrace=False)


def tagged(text: str, tag: str) -> list[str]:
    return [line[len(tag) + 1:] for line in text.splitlines() if line.startswith(tag + ' ')]


def kill_group(process: subprocess.Popen) -> None:
    if process.poll() is None:
        try:
            os.killpg(process.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    process.wait()


def test_driver_and_controller_on_two_hosts(domain_id, tmp_path):
    require_tools()
    began = time.monotonic()
    env = ros_env(domain_id)
    controller_file = tmp_path / 'controller.yaml'
    design = subprocess.run([sys.executable, '-m', 'conveyor_ros.cli.main', *DESIGN, '--out',
                             str(controller_file)], cwd=ROOT, env=env, capture_output=True,
                            text=True, timeout=120)
    assert design.returncode == 0, design.stdout + design.stderr
    logs = {role: tmp_path / f'{role}.log' for role in ('controller', 'rig')}
    streams = {role: open(path, 'w') for role, path in logs.items()}
    processes: dict[str, subprocess.Popen] = {}

    def text(role: str) -> str:
        return logs[role].read_text(errors='replace')

    def outputs() -> str:
        return ''.join(f'\n--- {role} host (rc={processes[role].poll() if role in processes else None})'
                       f' ---\n{text(role)}' for role in logs)
    try:
        # the controller host first: the rig host moves its end of the link into it
        processes['controller'] = subprocess.Popen(
            ['unshare', '-n', sys.executable, str(SCENARIO), 'controller', '--controller-file',
             str(controller_file)], cwd=ROOT, env=env, stdout=streams['controller'],
            stderr=subprocess.STDOUT, stdin=subprocess.PIPE, start_new_session=True)
        deadline = time.monotonic() + START_TIMEOUT
        # its first line is printed from inside the new namespace: only then is its pid there
        while 'controller host: waiting' not in text('controller'):
            assert processes['controller'].poll() is None and time.monotonic() < deadline, \
                f'the controller host did not start{outputs()}'
            time.sleep(0.05)
        processes['rig'] = subprocess.Popen(
            ['unshare', '-n', sys.executable, str(SCENARIO), 'rig', '--peer-pid',
             str(processes['controller'].pid), '--workdir', str(tmp_path)], cwd=ROOT, env=env,
            stdout=streams['rig'], stderr=subprocess.STDOUT, stdin=subprocess.PIPE,
            start_new_session=True)
        # the controller host's verdict; its namespace (and the link) stays until its stdin
        # closes, so the rig host stops its processes and reads its counters first
        deadline = time.monotonic() + TIMEOUT
        while 'RESULT ' not in text('controller') and processes['controller'].poll() is None:
            if processes['rig'].poll() is not None:  # it failed: its reason is in its output
                pytest.fail(f'the rig host ended while the controller host ran{outputs()}',
                            pytrace=False)
            if time.monotonic() > deadline:
                pytest.fail(f'the controller host did not finish within {TIMEOUT:g} s'
                            f'{outputs()}', pytrace=False)
            time.sleep(0.1)
        for role in ('rig', 'controller'):
            processes[role].stdin.close()
            try:
                processes[role].wait(timeout=60)
            except subprocess.TimeoutExpired:
                pytest.fail(f'the {role} host did not stop within 60 s{outputs()}',
                            pytrace=False)
    finally:
        for process in processes.values():
            kill_group(process)  # the namespaces and the veth pair go with their processes
        for stream in streams.values():
            stream.close()
    controller, rig = text('controller'), text('rig')
    print(f'two hosts: {time.monotonic() - began:.1f} s{outputs()}')
    for role, output in (('controller', controller), ('rig', rig)):
        results = tagged(output, 'RESULT')
        assert results and results[-1].startswith('ok'), \
            f'{role} host: {results[-1] if results else "no RESULT line"}{outputs()}'
        assert processes[role].returncode == 0, \
            f'{role} host exit status {processes[role].returncode}{outputs()}'

    # conveyorctl status on the controller host names the driver, its drive and its state
    status = json.loads(tagged(controller, 'STATUS')[-1])
    assert status['rc'] == 0, outputs()
    node = next(line for line in status['lines'] if line.startswith('node'))
    health = next(line for line in status['lines'] if line.startswith('health'))
    assert '/conveyor_driver' in node and 'cia402 on udp_multicast' in node, node
    assert health.split()[1:4] == ['OK', 'drive', 'enabled'], health

    # what the controller host saw came over the link, and its commands went back over it: it
    # has no other link (the scenario checks), and the counters of both ends carried them
    seen = json.loads(tagged(controller, 'SEEN')[-1])
    link = json.loads(tagged(controller, 'COUNTERS vb')[-1])
    rig_link = json.loads(tagged(rig, 'COUNTERS va')[-1])  # read later than the other end's
    assert seen['joint_states'] >= RATE_HZ * 2 and seen['load_position'] >= RATE_HZ * 2, seen
    # one datagram per message to the probe (and as many to the controller)
    assert link['rx_packets'] >= seen['joint_states'] + seen['load_position'], (link, seen)
    assert rig_link['tx_packets'] >= link['rx_packets'], (rig_link, link)
    # voltage_cmd at 200 Hz, over the 2 s held at least
    assert link['tx_packets'] >= RATE_HZ * 2 and rig_link['rx_packets'] >= RATE_HZ * 2, \
        (link, rig_link)
    # and the CAN frames stayed on the rig host
    assert json.loads(tagged(controller, 'CAN')[-1])['frames_on_link'] == 0, outputs()
