"""Identification: the plant parameters that make the model reproduce a record.

Nonlinear least squares (``scipy.optimize.least_squares``, trust-region reflective, bounded) on
the simulated output error, each signal normalized by its spread, ``||y - mean(y)||``, so the
cost is the sum of the signals' squared NRMSE. Positive parameters are fitted as logarithms
(relative steps, positivity for free, bounds at 1/1000 and 1000 times the start); ``spring_b``,
which may be negative, and initial states as they are.

Two stages, because the output error of a long record with stick-slip is not convex in the
parameters: a slightly wrong friction level makes the load stick a period earlier or later,
and from there the simulated and the measured run part ways for good.

1. **Segment-wise**: the record is cut into segments (``segment``, 1 s), and at every segment
   start the simulated state is moved onto the measured one (theta, x_m, omega, current where
   recorded; the unmeasured section positions and speeds dragged along, the bristle states
   kept, ``_batch.reset_to_measured``). No simulated run can part ways with the data for more
   than a segment, so this cost is close to convex; it brings the parameters into the basin.
   (It is slightly biased: each reset takes a noisy sample for the truth.)
2. **Single-shooting polish**: one run per record over the whole record from its start, what
   ``validate`` measures, from stage 1's estimate; its Jacobian gives the covariance.

The measured start positions (theta, x_m) are unknowns too, "estimated along": a single noisy,
quantized first sample is not the start, and a position error there never decays (friction
holds it and a spring stays stretched by it), so it would bend the parameters. So are the
motor's start speed and current where the record does not measure them.

Sensitivities: forward finite differences over the compiled stepper, all runs of one
Jacobian in one batch spread over the cores (``_batch``); both stages cost (free values + 1)
record simulations per Jacobian. A perturbed run that becomes non-finite gives no derivative
(its clipped residual over a 1e-6 step was once taken for one, and steered the fit to the edge
of what the model can simulate): that column is a backward difference, or zero.

The covariance's Jacobian is checked: central differences at two steps (1e-4 and 1e-3,
relative), which must agree within 5 % and whose runs must all stay finite. With stick-slip
the outputs are only piecewise smooth in some parameters (a load that sticks a period
earlier), and a derivative that changes with its step is no basis for an interval: such a
parameter is flagged and gets none. So is an interval narrower than 1e-8 (relative), below
what the fit resolves.

The weak pull towards the start (``PRIOR``) biases a parameter the record barely shows; one
Gauss-Newton step on the outputs alone takes it back where that matters.

95 % intervals: from the Jacobian at the optimum, as a sandwich covariance whose middle term
is estimated from the residuals themselves (Newey-West, Bartlett window, the window from the
residuals' autocorrelation), over the scores of all signals at each sample summed: residuals
of a quantized angle or of a stuck load are neither white nor independent across signals
(one trajectory error moves theta and x_m alike), and the plain s^2 (J'J)^-1 would claim far
too much. Over 20 PRBS records (``benchmarks/fit_coverage.py``, seeds 100-119) they covered
the truth in 97 % of 120 cases; with a middle term per signal, the cross terms left out, in
87 % (83 % on seeds 0-19).

Flags: a parameter is not identifiable when its interval is wider than its estimate, when it
correlates beyond 0.99 with another, when the record does not move the outputs with it, alone
or together with others (a null direction of the Jacobian, e.g. torque_constant, resistance
and inductance scaled together when the current is not recorded), or when its derivative
fails the check above; weakly identified when a 10 % change of it moves the outputs by less
than 1e-3 of their spread (section_mass from a slow sine): its interval then holds only as far
as the model is exact. A fit that leaves theta or x_m below what a validation asks (95 %,
90 %), or any signal worse than the start, says so.
"""
from __future__ import annotations

import dataclasses
import math
import time as _time

import numpy as np

from ..config import specs
from ..errors import ConveyorError
from ..plant.models import StateLayout
from ..plant.parameters import PlantParameters
from . import record_format as rf
from .data import SIGNALS, Record, recorded_delay
from .simulator import Plan, Simulator, cut, make_plan, whole_records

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
    max_nfev: int = 40  # per stage: model evaluations least_squares may ask for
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
        self.sim = Simulator(options.model, base, self.step, options.alpha, options.q)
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
        if self.options.estimate_start:
            for name, signal, when in (('initial_motor_angle', 'theta', True),
                                       ('initial_load_position', 'x_m', True),
                                       ('initial_motor_velocity', 'omega', False),
                                       ('initial_armature_current', 'current', False)):
                if name not in free:
                    out.extend(u for u in self._initial_unknowns(name, True)
                               if (signal in self.records[u.record].signals) == when)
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
                    y = record.signals[name]
                    spread = float(np.linalg.norm(y - y.mean()))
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
                d = float(np.linalg.norm(y - y.mean()))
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


def _finite_residual(r: np.ndarray) -> np.ndarray:
    """A run that blew up gets a huge but finite residual, so the step is just rejected."""
    return np.clip(np.where(np.isfinite(r), r, 1e6), -1e6, 1e6)


class _SingleShooting:
    """Unknowns: the free plant parameters and initial entries; residuals: every measured
    sample, plus a weak pull of each plant parameter towards its start (``PRIOR``)."""

    def __init__(self, problem: Problem, starts: list[np.ndarray], x_start: np.ndarray,
                 resets: np.ndarray | None = None, label: str = 'single shooting'):
        self.p = problem
        self.segments = whole_records(problem.plan)
        self.starts = np.array(starts)  # (R, n)
        self.resets = resets
        self.label = label
        self.mask = problem.weights > 0
        self.x_start = np.array(x_start, dtype=float)
        self.prior = np.array([PRIOR / (1.0 if u.log else max(abs(u.start), 1.0))
                               if u.plant_name else 0.0 for u in problem.unknowns])
        self.cache = (None, None)

    def _states(self, x: np.ndarray) -> np.ndarray:
        return self.p.apply_initial(self.starts, x)

    def simulate(self, xs: list[np.ndarray]) -> np.ndarray:
        params = [self.p.params_of(x) for x in xs]
        starts = np.stack([self._states(x) for x in xs])
        if self.resets is not None:
            return self.p.sim.run_with_resets(params, starts, self.p.plan, self.resets)
        outputs, _ = self.p.sim.run(params, starts, self.p.plan, self.segments)
        return outputs

    def residual_of(self, outputs: np.ndarray) -> np.ndarray:
        y = np.nan_to_num(self.p.plan.measured)
        return _finite_residual(((outputs - y) * self.p.weights)[self.mask])

    def outputs_residual(self, x: np.ndarray) -> np.ndarray:
        if self.cache[0] is not None and np.array_equal(self.cache[0], x):
            return self.cache[1]
        r = self.residual_of(self.simulate([x])[0])
        self.cache = (x.copy(), r)
        if self.p.options.verbose:
            print(f'  {self.label}: cost {0.5 * float(r @ r):.6g}', flush=True)
        return r

    def fun(self, x: np.ndarray) -> np.ndarray:
        return np.concatenate([self.outputs_residual(x), self.prior * (x - self.x_start)])

    def jac(self, x: np.ndarray) -> np.ndarray:
        """The optimizer's Jacobian: forward differences of FD_STEP. A perturbed run that
        becomes non-finite has no derivative to offer (its clipped residual divided by the
        step is a number of 1e12, and was taken for one): that column is a backward
        difference instead, or zero when both sides fail."""
        h = fd_steps(self.p.unknowns, x, FD_STEP)
        r0 = self.outputs_residual(x)
        res, ok = self._perturbed(x, h, [1.0])
        cols = [(r - r0) / h[i] for i, r in enumerate(res[0])]
        failed = [i for i, good in enumerate(ok[0]) if not good]
        if failed:
            back, back_ok = self._perturbed(x, h, [-1.0], failed)
            for i, r, good in zip(failed, back[0], back_ok[0]):
                cols[i] = (r0 - r) / h[i] if good else np.zeros_like(r0)
        return np.vstack([np.column_stack(cols), np.diag(self.prior)])

    def _perturbed(self, x, h, signs, which=None):
        """Residuals at x + sign h_i e_i, for each sign and each i in ``which`` (default
        all), in one batch; and whether each run stayed finite."""
        which = list(range(len(x))) if which is None else list(which)
        xs = []
        for sign in signs:
            for i in which:
                e = np.zeros(len(x))
                e[i] = sign * h[i]
                xs.append(x + e)
        outputs = self.simulate(xs)
        measured = np.isfinite(self.p.plan.measured)
        n = len(which)
        res = [[self.residual_of(o) for o in outputs[k * n:(k + 1) * n]]
               for k in range(len(signs))]
        ok = [[bool(np.all(np.isfinite(o[measured]))) for o in outputs[k * n:(k + 1) * n]]
              for k in range(len(signs))]
        return res, ok

    def checked_jacobian(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The covariance's Jacobian (outputs only): central differences at two steps,
        CHECK_STEPS. Returns J at the smaller step (an exact null direction, such as the
        motor constants scaled together without a current signal, stays null to its
        O(h^2)), each column's disagreement between the two (relative), and whether all four
        runs of each column stayed finite.

        With stick-slip the output is only piecewise smooth in the parameters (a load that
        sticks a period later), and near the edge of what the model can simulate a step
        may make the run blow up; a derivative that changes with its step, or does not
        exist, is no basis for an interval."""
        cols, finite = {}, {}
        signs = [1.0, -1.0]
        for step in CHECK_STEPS:
            h = fd_steps(self.p.unknowns, x, step)
            res, ok = self._perturbed(x, h, signs)
            cols[step] = np.column_stack([(res[0][i] - res[1][i]) / (2 * h[i])
                                          for i in range(len(x))])
            finite[step] = np.array(ok[0]) & np.array(ok[1])
        small, large = (cols[s] for s in CHECK_STEPS)
        norm = np.maximum(np.linalg.norm(small, axis=0), np.linalg.norm(large, axis=0))
        with np.errstate(divide='ignore', invalid='ignore'):
            disagreement = np.where(norm > 0, np.linalg.norm(small - large, axis=0) / norm, 0.0)
        return small, disagreement, finite[CHECK_STEPS[0]] & finite[CHECK_STEPS[1]]


# Finite-difference steps, relative (log coordinates) or times max(|value|, 1e-3): the
# optimizer's forward differences, and the covariance's two central ones. The covariance
# steps are large enough that a piecewise-smooth output (stick-slip) gives a derivative that
# means something at the scale of an interval, and the two are compared (DERIVATIVE_LIMIT).
FD_STEP = 1e-6
CHECK_STEPS = (1e-4, 1e-3)
DERIVATIVE_LIMIT = 0.05
# An interval narrower than this (relative half-width) is below the fit's numerical
# resolution (least_squares stops at relative steps of about 1e-9; the simulated outputs
# are smooth in the parameters only to about their rounding): reported, not believed.
RESOLUTION = 1e-8
# A parameter whose relative change by 1 moves the outputs by less than this (NRMSE, all
# signals) is only weakly identified: any model error, not the noise, sets its estimate
# (section_mass from a slow sine: 5e-4; the six of the PRBS tests: 0.17 and more).
WEAK = 1e-2


def fd_steps(unknowns: list[Unknown], x: np.ndarray, step: float) -> np.ndarray:
    return np.array([step if u.log else step * max(abs(v), 1e-3)
                     for u, v in zip(unknowns, x)])


def _stages(problem: 'Problem', x_start: np.ndarray, x_prior: np.ndarray, lower, upper,
            iterations: dict, polish_only: bool = False) -> tuple['_SingleShooting', object]:
    """Segment-wise, then the single-shooting polish, from ``x_start`` at the problem's
    delay; (the polish's objective, its least_squares solution). ``iterations`` adds up.
    ``polish_only``: a start already fitted (at a neighbouring delay) needs no segment-wise
    stage to get near: the polish alone."""
    from scipy.optimize import least_squares
    options = problem.options
    single = _SingleShooting(problem, problem.z0, x_prior)
    x_plant = x_start
    segments = (cut(problem.plan, options.segment)
                if options.segment > 0 and not polish_only else None)
    if segments is not None and segments.count > len(problem.records):
        resets = np.zeros(problem.plan.samples, dtype=bool)
        resets[segments.begin] = True
        stage = _SingleShooting(problem, problem.z0, x_prior, resets, 'segment-wise')
        if options.verbose:
            print(f'segment-wise: {segments.count} segments, {len(x_start)} unknowns, '
                  f'delay {problem.delay}', flush=True)
        sol = least_squares(stage.fun, x_start, jac=stage.jac, bounds=(lower, upper),
                            method='trf', x_scale='jac', max_nfev=options.max_nfev,
                            ftol=1e-8, xtol=1e-8, gtol=1e-8)
        iterations['segment_wise'] = iterations.get('segment_wise', 0) + int(sol.nfev)
        # The polish starts from the better of the two in its own cost: where the segment-
        # wise estimate replays the record worse than the start, it is no step forward
        # (least_squares then only goes downhill from the start).
        if _cost(single.fun(sol.x)) < _cost(single.fun(x_start)):
            x_plant = sol.x

    if options.verbose:
        print(f'single shooting polish: {len(x_start)} unknowns, delay {problem.delay}',
              flush=True)
    sol = least_squares(single.fun, x_plant, jac=single.jac, bounds=(lower, upper),
                        method='trf', x_scale='jac', max_nfev=options.max_nfev, ftol=1e-10,
                        xtol=1e-9, gtol=1e-10)
    iterations['single_shooting'] = iterations.get('single_shooting', 0) + int(sol.nfev)
    return single, sol


# The delay is estimated as a profile: the parameters fitted at one delay (first the one the
# record carries: its node's io delay, else 0), their replay scored at every delay
# 0..max_delay at once (one batch), and a refit at the delay that scan likes best, else at a
# neighbour of the best so far; the refit that lowers the fitted cost becomes the best, until
# the scan's choice and both neighbours of the best are fitted (a minimum of the fitted cost
# over the delay). Why not before the fit, or by a cross-correlation: at the start values
# (Table 1, far from the truth) every replay, single shooting or segment-wise down to 50 ms
# segments, scored delay 0 best on records made with 2 periods (what the start leaves
# unexplained outweighs a shift of 2 ms), and the current's direct response to a voltage step
# is within its noise over a period (a record of theta alone has none). Fitted, the shift
# shows (a replay one period off costs 1.07-1.1 times the least with all four signals, whose
# cost the speed's and current's noise dominate; 3500 times from theta alone). Why the
# neighbours: parameters fitted at a wrong delay make up for part of it; from a theta-only
# record made with 3 and fitted at 2 the scan liked 2, where the fit at 3 costs 1000 times less.
MAX_DELAY_FITS = 8


def run(records: list[Record], base: PlantParameters, free: list[str],
        options: Options = Options()) -> FitResult:
    started = _time.perf_counter()
    problem = Problem(records, base, free, options)
    unknowns = problem.unknowns
    x_plant0 = np.array([u.to_x(u.start) if u.plant_name else 0.0 for u in unknowns])
    for i, u in enumerate(unknowns):
        if u.plant_name is None:
            x_plant0[i] = problem.z0[u.record][u.state_index]
            u.start = x_plant0[i]
    lower = np.array([u.lower for u in unknowns])
    upper = np.array([u.upper for u in unknowns])
    fixed = options.delay is not None
    # an estimate starts from the delay the record already carries (its node's io delay):
    # what the record's own pairing says, the replay of old
    start_delay = options.delay if fixed else min(recorded_delay(records[0]), options.max_delay)
    problem.set_delay(start_delay)
    start = _SingleShooting(problem, problem.z0, x_plant0)
    before = start.simulate([x_plant0])[0]
    nrmse_before, per_before = problem.nrmse(before)
    iterations = {}

    single, sol = _stages(problem, x_plant0, x_plant0, lower, upper, iterations)
    delays = list(range(options.max_delay + 1))
    scan, scanned, best = None, None, problem.delay
    if not fixed:
        fitted = {problem.delay: (single, sol, _cost(single.outputs_residual(sol.x)))}
        while len(fitted) < MAX_DELAY_FITS:
            if scanned != best:
                scan, scanned = problem.scan_delays(fitted[best][1].x, delays), best
            trials = [delays[int(np.argmin(scan))], best - 1, best + 1]
            trial = next((d for d in trials if d in delays and d not in fitted), None)
            if trial is None:  # the scan's best and both neighbours fitted: a minimum
                break
            problem.set_delay(trial)
            refit = _stages(problem, fitted[best][1].x, x_plant0, lower, upper, iterations,
                            polish_only=True)
            fitted[trial] = (*refit, _cost(refit[0].outputs_residual(refit[1].x)))
            if options.verbose:
                print(f'delay {trial}: cost {fitted[trial][2]:.6g} (delay {best}: '
                      f'{fitted[best][2]:.6g})', flush=True)
            if fitted[trial][2] < fitted[best][2]:
                best = trial
        problem.set_delay(best)
        single, sol, _ = fitted[best]
    converged = sol.status > 0
    reason = (sol.message if converged else
              f'no convergence within {options.max_nfev} iterations ({sol.message})')
    x = sol.x
    after = single.simulate([x])[0]
    nrmse_after, per_after = problem.nrmse(after)
    if not np.all(np.isfinite(after[np.isfinite(problem.plan.measured)])):
        converged, reason = False, 'the simulation with the best estimate became non-finite'

    J, disagreement, finite = single.checked_jacobian(x)
    residual = single.outputs_residual(x)
    # a derivative that depends on its step, or does not exist, gives no interval
    rough = ~finite | (disagreement > DERIVATIVE_LIMIT)
    std_x, corr, null_groups = _covariance(J, residual, single.mask)
    # The weak pull towards the start (PRIOR) biases a parameter the record shows only
    # faintly, and the covariance leaves it out: one Gauss-Newton step on the outputs
    # alone takes it back off (section_mass from a 0.1 Hz sine: 0.5 % low, five times its
    # interval, from the pull alone). Where it matters, the step is taken and checked.
    step = _gauss_newton_step(J, residual, ~rough)
    if np.any(np.abs(step) > 0.1 * std_x):
        x_new = np.clip(x + step, lower, upper)
        r_new = single.outputs_residual(x_new)
        if _cost(r_new) < _cost(residual):
            x = x_new
            after = single.simulate([x])[0]
            nrmse_after, per_after = problem.nrmse(after)
            J, disagreement, finite = single.checked_jacobian(x)
            residual = single.outputs_residual(x)
            rough = ~finite | (disagreement > DERIVATIVE_LIMIT)
            std_x, corr, null_groups = _covariance(J, residual, single.mask)
    std_x[rough] = np.inf
    estimate = np.array([u.from_x(v) for u, v in zip(unknowns, x)])
    interval = np.empty((len(x), 2))
    for i, u in enumerate(unknowns):
        lo_x, hi_x = x[i] - Z95 * std_x[i], x[i] + Z95 * std_x[i]
        interval[i] = (u.from_x(lo_x), u.from_x(hi_x)) if np.isfinite(std_x[i]) else (
            -math.inf if not u.log else 0.0, math.inf)
    # how far the outputs move (NRMSE, all signals) per unit of relative change
    sensitivity = np.linalg.norm(J, axis=0) * np.array(
        [1.0 if u.log else max(abs(v), 1e-12) for u, v in zip(unknowns, x)])
    resolution = fd_steps(unknowns, x, RESOLUTION)
    warnings, identifiable = _identifiability(
        unknowns, estimate, interval, corr, null_groups,
        derivative=[(not finite[i], float(disagreement[i])) if rough[i] else None
                    for i in range(len(x))],
        too_narrow=[bool(Z95 * std_x[i] < resolution[i]) for i in range(len(x))],
        weak=[float(sensitivity[i]) if 0 < sensitivity[i] < WEAK else None
              for i in range(len(x))])
    warnings += _nrmse_warnings(nrmse_before, nrmse_after)
    if not converged:
        warnings.insert(0, f'the fit did not converge: {reason}')
    params = problem.params_of(x)
    fitted_starts = single._states(x)
    if fixed or scanned != best or not np.array_equal(x, sol.x):
        delays = list(range(max(options.max_delay, problem.delay) + 1))
        scan = problem.scan_delays(x, delays)
    if not fixed and problem.delay == options.max_delay and options.max_delay > 0:
        warnings.append(f'the actuation delay is at the end of the range tried '
                        f'(0..{options.max_delay} periods): it may be longer; pass a larger '
                        f'--max-delay, or --delay')
    return FitResult(
        unknowns=unknowns, estimate=estimate, interval=interval, std_x=std_x,
        correlation=corr, identifiable=identifiable, warnings=warnings,
        nrmse_before=nrmse_before, nrmse_after=nrmse_after,
        nrmse_records=[{'before': b, 'after': a} for b, a in zip(per_before, per_after)],
        params=params, converged=converged, reason=reason,
        evaluations=problem.sim.evaluations, iterations=iterations,
        wall_time=_time.perf_counter() - started,
        initial_states=[list(map(float, z)) for z in fitted_starts],
        delay=problem.delay, delay_fixed=fixed, delay_scan=scan, period=records[0].period(),
        start_delay=start_delay)


def _gauss_newton_step(J: np.ndarray, residual: np.ndarray, usable: np.ndarray
                       ) -> np.ndarray:
    """The least-squares step -pinv(J) r over the usable columns (the others stay), with
    directions the outputs do not see left out as in ``_covariance``."""
    step = np.zeros(J.shape[1])
    cols = np.nonzero(usable & (np.linalg.norm(J, axis=0) > 0))[0]
    if cols.size == 0:
        return step
    norms = np.linalg.norm(J[:, cols], axis=0)
    Js = J[:, cols] / norms
    w, v = np.linalg.eigh(Js.T @ Js)
    keep = w >= NULL_EIGENVALUE * max(w.max(), 1e-300)
    g = v.T @ (Js.T @ residual)
    step[cols] = -(v[:, keep] @ (g[keep] / w[keep])) / norms
    return step


def _cost(r: np.ndarray) -> float:
    return 0.5 * float(r @ r)


def _nrmse_warnings(before: dict, after: dict) -> list:
    """A fit that leaves the record explained worse, or no better, than its start says so."""
    worse = [n for n in after if after[n] > 1.01 * before[n]]
    total_before = sum(v * v for v in before.values())
    total_after = sum(v * v for v in after.values())
    listed = ', '.join(f'{n} {before[n]:.4g} -> {after[n]:.4g}' for n in after)
    if worse:
        return [f'the fit made {", ".join(worse)} fit worse than the start (NRMSE {listed}): '
                f'these free parameters do not explain this record; do not use this result']
    if not total_after < 0.99 * total_before:
        return [f'the fit did not improve the NRMSE ({listed}): these free parameters do not '
                f'explain what the start leaves unexplained']
    # what a validation must show: fit >= 95 % on theta, >= 90 % on x_m
    missed = [n for n, limit in (('theta', 0.05), ('x_m', 0.10))
              if n in after and not after[n] <= limit]
    if missed:
        return [f'the fitted model still misses {", ".join(missed)} (NRMSE {listed}): these '
                f'free parameters do not explain this record, the estimates may be making up '
                f'for something else, and their intervals (statistical only) do not say so']
    return []


def _covariance(J: np.ndarray, residual: np.ndarray, mask: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, list]:
    """Standard deviations (fitted coordinates), correlation matrix and the groups of
    unknowns that move along a direction the outputs do not see (null directions of the
    Jacobian), from a sandwich covariance with a Newey-West middle term per signal."""
    p = J.shape[1]
    norms = np.linalg.norm(J, axis=0)
    null = norms == 0
    groups = [[i] for i in np.nonzero(null)[0]]
    scale = np.where(null, 1.0, 1.0 / np.where(null, 1.0, norms))
    Js = J * scale
    bread = Js.T @ Js
    w, v = np.linalg.eigh(bread)
    tiny = w < NULL_EIGENVALUE * max(w.max(), 1e-300)
    for k in np.nonzero(tiny)[0]:  # whoever takes part in an unseen direction is flagged
        members = [int(i) for i in np.nonzero((np.abs(v[:, k]) > 0.1) & ~null)[0]]
        if members:
            groups.append(members)
    for members in groups:
        null[members] = True
    w_inv = np.where(tiny, 0.0, 1.0 / np.where(tiny, 1.0, w))
    bread_inv = (v * w_inv) @ v.T
    # The residual rows are ordered (sample, signal) row-major. The scores of all signals at
    # one sample are summed before the Newey-West sum over time: the signals' residuals are
    # correlated with each other (one trajectory error moves theta and x_m alike), and a
    # middle term per signal, which leaves those cross terms out, covered the truth in
    # only 83 % of PRBS records (benchmarks/fit_coverage.py). The window is the longest
    # any one signal's residual needs.
    row_sample, row_signal = np.nonzero(mask)
    scores = np.zeros((mask.shape[0], p))
    np.add.at(scores, row_sample, Js * residual[:, None])
    window = max(_window(residual[row_signal == o]) for o in np.unique(row_signal))
    meat = _newey_west(scores, window)
    cov_s = bread_inv @ meat @ bread_inv
    cov = cov_s * np.outer(scale, scale)
    var = np.diag(cov).copy()
    var[null] = np.inf
    std = np.sqrt(np.maximum(var, 0.0))
    with np.errstate(divide='ignore', invalid='ignore'):
        d = np.sqrt(np.diag(cov))
        corr = cov / np.outer(d, d)
    corr[~np.isfinite(corr)] = 0.0
    np.fill_diagonal(corr, 1.0)
    return std, corr, groups


def _window(residual: np.ndarray) -> int:
    """Newey-West window L from a residual's own correlation: four times its integrated
    autocorrelation time (summed up to the first zero crossing), at least 1, at most a
    quarter of the samples. A quantized angle that sits still for seconds has a small but
    long-lived correlation that a first-drop rule misses, and it is what makes a slow record
    less informative than its sample count. (Computed in the frequency domain.)"""
    m = residual.shape[0]
    size = 1 << int(math.ceil(math.log2(2 * m)))
    e = residual - residual.mean()
    spec = np.fft.rfft(e, size)
    acf = np.fft.irfft(spec * np.conj(spec), size)[:m]
    if acf[0] > 0:
        acf = acf / acf[0]
        crossing = np.nonzero(acf[1:] <= 0)[0]
        window = int(crossing[0]) + 1 if crossing.size else m
        tau = 1.0 + 2.0 * float(np.sum(acf[1:window]))
    else:
        tau = 1.0
    return int(min(max(math.ceil(4 * tau), 1), max(1, m // 4)))


def _newey_west(scores: np.ndarray, window: int) -> np.ndarray:
    """sum_t sum_u s_t s_u' w(t - u), Bartlett window w(l) = 1 - |l|/(L+1) for |l| <= L
    (Parseval: in the frequency domain)."""
    m = scores.shape[0]
    size = 1 << int(math.ceil(math.log2(2 * m)))
    L = int(window)
    weights = np.zeros(size)
    lags = np.arange(L + 1)
    weights[lags] = 1.0 - lags / (L + 1)
    weights[size - lags[1:]] = weights[lags[1:]]
    f = np.fft.fft(scores, size, axis=0)
    gain = np.real(np.fft.fft(weights))
    meat = np.real((f * gain[:, None]).T @ np.conj(f)) / size
    return 0.5 * (meat + meat.T)


def _identifiability(unknowns, estimate, interval, corr, null_groups, derivative=None,
                     too_narrow=None, weak=None) -> tuple[list, list]:
    """Warnings (one line each) and a flag per unknown. The interval test is for plant
    parameters only: an initial state may well be 0. Nuisance unknowns are only reported
    through the plant parameters they are entangled with, or when their own derivative
    fails (then no interval of the fit can be trusted). ``derivative[i]``: None, or
    (the run failed, disagreement) of a derivative that failed the check; ``too_narrow[i]``:
    the interval is narrower than the finite differences resolve."""
    warnings, ok = [], [True] * len(unknowns)
    derivative = derivative or [None] * len(unknowns)
    too_narrow = too_narrow or [False] * len(unknowns)
    null = set()
    for i, u in enumerate(unknowns):
        if derivative[i] is None:
            continue
        ok[i] = False
        null.add(i)
        failed, disagreement = derivative[i]
        if failed:
            warnings.append(f'{u.name} is not identifiable here: a step of at most '
                            f'{CHECK_STEPS[1]:g} (relative) from the estimate '
                            f'{estimate[i]:.6g} makes the simulation fail (non-finite), so '
                            f'the estimate sits at the edge of what the model can simulate '
                            f'and has no interval')
        else:
            warnings.append(f'{u.name} is not identifiable here: the outputs do not change '
                            f'smoothly with it (derivatives at steps {CHECK_STEPS[0]:g} and '
                            f'{CHECK_STEPS[1]:g} differ by {100 * disagreement:.0f} %, e.g. '
                            f'stick-slip that starts a period earlier or later), so the '
                            f'estimate {estimate[i]:.6g} has no interval')
    for i, u in enumerate(unknowns):
        if i not in null and too_narrow[i] and u.plant_name:
            ok[i] = False
            null.add(i)
            warnings.append(f'{u.name}: its 95 % interval [{interval[i, 0]:.10g}, '
                            f'{interval[i, 1]:.10g}] is narrower than the fit resolves '
                            f'({RESOLUTION:g} relative): not a meaningful '
                            f'interval, the estimate {estimate[i]:.6g} is not confirmed')
    for i, u in enumerate(unknowns):
        if (i not in null and weak and weak[i] is not None and u.plant_name
                and interval[i, 1] - interval[i, 0] <= abs(estimate[i])):
            ok[i] = False
            null.add(i)
            warnings.append(f'{u.name} is only weakly identified by this record: a 10 % '
                            f'change of it moves the outputs by {0.1 * weak[i]:.2g} of their '
                            f'spread (NRMSE); its estimate {estimate[i]:.6g} and interval '
                            f'[{interval[i, 0]:.6g}, {interval[i, 1]:.6g}] hold only as far '
                            f'as the model is exact: record a run that shows it more')
    flagged = set(null)
    for members in null_groups:
        members = [i for i in members if i not in flagged]
        if not members:
            continue
        null.update(members)
        for i in members:
            ok[i] = False
        shown = [i for i in members if not unknowns[i].nuisance]
        if not shown:
            continue
        names = ', '.join(unknowns[i].name for i in shown)
        if len(members) == 1:
            warnings.append(f'{names} is not identifiable: the record does not move the outputs '
                            f'with it (it stays at its start, {estimate[shown[0]]:.6g})')
        else:
            values = ', '.join(f'{estimate[i]:.4g}' for i in shown)
            warnings.append(f'{names} are not identifiable from this record: changed together '
                            f'they leave the outputs as they are ({values} is one fit of many); '
                            f'fix all but one of them')
    for i, u in enumerate(unknowns):
        if i not in null and u.plant_name and not (
                interval[i, 1] - interval[i, 0] <= abs(estimate[i])):
            ok[i] = False
            warnings.append(f'{u.name} is not identifiable from this record: its 95 % interval '
                            f'[{interval[i, 0]:.4g}, {interval[i, 1]:.4g}] is wider than the '
                            f'estimate {estimate[i]:.4g}')
    for i in range(len(unknowns)):
        for j in range(i + 1, len(unknowns)):
            a, b = unknowns[i], unknowns[j]
            if abs(corr[i, j]) > CORRELATION_LIMIT and not (i in null or j in null) and not (
                    a.nuisance and b.nuisance):
                ok[i] = ok[j] = False
                warnings.append(f'{a.name} and {b.name} are not separately identifiable from '
                                f'this record: correlation {corr[i, j]:+.4f}; fix one of them')
    return warnings, ok
