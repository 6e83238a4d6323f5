"""``conveyor-model design``: a state-feedback controller from the model, as a params file.

    conveyor-model design --model linear [--sections N] [--params P.yaml] --rate-hz 1000 \\
        [--method lqr|poles] [--weights x_m=3e3,integral=5e4] [--voltage-limit 24] \\
        --out controller.yaml [--json] [--plot step.png]

It prints (or with --json writes as JSON) the gains, the observer gain, the closed-loop poles
of the controller and of the observer, the margins at the plant input and the step response
predicted on the design model next to the one simulated on the nonlinear plant. A design whose
step does not settle on the nonlinear plant, or runs into the voltage limit there, is a warning
and exit status 1, its file not written, unless ``--force``. This is the handler; its arguments
are in ``conveyor_ros/cli/control.py``, which imports this module only when it runs.
"""
from __future__ import annotations

import datetime
import json
import math
import os
import sys

import numpy as np

from ..plant.cli import plant_parameters


def _assignments(items: list[str], what: str) -> dict:
    """``NAME=NUMBER[,NAME=NUMBER...]``, repeatable."""
    values = {}
    for item in items:
        for part in filter(None, (p.strip() for p in item.split(','))):
            name, separator, text = part.partition('=')
            try:
                if not separator:
                    raise ValueError
                values[name.strip()] = float(text)
            except ValueError:
                raise ValueError(f'{what} {part!r}: expected NAME=NUMBER') from None
    return values


def _poles(items: list[str]) -> tuple:
    poles = []
    for item in items:
        for part in filter(None, (p.strip() for p in item.split(','))):
            try:
                poles.append(complex(part.replace(' ', '').replace('i', 'j')))
            except ValueError:
                raise ValueError(f'--poles {part!r}: expected a number like -5 or -4+3j '
                                 f'(rad/s)') from None
    for pole in poles:  # a real gain needs each complex pole's conjugate
        if pole.imag and not any(abs(q - pole.conjugate()) < 1e-9 for q in poles):
            raise ValueError(f'--poles {pole}: its conjugate {pole.conjugate()} is missing')
    return tuple(poles)


def _complex(values) -> list:
    return [[float(v.real), float(v.imag)] for v in values]


def _fmt_complex(v: complex) -> str:
    if abs(v.imag) < 1e-12:
        return f'{v.real:.6g}'
    return f'{v.real:.6g}{"+" if v.imag >= 0 else "-"}{abs(v.imag):.6g}j'


def _s_plane(z: np.ndarray, period: float) -> np.ndarray:
    return np.log(z.astype(complex)) / period


def _sorted(z: np.ndarray) -> np.ndarray:
    return np.array(sorted(z, key=lambda v: (-abs(v), v.imag)))


def design_delay(args) -> tuple[int, str]:
    """(input delay, where it comes from): --input-delay, else the params file's
    actuation_delay (a rig's delay, which a simulator on that file reproduces), else 0."""
    if args.input_delay is not None:
        return args.input_delay, '--input-delay'
    if args.params:
        from ..plant.parameters import load_ros_parameters
        values = load_ros_parameters(args.params)
        value = values.get('actuation_delay', 0)
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f'{args.params}: actuation_delay {value!r} is invalid: allowed an '
                             f'integer >= 0 (periods)')
        if value:
            # periods of the file's rate_hz (the rig's, recorded): the same time at the design's
            rate = values.get('rate_hz', args.rate_hz)
            if not isinstance(rate, (int, float)) or isinstance(rate, bool) or not rate > 0:
                rate = args.rate_hz
            delay = int(round(value * args.rate_hz / rate))
            at = '' if rate == args.rate_hz else f' at {rate:g} Hz'
            return delay, f'actuation_delay {value}{at} of {args.params}'
    return 0, 'default'


def cmd_design(args) -> int:
    from . import design as dz
    params = plant_parameters(args)
    input_delay, delay_from = design_delay(args)
    measurements = tuple(name.strip() for name in args.measure.split(',') if name.strip())
    options = dz.DesignOptions(
        model=args.model, rate_hz=args.rate_hz, method=args.method,
        weights=_assignments(args.weights, '--weights'), poles=_poles(args.poles),
        bandwidth=args.bandwidth, measurements=measurements,
        noise=_assignments(args.noise, '--noise'),
        process_noise=_assignments(args.process_noise, '--process-noise'),
        voltage_limit=args.voltage_limit, input_delay=input_delay,
        applied_offset=args.applied_offset, alpha=args.alpha, q=args.q)
    result = dz.design(params, options)
    changes = {'setpoint': args.setpoint}
    if args.integral_limit is not None:
        changes['integral_limit'] = args.integral_limit
    if args.setpoint_rate is not None:
        if not (math.isfinite(args.setpoint_rate) and args.setpoint_rate >= 0.0):
            raise ValueError(f'--setpoint-rate {args.setpoint_rate!r} is invalid: allowed >= 0')
        changes['setpoint_rate'] = args.setpoint_rate
    result.settings = result.settings.replace(**changes)
    margins = dz.margins(result.settings)
    # whole periods of extra delay the loop takes (what the controller checks io_delay against)
    tolerated = dz.tolerated_periods(margins.delay_margin, 1.0 / args.rate_hz)
    result.settings = result.settings.replace(delay_tolerance=tolerated)
    model_step = dz.step_on_model(result, args.setpoint, args.duration)
    plant_step = dz.step_on_plant(result, setpoint=args.setpoint, duration=args.duration)
    predicted, simulated = dz.metrics(model_step), dz.metrics(plant_step)
    period = result.period
    s = result.settings
    stamp = datetime.datetime.now().astimezone().isoformat(timespec='seconds')
    comments = [
        f'State-feedback controller from `conveyor-model design` on {stamp}.',
        f'Run with: ros2 run conveyor_ros state_feedback_controller --ros-args --params-file '
        f'{os.path.basename(args.out)}', '',
        f'{s.design}; design states {s.state_names}; measured {s.measurements}',
        *[f'left out: {line}' for line in result.model.left_out],
        f'margins at the plant input: gain +{margins.gain_margin_db:.3g} / '
        f'{margins.gain_reduction_db:.3g} dB, phase {margins.phase_margin_deg:.3g} deg at '
        f'{margins.crossover:.3g} rad/s, delay {margins.delay_margin * 1e3:.3g} ms',
        f'designed for an io_delay of {input_delay} periods ({delay_from}); it tolerates '
        f'{tolerated} more',
        f'{args.setpoint:g} m step, predicted on the model / simulated on the nonlinear plant: '
        f'settling to 1 cm {predicted["settling_time"]:.3g} / {simulated["settling_time"]:.3g} '
        f's, overshoot {predicted["overshoot"] * 100:.3g} / {simulated["overshoot"] * 100:.3g} '
        f'cm', 'The interface must run at rate_hz (one step per joint state).']
    failures = _failures(simulated, args, dz.SETTLE_BAND)
    comments += [f'WARNING: {failure} (written with --force)' for failure in failures]
    written = not failures or args.force
    if written:
        try:
            from .law import write_params_file
            write_params_file(args.out, result.settings, comments)
        except OSError as error:
            raise ValueError(f'cannot write {args.out!r}: {error.strerror}') from None
    if args.plot:
        from ..plant.plotting import save, step_responses_figure
        runs = [('design model', model_step.time, model_step.load_position,
                 model_step.voltage, 'C2', '--'),
                ('nonlinear plant', plant_step.time, plant_step.load_position,
                 plant_step.voltage, 'C0', '-')]
        try:
            save(step_responses_figure([(f'{s.design}', runs)], args.setpoint,
                                       title=f'{args.setpoint:g} m step'), args.plot)
        except OSError as error:
            raise ValueError(f'cannot write the plot {args.plot!r}: {error.strerror}') from None
    report = {
        'design': s.design, 'model': args.model, 'sections': params.sections,
        'rate_hz': args.rate_hz, 'method': args.method, 'states': s.state_names.split(','),
        'left_out': result.model.left_out, 'measurements': list(result.settings.measured),
        'feedback_gain': list(s.feedback_gain), 'integral_gain': s.integral_gain,
        'input_delay': s.input_delay, 'input_delay_from': delay_from,
        'delay_tolerance': tolerated, 'delay_gain': list(s.delay_gain),
        'reference_state': list(s.reference_state), 'reference_voltage': s.reference_voltage,
        'observer_gain': result.M.tolist(),
        'controller_poles': _complex(_sorted(result.controller_poles)),
        'observer_poles': _complex(_sorted(result.observer_poles)),
        'margins': margins.as_dict(),
        'step': {'setpoint': args.setpoint, 'voltage_limit': args.voltage_limit,
                 'predicted': predicted, 'nonlinear_plant': simulated},
        'out': args.out, 'written': written, 'warnings': failures,
    }
    if args.json:
        print(json.dumps(report, default=lambda v: None if v is None else float(v)))
        return _verdict(failures, args)
    print(f'{s.design}: design states {s.state_names}; measured {s.measurements}')
    for line in result.model.left_out:
        print(f'  left out: {line}')
    with np.printoptions(precision=5, suppress=False, linewidth=150):
        print(f'feedback gain K [V per state unit] = {np.array(s.feedback_gain)}')
        if s.input_delay:
            print(f'input delay {s.input_delay} periods: gain on the voltages already '
                  f'commanded K_w = {np.array(s.delay_gain)}')
        print(f'integral gain K_i = {s.integral_gain:.6g} V/(m s); feedforward N_u = '
              f'{s.reference_voltage:.6g} V/m, N_z = {np.array(s.reference_state)}')
        print(f'observer gain M ({len(result.M)} x {result.M.shape[1]}, columns '
              f'{s.measurements}) =\n{result.M}')
    for label, poles in (('controller', result.controller_poles),
                         ('observer', result.observer_poles)):
        ordered = _sorted(poles)
        print(f'{label} poles (z; s = ln z / T in 1/s):')
        for z, s_value in zip(ordered, _s_plane(ordered, period)):
            print(f'  {_fmt_complex(z):>28}   {_fmt_complex(s_value)}')
    print(f'margins at the plant input: gain +{margins.gain_margin_db:.3g} dB / '
          f'{margins.gain_reduction_db:.3g} dB, phase {margins.phase_margin_deg:.3g} deg at '
          f'{margins.crossover:.3g} rad/s, delay margin {margins.delay_margin * 1e3:.3g} ms')
    print(f'designed for an io_delay of {s.input_delay} periods ({delay_from}); tolerates '
          f'{tolerated} more ({tolerated / args.rate_hz * 1e3:.3g} ms): the node\'s io_delay '
          f'{s.input_delay}..{s.input_delay + tolerated} is within it')
    print(f'{args.setpoint:g} m step at {args.voltage_limit:g} V: {"":22}design model   '
          f'nonlinear plant')
    rows = (('settling to 1 cm [s]', 'settling_time', 1.0), ('overshoot [cm]', 'overshoot', 100),
            (f'error after {dz.FINAL_AFTER:g} s [mm]', 'final_error', 1e3),
            ('peak voltage [V]', 'peak_voltage', 1.0))
    for label, key, scale in rows:
        print(f'  {label:<42}{predicted[key] * scale:>12.4g}   {simulated[key] * scale:>12.4g}')
    wrote = ([args.out] if written else []) + ([args.plot] if args.plot else [])
    if wrote:
        print(f'wrote {" and ".join(wrote)}', file=sys.stderr)
    return _verdict(failures, args)


def _failures(simulated: dict, args, band: float) -> list[str]:
    """What makes the design unfit to run, from its step on the nonlinear plant: the numbers
    printed alone did not stop anybody writing and running a controller that never settles."""
    failures = []
    if not math.isfinite(simulated['settling_time']):
        failures.append(f'the {args.setpoint:g} m step does not settle to {band * 100:g} cm on '
                        f'the nonlinear plant within {args.duration:g} s')
    if simulated['peak_voltage'] >= args.voltage_limit:  # the law clamps at exactly the limit
        failures.append(f'the {args.setpoint:g} m step needs more than the '
                        f'{args.voltage_limit:g} V voltage limit on the nonlinear plant (the '
                        f'command is clamped at it)')
    return failures


def _verdict(failures: list[str], args) -> int:
    for failure in failures:
        print(f'conveyor-model: warning: {failure}', file=sys.stderr)
    if failures and not args.force:
        print(f'conveyor-model: error: {args.out} not written: the design fails on the nonlinear '
              f'plant (--force writes it anyway)', file=sys.stderr)
        return 1
    return 0
