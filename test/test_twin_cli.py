"""``conveyor-model excite``, and bad input to ``fit``/``validate``: separate processes, one-line
errors, exit status 2 (a fit that does not converge: 1, with its best estimate written)."""
import csv
import json

import numpy as np
import pytest
from twin_helpers import record_run, truth, twin_cli

from conveyor_ros.plant import inputs
from conveyor_ros.plant.parameters import PlantParameters
from conveyor_ros.twin import record_format as rf


def _rows(path):
    return [(float(t), float(v)) for t, v in list(csv.reader(open(path)))[1:]]


@pytest.mark.parametrize('kind', ['prbs', 'chirp', 'steps'])
def test_excite_writes_a_profile_play_and_simulate_can_hold(tmp_path, kind):
    out = tmp_path / f'{kind}.csv'
    result = twin_cli('excite', '--kind', kind, '--amplitude', '3', '--duration', '10',
                      '--seed', '4', '--out', out)
    assert f'wrote {out}' in result.stderr
    rows = _rows(out)
    times, volts = np.array(rows).T
    assert times[0] == 0.0 and times[-1] == 10.0 and np.all(np.diff(times) > 0)
    assert np.max(np.abs(volts)) <= 3.0 + 1e-9 and volts[-1] == 0.0  # 0 V at the end
    assert np.max(np.abs(volts)) > 2.9
    profile = inputs.from_csv(str(out))  # what simulate --input csv (and play) read
    assert profile(times[1] + 1e-6) == volts[1]
    if kind == 'prbs':
        holds = np.diff(times[:-1])
        assert holds.min() >= 0.05 - 1e-9 and holds.max() <= 0.4 + 1e-9
        assert set(np.round(np.abs(volts[:-1]), 6)) == {3.0, 1.2}
    if kind == 'chirp':  # the sweep speeds up: zero crossings come closer together
        crossings = times[np.nonzero(np.diff(np.sign(volts[:-1])))[0]]
        gaps = np.diff(crossings)
        assert gaps[:3].mean() > 20 * gaps[-3:].mean()
    if kind == 'steps':
        assert list(volts) == [3.0, 0.0, -3.0, 0.0, 1.5, 0.0, -1.5, 0.0, 0.0]


def test_excite_prbs_seed_repeats_and_differs(tmp_path):
    paths = [tmp_path / f'{i}.csv' for i in range(3)]
    for path, seed in zip(paths, (1, 1, 2)):
        twin_cli('excite', '--kind', 'prbs', '--amplitude', '2', '--duration', '5', '--seed',
                 seed, '--out', path)
    assert _rows(paths[0]) == _rows(paths[1]) != _rows(paths[2])


@pytest.fixture(scope='module')
def good(tmp_path_factory):
    """A short valid record, as MCAP and as CSV."""
    folder = tmp_path_factory.mktemp('good')
    run = record_run(truth(1), 'prbs', 2.0)
    run.write_mcap(folder / 'run.mcap')
    run.write_csv(folder / 'run.csv')
    return folder


def _one_line_error(result, *words):
    assert result.returncode == 2, (result.returncode, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith('conveyor-model') and 'error: ' in lines[0], lines[0]
    for word in words:
        assert word in lines[0], lines[0]
    return lines[0]


def _fit(tmp_path, data, *extra):
    return twin_cli('fit', '--delay', '0', '--data', data, '--free', 'spring_k', '--out',
                    tmp_path / 'f.yaml',
                    *extra, check=False)


@pytest.mark.parametrize('name, text, words', [
    ('no_voltage.csv', 'time,theta,x_m\n0,0,0\n0.001,0,0\n0.002,0,0\n', ['no voltage column']),
    ('no_signal.csv', 'time,voltage,temperature\n0,0,20\n0.001,0,20\n0.002,0,20\n',
     ['no measured signal column', 'theta']),
    ('backwards.csv', 'time,voltage,theta\n0,0,0\n0.002,0,0\n0.001,0,0\n0.003,0,0\n',
     ['time is not increasing at sample 2', '0.001 s after 0.002 s']),
    ('nan_row.csv', 'time,voltage,theta\n0,0,0\n0.001,1,nan\n0.002,0,0\n0.003,0,0\n',
     ['nan_row.csv:3', 'NaN']),
    ('text.csv', 'time,voltage,theta\n0,0,0\n0.001,one,0\n0.002,0,0\n', ["'one' is not a number"]),
    ('short.csv', 'time,voltage,theta\n0,0,0\n', ['1 samples', 'at least 3']),
])
def test_bad_csv_is_one_line_exit_2_and_writes_nothing(tmp_path, name, text, words):
    path = tmp_path / name
    path.write_text(text)
    _one_line_error(_fit(tmp_path, path), name, *words)
    assert not (tmp_path / 'f.yaml').exists()
    _one_line_error(twin_cli('validate', '--data', path, '--params', 'config/conveyor.yaml',
                             check=False), *words)


def test_mcap_without_joint_states_or_with_nan_samples(tmp_path):
    from mcap_ros2.writer import Writer
    path = tmp_path / 'volts_only.mcap'
    with open(path, 'wb') as stream:
        writer = Writer(stream)
        schema = writer.register_msgdef(rf.FLOAT64, rf.MSGDEFS[rf.FLOAT64])
        for k in range(5):
            writer.write_message('/voltage_applied', schema, {'data': 1.0}, log_time=k * 10**6)
        writer.finish()
    _one_line_error(_fit(tmp_path, path), 'no joint_states topic')
    run = record_run(truth(1), 'prbs', 0.2)
    run.x_m[50] = np.nan
    run.write_mcap(tmp_path / 'nan.mcap')
    _one_line_error(_fit(tmp_path, tmp_path / 'nan.mcap'), 'x_m is NaN', 'sample 50')
    (tmp_path / 'garbage.mcap').write_bytes(b'\x89MCAP0\r\n' + b'\x00' * 40)
    _one_line_error(_fit(tmp_path, tmp_path / 'garbage.mcap'), 'garbage.mcap')
    _one_line_error(_fit(tmp_path, tmp_path / 'missing.mcap'), 'cannot read', 'missing.mcap')


def test_unknown_free_parameter_and_bad_params(good, tmp_path):
    result = twin_cli('fit', '--delay', '0', '--data', good / 'run.csv', '--free',
                      'spring_k,spring_q',
                      '--out', tmp_path / 'f.yaml', check=False)
    _one_line_error(result, "unknown parameter 'spring_q'", 'coulomb_per_kg')
    bad = tmp_path / 'bad.yaml'
    bad.write_text('conveyor_simulator:\n  ros__parameters:\n    spring_k: -3.0\n')
    result = twin_cli('fit', '--delay', '0', '--data', good / 'run.csv', '--free', 'spring_k',
                      '--params', bad,
                      '--out', tmp_path / 'f.yaml', check=False)
    _one_line_error(result, "'spring_k' = -3.0", 'allowed (0, inf) N/m')
    assert not (tmp_path / 'f.yaml').exists()
    result = twin_cli('excite', '--kind', 'prbs', '--amplitude', '-1', '--duration', '1',
                      check=False)
    _one_line_error(result, 'amplitude')


def test_a_fit_that_does_not_converge_exits_1_with_its_best_estimate_written(good, tmp_path):
    out = tmp_path / 'best.yaml'
    result = twin_cli('fit', '--delay', '0', '--data', good / 'run.mcap', '--free',
                      'spring_k,resistance',
                      '--segment', '0', '--max-evaluations', '1', '--out', out, '--json',
                      check=False)
    assert result.returncode == 1, result.stderr
    assert 'did not converge' in result.stderr and str(out) in result.stderr
    report = json.loads(result.stdout)
    assert report['converged'] is False and 'evaluations' in report['reason']
    fitted = PlantParameters.from_yaml(str(out))
    assert fitted.spring_k == pytest.approx(report['parameters']['spring_k']['estimate'])
    assert 'DID NOT CONVERGE' in out.read_text()
