"""A recorded run as arrays: from an MCAP record (``record_format``) or a CSV a user logged.

``Record`` holds, per sample k: ``time[k]`` (s from the first sample), ``voltage[k]`` (V held
from sample k to sample k + 1) and the measured signals present, of ``theta`` (rad), ``omega``
(rad/s), ``current`` (A) and ``x_m`` (m); ``v_m`` (m/s) when recorded, for the initial state.

- MCAP (read by ``record_reader``): ``joint_states`` gives the samples (header stamps) and
  the signals (joints matched by name, from the metadata's ``motor_joint_name``/
  ``load_joint_name`` or ``motor``/``load``;
  current = motor effort / torque_constant, absent when the effort is NaN). The voltage held
  *after* sample k is the ``voltage_applied`` of period k + 1 (a period's applied voltage leads
  to the state published with it). The metadata says which plant produced the file.
  With ``encoder_resolution`` in the metadata, theta is moved to the middle of its count
  (``center_quantization``).
- CSV: a header row naming the columns ``time,voltage`` and any of ``theta, omega, current
  (or i_a), x_m, v_m``, with or without a unit (``theta [rad]``; other columns are ignored),
  or no header and the columns ``time,voltage,theta[,omega][,current][,x_m]`` in that order.
  The voltage of a row is held until the next row, as ``conveyor-model simulate --input csv``
  holds it.

Every problem is a ``DataError`` with a one-line message naming the file and the problem.
"""
from __future__ import annotations

import csv
import dataclasses
import math
import os

import numpy as np

from ..errors import ConveyorError
from . import record_format as rf
from .record_reader import MCAP_MAGIC, RecordReadError, read_mcap

SIGNALS = ('theta', 'omega', 'current', 'x_m')
UNITS = {'theta': 'rad', 'omega': 'rad/s', 'current': 'A', 'x_m': 'm', 'v_m': 'm/s',
         'voltage': 'V'}
LABELS = {'theta': 'motor angle theta', 'omega': 'motor velocity omega',
          'current': 'armature current i_a', 'x_m': 'load position x_m',
          'voltage': 'voltage V'}
CSV_ALIASES = {'i_a': 'current', 'v': 'voltage', 't': 'time'}


class DataError(ConveyorError, ValueError):
    """A record cannot be used; the message is one line."""


@dataclasses.dataclass
class Record:
    source: str
    time: np.ndarray  # (K,) s, from 0, strictly increasing
    voltage: np.ndarray  # (K,) V held from each sample to the next
    signals: dict  # name -> (K,) measured values, for the names of SIGNALS present
    v_m: np.ndarray | None = None  # (K,) m/s when recorded (initial state only)
    metadata: dict = dataclasses.field(default_factory=dict)  # the record's metadata, decoded
    #: (start, end) s of ``time``: stalls of the recording driver, where what the drive did
    #: is not in the record (``pieces`` leaves them out)
    stalls: list = dataclasses.field(default_factory=list)

    @property
    def duration(self) -> float:
        return float(self.time[-1] - self.time[0])

    @property
    def samples(self) -> int:
        return len(self.time)

    def describe(self) -> str:
        return (f'{os.path.basename(self.source)}: {self.samples} samples over '
                f'{self.duration:.3f} s, signals {", ".join(self.signals)}')

    def period(self) -> float:
        """Median sample interval, s."""
        return float(np.median(np.diff(self.time)))


def recorded_delay(record: Record) -> int:
    """Periods by which a record's voltage already lags the commands that answer its states:
    the io delay its node measured while recording (its diagnostics, in the file; both nodes
    record each state with the voltage of the period that ended at it, so a command answering
    a state shows in the voltage this many periods later: the simulator's actuation_delay, the
    driver's SYNC and bus timing); else the simulator's ``actuation_delay`` (its metadata, the
    node's parameters); a CSV says nothing of it (0)."""
    value = record.metadata.get('io_delay', -1)
    if isinstance(value, (int, float)) and not isinstance(value, bool) and value >= 0:
        return int(round(value))
    value = record.metadata.get('actuation_delay', 0)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
        return 0
    return int(round(value))


#: a gap in a drive record's samples longer than this many periods, and than ``STALL_MIN``
#: s, is a stall of the driver (its loop, or the machine), not jitter. Gaps of 20-35 ms at
#: 200 Hz, a quarter of the periods skipped, came on a machine at a load of 11 and the fit was
#: as good as on a quiet one: interpolated over, the drive held its voltage
STALL_PERIODS = 20
STALL_MIN = 0.100
#: periods after a stall's last late sample that are left out too: the drive's next answers
#: may still carry the stall (a state sampled before it, an emulated drive's catch-up step)
STALL_SETTLE = 3
#: s: a piece between stalls shorter than this is left out (its start state, unknown in
#: part, would cost more than its few samples tell)
MIN_PIECE = 0.5


def pieces(record: Record, min_duration: float = MIN_PIECE) -> list[Record]:
    """The record without its stalls: the parts between them, each a record from its own
    start (time from 0 again; the fit and ``validate`` take each from its measured state).
    Over a stall the drive did what the record cannot say: held the voltage, or its
    watchdog stopped it part way, or (an emulated drive in the stalled process) it stood
    still and caught up at once. Interpolated across, a stall of a loaded CI run's rig
    bent the fit to a 20 ms delay and missed theta by 14 % where the plant's own
    parameters replay the rest of the record to 0.1 %. Parts shorter than ``min_duration``
    s are left out; none left is a ``DataError``."""
    if not record.stalls:
        return [record]
    keep = np.ones(record.samples, dtype=bool)
    for start, end in record.stalls:
        keep &= ~((record.time > start) & (record.time < end))
    edges = np.flatnonzero(np.diff(np.concatenate(([0], keep.view(np.int8), [0]))))
    out = []
    for first, stop in zip(edges[::2], edges[1::2]):
        if record.time[stop - 1] - record.time[first] < min_duration:
            continue
        part = slice(first, stop)
        out.append(dataclasses.replace(
            record, time=record.time[part] - record.time[first], voltage=record.voltage[part],
            signals={k: v[part] for k, v in record.signals.items()},
            v_m=None if record.v_m is None else record.v_m[part], stalls=[],
            source=f'{record.source} [{record.time[first]:.2f}-{record.time[stop - 1]:.2f} s]'))
    if not out:
        raise DataError(f'{record.source}: no part of at least {min_duration:g} s between its '
                        f'{len(record.stalls)} stall(s) of the recording driver '
                        f'({describe_stalls(record)}): record it again')
    return out


def describe_stalls(record: Record) -> str:
    return ', '.join(f'{end - start:.3f} s at {start:.2f} s' for start, end in record.stalls)


def load(path: str, torque_constant: float | None = None) -> Record:
    """An MCAP or CSV record (by content, not by name). ``torque_constant`` (N m/A) converts an
    MCAP's effort to current when the file's metadata lacks it."""
    try:
        with open(path, 'rb') as stream:
            head = stream.read(5)
    except OSError as error:
        raise DataError(f'cannot read {path!r}: {error.strerror}') from None
    record = (_load_mcap(path, torque_constant) if head == MCAP_MAGIC else _load_csv(path))
    _check(record)
    return center_quantization(record)


def center_quantization(record: Record) -> Record:
    """An encoder reports the count the angle is in (floor), so its reading is on average
    half a count low; with the resolution in the metadata, theta is moved to the middle of
    its count. Left alone, that constant offset would be fitted by bending the parameters."""
    counts = record.metadata.get('encoder_resolution') or 0
    if 'theta' in record.signals and isinstance(counts, (int, float)) and counts > 0:
        record.signals = dict(record.signals)
        record.signals['theta'] = record.signals['theta'] + math.pi / counts
        record.metadata = dict(record.metadata, theta_centered=True)
    return record


def _check(record: Record) -> None:
    name = record.source
    if record.samples < 3:
        raise DataError(f'{name}: {record.samples} samples: a fit needs at least 3')
    if not record.signals:
        raise DataError(f'{name}: no measured signal: needs at least one of {", ".join(SIGNALS)}')
    steps = np.diff(record.time)
    bad = np.nonzero(~(steps > 0))[0]
    if bad.size:
        k = int(bad[0]) + 1
        raise DataError(f'{name}: time is not increasing at sample {k} '
                        f'({record.time[k]:.9g} s after {record.time[k - 1]:.9g} s)')
    for label, values in [('time', record.time), ('voltage', record.voltage),
                          *record.signals.items()]:
        bad = np.nonzero(~np.isfinite(values))[0]
        if bad.size:
            k = int(bad[0])
            raise DataError(f'{name}: {label} is NaN or infinite at sample {k} '
                            f'(t = {record.time[k]:.9g} s; {bad.size} such samples)')


# ------------------------------------------------------------------ CSV
def _load_csv(path: str) -> Record:
    try:
        with open(path, newline='', encoding='utf-8') as stream:
            rows = [row for row in csv.reader(stream)
                    if row and not row[0].strip().startswith('#')]
    except (OSError, UnicodeDecodeError) as error:
        reason = getattr(error, 'strerror', None) or 'not a text file'
        raise DataError(f'cannot read {path!r}: {reason}') from None
    if not rows:
        raise DataError(f'{path}: no rows')
    # names as they are, or with their unit as conveyor-model simulate writes: "theta [rad]"
    header = [c.split('[')[0].strip().lower() for c in rows[0]]
    if _is_number(header[0]):
        positional = ['time', 'voltage', 'theta', 'omega', 'current', 'x_m']
        if not 3 <= len(header) <= len(positional):
            raise DataError(f'{path}: {len(header)} columns without a header: expected '
                            f'time,voltage,theta[,omega][,current][,x_m] or a header row')
        columns, body, first_line = positional[:len(header)], rows, 1
    else:
        columns = [CSV_ALIASES.get(c, c) for c in header]
        body, first_line = rows[1:], 2
        missing = [c for c in ('time', 'voltage') if c not in columns]
        if missing:
            raise DataError(f'{path}: no {" or ".join(missing)} column '
                            f'(header: {",".join(header)})')
        if not any(s in columns for s in SIGNALS):
            raise DataError(f'{path}: no measured signal column: needs at least one of '
                            f'{", ".join(SIGNALS)} (header: {",".join(header)})')
    wanted = {c: i for i, c in reversed(list(enumerate(columns)))
              if c in ('time', 'voltage', 'v_m', *SIGNALS)}
    values = np.full((len(body), len(wanted)), np.nan)
    for r, row in enumerate(body):
        for j, (column, i) in enumerate(wanted.items()):
            try:
                values[r, j] = float(row[i])
            except IndexError:
                raise DataError(f'{path}:{r + first_line}: {len(row)} columns, expected '
                                f'{len(columns)}') from None
            except ValueError:
                raise DataError(f'{path}:{r + first_line}: {column} {row[i]!r} is not a '
                                f'number') from None
    if not len(body):
        raise DataError(f'{path}: no data rows')
    data = {c: values[:, j] for j, c in enumerate(wanted)}
    bad = np.nonzero(~np.all(np.isfinite(values), axis=1))[0]
    if bad.size:
        raise DataError(f'{path}:{int(bad[0]) + first_line}: NaN or infinite value '
                        f'({bad.size} such rows)')
    return Record(source=path, time=data['time'] - data['time'][0], voltage=data['voltage'],
                  signals={s: data[s] for s in SIGNALS if s in data}, v_m=data.get('v_m'))


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


# ------------------------------------------------------------------ MCAP
def _check_topics(path: str, topics: dict) -> None:
    """One conveyor per file, and the two topics the fit needs."""
    for role, names in topics.items():
        if role in rf.TOPIC_TYPES and len(names) > 1:
            raise DataError(f'{path}: several {role} topics ({", ".join(names)}): '
                            f'record one conveyor per file')
    for role in (rf.TOPIC_JOINT_STATES, rf.TOPIC_VOLTAGE_APPLIED):
        if role not in topics:
            raise DataError(f'{path}: no {role} topic: the fit needs '
                            f'{rf.TOPIC_JOINT_STATES} and {rf.TOPIC_VOLTAGE_APPLIED}')


def _load_mcap(path: str, torque_constant: float | None) -> Record:
    try:
        raw = read_mcap(path, (rf.TOPIC_JOINT_STATES, rf.TOPIC_VOLTAGE_APPLIED,
                               rf.TOPIC_DIAGNOSTICS),
                        check=lambda topics: _check_topics(path, topics))
    except RecordReadError as error:
        raise DataError(str(error)) from None
    states, metadata = raw.states, raw.metadata
    if not states or not len(raw.applied):
        raise DataError(f'{path}: {len(states)} {rf.TOPIC_JOINT_STATES} and {len(raw.applied)} '
                        f'{rf.TOPIC_VOLTAGE_APPLIED} messages: needs both')
    if raw.io_delays:  # what the node measured while it recorded (its median)
        metadata = dict(metadata, io_delay=int(np.median(raw.io_delays)))
    motor = str(metadata.get('motor_joint_name', rf.DEFAULT_MOTOR_JOINT))
    load_joint = str(metadata.get('load_joint_name', rf.DEFAULT_LOAD_JOINT))
    # the simulator's Table 1 value, or the driver's drive.torque_constant (its effort = K_m i_a)
    km = metadata.get('torque_constant', metadata.get('drive.torque_constant', torque_constant))
    stamps, logs = raw.state_stamp_ns, raw.state_log_ns
    columns = {name: np.full(len(states), np.nan) for name in
               ('theta', 'omega', 'effort', 'x_m', 'v_m')}
    has = {'motor': False, 'load': False}
    for k, msg in enumerate(states):
        names = list(msg.name)
        for joint, fields in ((motor, ('theta', 'omega', 'effort')), (load_joint, ('x_m', 'v_m'))):
            if joint not in names:
                continue
            has['motor' if joint == motor else 'load'] = True
            i = names.index(joint)
            for array, name in zip((msg.position, msg.velocity, msg.effort), fields):
                if i < len(array):
                    columns[name][k] = array[i]
    if not has['motor'] and not has['load']:
        raise DataError(f'{path}: {rf.TOPIC_JOINT_STATES} has neither joint {motor!r} nor '
                        f'{load_joint!r} (names: {", ".join(states[0].name)})')
    # One sample per control period. A simulator stamps its state with the period's time, so
    # stamps and log times agree. A drive stamps each state with the time its values were
    # sampled (the SYNC it answers, or its frame's arrival: feedback every few periods, at its
    # own times), and its voltage_applied, logged with the state, is the voltage of the period
    # that ended at that sample (the timing contract, docs/interface.md): there the signals
    # are interpolated from their sample times onto a grid at the rate, and the voltage over
    # (sample j-1, sample j] is the one logged with sample j (after a stall: see below).
    applied_times, applied_values = raw.applied_log_ns, raw.applied
    # the voltage logged with each state: the latest voltage_applied logged up to its log time
    # (the recorder logs both with the period's time)
    index = np.searchsorted(applied_times, logs, side='right') - 1
    if index[0] < 0:
        raise DataError(f'{path}: no {rf.TOPIC_VOLTAGE_APPLIED} at or before the first '
                        f'{rf.TOPIC_JOINT_STATES} stamp')
    with_state = applied_values[index]
    if np.any(stamps != logs):
        first = np.concatenate(([True], np.diff(stamps) > 0))  # each sample once
        measured = stamps[first]
        if len(measured) < 2 or np.any(np.diff(measured) <= 0):
            raise DataError(f'{path}: {rf.TOPIC_JOINT_STATES} stamps go back in time')
        # the loop's periods jitter (and a stall skips some): one uniform grid at the rate
        rate = metadata.get('rate_hz')
        period_ns = int(round(1e9 / rate)) if isinstance(rate, (int, float)) and rate > 0 \
            else int(np.median(np.diff(logs)))
        grid = np.arange(measured[0], measured[-1] + 1, period_ns, dtype=np.int64)
        for name, column in columns.items():
            values = column[first]
            columns[name] = (np.interp(grid, measured, values) if np.all(np.isfinite(values))
                             else np.full(len(grid), np.nan))
        # a grid time in (sample j-1, sample j]: the period ending at sample j. A sample logged
        # long after it was taken (the driver stalled: it had the sample before
        # and logged it after) ends its period at its log time less the usual age instead: its
        # voltage, the last one from before the stall, was held through it, and the next
        # sample's voltage only over the one period after the stall, not the whole gap
        ends_at = measured.copy()
        logged = logs[first]
        age = logged - measured
        usual = max(0, int(np.median(age)))
        # a stall, not the jitter of a fast loop (at 1 kHz a sample is often 2-3 periods old)
        stale = age - usual > max(5 * period_ns, 20_000_000)
        ends_at[stale] = logged[stale] - usual
        # a stall: a sample logged long after it was taken, or periods without one; from
        # the sample before it to the stall's end (its late log) and a few periods on
        limit = max(STALL_PERIODS * period_ns, int(STALL_MIN * 1e9))
        stalled = age - usual > limit
        stalled[1:] |= np.diff(logged) > limit
        stalls = []
        for j in np.flatnonzero(stalled):
            start = measured[max(j - 1, 0)]
            end = max(measured[j], logged[j] - usual) + STALL_SETTLE * period_ns
            if stalls and start <= stalls[-1][1]:
                stalls[-1][1] = max(stalls[-1][1], end)
            else:
                stalls.append([start, end])
        ends_at = np.maximum.accumulate(ends_at)
        ends = np.minimum(np.searchsorted(ends_at, grid, side='left'), len(measured) - 1)
        in_period = with_state[first][ends]
        logs = grid
    else:
        # a simulator's periods are its plant's: a stall of its loop pauses both
        in_period, stalls = with_state, []
    if metadata.get('load_position_is_estimate') is True:
        columns['x_m'][:] = np.nan  # r * theta, not a measurement of the load
        columns['v_m'][:] = np.nan
    stamps = logs
    # held after sample k = applied in period k + 1 (the last one is never used)
    voltage = np.append(in_period[1:], in_period[-1])
    signals = {}
    for name, source in (('theta', 'theta'), ('omega', 'omega'), ('x_m', 'x_m')):
        if not np.all(np.isnan(columns[source])):
            signals[name] = columns[source]
    if not np.all(np.isnan(columns['effort'])):
        if km is None:
            raise DataError(f'{path}: effort needs the torque constant to become current: '
                            f'the file has no torque_constant metadata; pass --params')
        signals['current'] = columns['effort'] / float(km)
    v_m = None if np.all(np.isnan(columns['v_m'])) else columns['v_m']
    if v_m is not None and not np.all(np.isfinite(v_m)):
        v_m = None  # only an initial-state hint
    signals = {s: signals[s] for s in SIGNALS if s in signals}
    time = (stamps - stamps[0]) * 1e-9
    return Record(source=path, time=time, voltage=voltage, signals=signals, v_m=v_m,
                  metadata=metadata,
                  stalls=[((a - stamps[0]) * 1e-9, (b - stamps[0]) * 1e-9) for a, b in stalls])
