"""``record_file``: every control period of the simulator node, and of the driver node with an
emulated drive (test/scenarios/drive_rig.py), in an MCAP file rosbag2 reads.

The files are read back with the ``mcap`` reader and decoded with ``mcap-ros2-support``, the
libraries any MCAP user has; no code of ours is between the file and the assertions.
"""
import json
import signal
import time

import numpy as np
import pytest
import test_driver_node as driver_tests
from mcap.reader import NonSeekingReader, make_reader
from mcap_ros2.decoder import DecoderFactory
from std_msgs.msg import Float64
from std_srvs.srv import Trigger

from conveyor_ros.nodes.recorder import CHUNK_SIZE

pytestmark = pytest.mark.timeout(180)
SIMULATOR = 'conveyor_ros.nodes.simulator'


def read_all(path):
    """topic -> [(log_time, decoded message)], the file's metadata, and its summary."""
    with open(path, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        out = {}
        for _schema, channel, message, decoded in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append((message.log_time, decoded))
    return out, metadata, summary


def command_for(probe, sim, seconds, volts=3.0):
    publisher = probe.publisher(Float64, 'voltage_cmd')
    probe.record(Float64, 'voltage_applied', reliable=False)
    probe.wait_for(lambda: probe.count('voltage_applied') > 0, 60, 'simulator states', sim)
    import time
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        publisher.publish(Float64(data=volts))
        time.sleep(0.02)


@pytest.mark.parametrize('sig', [signal.SIGTERM, signal.SIGINT])
def test_every_period_is_recorded_and_the_file_is_whole_after_a_signal(tmp_path, launch, probe,
                                                                        sig):
    path = tmp_path / 'run.mcap'
    sim = launch(SIMULATOR, params={'record_file': str(path), 'diagnostics_period': 0.25})
    command_for(probe, sim, 2.0)
    assert sim.stop(sig) == 0, sim.text
    topics, metadata, summary = read_all(path)
    assert summary is not None and summary.statistics.message_count > 0  # summary and index
    assert set(topics) == {'/voltage_cmd', '/voltage_applied', '/joint_states', '/diagnostics'}
    states, applied = topics['/joint_states'], topics['/voltage_applied']
    assert len(states) == len(applied) > 1000
    # one state per control period: 1 ms apart in stamps, none missing
    stamps = [s.header.stamp.sec * 10**9 + s.header.stamp.nanosec for _, s in states]
    assert all(b - a == 10**6 for a, b in zip(stamps, stamps[1:]))
    # the node's own count of cycles, as its last recorded diagnostics said it
    log_time, diagnostics = topics['/diagnostics'][-1]
    values = {kv.key: kv.value for kv in diagnostics.status[0].values}
    assert int(values['record_dropped']) == 0
    assert sum(1 for t, _ in states if t <= log_time) == int(values['cycles'])
    assert states[0][1].name == ['motor', 'load']
    assert {round(m.data, 9) for _, m in applied} >= {0.0, 3.0}
    assert all(m.data == 3.0 for _, m in topics['/voltage_cmd'])
    meta = metadata['conveyor_ros']
    assert meta['model'] == 'nonlinear' and json.loads(meta['sections']) == 1
    assert json.loads(meta['rate_hz']) == 1000.0 and json.loads(meta['spring_k']) > 0


def test_reset_closes_the_file_and_goes_on_in_the_next(tmp_path, launch, probe):
    path = tmp_path / 'run.mcap'
    sim = launch(SIMULATOR, params={'record_file': str(path)})
    command_for(probe, sim, 0.5)
    answer = probe.call(Trigger, '/conveyor_simulator/reset', Trigger.Request())
    assert answer.success, answer.message
    command_for(probe, sim, 0.5)
    assert sim.stop(signal.SIGTERM) == 0, sim.text
    first, _, summary = read_all(path)
    second, _, summary_2 = read_all(tmp_path / 'run-1.mcap')
    assert summary is not None and summary_2 is not None
    assert len(first['/joint_states']) > 100 and len(second['/joint_states']) > 100
    # the second file starts where the reset put the plant: at rest at the initial position
    assert second['/joint_states'][0][1].position[1] == pytest.approx(0.0, abs=1e-4)


def test_after_a_reset_a_held_torque_builds_up_as_after_the_start(tmp_path, launch, probe):
    """A torque (the joint_commands effort) held through ~/reset: the plant starts afresh, and
    so does the node's current loop, so the motor's torque after the reset rises period by
    period as it did after the start (same plant, same command; each file's own record). The
    loop's integral from the run before had it 0.32 N m for over 100 ms where 0.30 was due."""
    from sensor_msgs.msg import JointState
    path = tmp_path / 'run.mcap'
    # the watchdog off: the one command is held through the reset, whatever the machine's load
    sim = launch(SIMULATOR, params={'record_file': str(path), 'command_timeout': 0.0})
    states = probe.record(JointState, 'joint_states', reliable=False)
    probe.wait_for(lambda: len(states) > 0, 60, 'simulator states', sim)
    publisher = probe.publisher(JointState, 'joint_commands')

    def torque_applied():  # the same command until it is taken (one can be lost in discovery)
        publisher.publish(JointState(name=['motor', 'load'], effort=[0.3]))
        time.sleep(0.02)
        with probe.lock:
            return any(m.effort[0] != 0.0 for _, m in states[-20:])
    probe.wait_for(torque_applied, 20.0, 'the torque command taken', sim)
    time.sleep(1.5)
    answer = probe.call(Trigger, '/conveyor_simulator/reset', Trigger.Request())
    assert answer.success, answer.message
    time.sleep(0.5)
    assert sim.stop(signal.SIGTERM) == 0, sim.text

    def rise(file):
        efforts = [m.effort[0] for _, m in read_all(file)[0]['/joint_states']]
        start = next(i for i, effort in enumerate(efforts) if effort != 0.0)
        return np.array(efforts[start:start + 300])
    after_start, after_reset = rise(path), rise(tmp_path / 'run-1.mcap')
    assert len(after_start) == len(after_reset) == 300
    assert after_start[-1] == pytest.approx(0.3, rel=0.1), after_start[-1]
    assert np.max(np.abs(after_reset - after_start)) < 1e-3, \
        (after_start[:100:10], after_reset[:100:10])


def states_readable_after_kill_9(path):
    """The joint_states a reader gets from a file whose writer was killed mid-run."""
    count = 0
    with open(path, 'rb') as stream:
        reader = NonSeekingReader(stream, decoder_factories=[DecoderFactory()])
        try:  # in file order: a time-ordered read would first need the (missing) end
            for _schema, channel, _message, _decoded in reader.iter_decoded_messages(
                    log_time_order=False):
                count += channel.topic == '/joint_states'
        except Exception:  # noqa: BLE001 - the cut-off end of the file, as expected
            pass
    return count


def test_after_kill_9_the_file_reads_up_to_its_last_chunk(tmp_path, launch, probe):
    path = tmp_path / 'run.mcap'
    sim = launch(SIMULATOR, params={'record_file': str(path)})
    command_for(probe, sim, 4.0)
    sim.process.kill()
    sim.wait(10)
    count = states_readable_after_kill_9(path)
    assert count > 1000, f'only {count} states readable after kill -9'


# --- the driver: the same recorder behind the same interface, periods in wall time ----------
PROTOCOLS = driver_tests.PROTOCOLS
rig_factory = driver_tests.rig_factory  # the fixture: rigs stopped at the end
start, drive, near = driver_tests.start, driver_tests.drive, driver_tests.near
DRIVER_TOPICS = {'/voltage_cmd', '/voltage_applied', '/joint_states', '/diagnostics'}


def driver_recording(rig_factory, probe, protocol, path, *ros_args):
    """The driver recording to ``path``, commanded 3 V for 2 s. (Not "until applied": on a
    loaded machine the emulated drive, sharing the rig's process, may fault on a late command;
    the recording goes on through a fault all the same.)"""
    rig = start(rig_factory, probe, protocol, '-p', f'record_file:={path}', '-p',
                'diagnostics_period:=0.25', '-p', 'command_timeout:=5.0', *ros_args)
    drive(probe, 3.0, 2.0)
    return rig


@pytest.mark.parametrize('sig', [signal.SIGTERM, signal.SIGINT])
@pytest.mark.parametrize('protocol', PROTOCOLS)
def test_driver_records_every_period_and_the_file_is_whole_after_a_signal(
        tmp_path, rig_factory, probe, protocol, sig):
    path = tmp_path / 'drive.mcap'
    rig = driver_recording(rig_factory, probe, protocol, path)
    assert rig.stop(sig) == 0, rig.text
    topics, metadata, summary = read_all(path)
    assert summary is not None and summary.statistics.message_count > 0  # summary and index
    assert set(topics) == DRIVER_TOPICS
    states, applied = topics['/joint_states'], topics['/voltage_applied']
    # (the emulated drive shares the rig's process: its loop skips periods on a loaded machine)
    assert len(states) == len(applied) > 100
    # each period once, at its own time: log times strictly increase (a stall skips periods)
    logs = [t for t, _ in states]
    assert all(b > a for a, b in zip(logs, logs[1:]))
    # the driver's own count of cycles, as its last recorded diagnostics said it
    log_time, diagnostics = topics['/diagnostics'][-1]
    values = {kv.key: kv.value for kv in diagnostics.status[0].values}
    assert int(values['record_dropped']) == 0
    assert sum(1 for t, _ in states if t <= log_time) == int(values['cycles'])
    assert values['backend'] == protocol
    assert states[0][1].name == ['motor', 'load']
    # what the drive applied, period by period: 0 V until enabled, 3 V as commanded, 0 V from
    # the signal on (or from a fault: the emulated drive shares the rig's process and may fault
    # on a late command when the machine is loaded; the diagnostics then count it)
    volts = [3.0 if near(m.data, 3.0) else m.data for _, m in applied]
    runs = [v for k, v in enumerate(volts) if k == 0 or v != volts[k - 1]]
    faulted = int(values['faults_total']) > 0
    assert runs in ([0.0, 3.0], [0.0, 3.0, 0.0]) or (faulted and runs == [0.0]), (runs, values)
    assert {m.data for _, m in topics['/voltage_cmd']} == {3.0}
    meta = metadata['conveyor_ros']
    # the file says the rate the driver ran at (the rig's CiA 402 runs 200 Hz, see drive_rig.py)
    assert meta['protocol'] == protocol
    assert json.loads(meta['rate_hz']) == pytest.approx(1.0 / float(values['period']))
    assert json.loads(meta['load_position_is_estimate']) is True  # no load sensor: r * theta


@pytest.mark.parametrize('protocol', PROTOCOLS)
def test_driver_refuses_reset_and_records_on_in_the_same_file(tmp_path, rig_factory, probe,
                                                               protocol):
    path = tmp_path / 'drive.mcap'
    rig = driver_recording(rig_factory, probe, protocol, path)
    answer = probe.call(Trigger, '/conveyor_driver/reset', Trigger.Request())
    assert not answer.success and 'cannot be reset' in answer.message, answer.message
    drive(probe, 3.0, 1.0)
    assert rig.stop(signal.SIGTERM) == 0, rig.text
    assert sorted(p.name for p in tmp_path.iterdir()) == ['drive.mcap']  # no drive-1.mcap
    topics, _, summary = read_all(path)
    assert summary is not None
    # one continuous run: the periods before and after the refused reset, in one file
    log_time, diagnostics = topics['/diagnostics'][-1]
    values = {kv.key: kv.value for kv in diagnostics.status[0].values}
    assert sum(1 for t, _ in topics['/joint_states'] if t <= log_time) == int(values['cycles'])
    assert int(values['cycles']) > 100 and int(values['record_dropped']) == 0


@pytest.mark.parametrize('protocol', PROTOCOLS)
def test_driver_file_reads_up_to_its_last_chunk_after_kill_9(tmp_path, rig_factory, probe,
                                                             protocol):
    path = tmp_path / 'drive.mcap'
    rig = driver_recording(rig_factory, probe, protocol, path)
    # a period is >= 150 bytes in a chunk (a JointState and a Float64 record, before zstd): a
    # kill -9 loses at most the chunk being filled, this many periods
    chunk_periods = CHUNK_SIZE // 150
    written = 0
    publisher = probe.publisher(Float64, '/voltage_cmd')
    deadline = time.monotonic() + 60.0
    while written < 3 * chunk_periods and time.monotonic() < deadline:
        publisher.publish(Float64(data=3.0))
        written = int(driver_tests.diagnostics_now(probe).get('record_periods', 0))
        time.sleep(0.01)
    assert written >= 3 * chunk_periods, f'only {written} periods recorded in 60 s'
    rig.process.kill()
    rig.process.wait(10)
    count = states_readable_after_kill_9(path)
    assert count >= written - chunk_periods, \
        f'only {count} states readable after kill -9; {written} were written before it'


# --- the timing contract both nodes keep (docs/interface.md, "Timing") -------------------------
def first_response(states, applied, volts):
    """Index k of the first period whose recorded voltage_applied is ``volts``, the motor
    effort's change over that period and the next (N m), and over the one before."""
    values = [m.data for _, m in applied]
    effort = [m.effort[0] for _, m in states]
    k = next(i for i, v in enumerate(values) if abs(v - volts) < 0.01 and i >= 2)
    return k, effort[k + 1] - effort[k - 1], effort[k - 1] - effort[k - 2]


#: runs at most of the driver's record where it skipped a period around the step
TWIN_ATTEMPTS = 3


def assert_voltage_paired_with_the_period_it_drove(path, volts):
    """Each recorded state comes with the voltage applied over the period that ended at its
    sample: the armature current rises from the first state recorded with the step's voltage
    on (L di/dt = V: 6 V over 5 ms at 0.5 H is 0.06 A, 0.12 N m a period; by the state after
    it at the latest, the room an emulated drive sharing a loaded process may take to apply
    it), and not before (the plant had no voltage yet). With the pairing off by the two
    periods of the driver's old one, neither of the two states shows a rise."""
    topics, _, _ = read_all(path)
    states, applied = topics['/joint_states'], topics['/voltage_applied']
    assert len(states) == len(applied), 'one state and one voltage per period'
    k, rise, before = first_response(states, applied, volts)
    assert rise > 0.1 and abs(before) < 0.02, (
        f'state {k}, the first with {volts} V: effort change over its period and the next '
        f'{rise:.4f} N m, over the period before {before:.4f} N m')


def test_simulator_records_each_state_with_the_voltage_of_its_period(tmp_path, launch, probe):
    path = tmp_path / 'sim.mcap'
    probe.record(Float64, '/voltage_applied')
    sim = launch(SIMULATOR, params={'record_file': str(path), 'rate_hz': 200.0})
    publisher = probe.publisher(Float64, '/voltage_cmd')
    for volts, seconds in ((0.0, 1.0), (6.0, 0.5)):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            publisher.publish(Float64(data=volts))
            time.sleep(0.005)
    sim.stop()
    assert_voltage_paired_with_the_period_it_drove(path, 6.0)


def test_driver_records_each_state_with_the_voltage_of_its_period(tmp_path, rig_factory, probe):
    """CiA 402 in sync mode: the state answers a SYNC, the voltage is the command held up to
    that SYNC (the one of the update before), not the command sent with it. The current comes
    with every SYNC here (TPDO2 every SYNC), so each state's effort is of its own sample.

    Both are judged on states sampled every period around the step: where the loaded machine
    made the driver skip one there, the grid's interpolation spreads the rise over the gap (a
    CI run: 0.037 A over two periods for 0.06 A a period), so that run is recorded again, at
    most TWIN_ATTEMPTS times, and named."""
    from conveyor_ros.twin import data
    from conveyor_ros.twin import record_format as rf
    from conveyor_ros.twin.record_reader import read_mcap
    skipped = []
    for attempt in range(TWIN_ATTEMPTS):
        path = tmp_path / f'drive_{attempt}.mcap'
        # at SCHED_FIFO (the emulated drive above the driver, as hardware is): the drive shares
        # the rig's process, and a loaded machine that starves its thread applies the step
        # late, which no real drive does (a CI run: a third of a period's rise by the next state)
        rig = start(rig_factory, probe, 'cia402', *driver_tests.RIG_REALTIME, '-p',
                    f'record_file:={path}', '-p', 'command_timeout:=5.0', '-p',
                    'drive.tpdo2_sync_every:=1')
        drive(probe, 0.0, 1.0)
        drive(probe, 6.0, 0.5)
        assert rig.stop(signal.SIGTERM) == 0, rig.text
        # the twin reads it so: the voltage held after sample k drives the current's change to
        # sample k + 1 (on the twin's uniform grid, interpolated from the jittering SYNC times:
        # a part of that period's 0.06 A), not before; the rig's io delay (2 in sync mode) is
        # what the node measured
        record = data.load(str(path))
        assert data.recorded_delay(record) == 2, record.metadata.get('io_delay')
        current = record.signals['current']
        k = int(np.argmax(record.voltage > 5.99))
        raw = read_mcap(str(path), (rf.TOPIC_JOINT_STATES,))
        stamps = (raw.state_stamp_ns - raw.state_stamp_ns[0]) * 1e-9
        period = record.period()
        near = stamps[(stamps > record.time[k] - 2.5 * period)
                      & (stamps < record.time[k] + 3.5 * period)]
        if len(near) >= 5 and np.all(np.diff(near) < 1.5 * period):
            break
        skipped.append(f'attempt {attempt + 1}: sample gaps {np.round(np.diff(near) * 1e3, 1)} '
                       f'ms around the step')
        print(f'the driver skipped a period around the step, {skipped[-1]}: run again')
    else:
        pytest.fail(f'the driver skipped a period around the step in each of {TWIN_ATTEMPTS} '
                    f'runs: the machine is overloaded\n' + '\n'.join(skipped), pytrace=False)
    assert_voltage_paired_with_the_period_it_drove(path, 6.0)
    assert current[k + 2] - current[k] > 0.05 and abs(current[k] - current[k - 1]) < 0.005, \
        (k, current[k - 2:k + 3], record.voltage[k - 2:k + 3])
