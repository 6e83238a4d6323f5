"""``conveyor-model`` as a user runs it: a separate process, its output and exit status."""
import csv
import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run(*args, check=True, module='conveyor_ros.cli', **extra_env):
    env = dict(os.environ, PYTHONPATH=ROOT, **extra_env)
    result = subprocess.run([sys.executable, '-m', module, *args],
                            capture_output=True, text=True, env=env, timeout=300, cwd=ROOT)
    if check:
        assert result.returncode == 0, result.stderr
    return result


def test_eig_json_linear_and_linearized():
    data = json.loads(run('eig', '--json').stdout)
    linear = [complex(*v) for v in data['eigenvalues']['linear']]
    linearized = [complex(*v) for v in data['eigenvalues']['linearized']]
    assert len(linear) == 7 and len(linearized) == 9
    assert any(abs(v - 63.48j) < 0.01 for v in linear)
    assert any(abs(v + 352.03) < 0.01 for v in linearized)


def test_eig_for_any_sections_alpha_q():
    data = json.loads(run('eig', '--model', 'linearized', '-N', '3', '--alpha', '0.4',
                          '--q', '0.2', '--json').stdout)
    assert data['sections'] == 3 and len(data['eigenvalues']['linearized']) == 15


def test_matrices_json_is_eq25():
    data = json.loads(run('matrices', '--model', 'linear', '--json').stdout)
    assert data['A'][3] == [2000, -4000, 0, 0, 200, 0, 0]
    assert [row[0] for row in data['B']] == [0, 0, 0, 0, 0, 0, 2]
    assert data['states'][4] == 'theta'


def test_simulate_writes_csv_and_plot(tmp_path):
    out, png = tmp_path / 'run.csv', tmp_path / 'run.png'
    run('simulate', '--model', 'nonlinear', '--input', 'pulse', '--amplitude', '6',
        '--start', '0.1', '--width', '0.2', '--duration', '1', '--initial', 'x_m=0.05',
        '--out', str(out), '--plot', str(png))
    rows = list(csv.DictReader(open(out)))
    assert len(rows) == 1001
    assert rows[0].keys() >= {'time [s]', 'voltage [V]', 'x_m [m]', 'theta [rad]',
                              'omega [rad/s]', 'i_a [A]', 'v_m [m/s]', 'p_m [m]', 'p_1 [m]'}
    assert float(rows[0]['x_m [m]']) == 0.05
    assert float(rows[150]['voltage [V]']) == 6.0 and float(rows[400]['voltage [V]']) == 0.0
    assert float(rows[-1]['theta [rad]']) > 0.5
    assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_simulate_from_voltage_csv_several_models(tmp_path):
    volts = tmp_path / 'volts.csv'
    volts.write_text('time,voltage\n0,0\n0.1,3\n0.3,-3\n0.5,0\n')
    run('simulate', '--model', 'linear', '--model', 'linearized', '--input', 'csv', '--csv',
        str(volts), '--duration', '0.6', '--out', str(tmp_path / 'r.csv'))
    for model in ('linear', 'linearized'):
        rows = list(csv.DictReader(open(tmp_path / f'r_{model}.csv')))
        assert float(rows[200]['voltage [V]']) == 3.0 and float(rows[400]['voltage [V]']) == -3.0


def test_simulate_without_out_prints_a_summary_not_the_csv():
    result = run('simulate', '--input', 'step', '--amplitude', '3', '--duration', '1')
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1, result.stdout[:500]
    assert lines[0].startswith('nonlinear: 1 s, 1001 samples; x_m 0 -> ')


def test_simulate_out_dash_writes_csv_to_stdout_with_units_and_no_duplicates():
    result = run('simulate', '--input', 'step', '--duration', '0.1', '--out', '-')
    header, *rows = list(csv.reader(result.stdout.splitlines()))
    assert len(rows) == 101
    assert header[:2] == ['time [s]', 'voltage [V]']
    assert len(set(header)) == len(header), header
    assert all(name.endswith(']') and ' [' in name for name in header), header
    several = run('simulate', '--model', 'linear', '--model', 'nonlinear', '--out', '-',
                  check=False)
    assert several.returncode == 2 and 'one --model' in several.stderr


def test_a_voltage_csv_shorter_than_the_run_holds_its_last_value(tmp_path):
    volts = tmp_path / 'volts.csv'
    volts.write_text('time [s],voltage [V]\n0,0\n0.1,2\n')
    result = run('simulate', '--input', 'csv', '--csv', str(volts), '--duration', '0.5',
                 '--out', str(tmp_path / 'r.csv'))
    assert 'ends at 0.1 s' in result.stderr and 'holds to --duration 0.5 s' in result.stderr
    rows = list(csv.DictReader(open(tmp_path / 'r.csv')))
    assert float(rows[-1]['voltage [V]']) == 2.0


def test_figures_keep_legends_off_the_data_one_colour_per_model_no_empty_voltage_panel():
    from conveyor_ros.plant import inputs
    from conveyor_ros.plant.parameters import PlantParameters
    from conveyor_ros.plant.plotting import trajectory_figure
    from conveyor_ros.plant.simulation import InitialState, simulate
    params = PlantParameters()
    colours = {}
    for signal, panels in ((inputs.zero(), 2), (inputs.pulse(6.0, 0.1, 0.1), 3)):
        runs = [simulate(m, params, 0.5, signal, InitialState(load_position=0.1))
                for m in ('nonlinear', 'linearized', 'linear')]
        order = runs if panels == 2 else runs[::-1]  # colours follow the model, not the order
        figure = trajectory_figure(order, 'test')
        figure.canvas.draw()
        assert len(figure.axes) == panels
        renderer = figure.canvas.get_renderer()
        legend = figure.axes[0].get_legend()
        assert legend is not None
        box = legend.get_window_extent(renderer)
        for ax in figure.axes:
            assert not box.overlaps(ax.get_window_extent(renderer)), 'legend covers a panel'
            for line in ax.get_lines():
                if line.get_label() in ('nonlinear', 'linearized', 'linear'):
                    colours.setdefault(line.get_label(), set()).add(line.get_color())
    assert all(len(c) == 1 for c in colours.values()), colours
    assert len({next(iter(c)) for c in colours.values()}) == 3


def test_paper_regenerates_both_figures(tmp_path):
    run('paper', '--out', str(tmp_path), '--duration', '3')
    for stem in ('fig3_zero_input', 'fig4_pulse'):
        assert (tmp_path / f'{stem}.png').stat().st_size > 10000
        for model in ('nonlinear', 'linearized', 'linear'):
            assert (tmp_path / f'{stem}_{model}.csv').exists()


@pytest.mark.parametrize('args, words', [
    (('eig', '--model', 'quadratic'), 'invalid choice'),
    (('eig', '-N', '0'), 'allowed integer >= 1'),
    (('simulate', '--input', 'csv', '--csv', '/nonexistent/volts.csv'), 'cannot read'),
    (('simulate', '--initial', 'x_9=1'), 'allowed x_m'),
    (('eig', '--q', '2'), 'allowed [0, 1]'),
])
def test_errors_are_one_line_and_nonzero(args, words):
    result = run(*args, check=False)
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert words in lines[0]


def test_unparseable_voltage_csv(tmp_path):
    bad = tmp_path / 'bad.csv'
    bad.write_text('time,voltage\n0,1\nzero,one\n')
    result = run('simulate', '--input', 'csv', '--csv', str(bad), check=False)
    assert result.returncode == 2 and 'bad.csv:3' in result.stderr


#: what building conveyor-model's parser must not load (slow: scipy.signal alone is ~1 s), and
#: what the plant layer must not load at all
HEAVY = ('scipy.signal', 'matplotlib', 'numba', 'conveyor_ros.twin', 'conveyor_ros.control')
ABOVE_PLANT = ('conveyor_ros.twin', 'conveyor_ros.control', 'conveyor_ros.cli',
               'conveyor_ros.nodes', 'conveyor_ros.drive', 'conveyor_ros.conveyorctl')


def loaded_after(code: str, prefixes: tuple) -> list:
    """The modules under ``prefixes`` a fresh interpreter holds after running ``code``."""
    probe = (f'{code}\nimport json, sys\nprint(json.dumps(sorted(m for m in sys.modules if any('
             f'm == p or m.startswith(p + ".") for p in {prefixes!r}))))')
    result = subprocess.run([sys.executable, '-c', probe], capture_output=True, text=True,
                            env=dict(os.environ, PYTHONPATH=ROOT), timeout=120, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def test_building_the_parser_loads_no_subcommand_s_heavy_imports():
    assert loaded_after('from conveyor_ros.cli.main import build_parser; build_parser()',
                        HEAVY) == []


def test_the_plant_layer_and_its_cli_handlers_load_nothing_above_it():
    every_plant_module = ('import importlib, pkgutil, conveyor_ros.plant as plant\n'
                          'for m in pkgutil.iter_modules(plant.__path__):\n'
                          '    importlib.import_module(f"conveyor_ros.plant.{m.name}")')
    assert loaded_after(every_plant_module, ABOVE_PLANT) == []


def test_eig_and_matrices_alone_skip_numba_with_the_same_numbers_and_callers_keep_it():
    for args in (('eig', '-N', '2', '--json'), ('matrices', '--model', 'nonlinear', '--json')):
        compiled = ('import runpy, sys\nsys.argv = ["conveyor-model", *%r]\n'
                    'import conveyor_ros.plant.kernels  # numba first: eig keeps it\n'
                    'runpy.run_module("conveyor_ros.cli", run_name="__main__")' % (args,))
        with_numba = subprocess.run([sys.executable, '-c', compiled], capture_output=True,
                                    text=True, env=dict(os.environ, PYTHONPATH=ROOT), cwd=ROOT)
        assert with_numba.returncode == 0, with_numba.stderr
        assert run(*args).stdout == with_numba.stdout
    # main([...]) in a caller's process leaves numba importable for what that process runs next
    code = ('import io, contextlib\nfrom conveyor_ros.cli.main import main\n'
            'with contextlib.redirect_stdout(io.StringIO()): main(["eig"])\n'
            'from conveyor_ros.plant import _jit\nassert _jit.HAVE_NUMBA')
    assert 'numba' in loaded_after(code, ('numba',))


def test_the_parser_s_copies_of_the_layers_names_agree_with_them():
    from conveyor_ros.cli import common, model, twin
    from conveyor_ros.plant.models import MODEL_NAMES
    from conveyor_ros.plant.simulation import DEFAULT_STEP
    from conveyor_ros.twin.excitation import KINDS
    assert common.MODEL_NAMES == MODEL_NAMES
    assert model.DEFAULT_STEP == DEFAULT_STEP
    assert twin.KINDS == KINDS


@pytest.mark.parametrize('module', ['conveyor_ros.plant.cli', 'conveyor_ros.twin.cli'])
def test_the_old_module_spellings_still_run_every_subcommand(module):
    """``python -m conveyor_ros.plant.cli`` / ``.twin.cli``, as from before conveyor_ros/cli/."""
    assert 'eigenvalues' in json.dumps(json.loads(run('eig', '--json', module=module).stdout))
    top = run('--help', module=module).stdout
    assert all(name in top for name in ('simulate', 'excite', 'validate', 'design'))
    bad = run('design', '--model', 'nonlinear', '--out', 'x.yaml', check=False, module=module)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
