"""The fit problem: unknowns (plant parameters and initial entries), the options and the
result, the simulation plan, the residuals and NRMSE, and the delay shifts.

Split out of ``fit``; import from ``conveyor_ros.twin.fit``.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..config import specs
from ..errors import ConveyorError
from ..plant.models import StateLayout
from ..plant.parameters import PlantParameters
from . import record_format as rf
from .data import SIGNALS, Record, recorded_delay
from .replay import Plan, Replayer, make_plan, whole_records

PARAMETER_NAMES = rf.TABLE1
INITIAL_NAMES = ('initial_load_position', 'initial_motor_angle', 'initial_load_velocity',
                 'initial_motor_velocity', 'initial_armature_current',
                 'initial_section_positions')
Z95 = 1.959963984540054
# Weak pull of every plant parameter towards its start, per unit of log (relative change):
# where the record does not move the outputs with a parameter, the cost is flat and the
# optimizer would wander off along it (and not stop); this keeps it where it started. Next
# to a parameter the record does show, it is nothing: the outputs' residual moves by about
# 0.5 per unit of log spring_k in the PRBS records of the tests, so the pull's share of the
# curvature is (1e-4 / 0.5)^2 = 4e-8. It is left out of the covariance.
PRIOR = 1e-4
CORRELATION_LIMIT = 0.99
# A direction of the (column-normalized) Jacobian whose eigenvalue is below this share of
# the largest moves the outputs by less than 1e-4 of what a single unknown does: "the
# record does not see it". (The motor constants scaled together without a current signal
# sit at 3e-10 once the unmeasured start current is off zero, not at 0.)
NULL_EIGENVALUE = 1e-8


def plant_metadata() -> dict:
    """Each Table 1 setting's metadata (unit, bounds) by name."""
    return {spec.name: spec.meta for spec in specs(PlantParameters)}


class FitError(ConveyorError, ValueError):
    """Bad fit input (exit status 2); the message is one line."""


@dataclasses.dataclass
class Unknown:
    """One free value: a plant parameter, or one record's initial-state entry."""

    name: str  # as reported (initial entries of several records get '[file]')
    plant_name: str | None  # the PlantParameters field, or None for an initial state entry
    state_index: int  # for initial entries
    record: int  # for initial entries
    log: bool
    start: float
    lower: float  # bounds, in the fitted coordinate (log or plain)
    upper: float
    nuisance: bool = False  # estimated along, not asked for (a record's start position)

    def to_x(self, value: float) -> float:
        return math.log(value) if self.log else float(value)

    def from_x(self, x: float) -> float:
        return (math.exp(min(x, 700.0)) if x < 700.0 else math.inf) if self.log else float(x)


def parse_free(items: list[str], sections: int) -> list[str]:
    """--free NAME[,NAME...] (repeatable) -> names; unknown names are a FitError."""
    names = []
    for item in items:
        for name in item.split(','):
            name = name.strip()
            if not name:
                continue
            if name not in PARAMETER_NAMES and name not in INITIAL_NAMES:
                raise FitError(f'unknown parameter {name!r} in --free: allowed '
                               f'{", ".join(PARAMETER_NAMES + INITIAL_NAMES)}')
            if name not in names:
                names.append(name)
    if not names:
        raise FitError('--free names no parameter')
    return names


def initial_index(name: str, layout: StateLayout) -> list[int]:
    return {'initial_load_position': [layout.load_position],
            'initial_motor_angle': [layout.motor_angle],
            'initial_load_velocity': [layout.load_velocity],
            'initial_motor_velocity': [layout.motor_velocity],
            'initial_armature_current': [layout.armature_current],
            'initial_section_positions': list(range(1, layout.bodies))}[name]


def initial_state(record: Record, params: PlantParameters, n_states: int, k: int = 0
                  ) -> np.ndarray:
    """The state at sample k as far as the record shows it; the rest assumed: sections spread
    evenly between the load and the belt's contact point r theta, at the speeds in between,
    bristles relaxed (p = 0), no current unless measured."""
    lay = StateLayout(params.sections)
    r, n = params.motor_radius, params.sections
    sig = record.signals
    theta = sig['theta'][k] if 'theta' in sig else None
    x_m = sig['x_m'][k] if 'x_m' in sig else None
    if theta is None:
        theta = x_m / r if x_m is not None else 0.0
    if x_m is None:
        x_m = r * theta
    omega = sig['omega'][k] if 'omega' in sig else (
        record.v_m[k] / r if record.v_m is not None else 0.0)
    v_m = record.v_m[k] if record.v_m is not None else r * omega
    z = np.zeros(n_states)
    z[lay.load_position], z[lay.motor_angle] = x_m, theta
    z[lay.load_velocity], z[lay.motor_velocity] = v_m, omega
    z[lay.armature_current] = sig['current'][k] if 'current' in sig else 0.0
    for j in range(1, n + 1):
        z[j] = x_m + j / (n + 1) * (r * theta - x_m)
        z[lay.bodies + j] = v_m + j / (n + 1) * (r * omega - v_m)
    return z


@dataclasses.dataclass
class Options:
    model: str = 'nonlinear'
    step: float | None = None  # s; default: the records' metadata, else their sample period
    segment: float = 1.0  # s, segment length of the segment-wise stage (0: skip it)
    alpha: float = 0.0
    q: float = 0.5
    # per stage: model evaluations least_squares may ask for. A six-parameter polish of a
    # record from a loaded CI run of the CiA 402 rig needed 43 (40 was the limit once); scipy's
    # own default is 100 per unknown, and a fit that converges stops long before either
    max_nfev: int = 100
    delay: int | None = None  # periods from a recorded voltage to the plant; None: estimated
    max_delay: int = 20  # periods: the estimate is one of 0..max_delay
    estimate_start: bool = True  # start positions (and unmeasured speed, current) estimated
    verbose: bool = False


@dataclasses.dataclass
class FitResult:
    unknowns: list
    estimate: np.ndarray  # plain values
    interval: np.ndarray  # (P, 2) 95 % interval
    std_x: np.ndarray  # standard deviation in the fitted coordinate
    correlation: np.ndarray
    identifiable: list  # bool per unknown
    warnings: list  # one line each
    nrmse_before: dict  # signal -> value, pooled over records
    nrmse_after: dict
    nrmse_records: list  # per record: {'before': {...}, 'after': {...}}
    params: PlantParameters  # the base with the fitted plant values
    converged: bool
    reason: str
    evaluations: float  # model evaluations, whole-record simulations
    iterations: dict  # stage -> least_squares nfev
    wall_time: float
    initial_states: list  # per record, the fitted start state
    delay: int = 0  # periods (of the first record) from its recorded voltage to the plant
    delay_fixed: bool = False  # given (--delay), not estimated
    delay_scan: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    # ^ the fitted model's replay cost at each delay 0, 1, ...: how clearly the record says it
    period: float = 0.0  # s, the first record's sample period: the delay's unit
    start_delay: int = 0  # the delay of the start values (nrmse_before)

    def change(self) -> np.ndarray:
        start = np.array([u.start for u in self.unknowns])
        with np.errstate(divide='ignore', invalid='ignore'):
            return np.where(start != 0, (self.estimate - start) / np.abs(start), np.nan)


class Problem:
    """The records, the model and the unknowns; evaluates residuals and Jacobians."""

    def __init__(self, records: list[Record], base: PlantParameters, free: list[str],
                 options: Options):
        self.records = records
        self.base = base
        self.options = options
        step = options.step or records[0].metadata.get('integration_step') or records[0].period()
        self.step = float(step)
        if not 0 < self.step <= 0.01:
            raise FitError(f'integration step {self.step!r} s is invalid: allowed (0, 0.01] s '
                           f'(pass --step)')
        self.delay = 0  # the rig's actuation delay the plan replays, periods (set_delay)
        self.plan: Plan = make_plan(records, self.step)
        self.sim = Replayer(options.model, base, self.step, options.alpha, options.q)
        self.layout = StateLayout(base.sections)
        self.unknowns = self._unknowns(free)
        self.weights = self._weights()
        self.z0 = [initial_state(r, base, self.sim.n_states) for r in records]

    # ----------------------------------------------------------------- delay
    def set_delay(self, delay: int) -> None:
        """Replay the records with the plant acting ``delay`` periods after each command."""
        self.delay = int(delay)
        self.plan = make_plan(self.records, self.step, delay_shifts(self.records, self.delay))

    def scan_delays(self, x: np.ndarray, delays: list[int]) -> np.ndarray:
        """The replay's cost at ``x`` (outputs only, what the polish minimizes without its
        pull to the start) for each delay: one batch, every delay a copy of the records."""
        copies = len(delays)
        plan = make_plan(self.records * copies, self.step,
                         [s for d in delays for s in delay_shifts(self.records, d)])
        starts = np.tile(self.apply_initial(self.z0, x), (copies, 1))[None]
        outputs, _ = self.sim.run([self.params_of(x)], starts, plan, whole_records(plan))
        self.sim.evaluations += copies - 1  # counted as one above (one pass over the plan)
        y = np.nan_to_num(plan.measured)
        n = self.plan.samples
        costs = np.empty(copies)
        mask = self.weights > 0
        for c in range(copies):
            rows = slice(c * n, (c + 1) * n)
            r = _finite_residual(((outputs[0, rows] - y[rows]) * self.weights)[mask])
            costs[c] = _cost(r)
        return costs

    # ----------------------------------------------------------------- unknowns
    def _unknowns(self, free: list[str]) -> list[Unknown]:
        meta = plant_metadata()
        out = []
        for name in free:
            if name in PARAMETER_NAMES:
                value = float(getattr(self.base, name))
                low, high = meta[name]['min'], meta[name]['max']
                positive = low >= 0
                if positive and value <= 0:
                    raise FitError(f'parameter {name!r} starts at {value!r}: a fit needs a '
                                   f'positive start (set it in --params)')
                if positive:
                    lo = math.log(max(value / 1e3, low)) if low > 0 else math.log(value / 1e3)
                    hi = math.log(min(value * 1e3, high))
                    if lo >= math.log(value):  # a start on its lower bound (stiction_ratio 1)
                        lo = math.log(value) - 1e-9
                else:
                    lo, hi = low, high
                out.append(Unknown(name, name, -1, -1, positive, value, lo, hi))
            else:
                out.extend(self._initial_unknowns(name, False))
        # The measured start positions are estimated along: one noisy, quantized first
        # sample is not the start, and a position error there never decays (friction holds
        # it; a spring stays stretched by it), so it would bend the parameters.
        # The same for the motor's speed and current where they are not measured: the first
        # sample may well be taken while the motor is running.
        # Not a position that stayed constant over its record, nor anything in a record in
        # which no measured signal moved (a part of a drive record where the motor stood at
        # 0 V): the residual weighs a constant signal 0 (it has no spread to scale it by), so
        # nothing would measure such a start, and the optimizer once took one to -30 rad,
        # where that part's replay blew up. The constant is the start.
        if self.options.estimate_start:
            # per record, its measured signals that are not constant
            varying = [{n for n, y in r.signals.items() if _spread(y) > 0} for r in self.records]
            for name, signal, measured in (('initial_motor_angle', 'theta', True),
                                           ('initial_load_position', 'x_m', True),
                                           ('initial_motor_velocity', 'omega', False),
                                           ('initial_armature_current', 'current', False)):
                if name in free:
                    continue
                for u in self._initial_unknowns(name, True):
                    moving = varying[u.record]
                    if moving and (signal in moving if measured
                                   else signal not in self.records[u.record].signals):
                        out.append(u)
        return out

    def _initial_unknowns(self, name: str, nuisance: bool) -> list[Unknown]:
        out = []
        for r, record in enumerate(self.records):
            indices = initial_index(name, self.layout)
            for j, index in enumerate(indices):
                label = name if len(indices) == 1 else f'{name}[{j}]'
                if len(self.records) > 1:
                    label += f'[{record.source}]'
                out.append(Unknown(label, None, index, r, False, math.nan, -math.inf,
                                   math.inf, nuisance))
        return out

    def apply_initial(self, starts: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Each record's start state (rows of ``starts``) with the initial unknowns set. A new
        load position or motor angle drags the section positions along (they were assumed
        spread between the two), unless those are unknowns themselves."""
        starts = np.array(starts, dtype=float)
        lay, r = self.layout, self.base.motor_radius
        n = self.base.sections
        share = np.arange(1, n + 1) / (n + 1)
        for u, value in zip(self.unknowns, x):
            if u.plant_name is not None:
                continue
            z = starts[u.record]
            change = value - z[u.state_index]
            z[u.state_index] = value
            if not self.sections_free:
                if u.state_index == lay.load_position:
                    z[1:lay.bodies] += change * (1.0 - share)
                elif u.state_index == lay.motor_angle:
                    z[1:lay.bodies] += change * r * share
        return starts

    @property
    def sections_free(self) -> bool:
        return any(u.name.startswith('initial_section_positions') for u in self.unknowns)

    @property
    def plant_unknowns(self) -> list[int]:
        return [i for i, u in enumerate(self.unknowns) if u.plant_name]

    def params_of(self, x: np.ndarray) -> PlantParameters:
        meta = plant_metadata()
        changes = {}
        for u, value in zip(self.unknowns, x):
            if u.plant_name:
                v = u.from_x(value)
                low = meta[u.plant_name]['min']
                if meta[u.plant_name].get('min_inclusive'):
                    v = max(v, low)  # the log bound may sit a hair below an inclusive limit
                changes[u.plant_name] = v
        return self.base.replace(**changes)

    # ----------------------------------------------------------------- residuals
    def _weights(self) -> np.ndarray:
        """(K, 4): 1 / ||y - mean(y)|| per record and signal, 0 where not measured."""
        w = np.zeros((self.plan.samples, len(SIGNALS)))
        for (lo, hi), record in zip(self.plan.bounds, self.records):
            for o, name in enumerate(SIGNALS):
                if name in record.signals:
                    spread = _spread(record.signals[name])
                    if spread > 0:
                        w[lo:hi, o] = 1.0 / spread
        if not np.any(w):
            raise FitError('every measured signal is constant: nothing to fit')
        return w

    def nrmse(self, outputs: np.ndarray) -> tuple[dict, list]:
        """Pooled and per-record NRMSE ||y - y_sim|| / ||y - mean(y)|| of each signal."""
        pooled, per_record = {}, []
        num, den = {}, {}
        for (lo, hi), record in zip(self.plan.bounds, self.records):
            values = {}
            for o, name in enumerate(SIGNALS):
                if name not in record.signals:
                    continue
                y = record.signals[name]
                e = float(np.linalg.norm(np.nan_to_num(outputs[lo:hi, o], nan=1e30) - y))
                d = _spread(y)
                values[name] = e / d if d > 0 else math.nan
                num[name] = num.get(name, 0.0) + e * e
                den[name] = den.get(name, 0.0) + d * d
            per_record.append(values)
        for name in num:
            pooled[name] = math.sqrt(num[name] / den[name]) if den[name] > 0 else math.nan
        return pooled, per_record


def delay_shifts(records: list[Record], delay: int) -> list[int]:
    """Per record, the samples by which its plant acts after its recorded voltage when the
    rig's actuation delay is ``delay`` periods (of the first record). A simulator's record
    already carries its own delay in its voltage (``data.recorded_delay``)."""
    period = records[0].period()
    return [int(round(delay * period / r.period())) - recorded_delay(r) for r in records]



def _spread(y: np.ndarray) -> float:
    """||y - mean(y)||, 0 for a signal constant to rounding: a constant interpolated onto a
    grid picks up errors of 1e-19, and their inverse would weigh that record 1e17 times."""
    if float(np.ptp(y)) <= 1e-12 * max(1.0, float(np.max(np.abs(y)))):
        return 0.0
    return float(np.linalg.norm(y - y.mean()))


def _finite_residual(r: np.ndarray) -> np.ndarray:
    """A run that blew up gets a huge but finite residual, so the step is just rejected."""
    return np.clip(np.where(np.isfinite(r), r, 1e6), -1e6, 1e6)


def _cost(r: np.ndarray) -> float:
    return 0.5 * float(r @ r)
