"""``record_file``: every control period of the simulator node in an MCAP file rosbag2 reads.

The files are read back with the ``mcap`` reader and decoded with ``mcap-ros2-support``, the
libraries any MCAP user has; no code of ours is between the file and the assertions.
"""
import json
import signal

import pytest
from mcap.reader import NonSeekingReader, make_reader
from mcap_ros2.decoder import DecoderFactory
from std_msgs.msg import Float64
from std_srvs.srv import Trigger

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


def test_after_kill_9_the_file_reads_up_to_its_last_chunk(tmp_path, launch, probe):
    path = tmp_path / 'run.mcap'
    sim = launch(SIMULATOR, params={'record_file': str(path)})
    command_for(probe, sim, 4.0)
    sim.process.kill()
    sim.wait(10)
    count = 0
    with open(path, 'rb') as stream:
        reader = NonSeekingReader(stream, decoder_factories=[DecoderFactory()])
        try:  # in file order: a time-ordered read would first need the (missing) end
            for _schema, channel, _message, _decoded in reader.iter_decoded_messages(
                    log_time_order=False):
                count += channel.topic == '/joint_states'
        except Exception:  # noqa: BLE001 - the cut-off end of the file, as expected
            pass
    assert count > 1000, f'only {count} states readable after kill -9'
