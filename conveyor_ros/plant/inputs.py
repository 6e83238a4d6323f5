"""Voltage inputs for offline simulation, all piecewise constant (held like a drive holds them)."""
from __future__ import annotations

import csv
import dataclasses
import math

import numpy as np

from conveyor_ros.errors import ConveyorError


class InputError(ConveyorError, ValueError):
    pass


@dataclasses.dataclass(frozen=True)
class PiecewiseConstant:
    """V(t) = values[k] for times[k] <= t < times[k+1]; 0 before times[0]."""

    times: tuple  # s, increasing
    values: tuple  # V

    def __call__(self, t: float) -> float:
        k = int(np.searchsorted(self.times, t, side='right')) - 1
        return 0.0 if k < 0 else float(self.values[k])

    def breakpoints(self) -> list[float]:
        return list(self.times)


def zero() -> PiecewiseConstant:
    return PiecewiseConstant((0.0,), (0.0,))


def step(amplitude: float, start: float = 0.0) -> PiecewiseConstant:
    return PiecewiseConstant((0.0, start), (0.0, amplitude))


def pulse(amplitude: float, start: float, width: float) -> PiecewiseConstant:
    if width <= 0:
        raise InputError(f'pulse width = {width!r} is invalid: allowed (0, inf) s')
    return PiecewiseConstant((0.0, start, start + width), (0.0, amplitude, 0.0))


def steps(levels: list[tuple[float, float]]) -> PiecewiseConstant:
    """[(time, volts), ...] held from each time on."""
    times, values = zip(*sorted(levels))
    return PiecewiseConstant(tuple(times), tuple(values))


def from_csv(path: str) -> PiecewiseConstant:
    """A CSV of ``time,voltage`` rows (s, V); a header row is allowed."""
    try:
        with open(path, newline='', encoding='utf-8') as stream:
            rows = list(csv.reader(stream))
    except OSError as error:
        raise InputError(f'cannot read input CSV {path!r}: {error.strerror}') from None
    times, values = [], []
    for number, row in enumerate(rows, start=1):
        if not row or row[0].strip().startswith('#'):
            continue
        try:
            t, v = float(row[0]), float(row[1])
        except (ValueError, IndexError):
            if number == 1:
                continue  # header
            raise InputError(f'{path}:{number}: expected "time,voltage" numbers, got {row!r}') from None
        if not (math.isfinite(t) and math.isfinite(v)):
            raise InputError(f'{path}:{number}: time and voltage must be finite')
        if times and t <= times[-1]:
            raise InputError(f'{path}:{number}: times must increase ({t} after {times[-1]})')
        times.append(t)
        values.append(v)
    if not times:
        raise InputError(f'input CSV {path!r} has no "time,voltage" rows')
    return PiecewiseConstant(tuple(times), tuple(values))
