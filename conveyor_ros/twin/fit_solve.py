"""Solving the fit: the single-shooting objective and its Jacobians, the two stages, the
delay profile loop and ``run``.

Split out of ``fit``; import from ``conveyor_ros.twin.fit``.
"""
from __future__ import annotations

import math
import time as _time

import numpy as np

from ..plant.parameters import PlantParameters
from .data import Record, recorded_delay
from .fit_problem import (
    PRIOR,
    Z95,
    FitResult,
    Options,
    Problem,
    _cost,
    _finite_residual,
)
from .fit_report import (
    CHECK_STEPS,
    DERIVATIVE_LIMIT,
    FD_STEP,
    RESOLUTION,
    WEAK,
    _covariance,
    _gauss_newton_step,
    _identifiability,
    _nrmse_warnings,
    fd_steps,
)
from .replay import cut, whole_records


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
