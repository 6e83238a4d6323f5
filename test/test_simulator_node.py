"""The simulator node from outside, as a controller sees it: separate processes, own domain."""
import math
import os
import signal
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from ros_helpers import ROOT, diagnostic_values
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from std_srvs.srv import SetBool, Trigger

from conveyor_ros.plant.parameters import PlantParameters
from conveyor_ros.plant.simulation import Plant

SIM = 'conveyor_ros.nodes.simulator'
PID = 'conveyor_ros.nodes.pid_controller'
CONFIG = os.path.join(ROOT, 'config', 'conveyor.yaml')
STARTUP = 30.0


def start_sim(launch, probe, joint_states=False, **params):
    """Start the simulator; record voltage_applied and diagnostics (and joint_states if
    asked: the probe is one Python executor, so it records only what a test needs)."""
    joints = probe.record(JointState, '/joint_states') if joint_states else None
    applied = probe.record(Float64, '/voltage_applied')
    probe.record(DiagnosticArray, '/diagnostics')
    sim = launch(SIM, params=params)
    probe.wait_for(lambda: len(applied) > 10, STARTUP, 'voltage_applied', sim)
    return sim, joints, applied


def eventually(probe, get, expected, timeout=3.0):
    """Wait until get() == expected (the probe may run behind the 1 kHz stream)."""
    probe.wait_for(lambda: get() == expected, timeout, f'{expected!r} (last: {get()!r})')


def settle(probe, topic, quiet=0.5, timeout=20.0):
    """Wait until no new message has arrived on topic for ``quiet`` seconds."""
    deadline = time.monotonic() + timeout
    count = -1
    while time.monotonic() < deadline:
        if probe.count(topic) == count:
            return count
        count = probe.count(topic)
        time.sleep(quiet)
    raise AssertionError(f'{topic} never went quiet')


def stamp(message) -> float:
    return message.header.stamp.sec + message.header.stamp.nanosec * 1e-9


def drive(probe, levels, reliable=True):
    """Publish each (volts, seconds) at 200 Hz."""
    publisher = probe.publisher(Float64, '/voltage_cmd', reliable=reliable)
    for volts, seconds in levels:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            publisher.publish(Float64(data=float(volts)))
            time.sleep(0.005)
    return publisher


def applied_now(probe):
    message = probe.latest('/voltage_applied')
    return None if message is None else message.data


def diagnostics_now(probe):
    message = probe.latest('/diagnostics')
    return None if message is None else diagnostic_values(message)


@pytest.mark.parametrize('model', ['nonlinear', 'linearized', 'linear'])
def test_replaying_applied_voltage_reproduces_published_states(launch, probe, model, tmp_path):
    """Every state the node published, replayed offline from its own applied voltages: equal.
    Read from the node's own record of every period (record_file), not from this process's
    subscription: a reliable KEEP_LAST 10 writer at 1 kHz overwrites what a stalled listener
    has not taken yet, and a lost sample would shift the pairing."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    start_sim(launch, probe, model=model, command_timeout=0.0)
    assert probe.call(SetBool, '/conveyor_simulator/pause', SetBool.Request(data=True)).success
    assert probe.call(Trigger, '/conveyor_simulator/reset', Trigger.Request()).success
    publisher = probe.publisher(Float64, '/voltage_cmd')
    publisher.publish(Float64(data=0.0))
    record = tmp_path / 'replay.mcap'
    assert set_parameter(probe, 'record_file', str(record)).successful
    assert probe.call(SetBool, '/conveyor_simulator/pause', SetBool.Request(data=False)).success
    drive(probe, [(8.0, 0.4), (-5.0, 0.4), (2.0, 0.3)])
    assert probe.call(SetBool, '/conveyor_simulator/pause', SetBool.Request(data=True)).success
    assert set_parameter(probe, 'record_file', '').successful  # the file closed, complete
    states, volts = [], []
    with open(record, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _, channel, _, message in reader.iter_decoded_messages(
                topics=['/joint_states', '/voltage_applied']):
            if channel.topic == '/joint_states':
                states.append(message)
            else:
                volts.append(message.data)
    assert len(states) == len(volts) > 800
    stamps_ns = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in states])
    assert np.abs(np.diff(stamps_ns) - 10**6).max() <= 1  # one state per period, none lost
    assert {8.0, -5.0, 2.0} <= set(volts)
    plant = Plant(PlantParameters(), model, 1e-3)
    worst = 0.0
    for volts_k, state in zip(volts, states):
        plant.advance_steps(volts_k)
        published = np.array([*state.position, *state.velocity])
        offline = np.array([plant.motor_angle, plant.load_position, plant.motor_velocity,
                            plant.load_velocity])
        worst = max(worst, np.abs(published - offline).max())
    assert worst <= 1e-6
    assert abs(plant.motor_angle) > 1.0  # it moved


def test_pid_controller_brings_load_to_setpoint(launch, probe):
    start_sim(launch, probe)
    loads = probe.record(Float64, '/load_position')
    controller = launch(PID, params={'setpoint': 0.5})
    held_near(probe, loads, 0.5, 0.005, controller)  # reaches and holds 0.5 m within 5 mm
    assert diagnostics_now(probe)['watchdog'] == 'ok'


def held_near(probe, loads, target, tolerance, process=None, hold=2.0, timeout=60.0):
    def held():
        with probe.lock:
            if not loads or loads[-1][0] - loads[0][0] < hold:
                return False
            tail = [m.data for t, m in loads if t > loads[-1][0] - hold]
        return max(abs(x - target) for x in tail) < tolerance
    probe.wait_for(held, timeout, f'the load held within {tolerance} m of {target} m '
                                  f'for {hold} s', process)


def test_pid_default_gains_keep_linearized_model_stable(launch, probe):
    start_sim(launch, probe, model='linearized')
    loads = probe.record(Float64, '/load_position')
    controller = launch(PID, params={'setpoint': 0.2})
    held_near(probe, loads, 0.2, 0.005, controller)


def test_watchdog_zeroes_voltage_and_next_command_resumes(launch, probe):
    start_sim(launch, probe, command_timeout=0.3)
    drive(probe, [(6.0, 0.5)])
    eventually(probe, lambda: applied_now(probe), 6.0)
    eventually(probe, lambda: applied_now(probe), 0.0)
    probe.wait_for(lambda: (diagnostics_now(probe) or {}).get('watchdog') == 'tripped', 5.0,
                   'diagnostics to report the watchdog')
    assert diagnostics_now(probe)['_level'] == 1
    drive(probe, [(3.0, 0.3)])
    eventually(probe, lambda: applied_now(probe), 3.0)


def test_commands_beyond_limit_clamped_nan_rejected(launch, probe):
    sim, _, applied = start_sim(launch, probe, voltage_limit=12.0, command_timeout=2.0)
    # 60 commands beyond the limit each way, counted, not timed: a loaded test process sends
    # fewer in a fixed time (a CI run: 46 clamped of the ~120 a 0.3 s burst should send)
    publisher = probe.publisher(Float64, '/voltage_cmd', reliable=True)
    for volts in (100.0, -100.0):
        for _ in range(60):
            publisher.publish(Float64(data=volts))
            time.sleep(0.005)
        eventually(probe, lambda: applied_now(probe), math.copysign(12.0, volts))
    drive(probe, [(5.0, 0.2), (math.nan, 0.3), (math.inf, 0.3)])
    eventually(probe, lambda: applied_now(probe), 5.0)  # held the last valid command
    # of ~120 non-finite commands sent (fewer on a loaded machine)
    probe.wait_for(lambda: int((diagnostics_now(probe) or {}).get('commands_rejected', 0)) >= 20,
                   5.0, 'rejected commands in diagnostics')
    # the node's own count (its diagnostics come once a second): every command it received
    # beyond the limit clamped (a reliable history of 10 may drop some on a stalled machine)
    probe.wait_for(lambda: int((diagnostics_now(probe) or {}).get('commands_clamped', 0)) >= 90,
                   10.0, 'clamped commands in diagnostics')
    # in the order the node applied them (not by this process's clock): from the 5 V command
    # on, 5 V through the non-finite ones, until the watchdog's 0 V (2 s after the last valid)
    with probe.lock:
        sequence = [m.data for _, m in applied]
    last_clamped = len(sequence) - 1 - sequence[::-1].index(-12.0)
    after = sequence[last_clamped + 1:]
    held = after[after.index(5.0):]
    settled = held[:held.index(0.0)] if 0.0 in held else held
    assert settled and set(settled) == {5.0} and set(held) <= {5.0, 0.0}, sorted(set(after))
    assert sim.process.poll() is None
    assert 'rejected non-finite voltage command' in sim.text
    assert 'clamped' in sim.text


@pytest.mark.parametrize('reliable', [True, False], ids=['reliable', 'best_effort'])
def test_reliable_and_best_effort_publishers_both_drive_it(launch, probe, reliable):
    start_sim(launch, probe)
    drive(probe, [(7.0, 0.5)], reliable=reliable)
    eventually(probe, lambda: applied_now(probe), 7.0)


@pytest.mark.parametrize('override, words', [
    ('sections:=0', "'sections'"), ('load_mass:=-0.5', "'load_mass'"),
    ('model:=quadratic', "'model'"), ('inductance:=0.0', "'inductance'"),
    ('integration_step:=0.0003', "'integration_step'"),
    ("motor_joint_name:=''", "'motor_joint_name'"), ('load_joint_name:=motor', "'load_joint_name'"),
])
def test_bad_parameter_stops_node_with_one_clear_line(launch, override, words, tmp_path):
    name, value = override.split(':=')
    params_file = tmp_path / 'bad.yaml'
    params_file.write_text(open(CONFIG).read().replace(f'    {name}: ', f'    {name}: {value} #'))
    sim = launch(SIM, params_file=str(params_file))
    code = sim.wait(STARTUP)
    assert code != 0
    errors = [line for line in sim.output if line.startswith('error:')]
    assert len(errors) == 1 and words in errors[0] and 'allowed' in errors[0], sim.text
    assert 'Traceback' not in sim.text


def set_parameter(probe, name, value):
    if isinstance(value, float):
        pv = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
    elif isinstance(value, str):
        pv = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)
    else:
        pv = ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=value)
    request = SetParameters.Request(parameters=[ParameterMsg(name=name, value=pv)])
    return probe.call(SetParameters, '/conveyor_simulator/set_parameters', request).results[0]


def test_bad_runtime_parameter_is_refused_and_changes_nothing(launch, probe):
    start_sim(launch, probe)
    refused = set_parameter(probe, 'voltage_limit', -3.0)
    assert not refused.successful and 'voltage_limit' in refused.reason
    refused = set_parameter(probe, 'sections', 5)
    assert not refused.successful and 'read-only' in refused.reason
    drive(probe, [(30.0, 0.3)])
    eventually(probe, lambda: applied_now(probe), 24.0)  # limit unchanged
    assert set_parameter(probe, 'voltage_limit', 10.0).successful
    drive(probe, [(30.0, 0.3)])
    eventually(probe, lambda: applied_now(probe), 10.0)


def test_reset_and_pause(launch, probe):
    sim, joints, _ = start_sim(launch, probe, joint_states=True, initial_load_position=0.05)
    drive(probe, [(12.0, 0.6)])
    probe.wait_for(lambda: probe.latest('/joint_states').position[1] > 0.2, 3.0, 'motion')
    assert probe.call(SetBool, '/conveyor_simulator/pause', SetBool.Request(data=True)).success
    frozen = settle(probe, '/joint_states')
    last_stamp = stamp(probe.latest('/joint_states'))
    time.sleep(0.5)
    assert probe.count('/joint_states') == frozen  # no simulated time passes while paused
    assert probe.call(Trigger, '/conveyor_simulator/reset', Trigger.Request()).success
    assert probe.call(SetBool, '/conveyor_simulator/pause', SetBool.Request(data=False)).success
    probe.wait_for(lambda: probe.count('/joint_states') > frozen + 5, 5.0, 'states after pause')
    after = probe.latest('/joint_states')
    assert abs(after.position[1] - 0.05) < 0.01 and abs(after.position[0]) < 0.05
    assert stamp(after) > last_stamp  # the clock goes on, it does not jump back


def test_clock_mode_runs_faster_than_real_time(launch, probe):
    # best effort and nothing else recorded: the probe must not be what slows the node down
    clock = probe.record(Clock, '/clock', depth=10, reliable=False)
    sim = launch(SIM, params={'publish_clock': True, 'real_time_factor': 0.0})
    probe.wait_for(lambda: len(clock) > 10, STARTUP, '/clock', sim)
    time.sleep(2.0)
    with probe.lock:
        (t0, first), (t1, last) = clock[0], clock[-1]
    simulated = (last.clock.sec + last.clock.nanosec * 1e-9) - (first.clock.sec + first.clock.nanosec * 1e-9)
    assert simulated > 1.2 * (t1 - t0)  # faster than real time (as fast as this machine goes)
    assert first.clock.sec < 1000  # /clock starts at the simulation's zero
    # a loop that never sleeps must not hold a core at real-time priority (realtime_priority is
    # 50 by default): every thread of the node runs at normal scheduling
    tasks = os.listdir(f'/proc/{sim.process.pid}/task')
    fifo = [tid for tid in tasks if os.sched_getscheduler(int(tid)) != os.SCHED_OTHER]
    assert not fifo, f'threads {fifo} of {len(tasks)} at real-time scheduling while as fast as possible'


def test_sigterm_shuts_down_cleanly(launch, probe):
    sim, _, _ = start_sim(launch, probe)
    drive(probe, [(5.0, 0.3)])
    assert sim.stop(signal.SIGTERM) == 0
    assert 'Traceback' not in sim.text


def test_non_finite_state_stops_plant_reports_error_and_reset_recovers(launch, probe):
    # a softening spring (b < 0) runs away once a push stretches it past sqrt(k / |b|)
    sim, _, _ = start_sim(launch, probe, spring_b=-2000.0, command_timeout=0.0)
    eventually(probe, lambda: (diagnostics_now(probe) or {}).get('_level'), 0)  # fine at rest
    drive(probe, [(24.0, 0.5), (0.0, 0.1)])
    time.sleep(0.5)
    probe.wait_for(lambda: (diagnostics_now(probe) or {}).get('_level') == 2, 10.0,
                   'ERROR in diagnostics')
    assert 'non-finite' in diagnostics_now(probe)['_message']
    # logged too, once, with the time and the largest component of the state
    logged = [line for line in sim.output if 'plant state became non-finite' in line]
    assert len(logged) == 1 and '[ERROR]' in logged[0], sim.text
    assert ' t = ' in logged[0] and 'largest component' in logged[0], logged[0]
    drive(probe, [(0.0, 0.1), (5.0, 0.2)])
    time.sleep(0.5)
    assert applied_now(probe) == 0.0
    drive(probe, [(0.0, 0.1)])
    assert probe.call(Trigger, '/conveyor_simulator/reset', Trigger.Request()).success
    probe.wait_for(lambda: (diagnostics_now(probe) or {}).get('_level') == 0, 5.0,
                   'diagnostics to leave ERROR after reset')
    drive(probe, [(1.0, 0.3)])
    eventually(probe, lambda: applied_now(probe), 1.0)  # stepping again


def test_lowering_voltage_limit_limits_the_command_already_held(launch, probe):
    start_sim(launch, probe, command_timeout=0.0)  # the last command holds for ever
    drive(probe, [(20.0, 0.3)])
    eventually(probe, lambda: applied_now(probe), 20.0)
    assert set_parameter(probe, 'voltage_limit', 5.0).successful
    eventually(probe, lambda: applied_now(probe), 5.0, timeout=2.0)  # no new command needed
    assert set_parameter(probe, 'voltage_limit', -5.0).successful is False
    eventually(probe, lambda: applied_now(probe), 5.0)
    # the command is the controller's: with the limit raised again, it applies as asked
    assert set_parameter(probe, 'voltage_limit', 24.0).successful
    eventually(probe, lambda: applied_now(probe), 20.0)


def test_a_new_diagnostics_reader_gets_a_status_at_once(launch, probe):
    """A subscriber that joins /diagnostics (conveyorctl status, a monitor) gets the node's
    status when it matches, not up to a diagnostics_period later (here 60 s)."""
    start_sim(launch, probe, diagnostics_period=60.0)
    started = time.monotonic()
    store = probe.messages['/diagnostics']
    with probe.lock:
        before = len(store)
    probe.record(DiagnosticArray, '/diagnostics')  # a second reader (the same store)
    probe.wait_for(lambda: len(store) > before, 20.0, 'a status for the new reader')
    assert time.monotonic() - started < 60.0  # not the 60 s timer's
    with probe.lock:
        status = store[-1][1].status[0]
    assert status.name.startswith('conveyor_simulator'), status.name
    assert {kv.key for kv in status.values} >= {'applied_voltage', 'cycles'}


def test_diagnostics_period_changes_at_runtime(launch, probe):
    start_sim(launch, probe)
    assert set_parameter(probe, 'diagnostics_period', 0.1).successful
    changed = time.time()

    # judged by the node's own stamps, not by when this (busy) process took the messages in:
    # on a loaded machine they arrive late and bunched, and a few may be dropped (depth 10)
    def stamps():
        with probe.lock:
            messages = list(probe.messages.get('/diagnostics') or [])
        out = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for _, m in messages]
        return [t for t in out if t > changed + 0.3]  # the new timer is running
    probe.wait_for(lambda: len(stamps()) >= 12, 30.0, '12 diagnostics after the change')
    gaps = sorted(b - a for a, b in zip(stamps(), stamps()[1:]))
    assert gaps[len(gaps) // 2] <= 0.15, gaps  # every 0.1 s (before: every 1 s)
    assert set_parameter(probe, 'diagnostics_period', 0.01).successful is False  # range checked


def test_empty_or_duplicate_joint_names_are_refused_at_runtime(launch, probe):
    start_sim(launch, probe, joint_states=True)
    for name, value in (('motor_joint_name', ''), ('load_joint_name', '  '),
                        ('load_joint_name', 'motor'), ('motor_joint_name', 'load')):
        refused = set_parameter(probe, name, value)
        assert not refused.successful and name in refused.reason, (name, value, refused.reason)
    probe.wait_for(lambda: list(probe.latest('/joint_states').name) == ['motor', 'load'], 3.0,
                   'joint names unchanged')
    assert set_parameter(probe, 'motor_joint_name', 'drive_shaft').successful
    probe.wait_for(lambda: list(probe.latest('/joint_states').name) == ['drive_shaft', 'load'],
                   3.0, 'the new joint name')


def test_drift_does_not_count_paused_time(launch, probe):
    start_sim(launch, probe)
    for _ in range(2):
        assert probe.call(SetBool, '/conveyor_simulator/pause', SetBool.Request(data=True)).success
        time.sleep(1.5)
        assert probe.call(SetBool, '/conveyor_simulator/pause',
                          SetBool.Request(data=False)).success
    resumed = time.monotonic()
    probe.wait_for(lambda: probe.messages['/diagnostics'][-1][0] > resumed + 1.2, 5.0,
                   'diagnostics after the pauses')
    values = diagnostics_now(probe)
    assert values['paused'] == 'False'
    # 3 s paused; without pauses drift stays within milliseconds on this machine
    assert float(values['drift_min']) > -0.5, values


def test_pid_law_holds_the_integrator_when_told():
    from conveyor_ros.nodes.pid_controller import PidLaw
    law = PidLaw(kp=2.0, ki=1.0, kd=0.0, limit=24.0, tau=0.02)
    for _ in range(100):
        law.update(0.5, 0.0, 0.01, integrate=False)
    assert law.integral == 0.0
    for _ in range(100):
        law.update(0.5, 0.0, 0.01)
    assert law.integral == pytest.approx(0.5)


def test_pid_does_not_wind_up_while_the_plant_applies_something_else(launch, probe):
    """A plant that applies (next to) nothing of what is asked, as a faulted drive: the
    controller's command stays at its proportional part instead of drifting."""
    start_sim(launch, probe, voltage_limit=0.001)
    commands = probe.record(Float64, '/voltage_cmd')
    controller = launch(PID, params={'setpoint': 0.5})
    probe.wait_for(lambda: len(commands) > 10, STARTUP, 'PID output', controller)
    time.sleep(4.0)
    # kp * error = 2 V/m * 0.5 m = 1 V; winding up adds ki * 0.5 m = 0.5 V every second
    last = probe.latest('/voltage_cmd').data
    assert abs(last - 1.0) < 0.1, last
    held = [line for line in controller.output if 'integrator held' in line]
    assert len(held) == 1 and 'applies 0.001 V' in held[0], controller.text


def topic_based_system_command(effort: float) -> JointState:
    """Exactly what topic_based_ros2_control's TopicBasedSystem publishes for a URDF whose
    motor joint has an effort command interface and whose load joint has none: every joint by
    name, empty position and velocity, one effort per joint that has an effort interface."""
    message = JointState()
    message.name = ['motor', 'load']
    message.effort = [float(effort)]
    return message


def test_joint_commands_effort_is_motor_torque_in_newton_metres(launch, probe):
    """The motor joint's effort on joint_commands is a motor torque in N m, the unit of
    joint_states' effort: 0.02 N m shows as a motor effort of 0.02 N m (within 25 %) after
    0.5 s; under effort_limit, the watchdog and the counters; the later of the two topics
    wins; diagnostics say which one is in use and in what unit."""
    import threading

    sim, joints, _ = start_sim(launch, probe, joint_states=True, voltage_limit=10.0,
                               effort_limit=0.05)
    commands = probe.publisher(JointState, '/joint_commands')
    volts = probe.publisher(Float64, '/voltage_cmd')
    sending = {'topic': 'joint_commands', 'value': 0.02}
    done = threading.Event()

    def keep_sending():  # as a controller does: every 5 ms, whatever the test waits for
        while not done.is_set():
            if sending['topic'] == 'joint_commands':
                commands.publish(topic_based_system_command(sending['value']))
            elif sending['topic'] == 'voltage_cmd':
                volts.publish(Float64(data=sending['value']))
            elif sending['topic'] == 'wrong joint':  # no effort for the motor joint: ignored
                commands.publish(JointState(name=['load'], effort=[5.0]))
            time.sleep(0.005)
    sender = threading.Thread(target=keep_sending, daemon=True)
    sender.start()

    def source():
        return (diagnostics_now(probe) or {}).get('command_source')

    def motor_effort_settles_at(torque, what):
        """Every motor effort published over 0.2 s (by the node's own stamps), once the
        command is 0.5 s old, within 25 % of ``torque``."""
        started = stamp(joints[-1][1]) if joints else -math.inf

        def held():
            recent = [m for _, m in list(joints)[-2000:] if stamp(m) - started >= 0.5]
            if len(recent) < 2 or stamp(recent[-1]) - stamp(recent[0]) < 0.2:
                return False
            window = [m.effort[0] for m in recent if stamp(recent[-1]) - stamp(m) <= 0.2]
            return all(abs(e - torque) <= 0.25 * abs(torque) for e in window)
        probe.wait_for(held, 10.0, f'{what}: motor effort {torque} N m (last: '
                                   f'{joints[-1][1].effort[0] if joints else None})')
    try:
        motor_effort_settles_at(0.02, 'joint_commands effort 0.02 N m')
        eventually(probe, source, 'joint_commands', timeout=5.0)
        values = diagnostics_now(probe)
        assert values['command_kind'] == 'torque' and float(values['requested_effort']) == 0.02
        sending['value'] = 1.0  # beyond effort_limit: clamped and counted
        motor_effort_settles_at(0.05, 'clamped to effort_limit 0.05 N m')
        # rejected and counted; it does not feed the watchdog either: 0 V after command_timeout
        sending['value'] = math.nan
        eventually(probe, lambda: applied_now(probe), 0.0)
        sending.update(topic='voltage_cmd', value=-3.0)  # the later command wins, in volts
        eventually(probe, lambda: applied_now(probe), -3.0)
        eventually(probe, source, 'voltage_cmd', timeout=5.0)
        sending.update(topic='joint_commands', value=-0.02)
        motor_effort_settles_at(-0.02, 'joint_commands after voltage_cmd')
        sending['topic'] = 'wrong joint'  # nothing valid comes: the watchdog ends the command
        eventually(probe, lambda: applied_now(probe), 0.0)
        probe.wait_for(lambda: int(diagnostics_now(probe)['joint_commands_ignored']) >= 20, 5.0,
                       'the ignored joint commands counted')
    finally:
        done.set()
        sender.join(2.0)
    values = diagnostics_now(probe)
    assert int(values['commands_clamped']) >= 1 and int(values['commands_rejected']) >= 10
    assert 'joint_commands without an effort' in sim.text
    assert 'torque command 1 N m on joint_commands clamped to 0.05 N m (effort_limit)' in sim.text


def clock_seconds(message) -> float:
    return message.clock.sec + message.clock.nanosec * 1e-9


@pytest.mark.parametrize('real_time_factor', [1.0, 0.0], ids=['real_time', 'afap'])
def test_state_topics_reach_subscribers_that_join_late_or_come_back(launch, domain_id, probe,
                                                                   real_time_factor):
    """The node sends nothing on a topic nobody subscribes to, so each one must start
    again as soon as somebody does, and again after everybody left; /clock stays the stamps of
    the published states (one per period, in step with joint_states)."""
    from ros_helpers import Probe
    probe.record(DiagnosticArray, '/diagnostics')
    # as fast as possible the loop never sleeps: not at SCHED_FIFO on a shared machine
    sim = launch(SIM, params={'publish_clock': True, 'real_time_factor': real_time_factor,
                              'diagnostics_period': 0.2,
                              'realtime_priority': 50 if real_time_factor else 0})
    probe.wait_for(lambda: int((diagnostics_now(probe) or {}).get('cycles', 0)) > 500, STARTUP,
                   'the loop running with nobody listening', sim)
    topics = {'/joint_states': JointState, '/motor_angle': Float64, '/load_position': Float64,
              '/voltage_applied': Float64, '/clock': Clock}
    for visit in range(2):  # join late, leave (no subscriber at all), come back
        listener = Probe(domain_id, name=f'late_listener_{visit}')
        try:
            # the stamps compared in full; the others only need to arrive
            stores = {topic: listener.record(kind, topic, depth=100000 if kind is not Float64
                                             else 10, reliable=kind is not Float64)
                      for topic, kind in topics.items()}
            listener.wait_for(lambda stores=stores: all(len(s) > 20 for s in stores.values()),
                              20.0,
                              f'every state topic (visit {visit}): '
                              f'{ {t: len(s) for t, s in stores.items()} }', sim)
            time.sleep(0.5)
            with listener.lock:
                joints = [stamp(m) for _, m in stores['/joint_states']]
                clocks = [clock_seconds(m) for _, m in stores['/clock']]
        finally:
            listener.close()
        assert all(b > a for a, b in zip(clocks, clocks[1:])), 'the clock goes forward'
        # on the period grid (whole milliseconds of simulated time from 0)
        for t in clocks + joints:
            assert abs(t * 1e3 - round(t * 1e3)) < 1e-4, t
        if real_time_factor == 1.0:
            # every state published while both topics had a subscriber has its period's /clock
            # (as fast as possible, the probe's reader may lose samples: not checked there)
            both = [t for t in joints if clocks[0] + 0.05 <= t <= clocks[-1] - 0.05]
            assert len(both) > 10, (len(joints), len(clocks))
            missing = set(round(t, 6) for t in both) - set(round(t, 6) for t in clocks)
            # the node sends one per period; a reliable KEEP_LAST 10 writer at 1 kHz overwrites
            # what a listener stalled over 10 ms has not taken yet (one in CI under load): a few
            # lost, never a period without its /clock as a rule
            assert len(missing) <= max(2, len(both) // 200), (len(missing), len(both),
                                                               sorted(missing)[:5])
        time.sleep(1.0)  # nobody listens now
    assert 'Traceback' not in sim.text


@pytest.mark.parametrize('params, delay', [({}, 0), ({'actuation_delay': 2}, 2),
                                           ({'actuation_delay': 1, 'measurement_delay': 0.003},
                                            4)])
def test_io_delay_is_measured_and_reported(launch, probe, params, delay):
    """The periods from the newest state's sample to the first period a command answering it
    drives: the simulator's actuation_delay, plus a sensor delay's periods (its states are
    that much older); in diagnostics and as the read-only parameter io_delay."""
    from rcl_interfaces.srv import GetParameters
    start_sim(launch, probe, **params)
    probe.wait_for(lambda: (diagnostics_now(probe) or {}).get('io_delay') not in (None, '-1'),
                   10.0, 'a measured io_delay')
    values = diagnostics_now(probe)
    assert int(values['io_delay']) == delay, values
    # (the first periods after the start measure less: a sensor delay's history starts full)
    assert int(values['io_delay_max']) == delay, values
    answer = probe.call(GetParameters, '/conveyor_simulator/get_parameters',
                        GetParameters.Request(names=['io_delay']))
    assert answer.values[0].integer_value == delay
