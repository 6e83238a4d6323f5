#!/usr/bin/env python3
"""Identification speed: the six-parameter fit on 20 s of 1 kHz data.

A synthetic record of the "true" conveyor (Table 1 with spring_k x1.3, spring_b x0.6,
coulomb_per_kg x1.5, lugre_sigma1 x0.7, viscous_friction x1.4, resistance x1.2; N = 1; PRBS
+-4 V; 4096-count encoder, 0.1 mm load noise) is fitted from Table 1:

- fast: ``twin.fit`` (the compiled RODAS4 stepper, batched finite differences over both
  cores, segment-wise then single-shooting least squares);
- naive: ``scipy.optimize.least_squares`` (trf, its own 2-point finite differences) over
  ``plant.simulation.reference`` (solve_ivp Radau, rtol 1e-6, atol 1e-9, restarted at every
  voltage change), single shooting on the same normalized residuals, from the same start.

The naive fit is capped (``--naive-seconds``, default 120 s of its model evaluations): its
full time is extrapolated as (seconds per naive evaluation) x (model evaluations the fast fit
needed, its covariance Jacobian included). The time it actually spent, still unconverged, is
printed as a bound that needs no extrapolation. Floors: fast under 60 s, and at least 10x
faster than naive.

    .venv/bin/python benchmarks/fit_speed.py [--naive-seconds 120]
"""
import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from conveyor_ros.plant import inputs  # noqa: E402
from conveyor_ros.plant.backend import SensorModel  # noqa: E402
from conveyor_ros.plant.parameters import PlantParameters  # noqa: E402
from conveyor_ros.plant.simulation import InitialState, reference  # noqa: E402
from conveyor_ros.twin import excitation, fit, synthetic  # noqa: E402
from conveyor_ros.twin.data import SIGNALS  # noqa: E402
from conveyor_ros.twin.replay import whole_records  # noqa: E402

FACTORS = {'spring_k': 1.3, 'spring_b': 0.6, 'coulomb_per_kg': 1.5, 'lugre_sigma1': 0.7,
           'viscous_friction': 1.4, 'resistance': 1.2}
DURATION = 20.0


class Budget(Exception):
    pass


def naive_fit(record, base, problem, seconds):
    """least_squares over solve_ivp, stopped after `seconds` of model evaluations."""
    from scipy.optimize import least_squares
    names = list(FACTORS)
    z0 = problem.z0[0]
    lay = problem.layout
    initial = InitialState(load_position=z0[lay.load_position], motor_angle=z0[lay.motor_angle],
                           load_velocity=z0[lay.load_velocity],
                           motor_velocity=z0[lay.motor_velocity],
                           armature_current=z0[lay.armature_current],
                           section_positions=tuple(z0[1:lay.bodies]))
    change = np.nonzero(np.diff(record.voltage) != 0)[0] + 1
    knots = np.concatenate([[0], change])
    signal = inputs.PiecewiseConstant(tuple(record.time[knots]), tuple(record.voltage[knots]))
    weights = problem.weights
    mask = weights > 0
    y = np.nan_to_num(problem.plan.measured)
    index = [lay.motor_angle, lay.motor_velocity, lay.armature_current, lay.load_position]
    log = {'evaluations': 0, 'seconds': 0.0, 'best': (np.inf, None)}

    def residual(x):
        if log['seconds'] > seconds:
            raise Budget()
        start = time.perf_counter()
        params = base.replace(**{n: float(np.exp(v)) if n != 'spring_b' else float(v)
                                 for n, v in zip(names, x)})
        try:
            run = reference('nonlinear', params, record.time[-1], signal, initial,
                            times=record.time, rtol=1e-6, atol=1e-9)
            out = run.states[:, index]
            r = ((out - y) * weights)[mask]
        except RuntimeError:
            r = np.full(int(mask.sum()), 1e6)
        log['seconds'] += time.perf_counter() - start
        log['evaluations'] += 1
        cost = 0.5 * float(r @ r)
        if cost < log['best'][0]:
            log['best'] = (cost, out)
        return r

    x0 = np.array([np.log(getattr(base, n)) if n != 'spring_b' else getattr(base, n)
                   for n in names])
    try:
        least_squares(residual, x0, method='trf', jac='2-point', x_scale='jac')
        finished = True
    except Budget:
        finished = False
    nrmse = problem.nrmse(np.concatenate([log['best'][1]], axis=0))[0]
    return log, finished, nrmse


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--naive-seconds', type=float, default=120.0)
    args = parser.parse_args()
    table1 = PlantParameters()
    true = table1.replace(**{k: getattr(table1, k) * f for k, f in FACTORS.items()})
    times, volts = excitation.prbs(4.0, DURATION, seed=5)
    run = synthetic.run(true, times, volts, DURATION,
                        SensorModel(encoder_resolution=4096, load_position_noise=1e-4,
                                    noise_seed=105))
    record = run.record('prbs')
    print(f'record: {record.samples} samples at 1 kHz over {record.duration:.3f} s, signals '
          f'{", ".join(record.signals)}; N = 1; six parameters from Table 1')
    warm = fit.Problem([record], table1, ['spring_k'], fit.Options())  # load the kernels
    warm.sim.run([table1], np.array([warm.z0]), warm.plan, whole_records(warm.plan))

    start = time.perf_counter()
    result = fit.run([record], table1, list(FACTORS), fit.Options())
    fast = time.perf_counter() - start
    errors = {u.name: 100 * (e / getattr(true, u.name) - 1)
              for u, e in zip(result.unknowns, result.estimate) if u.plant_name}
    print(f'fast : {fast:7.2f} s wall, {result.evaluations:.0f} model evaluations (record '
          f'simulations; {", ".join(f"{k} {v}" for k, v in result.iterations.items())} '
          f'least_squares evaluations), {fast / result.evaluations * 1e3:.1f} ms each')
    print('       final NRMSE ' + ', '.join(f'{s} {result.nrmse_after[s]:.3g}' for s in SIGNALS))
    print('       error vs truth ' + ', '.join(f'{k} {v:+.4f} %' for k, v in errors.items()))

    problem = fit.Problem([record], table1, list(FACTORS), fit.Options(estimate_start=False))
    log, finished, nrmse = naive_fit(record, table1, problem, args.naive_seconds)
    per = log['seconds'] / max(1, log['evaluations'])
    if finished:
        naive, how = log['seconds'], 'ran to convergence'
    else:
        naive = per * result.evaluations
        how = (f'stopped after {log["evaluations"]} evaluations ({log["seconds"]:.0f} s); '
               f'extrapolated to the fast fit\'s {result.evaluations:.0f} evaluations')
    print(f'naive: {naive:7.1f} s wall ({how}), {per:.2f} s per evaluation')
    print('       NRMSE at its best so far ' + ', '.join(f'{s} {nrmse[s]:.3g}' for s in SIGNALS))
    speedup = naive / fast
    ok = fast < 60.0 and speedup >= 10.0 and result.converged
    measured = '' if finished else (f' (from the naive time actually spent, not yet converged: '
                                    f'at least {log["seconds"] / fast:.0f}x)')
    print(f'speed-up {speedup:.0f}x{measured}; floors: fast < 60 s '
          f'{"ok" if fast < 60 else "MISSED"}, >= 10x {"ok" if speedup >= 10 else "MISSED"}')
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
