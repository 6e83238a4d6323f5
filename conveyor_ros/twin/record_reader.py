"""An MCAP record read back as it is: the one reader of recorded runs (no ROS needed).

``read_mcap`` opens a file once and returns its raw per-topic series (``RecordedSeries``):
the metadata, the ``joint_states`` messages with their log times and header stamps,
``voltage_applied``, ``voltage_cmd`` and ``load_position_setpoint`` with their log times, the
``io_delay`` values of the ``/diagnostics``. What a series means is left to the caller:
``twin.data`` puts the samples on a grid under the timing contract for the fit,
``conveyorctl plot`` (``conveyorctl.runfile``) shows them as they are. A file that cannot be
read is a ``RecordReadError`` (one line, naming the file), whoever reads it.

Topics are matched by role, the last component of their name (``record_format.topic_role``,
and ``load_position_setpoint``), so a namespaced record (``/cia402/joint_states``) reads as
any other; all topics of a requested role are read together, in log-time order.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from ..errors import ConveyorError
from . import record_format as rf

MCAP_MAGIC = b'\x89MCAP'  # the first bytes of every MCAP file
TOPIC_SETPOINT = 'load_position_setpoint'  # a controller's setpoint, m (std_msgs/Float64)


class RecordReadError(ConveyorError, ValueError):
    """An MCAP file cannot be read; the message is one line."""


def topic_role(topic: str) -> str | None:
    """The role of a recorded topic: one of record_format's four, the setpoint, or None."""
    role = rf.topic_role(topic)
    if role is None and topic.rstrip('/').split('/')[-1] == TOPIC_SETPOINT:
        return TOPIC_SETPOINT
    return role


@dataclasses.dataclass
class RecordedSeries:
    """The raw series of one MCAP record, each in log-time order (times in integer ns)."""
    metadata: dict  # the conveyor_ros metadata record, decoded ({} when absent)
    topics: dict  # role -> the recorded topic names with that role (all of the file's)
    states: list  # the decoded sensor_msgs/JointState messages
    state_log_ns: np.ndarray  # (K,) int64, their log times
    state_stamp_ns: np.ndarray  # (K,) int64, their header stamps
    applied_log_ns: np.ndarray  # int64, voltage_applied's log times
    applied: np.ndarray  # float, its volts
    voltage_cmd: tuple  # (log ns int64, volts float)
    setpoint: tuple  # (log ns int64, metres float)
    io_delays: list  # the io_delay values (>= 0) of every /diagnostics status


def _io_delays(array) -> list[int]:
    """The measured io_delay values (>= 0) of a recorded DiagnosticArray."""
    out = []
    for status in array.status:
        for kv in status.values:
            if kv.key == 'io_delay':
                try:
                    value = int(kv.value)
                except ValueError:
                    continue
                if value >= 0:
                    out.append(value)
    return out


def _stamp_ns(message) -> int:
    return message.header.stamp.sec * 10**9 + message.header.stamp.nanosec


def read_mcap(path: str, roles: tuple[str, ...],
              check: Callable[[dict], None] | None = None) -> RecordedSeries:
    """The series of the topics with these ``roles`` (``rf.TOPIC_*``, ``TOPIC_SETPOINT``);
    the others' series are empty. ``check(topics)`` (role -> topic names) runs before any
    message is read: the caller's rules for which topics a file must have, raising its own
    error. A file the MCAP library cannot read, or whose messages do not decode, is a
    ``RecordReadError``."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    series = {role: [] for role in roles}
    metadata = {}
    try:
        with open(path, 'rb') as stream:
            reader = make_reader(stream, decoder_factories=[DecoderFactory()])
            for entry in reader.iter_metadata():
                if entry.name == rf.METADATA_NAME:
                    metadata = rf.decode_metadata(entry.metadata)
            summary = reader.get_summary()
            topics = {}
            for channel in (summary.channels.values() if summary else []):
                role = topic_role(channel.topic)
                if role:
                    topics.setdefault(role, []).append(channel.topic)
            if check is not None:
                check(topics)
            wanted = [topic for role in roles for topic in topics.get(role, [])]
            if wanted:
                for _schema, channel, message, decoded in reader.iter_decoded_messages(
                        topics=wanted, log_time_order=True):
                    series[topic_role(channel.topic)].append((message.log_time, decoded))
    except ConveyorError:
        raise  # the caller's check
    except McapError as error:
        raise RecordReadError(f'{path}: not a readable MCAP file ({error})') from None
    except (OSError, EOFError, ValueError) as error:
        raise RecordReadError(f'{path}: cannot read the MCAP file ({error})') from None

    def scalars(role):
        items = series.get(role, [])
        return (np.array([t for t, _ in items], dtype=np.int64),
                np.array([m.data for _, m in items], dtype=float))
    states = [m for _, m in series.get(rf.TOPIC_JOINT_STATES, [])]
    applied_log_ns, applied = scalars(rf.TOPIC_VOLTAGE_APPLIED)
    return RecordedSeries(
        metadata=metadata, topics=topics, states=states,
        state_log_ns=np.array([t for t, _ in series.get(rf.TOPIC_JOINT_STATES, [])],
                              dtype=np.int64),
        state_stamp_ns=np.array([_stamp_ns(m) for m in states], dtype=np.int64),
        applied_log_ns=applied_log_ns, applied=applied,
        voltage_cmd=scalars(rf.TOPIC_VOLTAGE_CMD), setpoint=scalars(TOPIC_SETPOINT),
        io_delays=[v for _, m in series.get(rf.TOPIC_DIAGNOSTICS, []) for v in _io_delays(m)])
