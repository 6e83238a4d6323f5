"""The MCAP record (twin.record_format) and reading records back (twin.data), MCAP and CSV."""
import math
import os
import re
import sys

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from twin_helpers import record_run, truth

from conveyor_ros.plant.parameters import PlantParameters
from conveyor_ros.twin import data
from conveyor_ros.twin import record_format as rf


@pytest.fixture(scope='module')
def short_run():
    return record_run(truth(1), 'prbs', 0.5)


def test_record_opens_with_the_mcap_reader_and_every_topic_decodes(tmp_path, short_run):
    path = tmp_path / 'run.mcap'
    commands = [(int(t * 1e9), 1.5) for t in (0.0005, 0.2505)]
    rf.write_arrays(path, short_run.stamps_ns, short_run.applied, short_run.theta,
                    short_run.omega, short_run.effort, short_run.x_m, short_run.v_m,
                    short_run.metadata, commands=commands, diagnostics_every=100)
    with open(path, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        summary = reader.get_summary()
        assert header.profile == 'ros2'
        assert summary is not None and summary.statistics.message_count == 500 * 2 + 2 + 5
        schemas = {s.name: s for s in summary.schemas.values()}
        assert set(schemas) == {rf.FLOAT64, rf.JOINT_STATE, rf.DIAGNOSTIC_ARRAY}
        assert all(s.encoding == 'ros2msg' for s in schemas.values())
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == {'/voltage_cmd', '/voltage_applied', '/joint_states',
                                 '/diagnostics'}
        assert all(c.message_encoding == 'cdr' for c in channels.values())
        counts = {}
        for _schema, channel, message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == '/joint_states':
                assert list(decoded.name) == ['motor', 'load']
                assert math.isnan(decoded.effort[1])
                stamp = decoded.header.stamp.sec * 10**9 + decoded.header.stamp.nanosec
                assert stamp == message.log_time  # the period's stamp pairs the two topics
        assert counts == {'/voltage_applied': 500, '/joint_states': 500, '/voltage_cmd': 2,
                          '/diagnostics': 5}
        (metadata,) = list(reader.iter_metadata())
    assert metadata.name == rf.METADATA_NAME
    values = rf.decode_metadata(metadata.metadata)
    assert set(rf.REQUIRED_METADATA) <= set(values)
    assert values['spring_k'] == pytest.approx(26.0) and values['sections'] == 1
    assert values['model'] == 'nonlinear' and values['rate_hz'] == 1000.0


def test_schemas_are_the_ros2_definitions_as_rosbag2_concatenates_them():
    """Each schema's own part and every 'MSG:' part is the .msg file (comments dropped)."""
    try:  # a ROS install: the ament index; the venv's wheels: share/ beside the interpreter
        from ament_index_python.packages import get_package_share_directory
        share = os.path.dirname(get_package_share_directory('sensor_msgs'))
    except (ImportError, LookupError, OSError):  # OSError: no AMENT_PREFIX_PATH set
        share = os.path.join(sys.prefix, 'share')
    if not os.path.isdir(os.path.join(share, 'sensor_msgs')):
        pytest.fail(f'no ROS 2 interface definitions (.msg files) under {share}: install '
                    f'requirements.txt (ros-jazzy-common-interfaces) or source a ROS 2 install',
                    pytrace=False)

    def fields(text):
        lines = (line.split('#')[0].strip() for line in text.splitlines())
        return [re.sub(r'\s+', ' ', line) for line in lines if line]

    def msg_file(name):  # 'std_msgs/Header' or 'std_msgs/msg/Header'
        package, *_, message = name.split('/')
        with open(os.path.join(share, package, 'msg', message + '.msg')) as stream:
            return fields(stream.read())

    for name, text in rf.MSGDEFS.items():
        parts = re.split(r'^=+$', text, flags=re.MULTILINE)
        assert fields(parts[0]) == msg_file(name)
        for part in parts[1:]:
            head, _, body = part.strip().partition('\n')
            assert head.startswith('MSG: ')
            assert fields(body) == msg_file(head[5:])


def test_load_mcap_pairs_each_period_and_converts_effort_to_current(tmp_path, short_run):
    path = tmp_path / 'run.mcap'
    short_run.write_mcap(path)
    record = data.load(str(path))
    assert record.samples == 500 and list(record.signals) == list(data.SIGNALS)
    assert record.time[0] == 0.0 and record.time[-1] == pytest.approx(0.499)
    # the voltage held after sample k is the one applied in period k + 1
    np.testing.assert_array_equal(record.voltage[:-1], short_run.applied[1:])
    np.testing.assert_allclose(record.signals['current'], short_run.effort / 2.0)
    # encoder readings are floor()ed counts: moved to the middle of their count
    count = 2 * math.pi / 4096
    np.testing.assert_allclose(record.signals['theta'], short_run.theta + count / 2)
    np.testing.assert_allclose(record.signals['x_m'], short_run.x_m)
    same = short_run.record()
    for name in data.SIGNALS:
        np.testing.assert_allclose(record.signals[name], same.signals[name])


def test_joint_names_come_from_the_metadata_and_namespaced_topics_are_found(tmp_path):
    path = tmp_path / 'ns.mcap'
    meta = rf.plant_metadata(PlantParameters(), 'nonlinear', 1000.0, 1e-3,
                             motor_joint_name='drive_shaft', load_joint_name='tray')
    n = 5
    stamps = 10**9 + np.arange(1, n + 1) * 10**6
    rf.write_arrays(path, stamps, np.full(n, 2.0), np.arange(n) * 0.01, np.ones(n),
                    np.full(n, 0.4), np.arange(n) * 0.001, np.ones(n) * 0.1, meta,
                    namespace='cia402')
    record = data.load(str(path))
    assert record.time[-1] == pytest.approx(0.004)
    np.testing.assert_allclose(record.signals['theta'], np.arange(n) * 0.01)
    np.testing.assert_allclose(record.signals['current'], 0.2)
    np.testing.assert_allclose(record.v_m, 0.1)


def test_a_driver_stall_holds_the_voltage_from_before_it_over_the_gap(tmp_path):
    """A drive record (each state stamped when it was sampled, logged at the period's time)
    where the driver stalled 335 ms: the sample it had before the stall is logged after it,
    then the first fresh sample, with the first new voltage. The drive held the voltage from
    before the stall all along; the new one was applied over one period only. Read as the
    voltage of the whole gap, it made the fit of a loaded CI run miss the motor by radians."""
    path = tmp_path / 'stall.mcap'
    meta = rf.plant_metadata(PlantParameters(), 'nonlinear', 200.0, 1e-3)
    period, age = 5 * 10**6, 10**6  # 200 Hz; each state logged 1 ms after it was sampled
    before = np.arange(100)  # periods before the stall, then 67 missed, then 30 after
    after = np.arange(167, 197)
    stamps = np.concatenate((before * period, [100 * period], after * period))
    logs = np.concatenate((before * period + age, [167 * period], after * period + age))
    applied = np.concatenate((np.zeros(101), np.full(30, 4.0)))
    with open(path, 'wb') as stream, rf.RecordWriter(stream, meta) as writer:
        for stamp, log, volts in zip(stamps, logs, applied):
            writer.write_period(int(stamp), volts, 0.0, 0.0, 0.0, 0.0, 0.0, log_ns=int(log))
    record = data.load(str(path))
    assert record.samples == 197  # a grid at the rate over the gap
    held = record.voltage[:-1]  # held after sample k: applied over (t_k, t_k+1]
    # 0 V up to the stall's end; 4 V only over the period after it, and on from there
    last_zero = int(np.nonzero(held == 0.0)[0][-1])
    assert record.time[last_zero + 1] == pytest.approx(0.835, abs=0.006), record.time[last_zero]
    np.testing.assert_array_equal(held[last_zero + 1:], 4.0)


def test_csv_with_header_units_aliases_or_positional_columns(tmp_path):
    named = tmp_path / 'named.csv'
    named.write_text('# logged by hand\ntime [s],voltage [V],x_m [m],i_a [A],theta [rad],extra\n'
                     '0,1,0,0.1,0,9\n0.001,1,0.0001,0.2,0.001,9\n0.002,0,0.0002,0.3,0.002,9\n')
    record = data.load(str(named))
    assert list(record.signals) == ['theta', 'current', 'x_m']
    np.testing.assert_allclose(record.signals['current'], [0.1, 0.2, 0.3])
    positional = tmp_path / 'positional.csv'
    positional.write_text('1,0,0\n1.001,2,0.001\n1.002,2,0.002\n1.003,2,0.004\n')
    record = data.load(str(positional))
    assert list(record.signals) == ['theta'] and record.time[-1] == pytest.approx(0.003)
