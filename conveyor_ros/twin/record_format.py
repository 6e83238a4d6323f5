"""The MCAP record of a conveyor run: layout, schemas, metadata, and a writer (no ROS needed).

Shared by everything that writes or reads a record: the nodes' recorder (``record_file``) writes
through ``RecordWriter``, the tests write synthetic records with ``write_arrays``, and
``twin.record_reader`` reads them (for ``twin.data`` and ``conveyorctl plot``). The file is what
rosbag2 writes (profile ``ros2``, ``ros2msg`` schemas, CDR messages), so ``ros2 bag
info``/``play``, Foxglove and PlotJuggler open it.

Topics (recorded under their resolved names, e.g. ``/joint_states`` or ``/cia402/joint_states``;
a reader matches the last name component)::

    voltage_cmd      std_msgs/msg/Float64          as received; log time = its arrival
    voltage_applied  std_msgs/msg/Float64          the voltage the plant got in a period
    joint_states     sensor_msgs/msg/JointState    the state published in the same period
    /diagnostics     diagnostic_msgs/msg/DiagnosticArray

Timing convention (one control period k): the voltage ``voltage_applied[k]`` is held during the
period that ends at ``joint_states[k]``'s header stamp, and both messages carry that stamp as
their log time (Float64 has no header, so the log time pairs them). joint_states has joint
``motor_joint_name`` (position theta rad, velocity omega rad/s, effort K_m i_a N m) and joint
``load_joint_name`` (position x_m m, velocity v_m m/s, effort NaN: no sensor). All times are
integer nanoseconds on the node's clock.

Metadata record ``conveyor_ros`` (MCAP metadata values are strings: numbers and lists as JSON,
strings as they are): ``format``, ``node``, ``model``, ``sections``, every Table 1 value,
``rate_hz``, ``integration_step``, ``motor_joint_name``, ``load_joint_name``, and whatever else
the node has (initial state, sensor realism, ...). A file says what produced it.
"""
from __future__ import annotations

import dataclasses
import json
import math
from typing import Any, Iterable, Mapping

from ..plant.parameters import PlantParameters

FORMAT = 'conveyor_ros.record/1'
METADATA_NAME = 'conveyor_ros'

TOPIC_VOLTAGE_CMD = 'voltage_cmd'
TOPIC_VOLTAGE_APPLIED = 'voltage_applied'
TOPIC_JOINT_STATES = 'joint_states'
TOPIC_DIAGNOSTICS = '/diagnostics'

FLOAT64 = 'std_msgs/msg/Float64'
JOINT_STATE = 'sensor_msgs/msg/JointState'
DIAGNOSTIC_ARRAY = 'diagnostic_msgs/msg/DiagnosticArray'

TOPIC_TYPES = {TOPIC_VOLTAGE_CMD: FLOAT64, TOPIC_VOLTAGE_APPLIED: FLOAT64,
               TOPIC_JOINT_STATES: JOINT_STATE, TOPIC_DIAGNOSTICS: DIAGNOSTIC_ARRAY}

#: Table 1 names, as config/conveyor.yaml and the nodes' parameters spell them.
TABLE1 = tuple(f.name for f in dataclasses.fields(PlantParameters) if f.name != 'sections')
#: keys a record's metadata must have for the fit to know what produced it
REQUIRED_METADATA = ('format', 'model', 'sections', *TABLE1, 'rate_hz', 'motor_joint_name',
                     'load_joint_name')
STRING_KEYS = ('format', 'node', 'model', 'motor_joint_name', 'load_joint_name', 'backend',
               'namespace')
DEFAULT_MOTOR_JOINT = 'motor'
DEFAULT_LOAD_JOINT = 'load'

# The ROS 2 message definitions in the concatenated form rosbag2 writes into its schemas: the
# type's own .msg text, then every type it uses after a line of '=' and a "MSG: pkg/Type" line.
_TIME = 'int32 sec\nuint32 nanosec\n'
_HEADER = 'builtin_interfaces/Time stamp\nstring frame_id\n'
_STATUS = ('byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\nbyte level\nstring name\n'
           'string message\nstring hardware_id\nKeyValue[] values\n')
_KEY_VALUE = 'string key\nstring value\n'
_SEPARATOR = '=' * 80


def _concatenate(own: str, *dependencies: tuple[str, str]) -> str:
    parts = [own]
    for name, text in dependencies:
        parts.append(f'{_SEPARATOR}\nMSG: {name}\n{text}')
    return '\n'.join(part.rstrip('\n') for part in parts) + '\n'


MSGDEFS = {
    FLOAT64: 'float64 data\n',
    JOINT_STATE: _concatenate(
        'std_msgs/Header header\n\nstring[] name\nfloat64[] position\nfloat64[] velocity\n'
        'float64[] effort\n',
        ('std_msgs/Header', _HEADER), ('builtin_interfaces/Time', _TIME)),
    DIAGNOSTIC_ARRAY: _concatenate(
        'std_msgs/Header header\nDiagnosticStatus[] status\n',
        ('std_msgs/Header', _HEADER), ('builtin_interfaces/Time', _TIME),
        ('diagnostic_msgs/DiagnosticStatus', _STATUS), ('diagnostic_msgs/KeyValue', _KEY_VALUE)),
}


def topic_role(topic: str) -> str | None:
    """Which of the four topics a recorded (resolved) topic name is, or None."""
    last = topic.rstrip('/').split('/')[-1]
    if last == 'diagnostics':
        return TOPIC_DIAGNOSTICS
    return last if last in (TOPIC_VOLTAGE_CMD, TOPIC_VOLTAGE_APPLIED, TOPIC_JOINT_STATES) else None


def encode_metadata(values: Mapping[str, Any]) -> dict[str, str]:
    """MCAP metadata values are strings: strings stay, everything else becomes JSON."""
    out = {}
    for key, value in values.items():
        if isinstance(value, str):
            out[key] = value
        elif isinstance(value, float) and not math.isfinite(value):
            out[key] = repr(value)  # 'nan', 'inf' (JSON has no such numbers)
        else:
            out[key] = json.dumps(value)
    return out


def decode_metadata(values: Mapping[str, str]) -> dict[str, Any]:
    out = {}
    for key, text in values.items():
        if key in STRING_KEYS:
            out[key] = text
            continue
        try:
            out[key] = json.loads(text)
        except ValueError:
            try:
                out[key] = float(text)  # 'nan', 'inf'
            except ValueError:
                out[key] = text
    return out


def plant_metadata(params: PlantParameters, model: str, rate_hz: float,
                   integration_step: float, node: str = 'conveyor_simulator',
                   motor_joint_name: str = DEFAULT_MOTOR_JOINT,
                   load_joint_name: str = DEFAULT_LOAD_JOINT, **extra) -> dict[str, Any]:
    """The metadata a record needs (``extra``: any further node parameters to keep)."""
    values = {'format': FORMAT, 'node': node, 'model': model, 'sections': params.sections}
    values.update({name: getattr(params, name) for name in TABLE1})
    values.update(rate_hz=float(rate_hz), integration_step=float(integration_step),
                  motor_joint_name=motor_joint_name, load_joint_name=load_joint_name)
    values.update(extra)
    return values


def _time_msg(stamp_ns: int) -> dict:
    return {'sec': int(stamp_ns // 10**9), 'nanosec': int(stamp_ns % 10**9)}


class RecordWriter:
    """Writes one record: metadata first, then messages in the layout above.

    Not thread-safe: one writer thread owns it (the recorder's), the control loop never does.
    """

    def __init__(self, output, metadata: Mapping[str, Any], namespace: str = '',
                 chunk_size: int = 256 * 1024):
        from mcap_ros2.writer import Writer
        self._writer = Writer(output, chunk_size=chunk_size)
        self._schemas = {name: self._writer.register_msgdef(name, text)
                         for name, text in MSGDEFS.items()}
        prefix = '/' + namespace.strip('/') if namespace.strip('/') else ''
        self.topics = {role: (role if role.startswith('/') else f'{prefix}/{role}')
                       for role in TOPIC_TYPES}
        values = dict(metadata)
        values.setdefault('format', FORMAT)
        self.motor_joint = str(values.get('motor_joint_name', DEFAULT_MOTOR_JOINT))
        self.load_joint = str(values.get('load_joint_name', DEFAULT_LOAD_JOINT))
        self._writer.add_metadata(METADATA_NAME, encode_metadata(values))
        self.periods = 0
        self._closed = False

    def _write(self, role: str, message: dict, log_time: int) -> None:
        self._writer.write_message(self.topics[role], self._schemas[TOPIC_TYPES[role]], message,
                                   log_time=int(log_time), publish_time=int(log_time))

    def write_period(self, stamp_ns: int, applied: float, theta: float, omega: float,
                     motor_effort: float, x_m: float, v_m: float,
                     load_effort: float = math.nan, log_ns: int | None = None) -> None:
        """One control period: the applied voltage and the state published with it.

        ``stamp_ns``: the state's header stamp (when it was measured); ``log_ns``: the period's
        time, both messages' log time (default: the stamp, as in simulation)."""
        log_ns = stamp_ns if log_ns is None else log_ns
        self._write(TOPIC_VOLTAGE_APPLIED, {'data': float(applied)}, log_ns)
        self._write(TOPIC_JOINT_STATES, {
            'header': {'stamp': _time_msg(stamp_ns), 'frame_id': ''},
            'name': [self.motor_joint, self.load_joint],
            'position': [float(theta), float(x_m)], 'velocity': [float(omega), float(v_m)],
            'effort': [float(motor_effort), float(load_effort)]}, log_ns)
        self.periods += 1

    def write_command(self, arrival_ns: int, voltage: float) -> None:
        """A voltage_cmd as received (its value before limits), at its arrival time."""
        self._write(TOPIC_VOLTAGE_CMD, {'data': float(voltage)}, arrival_ns)

    def write_diagnostics(self, stamp_ns: int, statuses: Iterable[Mapping[str, Any]]) -> None:
        """statuses: mappings with level (0..3), name, message, hardware_id, values (a dict)."""
        self._write(TOPIC_DIAGNOSTICS, {
            'header': {'stamp': _time_msg(stamp_ns), 'frame_id': ''},
            'status': [{'level': int(s.get('level', 0)), 'name': str(s.get('name', '')),
                        'message': str(s.get('message', '')),
                        'hardware_id': str(s.get('hardware_id', '')),
                        'values': [{'key': str(k), 'value': str(v)}
                                   for k, v in dict(s.get('values', {})).items()]}
                       for s in statuses]}, stamp_ns)

    def close(self) -> None:
        """Writes the summary and index (the file is then complete)."""
        if not self._closed:
            self._closed = True
            self._writer.finish()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def write_arrays(path, stamps_ns, applied, theta, omega, motor_effort, x_m, v_m,
                 metadata: Mapping[str, Any], commands: Iterable[tuple[int, float]] = (),
                 diagnostics_every: int = 0, namespace: str = '') -> None:
    """A whole record from arrays (what a node's recorder writes period by period).

    Sample k: ``applied[k]`` was held during the period ending at ``stamps_ns[k]``, the state
    is the one measured then. ``commands``: (arrival_ns, volts) pairs. ``diagnostics_every``:
    a small /diagnostics message every that many periods (0: none).
    """
    commands = sorted(commands)
    with open(path, 'wb') as stream, RecordWriter(stream, metadata, namespace) as writer:
        c = 0
        for k in range(len(stamps_ns)):
            stamp = int(stamps_ns[k])
            while c < len(commands) and commands[c][0] <= stamp:
                writer.write_command(*commands[c])
                c += 1
            writer.write_period(stamp, applied[k], theta[k], omega[k], motor_effort[k], x_m[k],
                                v_m[k])
            if diagnostics_every and (k + 1) % diagnostics_every == 0:
                writer.write_diagnostics(stamp, [{'name': 'conveyor_ros: record', 'level': 0,
                                                  'message': 'synthetic record',
                                                  'values': {'periods': k + 1}}])
        for arrival, volts in commands[c:]:
            writer.write_command(arrival, volts)
