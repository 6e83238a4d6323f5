"""``conveyor-model excite | fit | validate``: the digital-twin workflow from a shell.

    conveyor-model excite --kind prbs --amplitude 4 --duration 20 --seed 1 --out prbs.csv
    conveyor-model fit --data run.mcap [--data run2.csv] --model nonlinear [--sections N] \\
        [--params base.yaml] --free spring_k,coulomb_per_kg --out fitted.yaml [--plot fit.png] \\
        [--delay N | --max-delay D]
    conveyor-model validate --data check.mcap --params fitted.yaml [--plot cmp.png] [--json] \\
        [--delay N]

These are their handlers; their arguments are in ``conveyor_ros/cli/twin.py``, which imports
this module only when one of them runs. Errors are one line and exit status 2 (``cli/main.py``
prints every ValueError so); a fit that does not converge exits 1 after writing its best
estimate.
"""
from __future__ import annotations

import datetime
import json
import math
import os
import sys

from conveyor_ros.errors import ConveyorError

from ..plant.models import MODEL_NAMES

PROG = 'conveyor-model'
#: the simulator's rate_hz where a params file has none (InterfaceSettings' default;
#: test_twin_delay.py checks they agree): the unit of its actuation_delay
DEFAULT_RATE_HZ = 1000.0


class TwinError(ConveyorError, ValueError):
    """A usage problem found by a handler (one line, exit status 2)."""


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
    """Each record, or where its driver stalled, its parts between the stalls (said)."""
    from . import data
    out = []
    for path in paths:
        record = data.load(path, torque_constant)
        parts = data.pieces(record)
        if record.stalls:
            print(f'{os.path.basename(path)}: the driver stalled {len(record.stalls)} time(s) '
                  f'while it recorded ({data.describe_stalls(record)}); what the drive did '
                  f'then is not in the record, so it is used as {len(parts)} part(s), '
                  f'{sum(p.duration for p in parts):.2f} s of its {record.duration:.2f} s',
                  file=sys.stderr)
        out.extend(parts)
    return out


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
                          max_nfev=args.max_evaluations, delay=args.delay,
                          max_delay=args.max_delay)
    result = fit.run(records, base, free, options)
    units = {name: meta['unit'] for name, meta in fit.plant_metadata().items()}
    rate_hz = _twin_rate(values, records)
    # the delay in the simulator's own periods (the same number unless rates differ)
    actuation_delay = int(round(result.delay * result.period * rate_hz))

    fitted = dict(values)
    fitted['rate_hz'] = rate_hz
    fitted['model'] = model
    fitted['sections'] = base.sections
    for u, estimate in zip(result.unknowns, result.estimate):
        if u.plant_name:
            fitted[u.plant_name] = float(estimate)
    fitted['actuation_delay'] = actuation_delay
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
    comments.append(f'  {_delay_line(result, actuation_delay, rate_hz, " =")}')
    comments.append('NRMSE before -> after: ' + ', '.join(
        f'{name} {result.nrmse_before[name]:.4g} -> {result.nrmse_after[name]:.4g}'
        for name in result.nrmse_after))
    comments += [f'WARNING: {w}' for w in result.warnings]
    paramfile.write_fitted(args.out, fitted, comments)

    if args.plot:
        try:
            before = validate.replay(records, base, model, args.step,
                                     shifts=fit.delay_shifts(records, result.start_delay))
            after = validate.replay(records, result.params, model, args.step,
                                    starts=result.initial_states,
                                    shifts=fit.delay_shifts(records, result.delay))
            validate.plot(args.plot, after, f'fit of {", ".join(free)} ({model}, N = '
                          f'{base.sections})', before=before)
        except OSError as error:
            raise TwinError(f'cannot write the plot {args.plot!r}: {error.strerror}') from None

    if args.json:
        report = _fit_json(result, records, model, base, args, units)
        report['actuation_delay'] = {
            'periods': result.delay, 'seconds': result.delay * result.period,
            'period': result.period, 'fixed': result.delay_fixed,
            'max_delay': args.max_delay, 'simulator_periods': actuation_delay,
            'simulator_rate_hz': rate_hz, 'scan_cost': [float(c) for c in result.delay_scan]}
        print(json.dumps(report, indent=1))
    else:
        _print_fit(result, records, units, _delay_line(result, actuation_delay, rate_hz, ':'))
    for warning in result.warnings:
        print(f'{PROG}: warning: {warning}', file=sys.stderr)
    print(f'wrote {args.out}' + (f' and {args.plot}' if args.plot else ''), file=sys.stderr)
    if not result.converged:
        print(f'{PROG}: error: the fit did not converge ({result.reason}); the best estimate is '
              f'in {args.out}', file=sys.stderr)
        return 1
    return 0


def _twin_rate(values: dict, records) -> float:
    """The twin's rate_hz: the rig's, where the records say it (a node's metadata) and the
    params file's integration step divides its period, so that the simulator on fitted.yaml
    runs the controller the rig runs (one step per joint state) with the rig's delay in the
    same periods; else the params file's."""
    rates = {r.metadata.get('rate_hz') for r in records}
    if len(rates) == 1:
        rate = rates.pop()
        if isinstance(rate, (int, float)) and not isinstance(rate, bool) and 0 < rate <= 10000:
            from ..plant.simulation import steps_in
            step = values.get('integration_step', 1e-3)
            try:
                if isinstance(step, (int, float)) and steps_in(1.0 / rate, float(step)) >= 1:
                    return float(rate)
            except ValueError:
                pass
    return _rate_of(values)


def _rate_of(values: dict) -> float:
    rate = values.get('rate_hz', DEFAULT_RATE_HZ)
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not (
            math.isfinite(rate) and rate > 0):
        raise TwinError(f"parameter 'rate_hz' = {rate!r} is invalid: allowed (0, 10000] Hz")
    return float(rate)


def _delay_line(result, actuation_delay: int, rate_hz: float, sep: str) -> str:
    """The delay as ``fit`` prints it and fitted.yaml's comment says it: periods, ms, how it
    was found and how clearly (the fitted model's replay cost one period either side, as a
    multiple of the cost at the delay)."""
    d, scan = result.delay, result.delay_scan
    text = f'actuation_delay{sep} {d} periods ({1e3 * d * result.period:.4g} ms)'
    if result.delay_fixed:
        text += ', given (--delay)'
        if len(scan) and int(scan.argmin()) != d:
            text += f'; the fitted model replays the record best at {int(scan.argmin())}'
    else:
        text += f', estimated over 0..{len(scan) - 1}'
    sides = [f'x{scan[k] / scan[d]:.3g} at {k}' for k in (d - 1, d + 1)
             if 0 <= k < len(scan) and scan[d] > 0]
    if sides:
        text += f' (replay cost {", ".join(sides)})'
    if abs(actuation_delay - d * result.period * rate_hz) > 1e-9 or \
            abs(result.period * rate_hz - 1.0) > 1e-6:
        text += (f'; {actuation_delay} periods of the simulator\'s {rate_hz:g} Hz in the params '
                 f'file')
    return text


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


def _print_fit(result, records, units, delay_line: str) -> None:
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
    print(delay_line)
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
    from ..plant.simulation import SimulationSettings
    from . import paramfile, validate
    values = paramfile.read_simulator_parameters(args.params)
    params = _plant(values, args.sections)
    model = _model_of(values, args.model)
    if args.delay is not None:
        delay, delay_source = args.delay, '--delay'
    else:  # the simulator's own rule for it: one 'error:' line for a bad value
        delay = SimulationSettings.from_mapping(
            {'actuation_delay': values.get('actuation_delay', 0)}).actuation_delay
        delay_source = os.path.basename(args.params)
    rate_hz = _rate_of(values)
    records = _load_records(args.data, params.torque_constant)
    shifts = validate.simulator_shifts(records, delay, rate_hz)
    replays = validate.replay(records, params, model, args.step, shifts=shifts)
    worst = min(v for rp in replays for v in rp.fit.values())
    if args.plot:
        try:
            validate.plot(args.plot, replays, f'validation of {os.path.basename(args.params)} '
                          f'({model}, N = {params.sections})')
        except OSError as error:
            raise TwinError(f'cannot write the plot {args.plot!r}: {error.strerror}') from None
    if args.json:
        print(json.dumps({'params': args.params, 'model': model, 'sections': params.sections,
                          'actuation_delay': delay, 'actuation_delay_from': delay_source,
                          'records': [{'source': rp.record.source, 'samples': rp.record.samples,
                                       'duration': rp.record.duration, 'fit_percent': rp.fit,
                                       'delay_samples': shift}
                                      for rp, shift in zip(replays, shifts)]}, indent=1))
    else:
        for rp in replays:
            print(f'{rp.record.describe()}')
            for name, value in rp.fit.items():
                print(f'  {name:<8} fit {value:7.2f} %')
        print(f'actuation_delay: {delay} periods of {rate_hz:g} Hz ({delay_source}); '
              f'replayed {", ".join(str(s) for s in shifts)} samples after the recorded voltage')
    if args.plot:
        print(f'wrote {args.plot}', file=sys.stderr)
    if args.min_fit is not None and not worst >= args.min_fit:
        print(f'{PROG}: error: a signal fits {worst:.2f} %, below --min-fit {args.min_fit:g} %',
              file=sys.stderr)
        return 1
    return 0


# ---------------------------------------------------------------------------- alone
if __name__ == '__main__':
    # `python -m conveyor_ros.twin.cli` (as before conveyor_ros/cli/; the tests' twin_cli helper
    # runs it) is the whole command line. Only as a script: importing this module loads nothing
    # above the twin.
    import runpy
    runpy.run_module('conveyor_ros.cli', run_name='__main__', alter_sys=True)
