"""Backend and emulator in two processes over python-can's udp_multicast interface.

All of it runs in a private network namespace the test makes (``unshare -n``): only its own
loopback exists there, so no frame can reach any other host or process.
"""
import json
import os
import pathlib
import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.timeout(180)
ROOT = pathlib.Path(__file__).resolve().parents[1]

# Runs inside the namespace: starts drive_emulator as a subprocess, drives it from here.
SCRIPT = textwrap.dedent('''
    import json, signal, subprocess, sys, time
    from conveyor_ros.drive.backend import make_backend
    from conveyor_ros.drive.bus import BusConfig
    from drive_rigs import cia402_test_config, vesc_test_config

    protocol = sys.argv[1]
    group = '239.74.163.2'
    emulator = subprocess.Popen(
        [sys.executable, '-m', 'conveyor_ros.drive.emulator_cli', '--protocol', protocol,
         '--interface', 'udp_multicast', '--channel', group, '--node-id', '5',
         '--rate-hz', '200'], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    result = {'ready': emulator.stdout.readline().strip()}
    try:
        config = (cia402_test_config(node_id=5, connect_timeout=10.0) if protocol == 'cia402'
                  else vesc_test_config(controller_id=5, connect_timeout=10.0))
        backend = make_backend(protocol, BusConfig(interface='udp_multicast', channel=group),
                               config)
        backend.configure()
        backend.activate()

        def run(seconds, volts):
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                backend.write(volts)
                backend.update(0.1)
                time.sleep(0.02)
            return backend.read()

        result['moving'] = run(2.0, 8.0).motor_velocity
        status = backend.status()
        result['health'] = int(status.health)
        result['message'] = status.message
        result['applied'] = backend.applied_voltage()
        result['echoes'] = status.values['own_echoes']
        result['unexpected'] = status.values['unexpected_frames']
        backend.deactivate()
        result['coasting'] = run(1.5, 8.0).motor_velocity  # disabled: 8 V is not applied
        result['applied_after'] = backend.applied_voltage()
        backend.cleanup()
    finally:
        emulator.send_signal(signal.SIGTERM)
        out, err = emulator.communicate(timeout=30)
        result['emulator_rc'] = emulator.returncode
        result['emulator_out'] = out
        result['emulator_err'] = err[-2000:]
    print('RESULT ' + json.dumps(result))
''')


@pytest.mark.parametrize('protocol', ['cia402', 'vesc'])
def test_backend_and_emulator_in_two_processes(protocol, tmp_path):
    script = tmp_path / 'crossprocess.py'
    script.write_text(SCRIPT)
    path = os.pathsep.join([str(ROOT), str(ROOT / 'test' / 'helpers'), os.environ.get('PYTHONPATH', '')])
    env = dict(os.environ, PYTHONPATH=path)  # test/helpers: the script's drive_rigs
    # lo up and a multicast route on it: the namespace's only network
    shell = (f'ip link set lo up && ip route add 224.0.0.0/4 dev lo && '
             f'exec {sys.executable} {script} {protocol}')
    done = subprocess.run(['unshare', '-n', 'sh', '-c', shell], capture_output=True, text=True,
                          env=env, timeout=150)
    lines = [line for line in done.stdout.splitlines() if line.startswith('RESULT ')]
    assert done.returncode == 0 and lines, done.stdout + done.stderr
    result = json.loads(lines[-1][len('RESULT '):])
    assert result['ready'].startswith(f'drive_emulator: {protocol} id 5 on udp_multicast')
    assert result['health'] == 0, result
    assert result['moving'] > 1.0, result
    assert result['applied'] == pytest.approx(8.0, abs=1e-2)
    assert result['echoes'] > 0  # udp_multicast hands our own frames back; they are dropped
    assert result['unexpected'] == 0, result
    assert result['applied_after'] == 0.0
    assert result['coasting'] < result['moving'], result
    assert result['emulator_rc'] == 0, result['emulator_err']
    assert 'stopped after' in result['emulator_out']
