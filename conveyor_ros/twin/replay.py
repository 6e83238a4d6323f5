"""Records on the plant's step grid, and batched runs of a model over their segments.

A ``Plan`` puts the samples of one or more records on the grid of integration steps h (sample
k of a record is at step round(t_k / h), the voltage of sample k is held until the next), and
``Segments`` cut it into runs that each start from their own state (one per record for a plain
simulation, many for multiple shooting). ``Replayer.run`` simulates a batch of parameter sets
over those segments, compiled and in parallel (``_batch``): the nonlinear model with the
plant's RODAS4, the linear and linearized ones with their exact zero-order-hold matrices.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..plant import kernels
from ..plant.models import ExactStepper, NonlinearModel, StateLayout, make_model
from ..plant.parameters import PlantParameters
from . import _batch
from .data import SIGNALS, DataError, Record


@dataclasses.dataclass
class Plan:
    records: list  # Record
    step: float  # s
    sample_step: np.ndarray  # (K,) int64 step index of every sample within its record
    sample_volt: np.ndarray  # (K,) V held from each sample to the next of its record
    bounds: list  # (begin, end) sample range of each record
    measured: np.ndarray  # (K, len(SIGNALS)) measured values, NaN where not recorded
    v_m: np.ndarray  # (K,) recorded load velocity, NaN where not (used for resets only)

    @property
    def samples(self) -> int:
        return len(self.sample_step)


def shifted(voltage: np.ndarray, shift: int) -> np.ndarray:
    """The voltage held from each sample on when the plant acts ``shift`` samples after the
    record's voltage (before it, when negative). Before the record's first voltage the plant
    is taken to have had that one: a record starts at rest at 0 V, or mid-run at a held command.
    (Beyond its end: the last.)"""
    voltage = np.asarray(voltage, dtype=float)
    if shift == 0 or len(voltage) == 0:
        return voltage
    index = np.clip(np.arange(len(voltage)) - int(shift), 0, len(voltage) - 1)
    return voltage[index]


def make_plan(records: list[Record], step: float, shifts: list[int] | None = None) -> Plan:
    """``shifts``: per record, the samples by which the plant acts after the record's voltage
    (the actuation delay the model replays it with; default 0)."""
    steps, volts, bounds, measured, v_m = [], [], [], [], []
    begin = 0
    shifts = [0] * len(records) if shifts is None else list(shifts)
    for record, shift in zip(records, shifts):
        n = np.rint(record.time / step).astype(np.int64)
        close = np.nonzero(np.diff(n) < 1)[0]
        if close.size:
            k = int(close[0]) + 1
            raise DataError(f'{record.source}: samples {k - 1} and {k} are closer than the '
                            f'integration step {step:g} s: pass a smaller --step')
        steps.append(n)
        volts.append(shifted(record.voltage, shift))
        y = np.full((record.samples, len(SIGNALS)), np.nan)
        for o, name in enumerate(SIGNALS):
            if name in record.signals:
                y[:, o] = record.signals[name]
        measured.append(y)
        v_m.append(record.v_m if record.v_m is not None else np.full(record.samples, np.nan))
        bounds.append((begin, begin + record.samples))
        begin += record.samples
    return Plan(records, step, np.concatenate(steps), np.concatenate(volts), bounds,
                np.concatenate(measured), np.concatenate(v_m))


@dataclasses.dataclass
class Segments:
    begin: np.ndarray  # (S,) first sample
    end: np.ndarray  # (S,) one past the last sample
    next: np.ndarray  # (S,) the following segment of the same record, or -1
    record: np.ndarray  # (S,) record index

    @property
    def count(self) -> int:
        return len(self.begin)


def whole_records(plan: Plan) -> Segments:
    b = np.array([lo for lo, _ in plan.bounds], dtype=np.int64)
    e = np.array([hi for _, hi in plan.bounds], dtype=np.int64)
    return Segments(b, e, np.full(len(b), -1, dtype=np.int64), np.arange(len(b)))


def cut(plan: Plan, seconds: float) -> Segments:
    """Segments of about ``seconds`` each (a record shorter than two is one segment)."""
    begin, end, nxt, rec = [], [], [], []
    for r, (lo, hi) in enumerate(plan.bounds):
        length = max(1, int(round(seconds / plan.records[r].period())))
        count = max(1, (hi - lo) // length)
        edges = np.linspace(lo, hi, count + 1).round().astype(np.int64)
        for s in range(count):
            begin.append(edges[s])
            end.append(edges[s + 1])
            nxt.append(len(begin) if s + 1 < count else -1)
            rec.append(r)
    as_int = lambda v: np.array(v, dtype=np.int64)  # noqa: E731
    return Segments(as_int(begin), as_int(end), as_int(nxt), as_int(rec))


class Replayer:
    """Runs one model kind (nonlinear, linearized, linear) for many parameter sets at once."""

    def __init__(self, model: str, base: PlantParameters, step: float, alpha: float = 0.0,
                 q: float = 0.5):
        self.model = model
        self.base = base
        self.step = float(step)
        self.alpha, self.q = alpha, q
        self.layout = StateLayout(base.sections)
        self.n_states = make_model(model, base, alpha=alpha, q=q).n_states
        # simulated outputs, in the order of data.SIGNALS: theta, omega, current, x_m
        lay = self.layout
        self.out_index = np.array([lay.motor_angle, lay.motor_velocity, lay.armature_current,
                                   lay.load_position], dtype=np.int64)
        self.evaluations = 0.0  # model evaluations, counted in whole-record simulations

    def run(self, params: list[PlantParameters], starts: np.ndarray, plan: Plan,
            segments: Segments) -> tuple[np.ndarray, np.ndarray]:
        """outputs (B, K, 4) at every sample of the segments (NaN elsewhere and after a
        blow-up) and ends (B, S, n): each segment's state at its next segment's first sample."""
        n_batch = len(params)
        outputs = np.full((n_batch, plan.samples, len(self.out_index)), np.nan)
        ends = np.full((n_batch, segments.count, self.n_states), np.nan)
        covered = int(np.sum(segments.end - segments.begin))
        self.evaluations += n_batch * covered / plan.samples
        if self.model == 'nonlinear':
            self._run_nonlinear(params, starts, plan, segments, outputs, ends)
        else:
            self._run_lti(params, starts, plan, segments, outputs, ends)
        return outputs, ends

    def run_with_resets(self, params: list[PlantParameters], starts: np.ndarray, plan: Plan,
                        resets: np.ndarray) -> np.ndarray:
        """outputs (B, K, 4) of each record run from its start (starts (B, R, n)), the state
        moved onto the measurements at every sample where ``resets`` is set."""
        n_batch = len(params)
        outputs = np.full((n_batch, plan.samples, len(self.out_index)), np.nan)
        self.evaluations += n_batch
        measured = np.ascontiguousarray(np.column_stack([plan.measured, plan.v_m]))
        if self.model == 'nonlinear':
            begin = np.array([lo for lo, _ in plan.bounds], dtype=np.int64)
            end = np.array([hi for _, hi in plan.bounds], dtype=np.int64)
            _batch.run_with_resets(np.ascontiguousarray(starts, dtype=float), begin, end,
                                   resets, measured, plan.sample_step, plan.sample_volt,
                                   self.out_index, self.step, *self._stacked(params),
                                   kernels.RODAS4_A, kernels.RODAS4_C, kernels.RODAS4_M, outputs)
        else:
            ends = np.full((n_batch, len(plan.bounds), self.n_states), np.nan)
            self._run_lti(params, starts, plan, whole_records(plan), outputs, ends,
                          resets, measured)
        return outputs

    @staticmethod
    def _stacked(params):
        models = [NonlinearModel(p) for p in params]
        return [np.ascontiguousarray(np.stack([m._args[i] for m in models])) for i in range(6)]

    def _run_nonlinear(self, params, starts, plan, segments, outputs, ends):
        stacked = self._stacked(params)
        _batch.run_segments(np.ascontiguousarray(starts, dtype=float), segments.begin,
                            segments.end, segments.next, plan.sample_step, plan.sample_volt,
                            self.out_index, self.step, *stacked, kernels.RODAS4_A,
                            kernels.RODAS4_C, kernels.RODAS4_M, outputs, ends)

    def _run_lti(self, params, starts, plan, segments, outputs, ends, resets=None,
                 measured=None):
        steppers = [ExactStepper(make_model(self.model, p, alpha=self.alpha, q=self.q),
                                 self.step) for p in params]
        ad = np.ascontiguousarray(np.stack([s.Ad for s in steppers]))
        bd = np.ascontiguousarray(np.stack([s.Bd for s in steppers]))
        radius = np.array([p.motor_radius for p in params], dtype=float)
        if resets is None:
            resets = np.zeros(plan.samples, dtype=bool)
            measured = np.full((plan.samples, len(SIGNALS) + 1), np.nan)
        _batch.run_lti(np.ascontiguousarray(starts, dtype=float), segments.begin, segments.end,
                       segments.next, resets, measured, plan.sample_step, plan.sample_volt,
                       self.out_index, ad, bd, radius, self.base.sections, outputs, ends)


