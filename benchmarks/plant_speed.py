#!/usr/bin/env python3
"""Real-time factor of the nonlinear plant stepper, against scipy's solve_ivp in the same run.

For N = 1, 10, 50 at the simulator node's step (1 ms), over the 10 s pulse scenario
(12 V, 0.5 s wide at t = 0.5 s): stepping one step per call, as the node does, versus
solve_ivp (LSODA, rtol 1e-6) simulating the same 10 s. Floors: real-time factor
>= 20 at N = 1 and >= 2 at N = 50, and faster than solve_ivp at every N.

    .venv/bin/python benchmarks/plant_speed.py      (or: make benchmark)
"""
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from conveyor_ros.plant import inputs  # noqa: E402
from conveyor_ros.plant.parameters import PlantParameters  # noqa: E402
from conveyor_ros.plant.simulation import DEFAULT_STEP, Plant, reference, steps_in  # noqa: E402

DURATION = 10.0
SIGNAL = inputs.pulse(12.0, 0.5, 0.5)


def stepping_wall_time(params: PlantParameters) -> float:
    plant = Plant(params, 'nonlinear', DEFAULT_STEP)
    volts = [SIGNAL(k * DEFAULT_STEP) for k in range(steps_in(DURATION, DEFAULT_STEP))]
    start = time.perf_counter()
    for voltage in volts:  # one call per 1 ms period, as the simulator node makes
        plant.advance_steps(voltage)
    return time.perf_counter() - start


def lsoda_wall_time(params: PlantParameters) -> float:
    start = time.perf_counter()
    reference('nonlinear', params, DURATION, SIGNAL, method='LSODA', rtol=1e-6, atol=1e-9,
              times=np.array([0.0, DURATION]))
    return time.perf_counter() - start


def main() -> int:
    Plant(PlantParameters(), 'nonlinear').advance_steps(0.0)  # compile (or load) the kernels
    floors = {1: 20.0, 50: 2.0}
    ok = True
    print(f'nonlinear plant, step {DEFAULT_STEP * 1e3:g} ms, {DURATION:g} s pulse scenario')
    print(f'{"N":>4} {"stepping s":>11} {"RTF":>8} {"LSODA s":>9} {"speed-up":>9}  floor')
    for sections in (1, 10, 50):
        params = PlantParameters(sections=sections)
        wall = min(stepping_wall_time(params) for _ in range(3))
        baseline = lsoda_wall_time(params)
        rtf = DURATION / wall
        floor = floors.get(sections)
        passed = rtf >= (floor or 0.0) and baseline > wall
        ok &= passed
        print(f'{sections:>4} {wall:>11.3f} {rtf:>8.1f} {baseline:>9.2f} {baseline / wall:>8.1f}x  '
              f'{"RTF >= %g, " % floor if floor else ""}faster than LSODA: '
              f'{"ok" if passed else "MISSED"}')
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
