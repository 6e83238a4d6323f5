"""What a fit reports: finite-difference steps, the covariance (Newey-West), intervals,
the Gauss-Newton polish step, NRMSE warnings and the identifiability flags.

Split out of ``fit``; import from ``conveyor_ros.twin.fit``.
"""
from __future__ import annotations

import math

import numpy as np

from .fit_problem import (
    CORRELATION_LIMIT,
    NULL_EIGENVALUE,
    Unknown,
)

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
