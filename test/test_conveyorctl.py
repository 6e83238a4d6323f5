"""``conveyorctl`` as an operator runs it: every subcommand its own process, against the
simulator node (one per module, in its own domain) and against the driver + emulated drive
(test/scenarios/drive_rig.py: driver and emulator in one process on python-can's virtual bus)."""
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParameters
from ros_helpers import ROOT, NodeProcess, Probe, diagnostic_values, new_domain_id, ros_env
from std_msgs.msg import Float64
from test_driver_node import (
    assert_drive_told_zero,
    rig_factory,  # noqa: F401 - the driver rig's fixture
)

from conveyor_ros.drive.cia402.state import FAULT_STATES

SIM = 'conveyor_ros.nodes.simulator'
CTL = [sys.executable, '-m', 'conveyor_ros.conveyorctl.cli']
STARTUP = 40.0
pytestmark = pytest.mark.timeout(240)


def ctl(domain, *args, timeout=60.0) -> subprocess.CompletedProcess:
    return subprocess.run([*CTL, *map(str, args)], env=ros_env(domain), cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def ctl_many(domain, *commands, timeout=60.0) -> list:
    """Several conveyorctl runs at once (independent ones: the tests' time is mostly waiting
    for imports and discovery), their results in order."""
    processes = [ctl_background(domain, *command) for command in commands]
    results = []
    for process in processes:
        stdout, stderr = process.communicate(timeout=timeout)
        results.append(subprocess.CompletedProcess(process.args, process.returncode, stdout,
                                                   stderr))
    return results


def ctl_background(domain, *args) -> subprocess.Popen:
    return subprocess.Popen([*CTL, *map(str, args)], env=ros_env(domain), cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def one_line_error(result, status=2, contains=''):
    """A failure as the issue wants it: one line on stderr, a non-zero status, nothing else."""
    assert result.returncode == status, (result.returncode, result.stdout, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('error: '), result.stderr
    assert contains in lines[0], lines[0]
    return lines[0]


class Sim:
    def __init__(self):
        self.domain = new_domain_id()
        self.probe = Probe(self.domain, 'ctl_probe')
        self.applied = self.probe.record(Float64, '/voltage_applied', reliable=False)
        self.probe.record(DiagnosticArray, '/diagnostics')
        self.node = NodeProcess(SIM, self.domain)
        self.probe.wait_for(lambda: len(self.applied) > 10, STARTUP, 'voltage_applied',
                            self.node)

    def applied_now(self):
        message = self.probe.latest('/voltage_applied')
        return None if message is None else message.data

    def wait_applied(self, volts, timeout=10.0, what=''):
        self.probe.wait_for(lambda: self.applied_now() is not None
                            and abs(self.applied_now() - volts) < 1e-6, timeout,
                            what or f'voltage_applied {volts} V (last {self.applied_now()})')

    def diagnostics(self):
        message = self.probe.latest('/diagnostics')
        return {} if message is None else diagnostic_values(message)

    def parameter(self, name):
        response = self.probe.call(GetParameters, '/conveyor_simulator/get_parameters',
                                   GetParameters.Request(names=[name]))
        value = response.values[0]
        return {2: value.integer_value, 3: value.double_value}.get(value.type)

    def set_parameter(self, name, value: float):
        request = SetParameters.Request(parameters=[Parameter(
            name=name, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                            double_value=value))])
        response = self.probe.call(SetParameters, '/conveyor_simulator/set_parameters', request)
        assert response.results[0].successful, response.results[0].reason

    def close(self):
        self.node.stop()
        self.probe.close()


@pytest.fixture(scope='module')
def sim():
    s = Sim()
    yield s
    s.close()


def status_json(sim):
    result = ctl(sim.domain, 'status', '--json')
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


# ---------------------------------------------------------------------- status
def test_status_and_the_scope_name_every_fault_and_show_a_torque_command():
    """The fault line of `conveyorctl status` and of the scope's page, from a node's
    diagnostics: a travel-limit fault (either node), a drive's reasons, both, or an ERROR's
    message; and a joint_commands effort shown as the command, not "--" V."""
    import types

    from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

    from conveyor_ros.conveyorctl.scope.bridge import Bridge
    from conveyor_ros.conveyorctl.status import fault_text, render
    travel = 'travel limit: load_position 0.06 m above load_position_max 0.05 m'
    assert fault_text({'travel_limit_fault': travel}, 'x', 2) == travel
    assert fault_text({'fault_reasons': 'feedback stale'}, 'x', 2) == 'feedback stale'
    assert fault_text({'travel_limit_fault': travel, 'fault_reasons': 'b'}, 'x', 2) == \
        f'{travel}; b'
    assert fault_text({}, 'non-finite state', 2) == 'non-finite state'
    assert fault_text({'travel_limit_fault': '', 'fault_reasons': ''}, 'all well', 0) == ''

    # the scope's status message: a travel-limit fault on the simulator (no fault_reasons)
    posted = []
    bridge = Bridge.__new__(Bridge)
    status = DiagnosticStatus(level=bytes([2]), name='conveyor_simulator: conveyor',
                              message=travel, values=[
                                  KeyValue(key='travel_limit_fault', value=travel)])
    bridge.session = types.SimpleNamespace(
        diagnostics=status, diagnostics_at=time.monotonic(),
        target=types.SimpleNamespace(fqn='/conveyor_simulator'))
    bridge.hub = types.SimpleNamespace(post=posted.append, clients=[], dropped=0)
    bridge._rate = (time.monotonic(), 0, None)
    bridge.ns, bridge.find_error, bridge.hold = '/', None, None
    bridge._status()
    assert json.loads(posted[-1])['fault'] == travel

    snap = {'node': '/conveyor_driver', 'kind': 'driver', 'model': None, 'protocol': 'cia402',
            'interface': 'virtual', 'channel': 'rig', 'backend': 'cia402', 'health': 'OK',
            'message': 'enabled', 'watchdog': 'ok', 'paused': False, 'fault': '',
            'travel_limit': 'off', 'torque_constant': 2.0, 'state_fresh': True,
            'effort_commanded': 0.02}
    snap.update({key: None for key in (
        'motor_angle', 'motor_velocity', 'motor_current', 'motor_torque', 'load_position',
        'load_velocity', 'voltage_commanded', 'voltage_applied', 'lateness_p99', 'overruns',
        'skipped_periods', 'command_age', 'cycles', 'state_rate_hz')})
    assert any('commanded +0.020 N m effort (joint_commands)' in line
               for line in render(snap)), render(snap)
    snap.update(effort_commanded=None, voltage_commanded=2.0)
    assert any('commanded +2.000 V' in line for line in render(snap)), render(snap)


def test_status_once_shows_the_simulator_as_text_and_json(sim):
    text = ctl(sim.domain, 'status', '--once')
    assert text.returncode == 0, text.stderr
    out = text.stdout
    for expected in ('/conveyor_simulator', 'simulator: nonlinear model', 'health', 'watchdog',
                     'theta', 'omega', 'current', 'x_m', 'v_m', 'commanded', 'applied',
                     'lateness p99', 'overruns', 'skipped periods', 'command age'):
        assert expected in out, f'{expected!r} missing from:\n{out}'
    snap = status_json(sim)
    assert snap['kind'] == 'simulator' and snap['backend'] == 'simulator'
    assert snap['model'] == 'nonlinear'
    assert snap['health'] in ('OK', 'WARN')  # WARN: nobody commands, the watchdog holds 0 V
    assert snap['watchdog'] in ('ok', 'tripped')
    assert snap['state_rate_hz'] > 0
    assert snap['torque_constant'] == pytest.approx(2.0)  # config: K_m, so current is shown
    for key in ('motor_angle', 'motor_velocity', 'motor_current', 'load_position',
                'load_velocity', 'voltage_applied', 'lateness_p99'):
        assert isinstance(snap[key], float) and math.isfinite(snap[key]), (key, snap[key])
    assert isinstance(snap['overruns'], int) and isinstance(snap['skipped_periods'], int)


def test_status_live_view_refreshes_until_ctrl_c(sim):
    process = ctl_background(sim.domain, 'status')
    try:
        deadline = time.monotonic() + 30
        output = ''
        # a few redraws (the view refreshes 4 times a second); read them as they come
        while output.count('node      ') < 3 and time.monotonic() < deadline:
            line = process.stdout.readline()
            if not line:
                break
            output += line
        assert output.count('node      ') >= 3, output + process.stderr.read()
    finally:
        process.send_signal(signal.SIGINT)
        code = process.wait(10)
    assert code == 0
    assert 'Ctrl-C quits' in output and 'lateness p99' in output


def seen_applied(probe, applied, volts: float, tolerance: float = 1e-9,
                 since: int = 0) -> bool:
    """Whether a recorded voltage_applied (from the ``since``-th on) is ``volts``."""
    with probe.lock:
        seen = [m.data for _, m in applied[since:]]
    return any(abs(v - volts) < tolerance for v in seen)


# ---------------------------------------------------------------------- voltage
def test_voltage_holds_then_sends_zero_at_the_end_and_on_ctrl_c(sim):
    # with the watchdog off only conveyorctl's own 0 V can bring the voltage back to zero
    sim.set_parameter('command_timeout', 0.0)
    try:
        with sim.probe.lock:
            since = len(sim.applied)
        result = ctl(sim.domain, 'voltage', '3', '--for', '2')
        assert result.returncode == 0, result.stdout + result.stderr
        assert 'watchdog off' in result.stderr  # it says what a kill would leave behind
        assert re.search(r'held 3 V for 2\.\d s; 0 V sent', result.stdout), result.stdout
        # conveyorctl saw it; this process's subscriber may still be taking it in (load)
        sim.probe.wait_for(lambda: seen_applied(sim.probe, sim.applied, 3.0, since=since),
                           5.0, 'voltage_applied 3 V in the record')
        sim.wait_applied(0.0, 2.0)

        process = ctl_background(sim.domain, 'voltage', '-4.5')  # until Ctrl-C
        sim.wait_applied(-4.5, 30.0)
        process.send_signal(signal.SIGINT)
        stdout, stderr = process.communicate(timeout=10)
        assert process.returncode == 0, stdout + stderr
        assert '(interrupted)' in stdout
        sim.wait_applied(0.0, 2.0)
        time.sleep(0.5)  # and it stays there: nothing re-sends the old voltage
        assert sim.applied_now() == 0.0
    finally:
        sim.set_parameter('command_timeout', 0.2)


def test_voltage_beyond_the_limit_is_announced_and_clamped_by_the_node(sim):
    result = ctl(sim.domain, 'voltage', '30', '--for', '1')
    assert result.returncode == 0, result.stdout + result.stderr
    assert 'beyond voltage_limit; the node applies 24 V' in result.stderr
    with sim.probe.lock:
        seen = [m.data for _, m in sim.applied][-2000:]
    assert max(seen) == pytest.approx(24.0)
    sim.wait_applied(0.0, 2.0)


# ---------------------------------------------------------------------- services
def test_reset_pause_resume_answer_and_act(sim):
    assert ctl(sim.domain, 'voltage', '6', '--for', '1.5').returncode == 0
    moved = status_json(sim)['load_position']
    assert abs(moved) > 0.05, moved
    result = ctl(sim.domain, 'reset')
    assert result.returncode == 0 and result.stdout.strip() == \
        'reset: plant back to its initial state', result.stdout + result.stderr
    back = status_json(sim)
    assert abs(back['load_position']) < 1e-3 and abs(back['motor_angle']) < 1e-3, back

    result = ctl(sim.domain, 'pause')
    assert result.returncode == 0 and result.stdout.strip() == 'pause: paused', result.stderr
    count = len(sim.applied)
    while True:  # what was in flight arrives, then nothing more
        time.sleep(0.5)
        if len(sim.applied) == count:
            break
        count = len(sim.applied)
    frozen = len(sim.applied)
    time.sleep(1.0)
    assert len(sim.applied) == frozen, 'states still published while paused'
    sim.probe.wait_for(lambda: sim.diagnostics().get('paused') == 'True', 5.0, 'paused')
    result = ctl(sim.domain, 'resume')
    assert result.returncode == 0 and result.stdout.strip() == 'resume: running', result.stderr
    sim.probe.wait_for(lambda: len(sim.applied) > frozen + 100, 10.0, 'states again')


def test_driver_services_on_the_simulator_fail_clearly(sim):
    services = ('recover', 'enable', 'disable')
    for service, result in zip(services, ctl_many(sim.domain, *[[s] for s in services])):
        one_line_error(result, 2, f'/conveyor_simulator offers no ~/{service} ({service} is a '
                                  f'driver service; this node is the simulator)')
        assert result.stdout == ''


# ---------------------------------------------------------------------- param, setpoint
def test_param_get_set_and_a_refused_value(sim):
    got = ctl(sim.domain, 'param', 'get', 'voltage_limit')
    assert got.returncode == 0, got.stderr
    assert got.stdout.startswith('voltage_limit = 24.0'), got.stdout
    assert 'clamped' in got.stdout  # the descriptor's description
    try:
        result = ctl(sim.domain, 'param', 'set', 'voltage_limit', '12')
        assert result.returncode == 0 and 'voltage_limit = 12.0 (was 24.0)' in result.stdout
        assert sim.parameter('voltage_limit') == 12.0
        refused, read_only, missing, not_bool = ctl_many(
            sim.domain, ['param', 'set', 'voltage_limit', '-1'],
            ['param', 'set', 'rate_hz', '500'], ['param', 'get', 'no_such_thing'],
            ['param', 'set', 'publish_clock', 'maybe'])
        one_line_error(refused, 1, 'voltage_limit not set:')
        assert sim.parameter('voltage_limit') == 12.0  # unchanged
        one_line_error(read_only, 1, 'read-only')
        one_line_error(missing, 1, "has no parameter 'no_such_thing'")
        one_line_error(not_bool, 2, 'is not true or false')
    finally:
        assert ctl(sim.domain, 'param', 'set', 'voltage_limit', '24').returncode == 0
    listed = ctl(sim.domain, 'param', 'list')
    assert listed.returncode == 0
    assert 'torque_constant = 2.0' in listed.stdout and "model = 'nonlinear'" in listed.stdout


def test_setpoint_reaches_its_subscribers_and_fails_without_one(sim):
    # 10 s: finding the simulator by DDS discovery first takes seconds on a loaded machine (3 s
    # was seen to be too short with two test workers)
    one_line_error(ctl(sim.domain, 'setpoint', '0.1', '--timeout', '10'), 1,
                   'nobody subscribes /load_position_setpoint (no controller running?)')
    setpoints = sim.probe.record(Float64, '/load_position_setpoint')  # as the PID subscribes
    result = ctl(sim.domain, 'setpoint', '0.2')
    assert result.returncode == 0, result.stdout + result.stderr
    assert 'setpoint 0.2 m published on /load_position_setpoint (1 subscriber(s))' in \
        result.stdout
    sim.probe.wait_for(lambda: [m.data for _, m in setpoints] == [0.2], 5.0,
                       'the setpoint on the topic, once')


# ---------------------------------------------------------------------- record, plot
def _command_in_background(sim, volts, seconds):
    """The probe commands ``volts`` at 50 Hz for ``seconds`` (a controller's part)."""
    publisher = sim.probe.publisher(Float64, '/voltage_cmd')

    def run():
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            publisher.publish(Float64(data=float(volts)))
            time.sleep(0.02)
        for _ in range(3):
            publisher.publish(Float64(data=0.0))
    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def test_record_mcap_opens_with_the_mcap_reader_and_decodes(sim, tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    out = tmp_path / 'run.mcap'
    commanding = _command_in_background(sim, 2.0, 12.0)
    # 5 s: the record starts at the first state, and on a loaded machine the probe's
    # voltage_cmd publisher was once not discovered within 2.5 s of it (none in the record)
    result = ctl(sim.domain, 'record', '--duration', '5', '--out', out)
    commanding.join()
    assert result.returncode == 0, result.stdout + result.stderr
    summary = result.stdout
    received = re.search(r'(\d+) joint_states received of (\d+) published \((\d+) lost', summary)
    assert received, summary
    states, published, lost = map(int, received.groups())
    assert published - states == lost and states > 0
    assert re.search(r'node cycles \d+ between its first and last diagnostics', summary), summary

    counts, applied, names = {}, [], set()
    with open(out, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        assert header.profile == 'ros2'
        summary_record = reader.get_summary()
        assert {s.encoding for s in summary_record.schemas.values()} == {'ros2msg'}
        assert {c.message_encoding for c in summary_record.channels.values()} == {'cdr'}
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        for _schema, channel, _message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == '/joint_states':
                names.add(tuple(decoded.name))
                assert all(math.isfinite(v) for v in decoded.position)
            elif channel.topic == '/voltage_applied':
                applied.append(decoded.data)
            elif channel.topic == '/diagnostics':
                assert decoded.status[0].name == 'conveyor_simulator: conveyor'
    assert counts['/joint_states'] == states
    assert counts['/voltage_applied'] >= states - 5 and counts.get('/diagnostics', 0) >= 2
    assert names == {('motor', 'load')}
    assert any(abs(v - 2.0) < 1e-9 for v in applied), 'the commanded 2 V is in the record'
    assert counts.get('/voltage_cmd', 0) > 0
    plant = metadata['conveyor_ros']
    assert plant['model'] == 'nonlinear' and json.loads(plant['rate_hz']) == 1000.0
    assert plant['node'] == '/conveyor_simulator'
    # the twin's loader (what the fit reads) takes it as the nodes' own records
    from conveyor_ros.twin import data
    record = data.load(str(out))
    assert record.samples == states and set(record.signals) == {'theta', 'omega', 'current',
                                                                'x_m'}
    # and `plot` draws it
    png = tmp_path / 'run.png'
    plotted = ctl(sim.domain, 'plot', out, '--out', png)
    assert plotted.returncode == 0, plotted.stderr
    _check_png(png)


def test_record_csv_has_a_row_per_state_and_plot_draws_it(sim, tmp_path):
    out = tmp_path / 'run.csv'
    commanding = _command_in_background(sim, -3.0, 12.0)
    result = ctl(sim.domain, 'record', '--duration', '1.5', '--out', out)
    commanding.join()
    assert result.returncode == 0, result.stdout + result.stderr
    states = int(re.search(r'(\d+) joint_states received', result.stdout).group(1))
    lines = out.read_text().splitlines()
    assert lines[0].startswith('# conveyorctl record /conveyor_simulator; units: time s')
    header = lines[1].split(',')
    assert header == ['time', 'voltage', 'voltage_applied', 'voltage_cmd', 'theta', 'omega',
                      'current', 'torque', 'x_m', 'v_m', 'setpoint', 'stamp']
    rows = [line.split(',') for line in lines[2:]]
    assert len(rows) == states
    column = {name: i for i, name in enumerate(header)}
    times = np.array([float(r[column['time']]) for r in rows])
    assert times[0] == 0.0 and np.all(np.diff(times) > 0)
    applied = [float(r[column['voltage_applied']]) for r in rows]
    assert -3.0 in applied
    current = np.array([float(r[column['current']]) for r in rows])
    torque = np.array([float(r[column['torque']]) for r in rows])
    assert np.allclose(current * 2.0, torque, rtol=1e-6, atol=1e-9)  # K_m = 2 N m/A
    png = tmp_path / 'run.png'
    plotted = ctl(sim.domain, 'plot', out, '--out', png)
    assert plotted.returncode == 0, plotted.stderr
    assert f'{states} states' in plotted.stdout
    _check_png(png)


def _check_png(path):
    import matplotlib.image
    assert path.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    image = matplotlib.image.imread(str(path))
    assert image.shape[0] > 500 and image.shape[1] > 500
    assert image[..., :3].std() > 0.05  # not a blank page


# ---------------------------------------------------------------------- bad input
def test_bad_input_is_one_line_and_changes_nothing(sim, tmp_path):
    before = len(sim.applied)
    (tmp_path / 'junk.csv').write_text('a,b\n1,2\n')
    # a record whose joint_states topic has no message (a recording stopped at once)
    from mcap.writer import Writer
    with open(tmp_path / 'empty.mcap', 'wb') as stream:
        writer = Writer(stream)
        writer.start(profile='ros2', library='test')
        schema = writer.register_schema('sensor_msgs/msg/JointState', 'ros2msg', b'')
        writer.register_channel('/joint_states', 'cdr', schema)
        writer.finish()
    cases = [
        (['voltage', 'abc'], "voltage 'abc' is not a number"),
        (['voltage', 'nan'], 'voltage must be finite'),
        (['voltage', '3', '--for', '-1'], 'positive number'),
        (['record', '--duration', '1', '--out', tmp_path / 'x.txt'], 'must end in .mcap or .csv'),
        (['record', '--duration', '1', '--out', tmp_path / 'x.mcap', '--topics', 'joint_states',
          'cmd_vel'], "cannot record 'cmd_vel'"),
        (['plot', tmp_path / 'missing.mcap', '--out', tmp_path / 'x.png'], 'cannot read'),
        (['plot', tmp_path / 'junk.csv', '--out', tmp_path / 'x.png'], "no 'time' column"),
        (['plot', tmp_path / 'empty.mcap', '--out', tmp_path / 'x.png'],
         '0 states: nothing to plot'),
        (['status', '--once', '--ns', '/nowhere', '--timeout', '2'],
         'no conveyor node in namespace /nowhere after 2 s'),
    ]
    for (_, message), result in zip(cases, ctl_many(sim.domain, *[c for c, _ in cases])):
        one_line_error(result, 2, message)
    assert not (tmp_path / 'x.mcap').exists() and not (tmp_path / 'x.png').exists()
    assert sim.applied_now() == 0.0 and len(sim.applied) > before  # still running, at 0 V


def test_console_script_is_installed():
    script = os.path.join(os.path.dirname(sys.executable), 'conveyorctl')
    assert os.access(script, os.X_OK), (f'{script} missing: the package is not installed with '
                                        f'its console scripts (run `make venv`)')
    result = subprocess.run([script, '--help'], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0
    for command in ('status', 'voltage', 'setpoint', 'reset', 'pause', 'resume', 'recover',
                    'enable', 'disable', 'param', 'record', 'plot', 'scope'):
        assert command in result.stdout, command


# ---------------------------------------------------------------------- the driver
def _driver_status(domain):
    result = ctl(domain, 'status', '--json')
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def test_status_voltage_and_recover_on_the_driver(rig_factory, probe, domain_id):  # noqa: F811
    applied = probe.record(Float64, '/voltage_applied', reliable=False)
    probe.record(DiagnosticArray, '/diagnostics')
    rig = rig_factory('cia402')
    probe.wait_for(lambda: len(applied) > 10 or rig.process.poll() is not None, 60.0,
                   'the driver to publish')
    assert rig.process.poll() is None, rig.text

    snap = _driver_status(domain_id)
    assert snap['node'] == '/conveyor_driver' and snap['kind'] == 'driver'
    assert snap['backend'] == 'cia402' and snap['protocol'] == 'cia402'
    assert snap['interface'] == 'virtual' and snap['health'] in ('OK', 'WARN')
    assert snap['torque_constant'] > 0  # drive.torque_constant: current is shown
    text = ctl(domain_id, 'status', '--once')
    assert 'driver: cia402 on virtual' in text.stdout, text.stdout

    result = ctl(domain_id, 'voltage', '2', '--for', '1.5')
    assert result.returncode == 0, result.stdout + result.stderr
    probe.wait_for(lambda: seen_applied(probe, applied, 2.0, tolerance=0.01), 5.0,
                   'the drive applying 2 V')
    probe.wait_for(lambda: abs(probe.latest('/voltage_applied').data) < 0.01, 5.0, '0 V')
    # the drive was told 0 V last: its settled report (a report read at once can come before
    # its receive thread has taken in the frames sent before)
    report = rig.drive_report(settled=True)
    assert report['last_command'] == 0.0, report

    # a fault: feedback stops; conveyorctl shows it, a voltage is not applied, recover fixes it
    rig.inject('stop_status')
    probe.wait_for(lambda: diagnostic_values(probe.latest('/diagnostics'))['_level'] == 2,
                   15.0, 'ERROR diagnostics')
    snap = _driver_status(domain_id)
    assert snap['health'] == 'ERROR' and snap['fault'], snap
    refused = ctl(domain_id, 'voltage', '2', '--for', '0.5')
    one_line_error(refused, 1, 'voltage_applied never reached 2 V while holding (node: fault')
    assert_drive_told_zero(rig)  # the drive's own account: told 0 V, power stage off
    early = ctl(domain_id, 'recover')
    one_line_error(early, 1, 'recover refused by /conveyor_driver: cannot recover')
    rig.inject('resume_status')
    time.sleep(0.5)
    result = ctl(domain_id, 'recover')
    assert result.returncode == 0 and result.stdout.startswith('recover: '), \
        result.stdout + result.stderr
    probe.wait_for(lambda: diagnostic_values(probe.latest('/diagnostics'))['_level'] != 2,
                   15.0, 'the fault cleared')
    assert _driver_status(domain_id)['health'] != 'ERROR'
    result = ctl(domain_id, 'voltage', '1.5', '--for', '1')
    assert result.returncode == 0, result.stdout + result.stderr

    # the driver's lifecycle from the terminal: disabled, a voltage is not applied; enabled again,
    # it is. `reset` is the simulator's: the driver says no, and conveyorctl exits 1 with it
    disabled = ctl(domain_id, 'disable')
    assert disabled.returncode == 0 and disabled.stdout.startswith('disable: '), \
        disabled.stdout + disabled.stderr
    refused = ctl(domain_id, 'voltage', '2', '--for', '0.5')
    assert refused.returncode == 1, refused.stdout + refused.stderr
    assert abs(probe.latest('/voltage_applied').data) < 0.01
    # the drive's own account: told 0 V, power stage off, disabled by the driver (which waits
    # for the drive to confirm it), not in FAULT: its own watchdogs did not have to stop it
    report = assert_drive_told_zero(rig, settled=False)
    assert report['state'] not in FAULT_STATES, report
    enabled = ctl(domain_id, 'enable')
    assert enabled.returncode == 0 and enabled.stdout.startswith('enable: '), \
        enabled.stdout + enabled.stderr
    result = ctl(domain_id, 'voltage', '1.5', '--for', '1')
    assert result.returncode == 0, result.stdout + result.stderr
    one_line_error(ctl(domain_id, 'reset'), 1, 'reset refused by /conveyor_driver: ')
    assert rig.process.poll() is None


def test_status_once_on_the_vesc_driver(rig_factory, probe, domain_id):  # noqa: F811
    applied = probe.record(Float64, '/voltage_applied', reliable=False)
    rig = rig_factory('vesc')
    probe.wait_for(lambda: len(applied) > 10 or rig.process.poll() is not None, 60.0,
                   'the driver to publish')
    snap = _driver_status(domain_id)
    assert snap['backend'] == 'vesc' and snap['kind'] == 'driver', snap
    assert isinstance(snap['motor_angle'], float)


def test_ns_finds_the_node_in_that_namespace_and_only_there(probe, domain_id, tmp_path):
    """Two rigs side by side run their simulators in namespaces: --ns picks one."""
    applied = probe.record(Float64, '/line1/voltage_applied', reliable=False)
    node = NodeProcess(SIM, domain_id, extra_args=['-r', '__ns:=/line1'])
    try:
        probe.wait_for(lambda: len(applied) > 10, STARTUP, '/line1/voltage_applied', node)
        status, root = ctl_many(domain_id, ('--ns', 'line1', 'status', '--json'), ('status', '--once'))
        assert status.returncode == 0, status.stderr
        assert json.loads(status.stdout)['node'] == '/line1/conveyor_simulator'
        one_line_error(root, 2)  # nothing behind the interface in the root namespace
        held = ctl(domain_id, '--ns', 'line1', 'voltage', '1', '--for', '1')
        assert held.returncode == 0, held.stdout + held.stderr
        probe.wait_for(lambda: seen_applied(probe, applied, 1.0), 5.0,
                       '/line1/voltage_applied 1 V')
        reset = ctl(domain_id, '--ns', 'line1', 'reset')
        assert reset.returncode == 0 and reset.stdout.startswith('reset: '), reset.stderr
        # a recording of a chosen subset has just those topics
        from mcap.reader import make_reader
        out = tmp_path / 'subset.mcap'
        recorded = ctl(domain_id, '--ns', 'line1', 'record', '--duration', '1', '--out', out,
                       '--topics', 'joint_states', 'voltage_applied')
        assert recorded.returncode == 0, recorded.stdout + recorded.stderr
        with open(out, 'rb') as stream:
            topics = {c.topic for c in make_reader(stream).get_summary().channels.values()}
        assert topics == {'/line1/joint_states', '/line1/voltage_applied'}, topics
    finally:
        node.stop()


# ---------------------------------------------------------------------- pieces, no processes
def test_serialized_joint_states_read_as_rclpy_reads_them():
    """The scope and the recorder read JointState CDR themselves (speed): the same values as
    rclpy's own conversion, whatever the string lengths and alignment."""
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    from conveyor_ros.conveyorctl.samples import joint_state_of, parse_float64, parse_joint_state
    for frame, names, values in (('', ['motor', 'load'], [1.5, -0.25]), ('abc', ['m'], [2.0]),
                                 ('frame_id', ['a' * 7, 'bb', 'c'], [1e-9, 3.0, -7.5]),
                                 ('x', [], [])):
        message = JointState(name=names, position=values, velocity=[2 * v for v in values],
                             effort=[math.nan] * len(values))
        message.header.frame_id = frame
        message.header.stamp.sec, message.header.stamp.nanosec = 1797270641, 888473410
        parsed = parse_joint_state(serialize_message(message))
        expected = joint_state_of(message)
        assert parsed[:2] == expected[:2]
        for got, want in zip(parsed[2:], expected[2:]):
            np.testing.assert_array_equal(np.array(got), np.array(want))
    assert parse_float64(serialize_message(Float64(data=-2.5))) == -2.5


def test_ring_keeps_the_newest_rows_in_order():
    from conveyor_ros.conveyorctl.samples import Ring
    ring = Ring(5, width=2)
    for start in range(0, 12, 3):
        ring.extend(np.array([[t, 10 * t] for t in range(start, start + 3)], dtype=float))
    np.testing.assert_array_equal(ring.rows()[:, 0], [7, 8, 9, 10, 11])
    np.testing.assert_array_equal(ring.last(2.0)[:, 0], [9, 10, 11])
    ring.extend(np.array([[t, 0] for t in range(20, 30)], dtype=float))  # more than it holds
    np.testing.assert_array_equal(ring.rows()[:, 0], [25, 26, 27, 28, 29])


def test_a_signal_that_lands_inside_rclpy_still_counts_as_the_stop():
    """pybind11 turns the handler's KeyboardInterrupt into a RuntimeError when SIGINT lands while
    rclpy's C++ converts a message (seen: `conveyorctl voltage` exited 1 with that traceback
    after Ctrl-C, though its 0 V went out). After a stop signal, any error is that stop."""
    from conveyor_ros.conveyorctl.client import install_interrupt_handlers, stopped_by_signal
    previous = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    converted = RuntimeError("Unable to convert call argument '0' to Python object")
    try:
        install_interrupt_handlers()
        assert not stopped_by_signal(converted)  # no signal yet: a real error
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)
        assert stopped_by_signal(converted)
        install_interrupt_handlers()  # a new command starts with no signal
        assert not stopped_by_signal(converted)
    finally:
        signal.signal(signal.SIGINT, previous[0])
        signal.signal(signal.SIGTERM, previous[1])
