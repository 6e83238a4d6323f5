"""``conveyor-model eig | matrices | simulate | paper``: the paper's models (``plant/cli.py``).

    conveyor-model eig --model linear --sections 1 [--json]
    conveyor-model matrices --model linearized --alpha 0.2 --q 0.5 [--json]
    conveyor-model simulate --model nonlinear --model linear --input pulse --amplitude 12 \\
        --start 0.1 --width 0.5 --duration 10 --out run.csv --plot run.png
    conveyor-model simulate --input step --duration 2            # a summary; --out - for CSV
    conveyor-model paper --out out/paper       # the paper's Fig. 3 and Fig. 4, all models
"""
from __future__ import annotations

import sys

from ..plant.argtypes import positive_int
from .common import MODEL_NAMES, handler

#: ``plant.simulation.DEFAULT_STEP`` (s), copied as MODEL_NAMES is (common.py)
DEFAULT_STEP = 1e-3
HANDLERS = 'conveyor_ros.plant.cli'


def _one_jacobian(name: str):
    """eig and matrices evaluate one Jacobian: importing numba and loading its compiled kernels
    from the cache (~0.5 s) costs far more than the plain Python kernels take, with the same
    results (plant/_jit.py runs them so where numba is missing). So in a process of its own
    (``args.own_process``: the console script, ``python -m``) that has not loaded numba, numba
    stays out of it; a caller's process is left as it is (its kernels stay compiled)."""
    run = handler(HANDLERS, name)

    def one_jacobian(args) -> int:
        if getattr(args, 'own_process', False):
            sys.modules.setdefault('numba', None)  # None: `import numba` fails, as if missing
        return run(args)
    return one_jacobian


def _common(p, many_models: bool, default_model: str) -> None:
    if many_models:
        p.add_argument('--model', action='append', choices=MODEL_NAMES,
                       help=f'one of {", ".join(MODEL_NAMES)}; repeat for several '
                            f'(default {default_model})')
    else:
        p.add_argument('--model', choices=MODEL_NAMES, default=default_model)
    p.add_argument('--sections', '-N', type=positive_int, default=None,
                   help='number of belt sections N (default from the parameters: 1)')
    p.add_argument('--params', help='a ROS 2 params YAML (e.g. config/conveyor.yaml)')
    p.add_argument('--alpha', type=float, default=0.0,
                   help='equilibrium position alpha, m (eq. 15)')
    p.add_argument('--q', type=float, default=0.5,
                   help='generalized-Jacobian weight q in [0, 1]')


def add_subcommands(sub) -> None:
    """Register eig, matrices, simulate and paper on an argparse subparsers object."""
    p = sub.add_parser('eig', help='eigenvalues')
    _common(p, True, 'linear and linearized')
    p.add_argument('--json', action='store_true')
    p.set_defaults(func=_one_jacobian('cmd_eig'), default_models=['linear', 'linearized'])

    p = sub.add_parser('matrices', help='A, B, C, D')
    _common(p, False, 'linear')
    p.add_argument('--json', action='store_true')
    p.set_defaults(func=_one_jacobian('cmd_matrices'))

    p = sub.add_parser('simulate', help='fixed-step simulation to CSV and PNG')
    _common(p, True, 'nonlinear')
    p.add_argument('--duration', type=float, default=10.0, help='s')
    p.add_argument('--step', type=float, default=DEFAULT_STEP, help='integration step, s')
    p.add_argument('--record', type=float, default=0.0, help='CSV row spacing, s (0: every step)')
    p.add_argument('--initial', action='append', default=[], metavar='NAME=VALUE',
                   help='initial state, e.g. --initial x_m=0.1 --initial theta=0.785')
    p.add_argument('--input', choices=('zero', 'step', 'pulse', 'csv'), default='zero')
    p.add_argument('--amplitude', type=float, default=12.0, help='V')
    p.add_argument('--start', type=float, default=0.0, help='s')
    p.add_argument('--width', type=float, default=0.5, help='pulse width, s')
    p.add_argument('--csv', help='with --input csv: a CSV of time,voltage rows (s, V), each '
                   'voltage held until the next row; the last one holds to --duration')
    p.add_argument('--out', help='CSV file (one per model, suffixed, when several); "-" writes '
                   'the CSV to stdout. Without --out a short summary is printed')
    p.add_argument('--plot', help='PNG file with all models overlaid')
    p.set_defaults(func=handler(HANDLERS, 'cmd_simulate'), default_models=['nonlinear'])

    p = sub.add_parser('paper', help="regenerate the paper's Fig. 3 and Fig. 4")
    p.add_argument('--out', default='out/paper', help='folder')
    p.add_argument('--sections', '-N', type=positive_int, default=None)
    p.add_argument('--params', help='a ROS 2 params YAML')
    p.add_argument('--duration', type=float, default=10.0, help='s')
    p.add_argument('--step', type=float, default=DEFAULT_STEP, help='s')
    p.set_defaults(func=handler(HANDLERS, 'cmd_paper'))
