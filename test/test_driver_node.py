"""The driver node with a drive emulator on python-can's virtual bus (one process, see
drive_rig.py), and the example PID and the state-feedback controller unchanged in their own
processes."""
import functools
import math
import pathlib
import shlex
import signal
import subprocess
import sys
import threading
import time

import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from drive_rigs import own_stall
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState
from ros_helpers import ROOT, diagnostic_values, ros_env
from std_msgs.msg import Float64
from std_srvs.srv import Trigger

from conveyor_ros.drive.cia402.state import OFF_STATES
from conveyor_ros.plant.parameters import PlantParameters

ROOT_PATH = pathlib.Path(ROOT)
PID = 'conveyor_ros.nodes.pid_controller'
STATE_FEEDBACK = 'conveyor_ros.nodes.state_feedback_controller'
PROTOCOLS = ['cia402', 'vesc']
#: every protocol and command mode the driver offers -> its ros args: the voltage paths
#: (CiA 402 vendor voltage object, VESC duty) and the torque ones (CiA 402 CST, VESC current)
MODES = {'cia402': (), 'cia402-torque': ('-p', 'drive.command_mode:=torque'),
         'vesc': (), 'vesc-current': ('-p', 'drive.command_mode:=current')}
#: the modes in which the drive takes a torque
TORQUE_DRIVES = ('cia402-torque', 'vesc-current')
#: the emulated VESC's modes without a duty (drive_rig.py reports its mode as its state)
VESC_OFF_MODES = ('released', 'brake', 'timeout')


class DriverRig:
    """test/scenarios/drive_rig.py as a process: driver node + emulated drive on a private virtual bus."""

    def __init__(self, protocol, domain_id, *ros_args, env=None):
        """``env``: more environment (RIG_PLANT_PARAMS: the plant the emulated drive runs)."""
        channel = f'rig-{protocol}-{domain_id}-{time.monotonic_ns()}'
        self.process = subprocess.Popen(
            [sys.executable, 'test/scenarios/drive_rig.py', protocol, channel, *ros_args], cwd=ROOT,
            env=dict(ros_env(domain_id), **(env or {})), stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True)
        self.output = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.process.stdout:
            self.output.append(line)

    @property
    def text(self):
        return ''.join(self.output)

    def inject(self, command):
        self.process.stdin.write(command + '\n')
        self.process.stdin.flush()

    def last_command_volts(self):
        """The volts of the last command frame the emulated drive received."""
        lines = [line for line in self.output if line.startswith('LAST_COMMAND_VOLTS=')]
        return float(lines[-1].split('=')[1]) if lines else None

    def drive_report(self, settled=False, timeout=10.0):
        """The emulated drive's own account (the rig's `last` report, or with ``settled`` its
        `report`: once the drive has taken in the frames sent before): ``last_command`` (volts
        of the last command frame it received, None before any), ``applied`` (what its power
        stage applies) and ``state`` (CiA 402 state, VESC mode)."""
        mark = len(self.output)
        self.inject('report' if settled else 'last')
        deadline = time.monotonic() + timeout
        while not any(line.startswith('EMULATOR_STATE=') for line in self.output[mark:]):
            if self.process.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f'no drive report from the rig:\n{self.text}')
            time.sleep(0.02)
        values = {}
        for line in self.output[mark:]:
            key, _, value = line.strip().partition('=')
            values.setdefault(key, value)  # this report's, not a later one's
        last = values['LAST_COMMAND_VOLTS']
        return {'last_command': None if last == 'None' else float(last),
                'applied': float(values['EMULATOR_APPLIED']), 'state': values['EMULATOR_STATE']}

    def stop(self, sig=signal.SIGINT, timeout=20.0):
        if self.process.poll() is None:
            self.process.send_signal(sig)
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                raise AssertionError(f'rig did not exit on {sig!r}:\n{self.text}') from None
        time.sleep(0.2)
        return self.process.returncode


@pytest.fixture
def rig_factory(domain_id):
    rigs = []

    def make(protocol, *ros_args, env=None):
        rig = DriverRig(protocol, domain_id, *ros_args, env=env)
        rigs.append(rig)
        return rig
    yield make
    for rig in rigs:
        try:
            rig.stop()
        except AssertionError:
            pass


def start(rig_factory, probe, protocol, *ros_args):
    applied = probe.record(Float64, '/voltage_applied')
    probe.record(DiagnosticArray, '/diagnostics')
    rig = rig_factory(protocol, *ros_args)
    probe.wait_for(lambda: len(applied) > 10 or rig.process.poll() is not None, 60.0,
                   'the driver to publish')
    assert rig.process.poll() is None, rig.text
    return rig


def applied_now(probe):
    message = probe.latest('/voltage_applied')
    return None if message is None else message.data


def near(value, volts):
    """Applied voltage as the drive quantizes it (VESC: duty in steps of 1e-5 of V_bus)."""
    return value is not None and abs(value - volts) < 0.01


def diagnostics_now(probe):
    message = probe.latest('/diagnostics')
    return {} if message is None else diagnostic_values(message)


def power_stage_off(report):
    """The emulated drive's power stage is off by its own account: CiA 402 in a state that
    applies no voltage (disabled or fault), a VESC in any mode but duty; and it applies 0 V."""
    return report['state'] in OFF_STATES + VESC_OFF_MODES and report['applied'] == 0.0


def assert_drive_told_zero(rig, settled=True):
    """The emulated drive's own account (not the driver's voltage_applied, which is 0 by
    construction once faulted or disabled): the last command frame it received was 0 V and
    its power stage is off at 0 V. ``settled``: once it has taken in the frames the driver
    sent before (the driver still sends); else as it is now."""
    report = rig.drive_report(settled=settled)
    assert power_stage_off(report) and report['last_command'] == 0.0, \
        f'the drive was told or applies a voltage: {report}'
    return report


def wait_drive_stops_by_itself(rig, timeout=15.0):
    """Where no frame gets out to the drive: its own watchdogs (command timeout, RPDO
    deadline, heartbeat consumer) turn its power stage off; polled, as that takes their time."""
    deadline = time.monotonic() + timeout
    while True:
        report = rig.drive_report()
        if power_stage_off(report):
            return report
        if time.monotonic() > deadline:
            raise AssertionError(f'the drive still applies a voltage: {report}')
        time.sleep(0.2)


def drive_until_applied(probe, volts, timeout=10.0):
    """Command ``volts`` at 100 Hz until the driver reports applying it (a controller keeps
    commanding too); fails after ``timeout``."""
    publisher = probe.publisher(Float64, '/voltage_cmd')
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        publisher.publish(Float64(data=float(volts)))
        if near(applied_now(probe), volts):
            return
        time.sleep(0.01)
    raise AssertionError(f'{volts} V never applied (last {applied_now(probe)!r}); '
                         f'diagnostics: {diagnostics_now(probe)}')


def drive(probe, volts, seconds):
    publisher = probe.publisher(Float64, '/voltage_cmd')
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        publisher.publish(Float64(data=float(volts)))
        time.sleep(0.01)


def held_at(probe, loads, target, band=0.01, hold=2.0):
    """The recorded load positions have stayed within ``band`` of ``target`` for ``hold`` s."""
    with probe.lock:
        if not loads or loads[-1][0] - loads[0][0] < hold:
            return False
        tail = [m.data for t, m in loads if t > loads[-1][0] - hold]
    return max(abs(x - target) for x in tail) < band


#: the state feedback's hold through the driver: the driver's loop at SCHED_FIFO 1 and the
#: emulated drive one above (drive_rig.py), as on a rig, where the driver runs real-time beside
#: other processes. At normal scheduling, beside another test's SCHED_FIFO nodes, the rig skipped
#: half its periods and the design on the CiA 402 torque drive swung metres for minutes before
#: it held (146 s in a suite run, 22-25 s at SCHED_FIFO beside the same tests). The PID holds
#: stay at normal scheduling: at SCHED_FIFO they took longer (13-18 s against 10 s).
RIG_REALTIME = ('-p', 'realtime_priority:=1')

#: runs at most of a hold through the driver in which the driver latched a fault on its own
#: stall (a loaded machine stopped the rig process past the stale limit: 0 V, as it must; a CI
#: run's rig stalled 670 ms against the 600 ms limit)
STALL_ATTEMPTS = 3


def what_the_load_did(probe, loads) -> str:
    """The recorded load positions' range over their last 5 s and the last one, to see why
    a hold failed."""
    with probe.lock:
        tail = [m.data for t, m in loads if t > loads[-1][0] - 5.0] if loads else []
    return (f'the last 5 s: {min(tail):.4f}..{max(tail):.4f} m, last {tail[-1]:.4f} m'
            if tail else 'no load_position')


def own_stall_line(rig_text: str) -> str:
    """The rig's line telling of a fault the driver latched on its own stall, else ''."""
    return next((line.strip() for line in rig_text.splitlines() if own_stall(line)), '')


def hold_on_the_driver(probe, loads, run, what, timeout, target=0.3):
    """``run()`` starts a rig and a controller, (rig, controller); the load held within 1 cm of
    ``target`` for 2 s within ``timeout`` s. A run in which the driver latched a fault on its
    own stall ends at once and runs again with a fresh rig, up to STALL_ATTEMPTS times, named
    on stdout and in the failure; any other failure to hold is the failure, with what the load
    did and the rig said. Returns (rig, controller) of the run that held."""
    stalls = []
    for attempt in range(STALL_ATTEMPTS):
        with probe.lock:
            loads.clear()
        rig, controller = run()
        seen = {'stall': ''}

        def done(rig=rig, seen=seen):
            if held_at(probe, loads, target):
                return True
            seen['stall'] = own_stall_line(rig.text)
            return bool(seen['stall'])
        try:
            probe.wait_for(done, timeout, f'{what}: the load held within 1 cm of {target} m '
                           f'for 2 s', controller)
        except AssertionError as error:
            raise AssertionError(f'{error}\n{what_the_load_did(probe, loads)}\n'
                                 f'driver diagnostics: {diagnostics_now(probe)}\n'
                                 f'rig (tail):\n{rig.text[-3000:]}') from None
        if not seen['stall']:
            return rig, controller
        stalls.append(f'attempt {attempt + 1}: {seen["stall"]}')
        print(f'{what}, {stalls[-1]}: run again')
        controller.stop()
        rig.stop()
    pytest.fail(f'{what}: the driver latched a fault on its own stall in each of '
                f'{STALL_ATTEMPTS} runs: the machine is overloaded, not a control failure.\n'
                + '\n'.join(stalls), pytrace=False)


@pytest.mark.parametrize('mode', MODES)
def test_pid_controller_unchanged_brings_load_to_setpoint(rig_factory, launch, probe, mode):
    """The example PID commands volts; on a torque drive the driver makes them a torque (the
    armature model): the same controller reaches the same target in every mode."""
    protocol = mode.split('-')[0]
    loads = probe.record(Float64, '/load_position')
    # a stock VESC tachometer counts 6 steps per electrical turn (1 rad on a brushed motor):
    # position control needs its encoder position (STATUS_4 PID position) instead
    finer = ('-p', 'drive.angle_source:=pid_pos') if protocol == 'vesc' else ()

    def run():
        return (start(rig_factory, probe, protocol, *finer, *MODES[mode]),
                launch(PID, params={'setpoint': 0.3}))
    rig, _ = hold_on_the_driver(probe, loads, run, f'{mode}: the PID', 90.0)
    values = diagnostics_now(probe)
    assert values['_level'] == 0, values
    assert values['backend'] == protocol
    assert values['command_interface'] == ('torque' if MODES[mode] else 'voltage'), values
    assert rig.process.poll() is None


@pytest.mark.parametrize('mode, effort', [('cia402-torque', 0.02), ('vesc-current', 0.4)])
def test_joint_commands_effort_shows_as_the_motor_effort_on_a_torque_drive(
        rig_factory, probe, mode, effort):
    """A joint_commands effort (N m) is the torque the drive applies: the joint state's effort
    (the drive's own torque reading) shows it within 25 % after 0.5 s. The VESC reports its
    current in steps of 0.1 A (0.2 N m here), so it is asked for 0.4 N m, not 0.02."""
    from sensor_msgs.msg import JointState
    protocol = mode.split('-')[0]
    joints = probe.record(JointState, '/joint_states')
    start(rig_factory, probe, protocol, *MODES[mode])
    commands = probe.publisher(JointState, '/joint_commands')
    started = time.monotonic()

    def shown():
        commands.publish(JointState(name=['motor', 'load'], effort=[effort]))
        time.sleep(0.01)
        with probe.lock:
            recent = [m.effort[0] for t, m in joints[-50:] if t > started + 0.5]
        return len(recent) >= 10 and all(abs(e - effort) <= 0.25 * effort for e in recent)
    probe.wait_for(shown, 20.0, f'a motor effort of {effort} N m (last: '
                                f'{joints[-1][1].effort[0] if joints else None})')

    def commanding():  # diagnostics while the command still comes (the watchdog: 0.2 s)
        commands.publish(JointState(name=['motor', 'load'], effort=[effort]))
        time.sleep(0.01)
        values = diagnostics_now(probe)
        return values.get('command_kind') == 'torque' and float(values['commands_received']) \
            and abs(float(values['applied_torque']) - effort) <= 0.01 * effort
    probe.wait_for(commanding, 10.0, f'diagnostics: the torque drive applies {effort} N m '
                                     f'(last: {diagnostics_now(probe)})')
    assert diagnostics_now(probe)['command_interface'] == 'torque'


@pytest.mark.parametrize('mode', TORQUE_DRIVES)
def test_diagnostics_say_the_voltage_a_torque_drive_is_given(rig_factory, probe, mode):
    """A voltage on a torque drive: the driver's diagnostics report as applied_voltage the
    voltage it publishes on voltage_applied (the one the torque stands for), not the drive
    backend's 0 (a torque drive takes no voltage). When the commands stop, the watchdog's
    message says what the drive holds: 0 N m, its safe state (not 0 V). The motor coasts on
    from there with no current, and what the driver publishes as applied is the voltage that
    stands for that, the back-emf K_b w, not 0 V (which at the terminals would brake it)."""
    from sensor_msgs.msg import JointState
    protocol = mode.split('-')[0]
    joints = probe.record(JointState, '/joint_states')
    start(rig_factory, probe, protocol, *MODES[mode])
    drive_until_applied(probe, 2.0)
    publisher = probe.publisher(Float64, '/voltage_cmd')

    def reported():
        publisher.publish(Float64(data=2.0))
        time.sleep(0.01)
        values = diagnostics_now(probe)
        return values.get('command_interface') == 'torque' \
            and near(float(values.get('applied_voltage', 'nan')), 2.0)
    try:
        probe.wait_for(reported, 10.0, f'{mode}: diagnostics applied_voltage 2 V, as on '
                                       f'voltage_applied')
    except AssertionError as error:
        raise AssertionError(f'{error}; diagnostics: {diagnostics_now(probe)}') from None
    probe.wait_for(lambda: 'watchdog: no command for' in diagnostics_now(probe).get('_message', ''),
                   10.0, f'{mode}: the watchdog in diagnostics')
    assert 'holding 0 N m' in diagnostics_now(probe)['_message'], diagnostics_now(probe)
    # the coast: 0.3 s of states and applied voltages received after the watchdog (the speed
    # changes little over it, so the two topics need no pairing message by message)
    since = time.monotonic()
    time.sleep(0.3)
    with probe.lock:
        speeds = [m.velocity[0] for t, m in joints if t > since]
        volts = [m.data for t, m in probe.messages['/voltage_applied'] if t > since]
    speed, volt = sorted(speeds)[len(speeds) // 2], sorted(volts)[len(volts) // 2]
    assert abs(speed) > 1.0, f'{mode}: the motor coasts after the watchdog ({speed} rad/s)'
    back_emf = float(diagnostics_now(probe)['motor.back_emf_constant'])
    assert volt == pytest.approx(back_emf * speed, rel=0.2), \
        f'{mode}: applied {volt} V while coasting at {speed} rad/s'


def test_a_motor_file_is_what_the_drive_parameters_read(rig_factory, probe, tmp_path):
    """motor_file gives the driver fitted motor constants: its drive.* parameters read them
    (what conveyorctl, the scope and a record's metadata take K_m from), as its diagnostics
    do, not the declared defaults."""
    from rcl_interfaces.srv import GetParameters
    fitted = tmp_path / 'fitted.yaml'
    fitted.write_text('conveyor_simulator:\n  ros__parameters:\n    resistance: 1.7\n'
                      '    inductance: 0.002\n    back_emf_constant: 0.05\n'
                      '    torque_constant: 0.05\n')
    start(rig_factory, probe, 'vesc', '-p', f'motor_file:={fitted}')
    names = ['drive.resistance', 'drive.inductance', 'drive.back_emf_constant',
             'drive.torque_constant']
    response = probe.call(GetParameters, '/conveyor_driver/get_parameters',
                          GetParameters.Request(names=names))
    assert [value.double_value for value in response.values] == [1.7, 0.002, 0.05, 0.05]
    probe.wait_for(lambda: 'motor.torque_constant' in diagnostics_now(probe), 10.0,
                   'the driver\'s diagnostics')
    assert float(diagnostics_now(probe)['motor.torque_constant']) == 0.05


@pytest.mark.parametrize('protocol', PROTOCOLS)
def test_stale_feedback_faults_to_zero_volts_and_recover_brings_it_back(rig_factory, probe,
                                                                       protocol):
    rig = start(rig_factory, probe, protocol, '-p', 'command_timeout:=5.0')
    drive_until_applied(probe, 4.0)
    rig.inject('stop_status')
    # ERROR as soon as the cause shows ('not ready: feedback stale'), then the fault the loop
    # latches on its next period: a diagnostics message can fall in between
    probe.wait_for(lambda: diagnostics_now(probe).get('_level') == 2
                   and 'fault' in diagnostics_now(probe)['_message'], 10.0,
                   'ERROR diagnostics with the latched fault')
    drive(probe, 4.0, 0.3)
    probe.wait_for(lambda: near(applied_now(probe), 0.0), 5.0, '0 V while faulted')
    assert_drive_told_zero(rig)  # and the drive, told 0 V, applies 0 V by its own account
    refused = probe.call(Trigger, '/conveyor_driver/recover', Trigger.Request())
    assert not refused.success  # the cause is still there
    rig.inject('resume_status')
    time.sleep(0.5)
    recovered = probe.call(Trigger, '/conveyor_driver/recover', Trigger.Request())
    assert recovered.success, recovered.message
    drive_until_applied(probe, 3.0)
    probe.wait_for(lambda: diagnostics_now(probe).get('_level') == 0, 10.0, 'OK diagnostics')


@pytest.mark.parametrize('protocol', PROTOCOLS)
def test_garbage_frames_are_counted_and_ignored(rig_factory, probe, protocol):
    rig = start(rig_factory, probe, protocol)
    for _ in range(5):
        rig.inject('garbage')
    time.sleep(1.5)
    drive_until_applied(probe, 2.0)
    probe.wait_for(lambda: int(diagnostics_now(probe).get('unexpected_frames', 0) or 0) >= 10,
                   10.0, 'unexpected frames counted in diagnostics')
    assert rig.process.poll() is None


@pytest.mark.parametrize('protocol', PROTOCOLS)
def test_a_stalled_loop_skips_its_missed_periods_instead_of_a_burst_of_commands(
        rig_factory, probe, protocol):
    rig = start(rig_factory, probe, protocol)
    # the rig's rate_hz (drive_rig.py: cia402 200 Hz, vesc the default 1 kHz): one command
    # frame per period
    probe.wait_for(lambda: diagnostics_now(probe).get('period'), 10.0, 'diagnostics')
    rate = 1.0 / float(diagnostics_now(probe)['period'])

    def line(prefix, after):
        probe.wait_for(lambda: any(x.startswith(prefix) for x in rig.output[after:]), 10.0,
                       f'a {prefix} line from the rig')
        return next(x for x in rig.output[after:] if x.startswith(prefix))

    def count():
        mark = len(rig.output)
        rig.inject('count')
        n, at = line('COMMANDS_RECEIVED=', mark).split()
        return int(n.split('=')[1]), float(at.split('=')[1])

    n0, t0 = count()
    mark = len(rig.output)
    rig.inject('stall')  # the next control cycle takes 0.5 s
    line('STALL_END=', mark)
    # at least 0.3 s after the stall (the drive's own clock: a loaded machine may hold the
    # loop back longer, and the bound below counts what the drive saw over the whole span)
    time.sleep(0.3)
    n1, t1 = count()
    deadline = time.monotonic() + 10.0
    while n1 - n0 <= 0.2 * rate * 0.3 and time.monotonic() < deadline:
        time.sleep(0.1)
        n1, t1 = count()
    sent = n1 - n0
    # skipping: about rate * (t1 - t0 - 0.5) frames; catching up would add the 0.5 s missed
    assert sent < rate * (t1 - t0 - 0.5) + 0.25 * rate * 0.5, \
        f'{sent} command frames in {t1 - t0:.3f} s around a 0.5 s stall: a burst'
    assert sent > 0.2 * rate * 0.3, f'only {sent} command frames in 10 s: the loop did not go on'
    probe.wait_for(lambda: int(diagnostics_now(probe).get('skipped_periods', 0) or 0)
                   >= 0.8 * rate * 0.5, 10.0, 'the skipped periods in diagnostics')
    assert rig.process.poll() is None


@pytest.mark.parametrize('way_out', ['SIGTERM', 'SIGINT'])
@pytest.mark.parametrize('protocol', PROTOCOLS)
def test_signals_leave_last_frame_at_zero_volts(rig_factory, probe, protocol, way_out):
    rig = start(rig_factory, probe, protocol, '-p', 'command_timeout:=5.0')
    drive_until_applied(probe, 5.0)
    assert rig.stop(getattr(signal, way_out)) == 0, rig.text
    assert rig.last_command_volts() == 0.0, rig.text


@pytest.mark.parametrize('protocol', PROTOCOLS)
def test_deactivate_commands_zero_volts(rig_factory, probe, protocol):
    rig = start(rig_factory, probe, protocol, '-p', 'command_timeout:=5.0')
    drive_until_applied(probe, 5.0)
    result = probe.call(ChangeState, '/conveyor_driver/change_state',
                        ChangeState.Request(transition=Transition(id=Transition.TRANSITION_DEACTIVATE)))
    assert result.success
    drive(probe, 5.0, 0.3)  # a controller that keeps commanding changes nothing
    assert_drive_told_zero(rig)
    assert rig.process.poll() is None


FAULTS = [  # (protocol, inject, clear)
    ('cia402', 'emcy', 'clear_emcy'),
    ('cia402', 'stop_heartbeat', 'resume_heartbeat'),
    ('cia402', 'drive_fault', 'clear_drive_fault'),
    ('cia402', 'bus_off', 'bus_restarted'),
    ('cia402', 'tx_full', 'tx_ok'),
    ('vesc', 'bus_off', 'bus_restarted'),
    ('vesc', 'tx_full', 'tx_ok'),
]


@pytest.mark.parametrize('protocol, inject, clear', FAULTS,
                         ids=[f'{p}-{i}' for p, i, _ in FAULTS])
def test_injected_fault_gives_zero_volts_error_and_recover_brings_it_back(
        rig_factory, probe, protocol, inject, clear):
    rig = start(rig_factory, probe, protocol, '-p', 'command_timeout:=5.0')
    drive_until_applied(probe, 4.0)
    rig.inject(inject)
    probe.wait_for(lambda: diagnostics_now(probe).get('_level') == 2, 10.0,
                   f'ERROR diagnostics after {inject}')
    drive(probe, 4.0, 0.3)
    probe.wait_for(lambda: near(applied_now(probe), 0.0), 5.0, '0 V while faulted')
    # and the drive applies 0 V by its own account: told so by the driver, or where no frame
    # gets out (tx_full), stopped by its own watchdogs
    if inject == 'tx_full':
        wait_drive_stops_by_itself(rig)
    else:
        assert_drive_told_zero(rig)
    if inject == 'drive_fault':  # a persistent drive fault refuses the reset
        assert not probe.call(Trigger, '/conveyor_driver/recover', Trigger.Request()).success
    rig.inject(clear)
    deadline = time.monotonic() + 15.0
    while True:  # the cause may take a few feedback periods to clear
        result = probe.call(Trigger, '/conveyor_driver/recover', Trigger.Request())
        if result.success or time.monotonic() > deadline:
            break
        time.sleep(0.3)
    assert result.success, result.message
    drive_until_applied(probe, 3.0)
    assert rig.process.poll() is None


@pytest.mark.parametrize('protocol', PROTOCOLS)
def test_exception_in_a_callback_leaves_last_frame_at_zero_volts(rig_factory, probe, protocol):
    rig = start(rig_factory, probe, protocol, '-p', 'command_timeout:=5.0')
    drive_until_applied(probe, 5.0)
    publisher = probe.publisher(Float64, '/voltage_cmd')
    rig.inject('explode')
    time.sleep(0.3)
    for _ in range(30):  # the next command's callback raises: the node goes down
        publisher.publish(Float64(data=5.0))
        time.sleep(0.01)
    rig.process.wait(20.0)
    time.sleep(0.3)
    assert 'injected failure' in rig.text
    assert rig.last_command_volts() == 0.0, rig.text


@pytest.mark.parametrize('protocol', PROTOCOLS)
def test_enable_and_disable_are_the_lifecycle_transitions(rig_factory, probe, protocol):
    """~/disable deactivates (0 V, lifecycle 'inactive'), ~/enable activates again
    (lifecycle 'active'), so get_state always says whether the drive is enabled."""
    from lifecycle_msgs.srv import GetState

    def state():
        return probe.call(GetState, '/conveyor_driver/get_state',
                          GetState.Request()).current_state.label

    rig = start(rig_factory, probe, protocol, '-p', 'command_timeout:=5.0')
    drive_until_applied(probe, 4.0)
    assert state() == 'active'
    answer = probe.call(Trigger, '/conveyor_driver/disable', Trigger.Request())
    assert answer.success, answer.message
    assert state() == 'inactive'
    # settled: the rig's report once the drive has taken in what was sent before (a report
    # read at once came before the drive's receive thread had the 0 V frame in a loaded CI run)
    assert_drive_told_zero(rig)
    answer = probe.call(Trigger, '/conveyor_driver/enable', Trigger.Request())
    assert answer.success, answer.message
    assert state() == 'active'
    drive_until_applied(probe, 4.0)
    assert rig.process.poll() is None, rig.text


@pytest.mark.parametrize('protocol', PROTOCOLS)
def test_an_enable_starts_at_0_v_whatever_command_was_held(rig_factory, probe, protocol):
    """With the watchdog off (command_timeout 0) a command is held until the next. A disable
    and an enable start the drive at 0 V, as the enable says: the command held from before
    waits for the controller's next one (it applied at once, a jump to a voltage nobody had
    asked for since)."""
    rig = start(rig_factory, probe, protocol, '-p', 'command_timeout:=0.0')
    drive_until_applied(probe, 4.0)
    time.sleep(0.3)  # every command published has arrived
    answer = probe.call(Trigger, '/conveyor_driver/disable', Trigger.Request())
    assert answer.success, answer.message
    assert_drive_told_zero(rig)
    answer = probe.call(Trigger, '/conveyor_driver/enable', Trigger.Request())
    assert answer.success and 'at 0 V' in answer.message, answer.message
    time.sleep(1.0)  # enabled, no new command
    assert near(applied_now(probe), 0.0), applied_now(probe)
    report = rig.drive_report(settled=True)  # the drive's own account: told 0 V, applies it
    assert report['last_command'] == 0.0 and report['applied'] == 0.0, report
    drive_until_applied(probe, 3.0)  # a new command applies
    assert rig.process.poll() is None, rig.text


DRIVER_RATE = 200.0  # Hz: what driver and emulated drive sharing one process hold here
#: feedback every control period: CiA 402 TPDOs on every SYNC (the master sends one after each
#: command), VESC status frames every period (and its encoder position: see the PID test)
FEEDBACK_EVERY_PERIOD = {
    # (the emulated drive's own SYNC watchdog has room for this shared process's stalls from
    # the rig itself, drive_rig.py: sync_timeout is the emulator's setting, not the driver's)
    'cia402': ('-p', 'drive.feedback_mode:=sync', '-p', 'drive.tpdo1_sync_every:=1',
               '-p', 'drive.tpdo2_sync_every:=1'),
    # the encoder position (pid_pos) comes in STATUS_4: every period too (at its default 10 ms,
    # every other period, the loop hunted +-1.5 cm and held within 1 cm for 2 s after 40-140 s)
    'vesc': ('-p', f'drive.status_period:={1.0 / DRIVER_RATE}', '-p', 'drive.angle_source:=pid_pos',
             '-p', f'drive.status4_period:={1.0 / DRIVER_RATE}'),
}


#: what the design measures per protocol: a VESC's STATUS rounds the speed to 1 ERPM (0.105
#: rad/s on a brushed motor), coarse at standstill, where the loop hunted +-1.5 cm on the
#: stiction with it (the 2 s hold after 12-82 s; without it 9-20 s): position and effort there
MEASURED = {'cia402': ('motor_position', 'motor_velocity', 'motor_effort'),
            'vesc': ('motor_position', 'motor_effort')}


DRIVE_DESIGN_MARKER = '<!-- recipe: drive design -->'


def readme_drive_design() -> list[str]:
    """The README's drive design command, as written (the first command of the block after
    its marker), split as a shell would."""
    text = (ROOT_PATH / 'README.md').read_text()
    block = text.split(DRIVE_DESIGN_MARKER, 1)[1].split('```', 2)[1]
    command = block.replace('\\\n', ' ').strip().splitlines()[0]
    words = shlex.split(command)
    assert words[:2] == ['.venv/bin/conveyor-model', 'design'], words
    return words[1:]


@pytest.fixture(scope='module')
def driver_controller_yaml(tmp_path_factory):
    """The README's drive design, unchanged but for its files, from a fitted.yaml that is
    Table 1 (the emulated drive's plant) at the rig's rate with the delay a fit of this rig
    finds (2 periods at 200 Hz: test_twin_recipe.py fits it from a record): for the driver's
    timing without a delay flag. Per protocol the measurements the README says (a VESC's
    STATUS rounds the speed to 1 ERPM, 0.105 rad/s on a brushed motor, coarse at standstill,
    where the loop hunted +-1.5 cm on the stiction with it). A function of the protocol: the
    controller's params file."""
    from conveyor_ros.cli.main import main as model_main
    folder = tmp_path_factory.mktemp('design')
    fitted = folder / 'fitted.yaml'
    fitted.write_text(yaml.safe_dump({'conveyor_simulator': {'ros__parameters': {
        'rate_hz': DRIVER_RATE, 'actuation_delay': 2}}}))

    @functools.cache
    def for_protocol(protocol: str) -> str:
        path = folder / f'controller_{protocol}.yaml'
        words = readme_drive_design()
        words = [str(fitted) if w == 'fitted.yaml' else str(path)
                 if w == 'drive_controller.yaml' else w for w in words]
        words[words.index('--measure') + 1] = ','.join(MEASURED[protocol])
        assert model_main(words) == 0, words
        return str(path)
    return for_protocol


#: the voltage modes' state feedback through the driver, with the README's design from a real
#: fit of the rig: test_twin_recipe.py (both protocols), and across two hosts: test_two_hosts.py
TORQUE_MODES = [mode for mode, args in MODES.items() if args]


@pytest.mark.parametrize('mode', TORQUE_MODES)
def test_state_feedback_controller_through_the_driver_settles(rig_factory, launch, probe,
                                                              driver_controller_yaml, mode):
    """The README's drive design, as written, on a torque drive: its volts become the torque
    they stand for (the armature model), and it holds as on a voltage drive."""
    protocol = mode.split('-')[0]
    loads = probe.record(Float64, '/load_position')

    def run():
        return (start(rig_factory, probe, protocol, *RIG_REALTIME,
                      '-p', f'rate_hz:={DRIVER_RATE}', *FEEDBACK_EVERY_PERIOD[protocol],
                      *MODES[mode]),
                launch(STATE_FEEDBACK, params_file=driver_controller_yaml(protocol),
                       params={'setpoint': 0.3}))
    rig, controller = hold_on_the_driver(probe, loads, run, f'{mode}: the state feedback',
                                         150.0)
    # the driver's own account says OK while the controller runs (a CI run read a WARN with 0 V
    # applied once: the controller, at normal scheduling beside the FIFO rig, late past the
    # 0.2 s watchdog; its next command clears it, so a status that stays WARN is the failure)
    try:
        probe.wait_for(lambda: diagnostics_now(probe).get('_level') == 0, 10.0,
                       f'{mode}: OK diagnostics after the hold', controller)
    except AssertionError as error:
        raise AssertionError(f'{error}: {diagnostics_now(probe)}') from None
    values = diagnostics_now(probe)
    assert values['backend'] == protocol
    # the state is a period or two old when it is published, the command goes out at the
    # next cycle: the io delay the design above was made for (its margin takes the spread)
    assert 1 <= int(values['io_delay']) <= 3, values
    assert rig.process.poll() is None, rig.text
    assert 'Traceback' not in controller.text


@pytest.mark.parametrize('stall', ['stall_torque', 'late_torque'], ids=['in-cycle', 'late-wake'])
@pytest.mark.parametrize('mode', TORQUE_DRIVES)
def test_a_voltage_held_through_a_stalled_loop_drives_the_current_it_would_by_then(
        rig_factory, probe, mode, stall):
    """A torque drive given 6 V, and the driver's loop stalls 0.5 s inside a cycle or wakes
    0.5 s late for one (as on a loaded machine; the drive holds the last torque meanwhile):
    the armature model's current runs on in wall time, so
    the torque written right after the stall is K_m times the current 6 V would have built
    over the time between the two writes, from the speed the driver measured. A model that
    stepped one period per cycle had fallen the whole stall behind (its L/R is 0.5 s; one
    that caught up only the periods the loop skipped after a cycle caught up a late wake-up
    one cycle late, at that late cycle's voltage), a lag
    that made the PID through the driver oscillate by metres on a loaded machine. Judged on
    the rig's record of the two writes, with their own times: the machine's load changes the
    gap, not the check."""
    protocol = mode.split('-')[0]
    # the stale limit well above the stall: a loaded machine that holds the loop back a little
    # longer must not make it a stale-feedback fault (0 V, the model reset: a test of nothing)
    rig = start(rig_factory, probe, protocol, *RIG_REALTIME, '-p', 'drive.stale_min_time:=3.0',
                *MODES[mode])
    drive_until_applied(probe, 6.0)
    mark = len(rig.output)
    # the next control cycle takes 0.5 s, or the loop wakes 0.5 s late for it
    rig.inject(stall)
    publisher = probe.publisher(Float64, '/voltage_cmd')
    deadline = time.monotonic() + 30.0
    while not any(x.startswith('STALL_TORQUE') for x in rig.output[mark:]):
        assert time.monotonic() < deadline, f'no STALL_TORQUE from the rig:\n{rig.text}'
        publisher.publish(Float64(data=6.0))  # the controller goes on commanding 6 V
        time.sleep(0.01)
    line = next(x for x in rig.output[mark:] if x.startswith('STALL_TORQUE'))
    assert 'none' not in line, line
    seen = dict(field.split('=') for field in line.split()[1:])
    before, after, gap, speed = (float(seen[k]) for k in ('before', 'after', 'gap', 'speed'))
    assert gap >= 0.45, line
    motor = PlantParameters()  # the driver's drive.* motor constants: Table 1
    steady = (6.0 - motor.back_emf_constant * speed) / motor.resistance
    start_current = before / motor.torque_constant
    by_then = motor.torque_constant * (steady + (start_current - steady) * math.exp(
        -gap * motor.resistance / motor.inductance))
    # within 5 % (the model starts to catch up past half a period, the rest is a period's)
    assert after == pytest.approx(by_then, rel=0.05, abs=0.1), (
        f'{mode}: the torque written after a {gap:.3f} s stall at 6 V is {after:.3f} N m, '
        f'the armature would carry {by_then:.3f} N m by then (from {before:.3f} N m at '
        f'{speed:.2f} rad/s): {line}\ndriver diagnostics: {diagnostics_now(probe)}\n'
        f'rig (tail):\n{rig.text[-3000:]}')
