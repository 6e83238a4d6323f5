"""One row per control period, put together from the interface's topics as an outside reader
receives them; the last minute in a ring buffer; rows as CSV.

The node publishes, in every period, ``voltage_applied`` and then ``joint_states`` (the state at
the end of the period, stamped). They are separate topics, so a reader pairs them: the applied
voltage of a state is the last ``voltage_applied`` the node sent before it (DDS source
timestamps, both from the node's one thread). ``voltage_cmd`` (whoever commands) and
``load_position_setpoint`` are held from their arrival to the next one.

Row columns (SI): ``time`` (s since the first state, from the node's stamps: simulated time on
the simulator), ``theta`` rad, ``omega`` rad/s, ``effort`` N m (K_m i_a), ``x_m`` m, ``v_m`` m/s,
``voltage_applied`` V (in the period that ended at this state), ``voltage_cmd`` V and
``setpoint`` m (NaN until one is seen).
"""
from __future__ import annotations

import collections
import math
import struct

import numpy as np

COLUMNS = ('time', 'theta', 'omega', 'effort', 'x_m', 'v_m', 'voltage_applied', 'voltage_cmd',
           'setpoint')
COL = {name: i for i, name in enumerate(COLUMNS)}
NAN = math.nan


def stamp_ns(message) -> int:
    stamp = message.header.stamp
    return stamp.sec * 1_000_000_000 + stamp.nanosec


# Serialized messages (CDR, as ``Tap(raw=True)`` takes them) read directly: rclpy's conversion
# to Python objects costs ~40 us per JointState here, this ~6 us, at 1000 states a second.
_U32 = {'<': struct.Struct('<I'), '>': struct.Struct('>I')}
_HEADER = {'<': struct.Struct('<iII'), '>': struct.Struct('>iII')}
_F64 = {'<': struct.Struct('<d'), '>': struct.Struct('>d')}


def parse_joint_state(data: bytes) -> tuple:
    """(stamp ns, names, positions, velocities, efforts) of a serialized JointState.

    CDR: a 4-byte encapsulation header (byte 1: 1 = little endian), then the fields, each
    aligned to its size counted from the end of that header."""
    e = '<' if data[1] & 1 else '>'
    u32 = _U32[e]
    sec, nanosec, length = _HEADER[e].unpack_from(data, 4)  # stamp, frame_id's length
    o = 16 + length
    o += -(o - 4) % 4
    count, = u32.unpack_from(data, o)
    o += 4
    names = []
    for _ in range(count):
        o += -(o - 4) % 4
        length, = u32.unpack_from(data, o)
        names.append(data[o + 4:o + 3 + length].decode())
        o += 4 + length
    arrays = []
    for _ in range(3):
        o += -(o - 4) % 4
        count, = u32.unpack_from(data, o)
        o += 4
        if count:
            o += -(o - 4) % 8
        arrays.append(struct.unpack_from(f'{e}{count}d', data, o))
        o += 8 * count
    return (sec * 1_000_000_000 + nanosec, tuple(names), *arrays)


def parse_float64(data: bytes) -> float:
    return _F64['<' if data[1] & 1 else '>'].unpack_from(data, 4)[0]


def joint_state_of(message) -> tuple:
    """The same tuple as ``parse_joint_state`` from a JointState message."""
    return (stamp_ns(message), tuple(message.name), message.position, message.velocity,
            message.effort)


class Assembler:
    """Turns batches of taken messages into rows (see the module's docstring)."""

    def __init__(self, motor_joint: str = 'motor', load_joint: str = 'load'):
        self.motor_joint, self.load_joint = motor_joint, load_joint
        self.origin_ns: int | None = None
        #: node clock minus this process's receive clock (ns), from the latest state
        self.clock_offset_ns = 0
        self.applied = self.command = self.setpoint = NAN
        self._applied = collections.deque()  # (source ns, volts) not yet paired
        self._commands = collections.deque()  # (receive ns, volts)
        self._setpoints = collections.deque()
        self._names = None
        self._index = (0, 1)
        self.states = 0  # rows made
        self.restarts = 0  # times the stamps went backwards: time starts from 0 again
        self._last_stamp = 0
        self.first_sequence = self.last_sequence = None  # joint_states publication numbers

    def feed_raw(self, joints, applied=(), commands=(), setpoints=()) -> np.ndarray:
        """Serialized messages as (bytes, info) pairs from ``Tap(raw=True).take``."""
        return self.feed([(parse_joint_state(d), i) for d, i in joints],
                         [(parse_float64(d), i) for d, i in applied],
                         [(parse_float64(d), i) for d, i in commands],
                         [(parse_float64(d), i) for d, i in setpoints])

    def feed(self, joints, applied=(), commands=(), setpoints=()) -> np.ndarray:
        """``joints``: (state, info) with ``state`` as ``parse_joint_state`` returns it; the
        others: (value, info); ``info`` as ``Tap.take`` gives it. Returns the new rows."""
        for value, info in applied:
            self._applied.append((info['source_timestamp'], value))
        for value, info in commands:
            if math.isfinite(value):  # the node rejects non-finite commands too
                self._commands.append((info['received_timestamp'], value))
        for value, info in setpoints:
            if math.isfinite(value):
                self._setpoints.append((info['received_timestamp'], value))
        rows = np.empty((len(joints), len(COLUMNS)))
        pending_applied, pending_commands = self._applied, self._commands
        pending_setpoints = self._setpoints
        k = 0
        for state, info in joints:
            sent, received = info['source_timestamp'], info['received_timestamp']
            while pending_applied and pending_applied[0][0] <= sent:
                self.applied = pending_applied.popleft()[1]
            if self.applied != self.applied:
                continue  # rows start with the first state whose applied voltage came too
            while pending_commands and pending_commands[0][0] <= received:
                self.command = pending_commands.popleft()[1]
            while pending_setpoints and pending_setpoints[0][0] <= received:
                self.setpoint = pending_setpoints.popleft()[1]
            stamp, names, position, velocity, effort = state
            if self.origin_ns is None or stamp < self._last_stamp:
                # first state, or the node started again (its clock from 0 with /clock)
                if self.origin_ns is not None:
                    self.restarts += 1
                self.origin_ns = stamp
            self._last_stamp = stamp
            self.clock_offset_ns = stamp - received
            if names != self._names:
                self._names = names
                self._index = (names.index(self.motor_joint) if self.motor_joint in names else 0,
                               names.index(self.load_joint) if self.load_joint in names else 1)
            m, ld = self._index
            n_p, n_v = len(position), len(velocity)
            rows[k] = ((stamp - self.origin_ns) * 1e-9, position[m] if n_p > m else NAN,
                       velocity[m] if n_v > m else NAN, effort[m] if len(effort) > m else NAN,
                       position[ld] if n_p > ld else NAN, velocity[ld] if n_v > ld else NAN,
                       self.applied, self.command, self.setpoint)
            k += 1
            sequence = info.get('publication_sequence_number')
            if sequence:
                if self.first_sequence is None:
                    self.first_sequence = sequence
                self.last_sequence = sequence
        # whatever arrived after the last state waits in the deques for the next batch
        self.states += k
        return rows[:k]

    def node_time_ns(self, received_ns: int) -> int:
        """A receive time of this process (ns) on the node's clock, by the latest state."""
        return received_ns + self.clock_offset_ns


class Ring:
    """The newest ``capacity`` rows, oldest overwritten first."""

    def __init__(self, capacity: int, width: int = len(COLUMNS)):
        self.data = np.full((capacity, width), NAN)
        self.capacity = capacity
        self.written = 0

    def extend(self, rows: np.ndarray) -> None:
        if not len(rows):
            return
        rows = rows[-self.capacity:]
        start = self.written % self.capacity
        first = min(len(rows), self.capacity - start)
        self.data[start:start + first] = rows[:first]
        self.data[:len(rows) - first] = rows[first:]
        self.written += len(rows)

    def rows(self) -> np.ndarray:
        """Every row held, oldest first (a copy)."""
        if self.written <= self.capacity:
            return self.data[:self.written].copy()
        start = self.written % self.capacity
        return np.concatenate([self.data[start:], self.data[:start]])

    def last(self, seconds: float) -> np.ndarray:
        rows = self.rows()
        if not len(rows):
            return rows
        return rows[rows[:, 0] >= rows[-1, 0] - seconds]

    def clear(self) -> None:
        self.written = 0


def csv_header(torque_constant: float | None) -> list[str]:
    """Names as ``conveyor_ros.twin.data`` reads them (``time``, ``voltage`` held to the next
    row, ``theta``, ``omega``, ``current``, ``x_m``, ``v_m``), plus what the operator wants."""
    return (['time', 'voltage', 'voltage_applied', 'voltage_cmd', 'theta', 'omega']
            + (['current'] if torque_constant else []) + ['torque', 'x_m', 'v_m', 'setpoint',
                                                          'stamp'])


def csv_comment(source: str, torque_constant: float | None) -> str:
    current = (f', current A (torque / K_m, K_m = {torque_constant:g} N m/A)'
               if torque_constant else '')
    return (f'# {source}; units: time s (from the first state), voltage V (applied from this '
            f'row to the next), voltage_applied V (in the period ending at this row), '
            f'voltage_cmd V (last command received), theta rad, omega rad/s{current}, '
            f'torque N m, x_m m, v_m m/s, setpoint m, stamp ns (node clock)\n')


def _cell(value: float) -> str:
    return '' if value != value else f'{value:.10g}'


class CsvWriter:
    """Writes rows as they come; one row is held back to know the voltage held after it."""

    def __init__(self, stream, origin_ns: int, torque_constant: float | None, source: str):
        self.stream = stream
        self.origin_ns = origin_ns
        self.km = torque_constant
        self.rows = 0
        self._held = None
        stream.write(csv_comment(source, torque_constant))
        stream.write(','.join(csv_header(torque_constant)) + '\n')

    def write(self, rows: np.ndarray) -> None:
        for row in rows:
            if self._held is not None:
                self._emit(self._held, row[COL['voltage_applied']])
            self._held = row

    def close(self) -> None:
        if self._held is not None:
            self._emit(self._held, self._held[COL['voltage_applied']])
            self._held = None
        self.stream.flush()

    def _emit(self, row, held_voltage: float) -> None:
        c = COL
        cells = [f'{row[c["time"]]:.9f}', _cell(held_voltage), _cell(row[c['voltage_applied']]),
                 _cell(row[c['voltage_cmd']]), _cell(row[c['theta']]), _cell(row[c['omega']])]
        if self.km:
            cells.append(_cell(row[c['effort']] / self.km))
        cells += [_cell(row[c['effort']]), _cell(row[c['x_m']]), _cell(row[c['v_m']]),
                  _cell(row[c['setpoint']]),
                  str(self.origin_ns + int(round(row[c['time']] * 1e9)))]
        self.stream.write(','.join(cells) + '\n')
        self.rows += 1


def rows_to_csv(rows: np.ndarray, origin_ns: int, torque_constant: float | None,
                source: str) -> str:
    import io
    stream = io.StringIO()
    writer = CsvWriter(stream, origin_ns, torque_constant, source)
    writer.write(rows)
    writer.close()
    return stream.getvalue()
