"""The handlers of ``conveyor-model eig | matrices | simulate | paper``: the paper's models.

Their arguments (and usage examples) are in ``conveyor_ros/cli/model.py``, which imports this
module only when one of them runs; this layer imports nothing above it. Errors (``CliError`` and
the plant's ``ValueError`` subclasses) are one line on stderr and exit status 2 (``cli/main.py``).
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys

import numpy as np

from ..errors import ConveyorError
from . import inputs
from .models import MODEL_NAMES, NonlinearModel, equilibrium, make_model
from .parameters import PlantParameters
from .simulation import InitialState, simulate

# The paper's Fig. 3 initial state, and our Fig. 4 pulse (the paper gives no amplitude/width).
PAPER_INITIAL = InitialState(load_position=0.1, motor_angle=math.pi / 4)
PAPER_PULSE = dict(amplitude=12.0, start=0.5, width=0.5)


class CliError(ConveyorError, ValueError):
    """A usage problem a handler finds (a ValueError: main prints it as one line, exit 2)."""


def plant_parameters(args) -> PlantParameters:
    """The plant of ``--params`` (default Table 1) with ``--sections``, as every subcommand
    that takes them reads it (design too)."""
    values = {}
    if args.params:
        from .parameters import load_ros_parameters
        values.update(load_ros_parameters(args.params))
    if args.sections is not None:
        values['sections'] = args.sections
    return PlantParameters.from_mapping(values)


def _complex_list(values) -> list:
    return [[float(v.real), float(v.imag)] for v in values]


def _sorted_eigenvalues(values: np.ndarray) -> np.ndarray:
    values = np.where(np.abs(values.imag) < 1e-9, values.real + 0j, values)
    return np.array(sorted(values, key=lambda v: (round(v.real, 9), v.imag)))


def _format_complex(v: complex) -> str:
    if abs(v.imag) < 1e-9:
        return f'{v.real:.6g}'
    return f'{v.real:.6g} {"+" if v.imag >= 0 else "-"} {abs(v.imag):.6g}j'


def _system(args, params):
    """(A, B, C, D, state names) of the chosen model; the nonlinear one at its equilibrium."""
    if args.model == 'nonlinear':
        m = NonlinearModel(params)
        z = equilibrium(params, args.alpha)
        a = m.jacobian(z, side=0.0)
        b = m.input_matrix()[:, None]
        c = np.zeros((2, m.n_states))
        c[0, m.layout.load_position] = 1.0
        c[1, m.layout.motor_angle] = 1.0
        return a, b, c, np.zeros((2, 1)), m.state_names
    m = make_model(args.model, params, alpha=args.alpha, q=args.q)
    return m.A, m.B, m.C, m.D, m.state_names


def cmd_eig(args) -> int:
    params = plant_parameters(args)
    result = {}
    for name in args.model:
        args_one = argparse.Namespace(**{**vars(args), 'model': name})
        a = _system(args_one, params)[0]
        result[name] = _sorted_eigenvalues(np.linalg.eigvals(a))
    if args.json:
        print(json.dumps({'sections': params.sections, 'alpha': args.alpha, 'q': args.q,
                          'eigenvalues': {k: _complex_list(v) for k, v in result.items()}}))
    else:
        for name, values in result.items():
            print(f'{name} (N = {params.sections}):')
            for v in values:
                print(f'  {_format_complex(v)}')
    return 0


def cmd_matrices(args) -> int:
    params = plant_parameters(args)
    a, b, c, d, names = _system(args, params)
    if args.json:
        print(json.dumps({'model': args.model, 'sections': params.sections, 'states': names,
                          'A': a.tolist(), 'B': b.tolist(), 'C': c.tolist(), 'D': d.tolist()}))
        return 0
    with np.printoptions(precision=6, suppress=True, linewidth=160):
        print(f'states: {" ".join(names)}')
        for label, matrix in (('A', a), ('B', b), ('C', c), ('D', d)):
            print(f'{label} =\n{matrix}')
    return 0


def _input_signal(args):
    if args.input == 'zero':
        return inputs.zero()
    if args.input == 'step':
        return inputs.step(args.amplitude, args.start)
    if args.input == 'pulse':
        return inputs.pulse(args.amplitude, args.start, args.width)
    if not args.csv:
        raise CliError('--input csv needs --csv FILE')
    return inputs.from_csv(args.csv)


def _initial_state(assignments: list[str], params: PlantParameters) -> InitialState:
    fields = {'x_m': 'load_position', 'theta': 'motor_angle', 'v_m': 'load_velocity',
              'omega': 'motor_velocity', 'i_a': 'armature_current'}
    values, sections = {}, [0.0] * params.sections
    for item in assignments:
        name, _, text = item.partition('=')
        try:
            value = float(text)
        except ValueError:
            raise CliError(f'--initial {item!r}: expected NAME=NUMBER') from None
        if name in fields:
            values[fields[name]] = value
        elif name.startswith('x_') and name[2:].isdigit() and 1 <= int(name[2:]) <= params.sections:
            sections[int(name[2:]) - 1] = value
        else:
            raise CliError(f'--initial {name!r}: allowed x_m, theta, v_m, omega, i_a, '
                           f'x_1..x_{params.sections}')
    return InitialState(section_positions=tuple(sections) if any(sections) else (), **values)


#: unit of each state, by the first letter(s) of its name (x_*, v_*, p_* are metres / m/s)
_STATE_UNITS = {'theta': 'rad', 'omega': 'rad/s', 'i_a': 'A'}


def state_unit(name: str) -> str:
    if name in _STATE_UNITS:
        return _STATE_UNITS[name]
    return 'm/s' if name.startswith('v_') else 'm'  # x_* positions, p_* bristle states


def csv_header(trajectory) -> list[str]:
    """``time [s]``, ``voltage [V]``, then every state once, with its unit."""
    return ['time [s]', 'voltage [V]'] + [f'{n} [{state_unit(n)}]' for n in trajectory.state_names]


def write_csv(stream, trajectory) -> None:
    writer = csv.writer(stream)
    writer.writerow(csv_header(trajectory))
    for t, u, z in zip(trajectory.time, trajectory.voltage, trajectory.states):
        writer.writerow([f'{t:.6f}', f'{u:.9g}'] + [f'{v:.12g}' for v in z])


def write_csv_file(path: str, trajectory) -> None:
    with open(path, 'w', newline='', encoding='utf-8') as stream:
        write_csv(stream, trajectory)


def summary(trajectory) -> str:
    """A few lines a person reads instead of thousands of CSV rows."""
    x, theta = trajectory.column('x_m'), trajectory.column('theta')
    v = trajectory.column('v_m')
    return (f'{trajectory.model}: {trajectory.time[-1]:g} s, {len(trajectory.time)} samples; '
            f'x_m {x[0]:.6g} -> {x[-1]:.6g} m (min {x.min():.6g}, max {x.max():.6g}), '
            f'theta {theta[0]:.6g} -> {theta[-1]:.6g} rad, peak |v_m| {np.abs(v).max():.6g} m/s, '
            f'voltage {trajectory.voltage.min():g}..{trajectory.voltage.max():g} V')


def plot(path: str, trajectories, title: str) -> None:
    from .plotting import plot_trajectories
    plot_trajectories(path, trajectories, title)


def _output_paths(out: str, models: list[str]) -> list[str]:
    if len(models) == 1:
        return [out]
    stem, ext = os.path.splitext(out)
    return [f'{stem}_{m}{ext or ".csv"}' for m in models]


def cmd_simulate(args) -> int:
    params = plant_parameters(args)
    signal = _input_signal(args)
    if args.out == '-' and len(args.model) > 1:
        raise CliError('--out - writes one model\'s CSV to stdout: give one --model, or --out FILE')
    initial = _initial_state(args.initial, params)
    record_every = max(1, int(round(args.record / args.step))) if args.record else 1
    if args.input == 'csv' and signal.times[-1] < args.duration:
        # documented: a profile shorter than --duration holds its last voltage to the end
        print(f'note: {args.csv} ends at {signal.times[-1]:g} s; its last voltage '
              f'({signal.values[-1]:g} V) holds to --duration {args.duration:g} s', file=sys.stderr)
    trajectories = [simulate(m, params, args.duration, signal, initial, step=args.step,
                             alpha=args.alpha, q=args.q, record_every=record_every)
                    for m in args.model]
    if args.out == '-':
        write_csv(sys.stdout, trajectories[0])
    elif args.out:
        for path, tr in zip(_output_paths(args.out, args.model), trajectories):
            write_csv_file(path, tr)
            print(f'wrote {path}', file=sys.stderr)
    if args.plot:
        plot(args.plot, trajectories, f'{", ".join(args.model)}, N = {params.sections}')
        print(f'wrote {args.plot}', file=sys.stderr)
    if args.out != '-':
        for tr in trajectories:
            print(summary(tr))
    return 0


def cmd_paper(args) -> int:
    params = plant_parameters(args)
    os.makedirs(args.out, exist_ok=True)
    cases = [
        ('fig3_zero_input', 'Fig. 3: zero input, x_m(0) = 0.1 m, theta(0) = pi/4',
         inputs.zero(), PAPER_INITIAL),
        ('fig4_pulse', f'Fig. 4: {PAPER_PULSE["amplitude"]:g} V pulse of '
         f'{PAPER_PULSE["width"]:g} s at t = {PAPER_PULSE["start"]:g} s',
         inputs.pulse(**PAPER_PULSE), InitialState()),
    ]
    record_every = max(1, int(round(0.01 / args.step)))
    for stem, title, signal, initial in cases:
        trajectories = [simulate(m, params, args.duration, signal, initial, step=args.step,
                                 record_every=record_every) for m in MODEL_NAMES]
        for tr in trajectories:
            write_csv_file(os.path.join(args.out, f'{stem}_{tr.model}.csv'), tr)
        plot(os.path.join(args.out, f'{stem}.png'), trajectories, f'{title} (N = {params.sections})')
        print(f'wrote {os.path.join(args.out, stem)}.png and CSVs')
    return 0


if __name__ == '__main__':
    # `python -m conveyor_ros.plant.cli` (the spelling from before conveyor_ros/cli/, which
    # scripts and tests still use) runs the whole command line. Only as a script: importing this
    # module loads nothing above plant/.
    import runpy
    runpy.run_module('conveyor_ros.cli', run_name='__main__', alter_sys=True)
