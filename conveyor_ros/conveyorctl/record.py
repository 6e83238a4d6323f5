"""``conveyorctl record``: the interface topics from outside, into MCAP or CSV.

The topics are read best effort (the node never waits for this reader) in batches (see
``client``), as serialized CDR: an MCAP gets the bytes as they came, in the layout of
``conveyor_ros.twin.record_format`` (rosbag2's: profile ``ros2``, ``ros2msg`` schemas, CDR
messages; ``joint_states`` logged at its header stamp and each ``voltage_applied`` at the stamp
of the state published with it, everything else at its arrival on the node's clock; metadata
``conveyor_ros`` with the node's parameters), so ``conveyor-model fit`` reads it as it reads the
nodes' own records. A CSV gets one row per state (``samples``).

Recording starts at the first state received and lasts ``duration`` seconds of wall time.
At the end: how many states arrived against how many the node published (DDS publication
sequence numbers) and against its cycles (``/diagnostics``), so what DDS dropped is visible.
"""
from __future__ import annotations

import math
import os
import struct
import sys
import time

from rclpy.serialization import deserialize_message

from ..twin import record_format as rf
from .client import TOPIC_TYPES, CtlError, Session, join, stopped_by_signal
from .samples import Assembler, CsvWriter

DEFAULT_TOPICS = ('joint_states', 'voltage_applied', 'voltage_cmd', 'load_position_setpoint',
                  '/diagnostics')
KNOWN_TOPICS = tuple(TOPIC_TYPES) + ('/diagnostics',)
CSV_TOPICS = ('joint_states', 'voltage_applied', 'voltage_cmd', 'load_position_setpoint')
BATCH_PERIOD = 0.02  # s between batches; the DDS history (DEPTH) holds 5 s at 1 kHz
DEPTH = 5000
SCHEMA_OF = {'joint_states': rf.JOINT_STATE, 'diagnostics': rf.DIAGNOSTIC_ARRAY}


def _short(topic: str) -> str:
    return topic.rstrip('/').split('/')[-1]


def check_topics(topics) -> tuple:
    topics = tuple(dict.fromkeys('/diagnostics' if t.strip('/') == 'diagnostics' else t
                                 for t in (topics or DEFAULT_TOPICS)))
    for topic in topics:
        if _short(topic) not in TOPIC_TYPES or (topic.startswith('/') and topic != '/diagnostics'):
            raise CtlError(f'cannot record {topic!r}: the interface topics are '
                           f'{", ".join(KNOWN_TOPICS)} (names relative to --ns)')
    for needed in ('joint_states', 'voltage_applied'):
        if needed not in topics:
            raise CtlError(f'--topics must include {needed} (the states and the voltage '
                           f'applied with them)')
    return topics


def stamp_of_cdr(data: bytes) -> int:
    """header.stamp (ns) of a serialized message that starts with a std_msgs/Header."""
    endian = '<' if data[1] & 1 else '>'  # CDR encapsulation: 0x0001 little-endian
    sec, nanosec = struct.unpack_from(endian + 'iI', data, 4)
    return sec * 1_000_000_000 + nanosec


class McapOut:
    """Raw CDR messages into an MCAP in the twin's record layout."""

    def __init__(self, path: str, ns: str, topics, metadata: dict, type_hashes: dict):
        from mcap.writer import Writer
        self.stream = open(path, 'wb')
        self.writer = Writer(self.stream)
        self.writer.start(profile='ros2', library='conveyorctl record')
        schemas = {}
        self.channels = {}
        for topic in topics:
            short = _short(topic)
            schema_name = SCHEMA_OF.get(short, rf.FLOAT64)
            if schema_name not in schemas:
                schemas[schema_name] = self.writer.register_schema(
                    name=schema_name, encoding='ros2msg',
                    data=rf.MSGDEFS[schema_name].encode())
            resolved = join(ns, topic)
            channel_metadata = {'offered_qos_profiles': '[]'}
            if type_hashes.get(resolved):
                channel_metadata['topic_type_hash'] = type_hashes[resolved]
            self.channels[topic] = self.writer.register_channel(
                topic=resolved, message_encoding='cdr', schema_id=schemas[schema_name],
                metadata=channel_metadata)
        self.writer.add_metadata(rf.METADATA_NAME, rf.encode_metadata(metadata))
        self._sequence = {}

    def write(self, topic: str, data: bytes, log_time: int) -> None:
        channel = self.channels[topic]
        sequence = self._sequence.get(channel, 0)
        self._sequence[channel] = sequence + 1
        self.writer.add_message(channel_id=channel, log_time=int(log_time), data=bytes(data),
                                publish_time=int(log_time), sequence=sequence)

    def close(self) -> None:
        self.writer.finish()
        self.stream.close()


class Recorder:
    def __init__(self, session: Session, topics, out_path: str):
        self.session = session
        self.topics = topics
        self.path = out_path
        self.format = 'csv' if out_path.lower().endswith('.csv') else 'mcap'
        self.target = session.target
        self.counts = {topic: 0 for topic in topics}
        self.first_stamp = self.last_stamp = None
        self.offset = None  # node clock - receive clock (ns), from the latest state
        self._pending_applied = []  # (source ns, bytes) waiting for the state they belong to
        self.diagnostics = []  # (receive ns, cycles) of the target
        self.state_receive_times = []
        self.sequences = [None, None]

    # ------------------------------------------------------------------ set-up
    def metadata(self) -> dict:
        session, target = self.session, self.target
        values = {}
        try:
            names = session.list_parameters(target)
            values = {k: v for k, v in session.get_parameters(target, names).items()
                      if v is not None}
        except CtlError as error:
            print(f'warning: no parameters from {target.fqn} ({error}); the file has no plant '
                  f'metadata', file=sys.stderr)
        values = {k: (list(v) if isinstance(v, (list, tuple)) or hasattr(v, 'tolist') else v)
                  for k, v in values.items()}
        if 'torque_constant' not in values and 'drive.torque_constant' in values:
            values['torque_constant'] = values['drive.torque_constant']
        values.update(format=rf.FORMAT, node=target.fqn, namespace=target.namespace,
                      backend=target.kind, recorded_by='conveyorctl record (from outside, best '
                      'effort)')
        return values

    def type_hashes(self) -> dict:
        hashes = {}
        for topic in self.topics:
            resolved = join(self.session.ns, topic)
            try:
                infos = self.session.node.get_publishers_info_by_topic(resolved)
            except Exception:  # noqa: BLE001 - optional
                continue
            for info in infos:
                hashes[resolved] = str(info.topic_type_hash)
        return hashes

    # ------------------------------------------------------------------ the run
    def run(self, duration: float, wait: float, progress=sys.stderr) -> str:
        session = self.session
        metadata = self.metadata()
        tap = session.tap(self.topics, depth=DEPTH, raw=True)
        km = metadata.get('torque_constant')
        km = float(km) if isinstance(km, (int, float)) and km > 0 else None
        # the first state starts the recording
        deadline = time.monotonic() + wait
        first = []
        while not first:
            if time.monotonic() > deadline:
                raise CtlError(f'no joint_states from {self.target.fqn} within {wait:g} s '
                               f'(paused, or publishing somewhere else?)')
            time.sleep(BATCH_PERIOD)
            first = tap.take('joint_states')
        for topic in self.topics:  # what came before is not part of the run
            tap.take(topic)
        directory = os.path.dirname(os.path.abspath(self.path))
        os.makedirs(directory, exist_ok=True)
        out = csv_out = stream = None
        assembler = Assembler(*self._joint_names(metadata))
        if self.format == 'mcap':
            out = McapOut(self.path, session.ns, self.topics, metadata, self.type_hashes())
        else:
            stream = open(self.path, 'w', newline='')
        start = time.monotonic()
        stopped_early = False
        try:
            batch = {}
            while True:
                self._process(batch, out, assembler)
                if csv_out is None and stream is not None and assembler.origin_ns is not None:
                    csv_out = CsvWriter(stream, assembler.origin_ns, km,
                                        f'conveyorctl record {self.target.fqn}')
                if csv_out is not None:
                    csv_out.write(self._rows)
                now = time.monotonic()
                self._progress(progress, now - start, duration)
                if now - start >= duration:
                    break
                time.sleep(BATCH_PERIOD)
                # applied before states: a state's voltage is published before it
                batch = {topic: tap.take(topic) for topic in sorted(
                    self.topics, key=lambda t: t != 'voltage_applied')}
        except Exception as error:  # a signal inside rclpy's C++ arrives as another exception
            if not stopped_by_signal(error):
                raise
            stopped_early = True
        except KeyboardInterrupt:
            stopped_early = True
        finally:
            if out is not None:
                out.close()
            if csv_out is not None:
                csv_out.close()
            if stream is not None:
                stream.close()
            if progress.isatty():
                progress.write('\n')
        return self.summary(time.monotonic() - start, stopped_early)

    def _joint_names(self, metadata):
        return (str(metadata.get('motor_joint_name', rf.DEFAULT_MOTOR_JOINT)),
                str(metadata.get('load_joint_name', rf.DEFAULT_LOAD_JOINT)))

    def _process(self, batch: dict, out: McapOut | None, assembler: Assembler) -> None:
        applied = batch.get('voltage_applied', [])
        joints = batch.get('joint_states', [])
        if self.first_stamp is None:
            # the run starts with a state whose applied voltage is in it too
            first_applied = min((info['source_timestamp'] for _, info in applied), default=None)
            joints = [] if first_applied is None else [
                (d, i) for d, i in joints if i['source_timestamp'] >= first_applied]
            if not joints:
                applied = []
        self._pending_applied.extend((info['source_timestamp'], data) for data, info in applied)
        self.counts['voltage_applied'] += len(applied)
        pending = self._pending_applied
        used = 0
        for data, info in joints:
            stamp = stamp_of_cdr(data)
            self.offset = stamp - info['received_timestamp']
            if self.first_stamp is None:
                self.first_stamp = stamp
            self.last_stamp = stamp
            self.state_receive_times.append(info['received_timestamp'])
            sequence = info.get('publication_sequence_number')
            if sequence:
                self.sequences = [self.sequences[0] or sequence, sequence]
            if out is not None:
                # the voltage applied in this state's period (and any whose state was lost)
                while used < len(pending) and pending[used][0] <= info['source_timestamp']:
                    out.write('voltage_applied', pending[used][1], stamp)
                    used += 1
                out.write('joint_states', data, stamp)
        if out is not None:
            del pending[:used]
        else:
            pending.clear()
        self.counts['joint_states'] += len(joints)
        for topic, items in batch.items():
            if topic in ('joint_states', 'voltage_applied') or self.first_stamp is None:
                continue
            self.counts[topic] += len(items)
            for data, info in items:
                arrival = info['received_timestamp'] + (self.offset or 0)
                if out is not None:
                    out.write(topic, data, arrival)
                if _short(topic) == 'diagnostics':
                    self._diagnostics(data, info)
        self._rows = assembler.feed_raw(
            joints, applied, batch.get('voltage_cmd', []),
            batch.get('load_position_setpoint', [])) if out is None else []

    def _diagnostics(self, data: bytes, info: dict) -> None:
        array = deserialize_message(data, TOPIC_TYPES['diagnostics'])
        for status in array.status:
            if self.target.owns(status):
                for kv in status.values:
                    if kv.key == 'cycles':
                        self.diagnostics.append((info['received_timestamp'], int(kv.value)))

    @staticmethod
    def _progress(stream, elapsed: float, duration: float) -> None:
        if not stream.isatty():
            return
        width = 30
        done = min(1.0, elapsed / duration) if duration > 0 else 1.0
        bar = '#' * int(done * width) + '-' * (width - int(done * width))
        stream.write(f'\rrecording [{bar}] {min(elapsed, duration):5.1f}/{duration:g} s')
        stream.flush()

    def summary(self, elapsed: float, stopped_early: bool) -> str:
        states = self.counts['joint_states']
        span = ((self.last_stamp - self.first_stamp) * 1e-9
                if self.first_stamp is not None else 0.0)
        parts = [f'recorded {span:.2f} s of {self.target.fqn} ({self.target.kind}) to '
                 f'{self.path}' + (' (stopped early)' if stopped_early else '')]
        first, last = self.sequences
        if first is not None:
            published = last - first + 1
            lost = published - states
            parts.append(f'{states} joint_states received of {published} published '
                         f'({lost} lost{" by DDS, best effort" if lost else ""})')
        else:
            parts.append(f'{states} joint_states received')
        if len(self.diagnostics) >= 2:
            (t0, c0), (t1, c1) = self.diagnostics[0], self.diagnostics[-1]
            between = sum(1 for t in self.state_receive_times if t0 < t <= t1)
            parts.append(f'node cycles {c1 - c0} between its first and last diagnostics '
                         f'({(t1 - t0) * 1e-9:.1f} s), {between} states received in that time')
        else:
            parts.append('node cycles: fewer than 2 diagnostics while recording (record longer '
                         'than diagnostics_period to compare)')
        others = [f'{self.counts[t]} {t}' for t in self.topics if t != 'joint_states']
        parts.append(', '.join(others))
        return '; '.join(parts)


def record(session: Session, duration: float, out_path: str, topics=None,
           wait: float = 10.0) -> str:
    if not (duration > 0 and math.isfinite(duration)):
        raise CtlError(f'--duration {duration!r} must be a positive number of seconds')
    lower = out_path.lower()
    if not (lower.endswith('.mcap') or lower.endswith('.csv')):
        raise CtlError(f'--out {out_path!r}: the file name must end in .mcap or .csv')
    topics = check_topics(topics)
    if lower.endswith('.csv'):
        topics = tuple(t for t in topics if t in CSV_TOPICS)
    return Recorder(session, topics, out_path).run(duration, wait)
