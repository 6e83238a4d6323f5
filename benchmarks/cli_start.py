"""Start-up time of the command-line tools against ``python -c "import numpy, scipy.linalg"``.

    .venv/bin/python benchmarks/cli_start.py [--runs 5]

Each command runs ``--runs`` times, interleaved with the baseline (so a busy machine slows
both alike); the table gives the median wall times and their ratio. The target:
``conveyor-model --help`` and ``conveyor-model eig`` within 1.5x of the baseline, the imports a
model's numbers need at all. The node has no ``--help``: its earliest exit is a params file
that does not exist (after its imports, before rclpy.init).
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

TARGET = 1.5
BIN = os.path.dirname(sys.executable)  # the console scripts beside this Python (the venv's)
BASELINE = [sys.executable, '-c', 'import numpy, scipy.linalg']
COMMANDS = [
    ('conveyor-model --help', ['conveyor-model', '--help']),
    ('conveyor-model eig --model linear', ['conveyor-model', 'eig', '--model', 'linear']),
    ('conveyorctl --help', ['conveyorctl', '--help']),
    ('play --help', ['play', '--help']),
    ('simulator, missing params file', ['simulator', '--ros-args', '--params-file',
                                        '/nonexistent/conveyor.yaml']),
]
#: the exit status each command ends with (the node's: a start-up error)
EXPECTED = {'simulator, missing params file': 2}


def wall_time(argv: list[str], expected: int = 0) -> float:
    start = time.perf_counter()
    done = subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    elapsed = time.perf_counter() - start
    if done.returncode != expected:
        sys.exit(f'cli_start: {" ".join(argv)} exited {done.returncode} (expected {expected}): '
                 f'{done.stderr.strip()[-300:]}')
    return elapsed


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--runs', '-n', type=int, default=5, help='runs of each (default 5)')
    args = parser.parse_args()
    if args.runs < 1:
        parser.error('--runs must be >= 1')
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')  # the node: loopback
    commands = [(label, [os.path.join(BIN, argv[0]), *argv[1:]]) for label, argv in COMMANDS]
    for label, argv in commands:  # warm the file cache and __pycache__ once, untimed
        wall_time(argv, EXPECTED.get(label, 0))
    wall_time(BASELINE)
    baseline: list[float] = []
    times: dict[str, list[float]] = {label: [] for label, _ in commands}
    for _ in range(args.runs):
        for label, argv in commands:
            baseline.append(wall_time(BASELINE))
            times[label].append(wall_time(argv, EXPECTED.get(label, 0)))
    base = statistics.median(baseline)
    print(f'median of {args.runs} runs; baseline python -c "import numpy, scipy.linalg" '
          f'{base:.3f} s')
    print(f'{"command":<36}{"median [s]":>11}{"ratio":>8}  within {TARGET:g}x')
    for label, values in times.items():
        median = statistics.median(values)
        ratio = median / base
        print(f'{label:<36}{median:>11.3f}{ratio:>8.2f}  {"yes" if ratio <= TARGET else "no"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
