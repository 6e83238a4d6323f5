"""``conveyor-model excite | fit | validate``: the digital-twin workflow from a shell.

    conveyor-model excite --kind prbs --amplitude 4 --duration 20 --seed 1 --out prbs.csv
    conveyor-model fit --data run.mcap [--data run2.csv] --model nonlinear [--sections N] \\
        [--params base.yaml] --free spring_k,coulomb_per_kg --out fitted.yaml [--plot fit.png]
    conveyor-model validate --data check.mcap --params fitted.yaml [--plot cmp.png] [--json]

``add_subcommands(subparsers)`` registers the three on ``conveyor-model``'s parser
(``plant/cli.py``); ``main`` here runs them alone. Errors are one line and exit status 2; a fit
that does not converge exits 1 after writing its best estimate.
"""
from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import sys

from ..plant.argtypes import non_negative_float, positive_float, positive_int
from ..plant.models import MODEL_NAMES

PROG = 'conveyor-model'


class TwinError(ValueError):
    """A usage problem found by a handler (one line, exit status 2)."""


def add_subcommands(subparsers) -> None:
    """Register excite, fit and validate on an argparse subparsers object."""
    from .excitation import KINDS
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
    p.set_defaults(func=cmd_excite)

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
    p.add_argument('--max-evaluations', type=positive_int, default=40,
                   help='least_squares evaluations per stage before giving up (default 40)')
    p.set_defaults(func=cmd_fit)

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
    p.set_defaults(func=cmd_validate)


# ---------------------------------------------------------------------------- excite
def cmd_excite(args) -> int:
    from . import excitation
    times, values = excitation.profile(args.kind, args.amplitude, args.duration, args.seed,
                                       args.rate_hz)
    out = args.out or '/dev/stdout'
    try:
        excitation.write_csv(out, times, values)
    except OSError as error:
        raise TwinError(f'cannot write {out!r}: {error.strerror}') from None
    if args.out:
        print(f'wrote {args.out}: {args.kind}, {args.duration:g} s, {len(times)} rows, '
              f'within +-{args.amplitude:g} V', file=sys.stderr)
    return 0


# ---------------------------------------------------------------------------- shared
def _plant(values: dict, sections: int | None):
    from ..plant.parameters import PlantParameters
    values = dict(values)
    if sections is not None:
        values['sections'] = sections
    return PlantParameters.from_mapping(values)


def _model_of(values: dict, model: str | None) -> str:
    model = model or values.get('model', 'nonlinear')
    if model not in MODEL_NAMES:
        raise TwinError(f"parameter 'model' = {model!r} is invalid: allowed one of "
                        f"{', '.join(MODEL_NAMES)}")
    return model


def _load_records(paths: list[str], torque_constant: float):
    from . import data
    return [data.load(path, torque_constant) for path in paths]


def _fmt(value: float, digits: int = 6) -> str:
    if not math.isfinite(value):
        return str(value)
    return f'{value:.{digits}g}'


def _digits(estimate: float, low: float, high: float) -> int:
    """Enough significant digits to tell an interval's ends from the estimate."""
    width = high - low
    if not (math.isfinite(width) and width > 0 and estimate != 0):
        return 6
    return int(min(10, max(6, math.ceil(math.log10(abs(estimate) / width)) + 2)))


def _interval(estimate: float, low: float, high: float) -> tuple[str, str]:
    d = _digits(estimate, low, high)
    return _fmt(estimate, d), f'[{_fmt(low, d)}, {_fmt(high, d)}]'


# ---------------------------------------------------------------------------- fit
def cmd_fit(args) -> int:
    from . import fit, paramfile, validate
    values, base_source = paramfile.base_values(args.params)
    base = _plant(values, args.sections)
    model = _model_of(values, args.model)
    free = fit.parse_free(args.free, base.sections)
    records = _load_records(args.data, base.torque_constant)
    print(f'fitting {", ".join(free)} of the {model} model (N = {base.sections}) to '
          f'{len(records)} record(s)...', file=sys.stderr, flush=True)
    options = fit.Options(model=model, step=args.step, segment=args.segment,
                          max_nfev=args.max_evaluations)
    result = fit.run(records, base, free, options)
    units = {name: meta['unit'] for name, meta in fit.plant_metadata().items()}

    fitted = dict(values)
    fitted['model'] = model
    fitted['sections'] = base.sections
    for u, estimate in zip(result.unknowns, result.estimate):
        if u.plant_name:
            fitted[u.plant_name] = float(estimate)
    stamp = datetime.datetime.now().astimezone().isoformat(timespec='seconds')
    comments = [f'Fitted by `conveyor-model fit` on {stamp}.',
                'Load with: ros2 run conveyor_ros simulator --ros-args --params-file '
                f'{os.path.basename(args.out)}', '',
                f'model {model}, N = {base.sections}, integration step '
                f'{_step_of(records, args.step):g} s; start values and everything not fitted '
                f'from {base_source}']
    comments += [f'data: {r.describe()}' for r in records]
    comments.append('fit: segment-wise (%s s segments), then single shooting over each record; '
                    '%s' % (_fmt(args.segment), 'converged' if result.converged else
                            f'DID NOT CONVERGE: {result.reason}'))
    for i, u in enumerate(result.unknowns):
        if u.plant_name:
            value, interval = _interval(result.estimate[i], *result.interval[i])
            comments.append(f'  {u.name} = {value} {units[u.name]}, 95 % {interval}, '
                            f'{100 * result.change()[i]:+.2f} % from {_fmt(u.start)}')
    comments.append('NRMSE before -> after: ' + ', '.join(
        f'{name} {result.nrmse_before[name]:.4g} -> {result.nrmse_after[name]:.4g}'
        for name in result.nrmse_after))
    comments += [f'WARNING: {w}' for w in result.warnings]
    paramfile.write_fitted(args.out, fitted, comments)

    if args.plot:
        try:
            before = validate.replay(records, base, model, args.step)
            after = validate.replay(records, result.params, model, args.step,
                                    starts=result.initial_states)
            validate.plot(args.plot, after, f'fit of {", ".join(free)} ({model}, N = '
                          f'{base.sections})', before=before)
        except OSError as error:
            raise TwinError(f'cannot write the plot {args.plot!r}: {error.strerror}') from None

    if args.json:
        print(json.dumps(_fit_json(result, records, model, base, args, units), indent=1))
    else:
        _print_fit(result, records, units)
    for warning in result.warnings:
        print(f'{PROG}: warning: {warning}', file=sys.stderr)
    print(f'wrote {args.out}' + (f' and {args.plot}' if args.plot else ''), file=sys.stderr)
    if not result.converged:
        print(f'{PROG}: error: the fit did not converge ({result.reason}); the best estimate is '
              f'in {args.out}', file=sys.stderr)
        return 1
    return 0


def _step_of(records, step) -> float:
    return float(step or records[0].metadata.get('integration_step') or records[0].period())


def _fit_json(result, records, model, base, args, units) -> dict:
    names = [u.name for u in result.unknowns]
    change = result.change()
    return {
        'model': model, 'sections': base.sections, 'out': args.out,
        'data': [{'source': r.source, 'samples': r.samples, 'duration': r.duration,
                  'signals': list(r.signals)} for r in records],
        'parameters': {u.name: {
            'estimate': float(result.estimate[i]), 'start': float(u.start),
            'change': None if not math.isfinite(change[i]) else float(change[i]),
            'interval95': [float(v) for v in result.interval[i]],
            'unit': units.get(u.plant_name, '') if u.plant_name else '',
            'identifiable': bool(result.identifiable[i]),
            'nuisance': bool(u.nuisance)} for i, u in enumerate(result.unknowns)},
        'nrmse': {'before': result.nrmse_before, 'after': result.nrmse_after,
                  'per_record': result.nrmse_records},
        'correlation': {'names': names, 'matrix': result.correlation.round(6).tolist()},
        'unidentifiable': [u.name for u, ok in zip(result.unknowns, result.identifiable)
                           if not ok and not u.nuisance],
        'warnings': result.warnings, 'converged': result.converged, 'reason': result.reason,
        'model_evaluations': round(result.evaluations, 2), 'iterations': result.iterations,
        'wall_time': round(result.wall_time, 3)}


def _print_fit(result, records, units) -> None:
    for r in records:
        print(f'data: {r.describe()}')
    print(f'{"parameter":<20}{"start":>10}{"estimate":>16}   {"95 % interval":<34}'
          f'{"change":>9}')
    change = result.change()
    for i, u in enumerate(result.unknowns):
        if not u.plant_name:
            continue
        value, interval = _interval(result.estimate[i], *result.interval[i])
        flag = '' if result.identifiable[i] else '  NOT IDENTIFIABLE'
        print(f'{u.name:<20}{_fmt(u.start):>10} {value:>15}   {interval:<34}'
              f'{100 * change[i]:>+8.2f} % {units[u.name]}{flag}')
    others = [i for i, u in enumerate(result.unknowns) if not u.plant_name]
    if others:
        print('initial state' + (' (measured start positions, estimated along)'
                                 if all(result.unknowns[i].nuisance for i in others) else ''))
        for i in others:
            u = result.unknowns[i]
            print(f'  {u.name:<26} {_fmt(u.start):>12} {_fmt(result.estimate[i]):>13}   '
                  f'[{_fmt(result.interval[i, 0])}, {_fmt(result.interval[i, 1])}]')
    print(f'{"NRMSE":<10}{"before":>12}{"after":>12}')
    for name, after in result.nrmse_after.items():
        print(f'{name:<10}{result.nrmse_before[name]:>12.4g}{after:>12.4g}')
    plant = [i for i, u in enumerate(result.unknowns) if u.plant_name]
    print('correlation:')
    width = max(len(result.unknowns[i].name) for i in plant) + 2
    print(' ' * width + ''.join(f'{result.unknowns[j].name[:9]:>10}' for j in plant))
    for i in plant:
        print(f'{result.unknowns[i].name:<{width}}' + ''.join(
            f'{result.correlation[i, j]:>10.3f}' for j in plant))
    stages = ', '.join(f'{k.replace("_", " ")} {v}' for k, v in result.iterations.items())
    print(f'model evaluations: {result.evaluations:.0f} record simulations ({stages} '
          f'least_squares evaluations), {result.wall_time:.1f} s')
    print(f'converged: {"yes" if result.converged else "NO"} ({result.reason})')


# ---------------------------------------------------------------------------- validate
def cmd_validate(args) -> int:
    from . import paramfile, validate
    values = paramfile.read_simulator_parameters(args.params)
    params = _plant(values, args.sections)
    model = _model_of(values, args.model)
    records = _load_records(args.data, params.torque_constant)
    replays = validate.replay(records, params, model, args.step)
    worst = min(v for rp in replays for v in rp.fit.values())
    if args.plot:
        try:
            validate.plot(args.plot, replays, f'validation of {os.path.basename(args.params)} '
                          f'({model}, N = {params.sections})')
        except OSError as error:
            raise TwinError(f'cannot write the plot {args.plot!r}: {error.strerror}') from None
    if args.json:
        print(json.dumps({'params': args.params, 'model': model, 'sections': params.sections,
                          'records': [{'source': rp.record.source, 'samples': rp.record.samples,
                                       'duration': rp.record.duration, 'fit_percent': rp.fit}
                                      for rp in replays]}, indent=1))
    else:
        for rp in replays:
            print(f'{rp.record.describe()}')
            for name, value in rp.fit.items():
                print(f'  {name:<8} fit {value:7.2f} %')
    if args.plot:
        print(f'wrote {args.plot}', file=sys.stderr)
    if args.min_fit is not None and not worst >= args.min_fit:
        print(f'{PROG}: error: a signal fits {worst:.2f} %, below --min-fit {args.min_fit:g} %',
              file=sys.stderr)
        return 1
    return 0


# ---------------------------------------------------------------------------- alone
def build_parser() -> argparse.ArgumentParser:
    from ..plant.cli import _OneLineErrors
    parser = _OneLineErrors(prog=PROG, description=__doc__.split('\n')[0])
    sub = parser.add_subparsers(dest='command', required=True, parser_class=_OneLineErrors)
    add_subcommands(sub)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ValueError as error:  # DataError, FitError, ParameterError, ...: all one line
        print(f'{PROG}: error: {error}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
