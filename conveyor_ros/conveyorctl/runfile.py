"""A recorded run read back for ``conveyorctl plot``: an MCAP (``record``'s, the nodes' own
records, any rosbag2 MCAP of the interface topics) or a CSV (``record``'s, the scope's
download; headers may carry units as ``name [unit]``)."""
from __future__ import annotations

import csv
import dataclasses
import re

import numpy as np

from ..twin import record_format as rf
from ..twin.record_reader import MCAP_MAGIC, TOPIC_SETPOINT, RecordReadError, read_mcap
from .client import CtlError


@dataclasses.dataclass
class Run:
    source: str
    time: np.ndarray  # s from the first state
    theta: np.ndarray
    x_m: np.ndarray
    voltage_applied: np.ndarray  # V in the period ending at each sample
    current: np.ndarray | None = None
    torque: np.ndarray | None = None
    voltage_cmd: tuple | None = None  # (times s, volts), held to the next
    setpoint: tuple | None = None  # (times s, metres)
    metadata: dict = dataclasses.field(default_factory=dict)

    def describe(self) -> str:
        span = float(self.time[-1] - self.time[0]) if len(self.time) else 0.0
        return f'{len(self.time)} states over {span:.3f} s'


def load_run(path: str, torque_constant: float | None = None) -> Run:
    try:
        with open(path, 'rb') as stream:
            head = stream.read(5)
    except OSError as error:
        raise CtlError(f'cannot read {path!r}: {error.strerror}') from None
    run = _mcap(path, torque_constant) if head == MCAP_MAGIC else _csv(path, torque_constant)
    if len(run.time) < 2:
        raise CtlError(f'{path}: {len(run.time)} states: nothing to plot')
    return run


def _has_states(path: str, topics: dict) -> None:
    if rf.TOPIC_JOINT_STATES not in topics:
        raise CtlError(f'{path}: no joint_states topic in this MCAP')


def _mcap(path: str, torque_constant: float | None) -> Run:
    try:
        raw = read_mcap(path, (rf.TOPIC_JOINT_STATES, rf.TOPIC_VOLTAGE_APPLIED,
                               rf.TOPIC_VOLTAGE_CMD, TOPIC_SETPOINT),
                        check=lambda topics: _has_states(path, topics))
    except RecordReadError as error:
        raise CtlError(str(error)) from None
    states, metadata, stamps = raw.states, raw.metadata, raw.state_stamp_ns
    if len(states) < 2:  # a topic with no messages (a recording stopped at once)
        raise CtlError(f'{path}: {len(states)} states: nothing to plot')
    motor = str(metadata.get('motor_joint_name', rf.DEFAULT_MOTOR_JOINT))
    load = str(metadata.get('load_joint_name', rf.DEFAULT_LOAD_JOINT))
    theta, x_m, effort = (np.full(len(states), np.nan) for _ in range(3))
    for k, m in enumerate(states):
        names = list(m.name)
        i = names.index(motor) if motor in names else 0
        j = names.index(load) if load in names else 1
        theta[k], x_m[k] = m.position[i], m.position[j]
        effort[k] = m.effort[i] if len(m.effort) > i else np.nan
    origin = stamps[0]
    applied_t, applied_v = raw.applied_log_ns, raw.applied
    if len(applied_t):
        index = np.searchsorted(applied_t, stamps, side='right') - 1
        applied = np.where(index >= 0, applied_v[np.maximum(index, 0)], np.nan)
    else:
        applied = np.full(len(states), np.nan)

    def steps(series):
        log_ns, values = series
        return ((log_ns - origin) * 1e-9, values) if len(log_ns) else None
    km = torque_constant or metadata.get('torque_constant') or \
        metadata.get('drive.torque_constant')
    has_effort = bool(np.any(np.isfinite(effort)))
    return Run(source=path, time=(stamps - origin) * 1e-9, theta=theta, x_m=x_m,
               voltage_applied=applied,
               current=effort / float(km) if km and has_effort else None,
               torque=effort if has_effort else None, voltage_cmd=steps(raw.voltage_cmd),
               setpoint=steps(raw.setpoint), metadata=metadata)


def _csv(path: str, torque_constant: float | None) -> Run:
    try:
        with open(path, newline='', encoding='utf-8') as stream:
            rows = [row for row in csv.reader(stream) if row and not row[0].startswith('#')]
    except (OSError, UnicodeDecodeError) as error:
        raise CtlError(f'cannot read {path!r}: '
                       f'{getattr(error, "strerror", None) or "not a text file"}') from None
    if len(rows) < 2:
        raise CtlError(f'{path}: no data rows (expected a header row and rows of numbers)')
    header = [re.sub(r'\s*\[.*\]\s*$', '', cell.strip()).lower() for cell in rows[0]]
    for needed in ('time', 'x_m', 'theta'):
        if needed not in header:
            raise CtlError(f'{path}: no {needed!r} column (header: {",".join(rows[0])})')

    def column(name):
        if name not in header:
            return None
        i = header.index(name)
        values = np.full(len(rows) - 1, np.nan)
        for r, row in enumerate(rows[1:]):
            try:
                cell = row[i].strip()
            except IndexError:
                raise CtlError(f'{path}:{r + 2}: {len(row)} columns, expected '
                               f'{len(header)}') from None
            if cell:
                try:
                    values[r] = float(cell)
                except ValueError:
                    raise CtlError(f'{path}:{r + 2}: {name} {cell!r} is not a number') from None
        return values
    time = column('time')
    time = time - time[0]
    applied = column('voltage_applied')
    if applied is None:
        applied = column('voltage')  # held from each row to the next
        if applied is not None:
            applied = np.concatenate([applied[:1], applied[:-1]])
    if applied is None:
        raise CtlError(f'{path}: no voltage_applied or voltage column')
    current, torque = column('current'), column('torque')
    if current is None and torque is not None and torque_constant:
        current = torque / torque_constant
    if current is None and torque is None:
        current = column('i_a')

    def held(name):
        values = column(name)
        if values is None or not np.any(np.isfinite(values)):
            return None
        return time, values
    return Run(source=path, time=time, theta=column('theta'), x_m=column('x_m'),
               voltage_applied=applied, current=current, torque=torque,
               voltage_cmd=held('voltage_cmd'), setpoint=held('setpoint'))
