#!/usr/bin/env python3
"""How often the fit's 95 % intervals cover the truth (what "a 95 % interval" must mean).

The six-parameter recovery of test/test_twin_fit.py (the "true" conveyor far from Table 1,
N = 1, PRBS +-4 V, a 4096-count encoder, 0.1 mm load noise, white noise on omega and current
as test/helpers/twin_helpers.py puts it) over ``--seeds`` records, PRBS seed s and noise seed
1000 + s for s = first, first + 1, ... (consecutive: no seed is picked or left out). For each
parameter: how many of its intervals cover the truth, and the rms of z = (estimate - truth) /
standard deviation (1 when the intervals are as wide as they should be).

Beside the fit's own covariance, the same fits with the middle term the fit used before
(Newey-West per signal, the signals' cross terms left out), for comparison.

    .venv/bin/python benchmarks/fit_coverage.py [--seeds 20] [--first 100] [--duration 20]
"""
import argparse
import math
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, 'test', 'helpers'))

from twin_helpers import SIX, record_run, truth  # noqa: E402

from conveyor_ros.plant.parameters import PlantParameters  # noqa: E402
from conveyor_ros.twin import fit  # noqa: E402


def per_signal_std(J, residual, mask):
    """The former covariance: sandwich with a Newey-West middle term summed per signal."""
    norms = np.linalg.norm(J, axis=0)
    norms = np.where(norms > 0, norms, 1.0)
    Js = J / norms
    bread_inv = np.linalg.pinv(Js.T @ Js)
    row_signal = np.nonzero(mask)[1]
    meat = np.zeros((J.shape[1], J.shape[1]))
    for o in np.unique(row_signal):
        rows = row_signal == o
        meat += fit._newey_west(Js[rows] * residual[rows, None], fit._window(residual[rows]))
    cov = bread_inv @ meat @ bread_inv / np.outer(norms, norms)
    return np.sqrt(np.maximum(np.diag(cov), 0.0))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--seeds', type=int, default=20)
    parser.add_argument('--first', type=int, default=100)
    parser.add_argument('--duration', type=float, default=20.0)
    args = parser.parse_args()
    true = truth(1)
    captured = {}
    covariance = fit._covariance

    def capture(J, residual, mask):  # the Jacobian and residuals the intervals come from
        captured.update(J=J.copy(), residual=residual.copy(), mask=mask.copy())
        return covariance(J, residual, mask)

    fit._covariance = capture
    z_new, z_old, started = [], [], time.perf_counter()
    print(f'{args.seeds} PRBS records of {args.duration:g} s (seeds {args.first}..'
          f'{args.first + args.seeds - 1}), six parameters from Table 1; z per parameter '
          f'({", ".join(SIX)})')
    for seed in range(args.first, args.first + args.seeds):
        record = record_run(true, 'prbs', args.duration, seed=seed,
                            noise_seed=1000 + seed).record()
        result = fit.run([record], PlantParameters(), SIX, fit.Options())
        index = [i for i, u in enumerate(result.unknowns) if u.plant_name]
        error = np.array([result.unknowns[i].to_x(result.estimate[i])
                          - result.unknowns[i].to_x(getattr(true, result.unknowns[i].name))
                          for i in index])
        z_new.append(error / result.std_x[index])
        z_old.append(error / per_signal_std(captured['J'], captured['residual'],
                                            captured['mask'])[index])
        flags = '' if all(result.identifiable[i] for i in index) else '  (flagged)'
        print(f'  seed {seed}: z ' + ' '.join(f'{v:+5.2f}' for v in z_new[-1]) + flags,
              flush=True)
    for label, z in (('fit (summed scores)', z_new), ('former (per signal)', z_old)):
        z = np.array(z)
        inside = np.abs(z) <= fit.Z95
        print(f'{label}: {100 * inside.mean():.0f} % of {inside.size} intervals cover the '
              f'truth; per parameter ' + ', '.join(
                  f'{n} {100 * c:.0f} %' for n, c in zip(SIX, inside.mean(axis=0))))
        print(' ' * len(label) + '  rms z ' + ', '.join(
            f'{n} {math.sqrt(v):.2f}' for n, v in zip(SIX, (z ** 2).mean(axis=0))))
    print(f'{time.perf_counter() - started:.0f} s')
    return 0


if __name__ == '__main__':
    sys.exit(main())
