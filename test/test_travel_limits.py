"""Travel limits: ``load_position_min``/``load_position_max`` on both nodes,
in the shared interface core. Outside them: 0 V first, diagnostics ERROR naming the limit and
the position, a counter, ``voltage_applied`` 0 from the next period on; the simulator until
``~/reset`` or the load is back inside, the driver until ``~/recover`` (refused while the load
is outside).

The simulator's own recording (``record_file``: every period, from the loop) says what each
period applied; the emulated drive says what its power stage applies (drive_rig.py's ``last``).
"""
import json
import math
import subprocess
import sys
import threading
import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from ros_helpers import ROOT, diagnostic_values, ros_env
from std_msgs.msg import Float64
from std_srvs.srv import Trigger
from test_driver_node import rig_factory  # noqa: F401 - the driver rig's fixture

from conveyor_ros.config import ParameterError
from conveyor_ros.conveyorctl.status import render
from conveyor_ros.nodes.node_core import TRAVEL_OFF, InterfaceSettings

pytestmark = pytest.mark.timeout(240)
SIM = 'conveyor_ros.nodes.simulator'
DRIVER = 'conveyor_ros.nodes.driver'
CTL = [sys.executable, '-m', 'conveyor_ros.conveyorctl.cli']
STARTUP = 60.0


# ---------------------------------------------------------------------- helpers
class Commander:
    """voltage_cmd at 100 Hz from a thread, at whatever ``volts`` is set to (commands go on)."""

    def __init__(self, probe, volts):
        self.publisher = probe.publisher(Float64, '/voltage_cmd')
        self.volts = volts
        self._running = True
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while self._running:
            self.publisher.publish(Float64(data=float(self.volts)))
            time.sleep(0.01)

    def stop(self):
        self._running = False
        self._thread.join(timeout=2)


def diagnostics(probe):
    message = probe.latest('/diagnostics')
    return {} if message is None else diagnostic_values(message)


def wait_diagnostics(probe, predicate, what, process=None, timeout=20.0):
    """The node's own account, once ``predicate(values)`` holds; returns those values."""
    probe.wait_for(lambda: predicate(diagnostics(probe)), timeout,
                   f'{what} (diagnostics: {diagnostics(probe)})', process)
    return diagnostics(probe)


def tripped(values):
    return values.get('travel_limit') == 'tripped'


def set_parameter(probe, node, name, value):
    request = SetParameters.Request(parameters=[ParameterMsg(
        name=name, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value))])
    return probe.call(SetParameters, f'{node}/set_parameters', request).results[0]


def read_recording(path):
    """(load positions, applied volts) of every recorded period, in order."""
    with open(path, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        topics = {}
        for _schema, channel, _message, decoded in reader.iter_decoded_messages(
                topics=['/joint_states', '/voltage_applied']):
            topics.setdefault(channel.topic, []).append(decoded)
    states, applied = topics['/joint_states'], topics['/voltage_applied']
    assert len(states) == len(applied) > 100
    return [s.position[1] for s in states], [a.data for a in applied]


# ---------------------------------------------------------------------- settings
def test_settings_off_by_default_validated_and_judged():
    settings = InterfaceSettings()
    assert (settings.load_position_min, settings.load_position_max) == (-TRAVEL_OFF, TRAVEL_OFF)
    assert settings.travel_limits() == 'off'
    assert settings.travel_outside(1e6) == '' and settings.travel_outside(math.nan) == ''
    upper = settings.replace(load_position_max=0.05)
    assert upper.travel_limits() == '(-inf, 0.05] m'
    assert upper.travel_outside(0.05) == '' and upper.travel_outside(-5.0) == ''
    assert upper.travel_outside(0.0512) == 'load_position 0.0512 m above load_position_max 0.05 m'
    assert 'not a number' in upper.travel_outside(math.nan)
    both = settings.replace(load_position_min=-0.1, load_position_max=0.5)
    assert both.travel_limits() == '[-0.1, 0.5] m'
    assert both.travel_outside(-0.2) == 'load_position -0.2 m below load_position_min -0.1 m'
    for low, high in ((0.1, 0.05), (0.05, 0.05)):
        with pytest.raises(ParameterError) as raised:
            InterfaceSettings(load_position_min=low, load_position_max=high)
        assert str(raised.value) == (f"parameter 'load_position_max' = {high!r} is invalid: "
                                     f"allowed ({low:g}, 1e+09] m: above load_position_min "
                                     f"({low:g} m)")
    with pytest.raises(ParameterError, match="'load_position_max' = inf"):
        InterfaceSettings(load_position_max=math.inf)  # off is the range's end, not inf


def test_status_shows_the_travel_limit_on_the_load_line():
    snap = {'node': '/conveyor_simulator', 'kind': 'simulator', 'model': 'nonlinear',
            'protocol': None, 'backend': 'simulator', 'health': 'ERROR',
            'message': 'travel limit: ...', 'watchdog': 'ok', 'paused': False,
            'fault': 'travel limit: load_position 0.06 m above load_position_max 0.05 m',
            'travel_limit': 'tripped', 'travel_limits': '(-inf, 0.05] m',
            'travel_limit_faults': 1, 'torque_constant': 2.0}
    snap.update({key: None for key in (
        'motor_angle', 'motor_velocity', 'motor_current', 'motor_torque', 'load_position',
        'load_velocity', 'voltage_commanded', 'voltage_applied', 'lateness_p99', 'overruns',
        'skipped_periods', 'command_age', 'cycles', 'state_rate_hz')})
    snap['state_fresh'] = True
    lines = render(snap)
    assert any(line.startswith('load ') and 'limits (-inf, 0.05] m TRIPPED (1 faults)' in line
               for line in lines), lines
    assert any('fault: travel limit: load_position 0.06 m' in line for line in lines), lines
    snap['travel_limit'] = 'off'
    assert not any('limits' in line for line in render(snap))


@pytest.mark.parametrize('module', [SIM, DRIVER])
@pytest.mark.parametrize('low, high', [(0.1, 0.05), (0.05, 0.05)])
def test_min_not_below_max_is_one_line_and_exit_2_at_start(launch, module, low, high):
    process = launch(module, params={'load_position_min': low, 'load_position_max': high})
    code = process.wait(STARTUP)
    lines = [line for line in process.output if line.strip()]
    assert code == 2, process.text
    assert len(lines) == 1 and lines[0].startswith('error: '), process.text
    assert f"'load_position_max' = {high!r}" in lines[0], lines[0]
    assert f'allowed ({low:g}, 1e+09] m' in lines[0], lines[0]


# ---------------------------------------------------------------------- simulator
def test_simulator_past_the_limit_holds_0v_until_reset(launch, probe, domain_id, tmp_path):
    path = tmp_path / 'run.mcap'
    probe.record(DiagnosticArray, '/diagnostics')
    applied = probe.record(Float64, '/voltage_applied', reliable=False, depth=10)
    sim = launch(SIM, params={'load_position_max': 0.05, 'diagnostics_period': 0.1,
                              'record_file': str(path)})
    probe.wait_for(lambda: len(applied) > 0, STARTUP, 'voltage_applied', sim)
    values = diagnostics(probe)
    assert values.get('travel_limit') in (None, 'ok'), values  # (None: no diagnostics yet)
    commander = Commander(probe, 3.0)
    try:
        values = wait_diagnostics(probe, tripped, 'the travel limit to trip', sim)
        assert values['_level'] == 2, values
        assert 'travel limit: load_position ' in values['_message'], values
        assert 'above load_position_max 0.05 m' in values['_message'], values
        assert values['travel_limit_faults'] == '1'
        assert float(values['travel_limit_trip_position']) > 0.05
        assert values['travel_limits'] == '(-inf, 0.05] m'
        # latched while the commands go on: the node receives 3 V and applies 0 V
        received = int(values['commands_received'])
        time.sleep(1.0)
        values = diagnostics(probe)
        assert tripped(values) and values['travel_limit_faults'] == '1', values
        assert int(values['commands_received']) > received + 20, values
        assert float(values['requested_voltage']) == 3.0
        assert float(values['applied_voltage']) == 0.0
        assert probe.latest('/voltage_applied').data == 0.0

        # conveyorctl status shows the fault
        result = subprocess.run([*CTL, 'status', '--json'], env=ros_env(domain_id), cwd=ROOT,
                                capture_output=True, text=True, timeout=60)
        assert result.returncode == 0, result.stderr
        snap = json.loads(result.stdout)
        assert snap['health'] == 'ERROR' and snap['travel_limit'] == 'tripped', snap
        assert 'above load_position_max 0.05 m' in snap['fault'], snap

        # ~/reset puts the plant back inside and clears it; a command away from the limit
        # applies again
        commander.volts = -1.0
        answer = probe.call(Trigger, '/conveyor_simulator/reset', Trigger.Request())
        assert answer.success, answer.message
        values = wait_diagnostics(probe, lambda v: v.get('travel_limit') == 'ok'
                                  and float(v['applied_voltage']) == -1.0, 'cleared by reset',
                                  sim)
        assert values['_level'] == 0 and values['travel_limit_faults'] == '1', values
    finally:
        commander.stop()
    assert sim.stop() == 0, sim.text
    assert sim.text.count('travel limit: load_position') == 1, sim.text  # logged once
    # the node's own record of every period up to the reset: 3 V up to the first period whose
    # load position is past 0.05 m (the plant got 3 V over it: that took the load there), 0 V
    # from the very next period on
    loads, volts = read_recording(path)
    first = next(i for i, x in enumerate(loads) if x > 0.05)
    assert 3.0 in volts[:first] and volts[first] == 3.0, volts[first - 5:first + 2]
    assert set(volts[first + 1:]) == {0.0}, sorted(set(volts[first + 1:]))


def test_simulator_clears_once_the_springs_pull_the_load_back_inside(launch, probe):
    """Started outside (0.1 m, max 0.05 m): at 0 V the stretched belt pulls the load back in,
    which clears the fault by itself; a command past the limit trips it again."""
    probe.record(DiagnosticArray, '/diagnostics')
    applied = probe.record(Float64, '/voltage_applied', reliable=False, depth=10)
    sim = launch(SIM, params={'load_position_max': 0.05, 'initial_load_position': 0.1,
                              'diagnostics_period': 0.1})
    probe.wait_for(lambda: len(applied) > 0, STARTUP, 'voltage_applied', sim)
    values = wait_diagnostics(probe, lambda v: v.get('travel_limit') == 'ok'
                              and v.get('travel_limit_faults') == '1', 'cleared inside', sim)
    assert abs(float(values['travel_limit_trip_position']) - 0.1) < 1e-3, values  # its 1st period
    assert 'travel limit: load_position 0.1 m above load_position_max 0.05 m' in sim.text
    assert 'travel limit fault cleared: load back within (-inf, 0.05] m' in sim.text

    # runtime: min >= max refused with the reason (blaming the one set), nothing changed
    result = set_parameter(probe, '/conveyor_simulator', 'load_position_min', 0.05)
    assert not result.successful
    assert "'load_position_min' = 0.05 is invalid: allowed [-1e+09, 0.05) m" in result.reason
    commander = Commander(probe, 3.0)
    try:
        values = wait_diagnostics(probe, lambda v: tripped(v)
                                  and v['travel_limit_faults'] == '2', 'tripped again', sim)
        assert values['_level'] == 2 and float(values['applied_voltage']) == 0.0, values
        # widened at runtime: the load is inside again, so the simulator drives on
        assert set_parameter(probe, '/conveyor_simulator', 'load_position_max', 100.0).successful
        values = wait_diagnostics(probe, lambda v: v.get('travel_limit') == 'ok'
                                  and float(v['applied_voltage']) == 3.0, 'widened', sim)
        assert values['travel_limits'] == '(-inf, 100] m'
    finally:
        commander.stop()


# ---------------------------------------------------------------------- driver
def emulator_applied(rig, timeout=10.0):
    """What the emulated drive's power stage applies now, by its own account (``last``)."""
    mark = len(rig.output)
    rig.inject('last')
    deadline = time.monotonic() + timeout
    while True:
        lines = [line for line in rig.output[mark:] if line.startswith('EMULATOR_APPLIED=')]
        if lines:
            return float(lines[0].split('=', 1)[1])
        if rig.process.poll() is not None or time.monotonic() > deadline:
            raise AssertionError(f'no report from the rig:\n{rig.text}')
        time.sleep(0.02)


def wait_emulator(rig, predicate, what, timeout=10.0):
    deadline = time.monotonic() + timeout
    while True:
        volts = emulator_applied(rig)
        if predicate(volts):
            return volts
        if time.monotonic() > deadline:
            raise AssertionError(f'{what}: the drive applies {volts} V\n{rig.text[-3000:]}')
        time.sleep(0.1)


def test_driver_latches_until_recover_which_refuses_while_outside(rig_factory, probe):  # noqa: F811
    node = '/conveyor_driver'
    applied = probe.record(Float64, '/voltage_applied', reliable=False, depth=10)
    probe.record(DiagnosticArray, '/diagnostics')
    rig = rig_factory('cia402', '-p', 'load_position_max:=0.05', '-p',
                      'diagnostics_period:=0.2')
    probe.wait_for(lambda: len(applied) > 10 or rig.process.poll() is not None, STARTUP,
                   'the driver to publish')
    assert rig.process.poll() is None, rig.text
    commander = Commander(probe, 3.0)
    try:
        values = wait_diagnostics(probe, tripped, 'the travel limit to trip', timeout=30.0)
        assert values['_level'] == 2, values
        assert 'above load_position_max 0.05 m' in values['_message'], values
        assert 'until ~/recover' in values['_message'], values
        assert values['travel_limit_faults'] == '1'
        # 0 V by the drive's own account, and it stays so while 3 V commands go on
        wait_emulator(rig, lambda volts: volts == 0.0, 'the drive to apply 0 V')
        time.sleep(1.0)
        assert emulator_applied(rig) == 0.0
        values = diagnostics(probe)
        assert tripped(values) and float(values['requested_voltage']) == 3.0, values
        assert values['travel_limit_faults'] == '1'
        assert probe.latest('/voltage_applied').data == 0.0

        # recover refuses while the load is outside, in one line naming the limit
        answer = probe.call(Trigger, f'{node}/recover', Trigger.Request())
        assert not answer.success, answer.message
        assert answer.message.startswith('cannot recover: load_position '), answer.message
        assert 'above load_position_max 0.05 m' in answer.message and '\n' not in answer.message
        assert emulator_applied(rig) == 0.0

        # widened at runtime: still latched (the driver waits for ~/recover) ...
        assert set_parameter(probe, node, 'load_position_max', 100.0).successful
        time.sleep(0.5)
        assert tripped(diagnostics(probe)) and emulator_applied(rig) == 0.0
        # ... and now recover succeeds: the held 3 V command applies again
        answer = probe.call(Trigger, f'{node}/recover', Trigger.Request())
        assert answer.success, answer.message
        assert answer.message.startswith('recovered from: travel limit: load_position '), \
            answer.message
        wait_emulator(rig, lambda volts: abs(volts - 3.0) < 0.01, 'the drive to apply 3 V')
        values = wait_diagnostics(probe, lambda v: v.get('travel_limit') == 'ok', 'cleared')
        assert values['travel_limit_faults'] == '1', values
    finally:
        commander.stop()
