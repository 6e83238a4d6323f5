"""``conveyor-model excite | fit | validate``: the digital twin (handlers in ``twin/cli.py``)."""
from __future__ import annotations

import argparse

from ..plant.argtypes import non_negative_float, positive_float, positive_int
from .common import MODEL_NAMES, handler

#: ``twin.excitation.KINDS``, here so that building the parser does not load the twin
#: (test_plant_cli.py checks the two agree)
KINDS = ('prbs', 'chirp', 'steps')
HANDLERS = 'conveyor_ros.twin.cli'
#: ``plant.simulation.MAX_ACTUATION_DELAY``: the simulator's actuation_delay range, periods
#: (here so that building the parser loads no plant; test_twin_delay.py checks they agree)
MAX_ACTUATION_DELAY = 50


def delay_periods(text: str) -> int:
    """A delay in whole control periods, 0..MAX_ACTUATION_DELAY."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not an integer') from None
    if not 0 <= value <= MAX_ACTUATION_DELAY:
        raise argparse.ArgumentTypeError(f'{value} is invalid: allowed integer in '
                                         f'[0, {MAX_ACTUATION_DELAY}] periods')
    return value


def add_subcommands(subparsers) -> None:
    """Register excite, fit and validate on an argparse subparsers object."""
    p = subparsers.add_parser('excite', help='an excitation voltage profile (CSV time,voltage)',
                              description='Voltage profiles for identification: prbs (several '
                              'parameters at once), chirp (resonances; validation), steps '
                              '(steady-state friction and motor constants). See '
                              'conveyor_ros/twin/excitation.py for which suits which.')
    p.add_argument('--kind', choices=KINDS, required=True)
    p.add_argument('--amplitude', type=positive_float, required=True, help='V')
    p.add_argument('--duration', type=positive_float, required=True, help='s')
    p.add_argument('--seed', type=int, default=0, help='prbs: random seed (default 0)')
    p.add_argument('--rate-hz', type=positive_float, default=1000.0,
                   help='time grid of the holds and the chirp samples (default 1000)')
    p.add_argument('--out', help='CSV file (default: standard output)')
    p.set_defaults(func=handler(HANDLERS, 'cmd_excite'))

    p = subparsers.add_parser('fit', help='fit plant parameters to recorded runs',
                              description='Nonlinear least squares on the simulated output '
                              'error (segment-wise, then single shooting); writes a params '
                              'file the simulator loads as it is.')
    p.add_argument('--data', action='append', required=True, metavar='RUN',
                   help='an MCAP record or a CSV time,voltage,theta[,omega][,current][,x_m]; '
                        'repeat for several')
    p.add_argument('--model', choices=MODEL_NAMES, default=None,
                   help='default: the base params file\'s model (nonlinear)')
    p.add_argument('--sections', '-N', type=positive_int, default=None,
                   help='belt sections N (default: the base params file\'s)')
    p.add_argument('--params', help='base params YAML: start values and everything not fitted '
                                    '(default config/conveyor.yaml)')
    p.add_argument('--free', action='append', required=True, metavar='NAME[,NAME...]',
                   help='parameters to fit: Table 1 names and initial_* state entries')
    p.add_argument('--out', required=True, help='the fitted params YAML to write')
    p.add_argument('--plot', help='PNG of measured vs start and fitted, with residuals')
    p.add_argument('--json', action='store_true', help='the result as JSON on standard output')
    p.add_argument('--step', type=positive_float, default=None,
                   help='integration step, s (default: the record\'s, else its sample period)')
    p.add_argument('--segment', type=non_negative_float, default=1.0,
                   help='segment length of the segment-wise stage, s (0 skips it; default 1)')
    p.add_argument('--max-evaluations', type=positive_int, default=100,
                   help='least_squares evaluations per stage before giving up (default 100)')
    p.add_argument('--delay', type=delay_periods, default=None, metavar='N',
                   help='the rig\'s actuation delay, control periods from a recorded voltage '
                        'to the plant, as given (default: estimated, 0..--max-delay); written '
                        'to the out file as actuation_delay')
    p.add_argument('--max-delay', type=delay_periods, default=20, metavar='D',
                   help='the estimated delay is one of 0..D periods (default 20)')
    p.set_defaults(func=handler(HANDLERS, 'cmd_fit'))

    p = subparsers.add_parser('validate', help='replay records through a parameter set',
                              description='Replays each record\'s applied voltage from its '
                              'initial state; fit per signal = 100 (1 - |y - y_sim| / '
                              '|y - mean(y)|) %.')
    p.add_argument('--data', action='append', required=True, metavar='RUN')
    p.add_argument('--params', required=True, help='params YAML (e.g. the fitted.yaml)')
    p.add_argument('--model', choices=MODEL_NAMES, default=None,
                   help='default: the params file\'s model (nonlinear)')
    p.add_argument('--sections', '-N', type=positive_int, default=None)
    p.add_argument('--step', type=positive_float, default=None, help='integration step, s')
    p.add_argument('--plot', help='PNG of measured vs simulated, with residuals')
    p.add_argument('--json', action='store_true')
    p.add_argument('--min-fit', type=float, default=None, metavar='PERCENT',
                   help='exit status 1 when a signal fits worse than this')
    p.add_argument('--delay', type=delay_periods, default=None, metavar='N',
                   help='replay with this actuation delay, periods (default: the params '
                        'file\'s actuation_delay, else 0)')
    p.set_defaults(func=handler(HANDLERS, 'cmd_validate'))
