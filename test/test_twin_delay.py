"""The rig's timing in the twin: a real drive applies a command one or more control periods
after the node took it (``actuation_delay``).

- The simulated conveyor reproduces it: a FIFO of commands in ``SimulatedConveyor``, with
  ``applied_voltage()`` the voltage the plant really gets, zeros after reset, and 0 V at once
  on a fault, a deactivate or the interface's stop (never delayed).
- ``conveyor-model fit`` estimates it from a record, or takes ``--delay N``, prints it and
  writes it into fitted.yaml as ``actuation_delay``; ``validate`` replays with it.

The records are synthetic (``twin.synthetic``), of the "true" conveyor of the other twin tests:
the command each period sent, the plant acting on it 2 periods later (a logger of commands;
the nodes' own records carry their io delay instead, which fit starts from). Every figure here
is computed, nothing is timed: no test depends on load.
"""
import json

import numpy as np
import pytest
import yaml
from twin_helpers import SIX, record_profile, truth, twin_cli

from conveyor_ros.config import ParameterError
from conveyor_ros.plant.backend import SimulatedConveyor
from conveyor_ros.plant.parameters import PlantParameters
from conveyor_ros.plant.simulation import MAX_ACTUATION_DELAY
from conveyor_ros.twin import data, excitation, fit
from conveyor_ros.twin.replay import shifted

PERIOD = 1e-3
DELAY = 2  # periods: the rig's of these tests


# ------------------------------------------------------------------ the simulated plant
def conveyor(delay: int) -> SimulatedConveyor:
    plant = SimulatedConveyor(PlantParameters(), period=PERIOD, actuation_delay=delay)
    plant.activate()
    return plant


def run_commands(plant: SimulatedConveyor, commands) -> tuple[np.ndarray, np.ndarray, list]:
    """One period per command as the interface runs it (write, update, read): the motor
    current after each period, applied_voltage() before and after each update."""
    current, before, after = [], [], []
    for volts in commands:
        plant.write(volts)
        before.append(plant.applied_voltage())
        plant.update(PERIOD)
        after.append(plant.applied_voltage())
        current.append(plant.read().motor_current)
    return np.array(current), np.array(before), after


STEP = [0.0] * 5 + [6.0] * 15  # a 6 V step in period 5


@pytest.mark.parametrize('delay', [1, DELAY, 7])
def test_a_voltage_step_shows_in_the_current_exactly_delay_periods_later(delay):
    current_0, applied_0, _ = run_commands(conveyor(0), STEP)
    current_d, applied_d, after = run_commands(conveyor(delay), STEP)
    # the undelayed plant answers in the step's own period; the delayed one `delay` later
    assert np.nonzero(current_0)[0][0] == 5
    assert np.nonzero(current_d)[0][0] == 5 + delay
    np.testing.assert_array_equal(current_d[delay:], current_0[:len(STEP) - delay])
    assert not np.any(current_d[:5 + delay])
    # applied_voltage() is what the plant gets: the command of `delay` periods before, the
    # same before its update (about to run on it) and after (ran on it)
    np.testing.assert_array_equal(applied_d, shifted(np.array(STEP), delay))
    np.testing.assert_array_equal(applied_d, after)
    np.testing.assert_array_equal(applied_0, STEP)


def test_a_period_without_a_write_holds_the_last_command_on_its_way():
    plant = conveyor(DELAY)
    run_commands(plant, [3.0])
    applied = []
    for _ in range(4):  # no write: the command held, as a drive holds it
        plant.update(PERIOD)
        applied.append(plant.applied_voltage())
    assert applied == [0.0, 3.0, 3.0, 3.0]


def test_a_fault_gives_0_volts_at_once_and_reset_empties_the_fifo():
    plant = conveyor(DELAY)
    run_commands(plant, [6.0] * 10)
    assert plant.applied_voltage() == 6.0
    plant.write(6.0)
    plant.plant.state[plant.plant.layout.motor_velocity] = np.inf  # the next step blows up
    plant.update(PERIOD)
    assert plant.fault() and plant.applied_voltage() == 0.0
    ok, _ = plant.reset()
    assert ok and not plant.fault()
    # the commands written before the reset never reach the new run: zeros, then the new ones
    _, applied, _ = run_commands(plant, [2.0, 2.0, 2.0, 2.0])
    np.testing.assert_array_equal(applied, [0.0, 0.0, 2.0, 2.0])


def test_reset_empties_the_fifo():
    plant = conveyor(DELAY)
    run_commands(plant, [5.0, 5.0, 5.0])
    assert plant.applied_voltage() == 5.0
    plant.reset()
    current, applied, _ = run_commands(plant, [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(applied, [0.0, 0.0, 0.0])
    assert not np.any(current)


def test_deactivate_gives_0_volts_at_once_and_activate_starts_from_zeros():
    plant = conveyor(DELAY)
    run_commands(plant, [6.0] * 5)
    plant.deactivate()
    assert plant.applied_voltage() == 0.0
    plant.write(6.0)  # refused while inactive
    plant.update(PERIOD)
    assert plant.applied_voltage() == 0.0
    plant.activate()
    _, applied, _ = run_commands(plant, [4.0, 4.0, 4.0])
    np.testing.assert_array_equal(applied, [0.0, 0.0, 4.0])


def test_the_interfaces_stop_on_top_of_a_command_is_0_volts_at_once_a_0_command_is_delayed():
    """The shared interface stops (travel limit, a signal, a failed cycle) with ``stop``: not
    delayed. A controller's 0 V command is the one write of its period and waits its turn like
    any other."""
    plant = conveyor(DELAY)
    run_commands(plant, [6.0] * 5)
    _, applied, _ = run_commands(plant, [0.0, 0.0, 0.0])  # commanded 0 V
    np.testing.assert_array_equal(applied, [6.0, 6.0, 0.0])

    plant = conveyor(DELAY)
    run_commands(plant, [6.0] * 5)
    plant.write(6.0)
    plant.stop()  # the stop on top of the period's command
    assert plant.applied_voltage() == 0.0
    plant.update(PERIOD)
    assert plant.applied_voltage() == 0.0
    _, applied, _ = run_commands(plant, [0.0, 0.0])
    np.testing.assert_array_equal(applied, [0.0, 0.0])

    # the travel-limit order: after the period's update, and again in the next period
    plant = conveyor(DELAY)
    run_commands(plant, [6.0] * 5)
    plant.stop()
    plant.stop()
    plant.update(PERIOD)
    assert plant.applied_voltage() == 0.0


@pytest.mark.parametrize('value', [-1, 1.5, MAX_ACTUATION_DELAY + 1, '2', True])
def test_a_bad_actuation_delay_is_one_parameter_error_naming_it_and_its_range(value):
    with pytest.raises(ParameterError) as raised:
        SimulatedConveyor(PlantParameters(), actuation_delay=value)
    assert str(raised.value) == (f'parameter \'actuation_delay\' = {value!r} is invalid: '
                                 f'allowed integer in [0, {MAX_ACTUATION_DELAY}] periods')


def test_the_simulator_node_declares_actuation_delay_and_gives_it_to_its_plant(domain_id):
    import rclpy
    from rclpy.parameter import Parameter

    from conveyor_ros.nodes.simulator import SimulatorNode

    context = rclpy.Context()
    rclpy.init(context=context, args=[], domain_id=domain_id)
    try:
        node = SimulatorNode(context=context,
                             parameter_overrides=[Parameter('actuation_delay', value=3)])
        try:
            assert node.core.backend.actuation_delay == 3
            assert node.core.backend.status().values['actuation_delay'] == 3
            descriptor = node.describe_parameter('actuation_delay')
            assert descriptor.read_only
            assert (descriptor.integer_range[0].from_value,
                    descriptor.integer_range[0].to_value) == (0, MAX_ACTUATION_DELAY)
            assert 'period k + this' in descriptor.description
        finally:
            node.destroy_node()
        with pytest.raises(ParameterError, match="'actuation_delay' = -2 is invalid: allowed "
                                                 r"integer in \[0, 50\] periods"):
            SimulatorNode(context=context,
                          parameter_overrides=[Parameter('actuation_delay', value=-2)])
    finally:
        rclpy.shutdown(context=context)


def test_a_bad_actuation_delay_stops_the_simulator_with_one_error_line(launch):
    process = launch('conveyor_ros.nodes.simulator', params={'actuation_delay': 2.5})
    assert process.wait(30.0) == 2, process.text
    lines = [line for line in process.output if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: parameter 'actuation_delay' = 2.5 "
                                                   "is invalid: allowed integer in [0, 50]"), \
        process.text


def test_the_command_lines_constants_are_the_simulators():
    from conveyor_ros.cli import twin as cli_twin
    from conveyor_ros.nodes.node_core import InterfaceSettings
    from conveyor_ros.twin import cli

    assert cli_twin.MAX_ACTUATION_DELAY == MAX_ACTUATION_DELAY
    assert cli.DEFAULT_RATE_HZ == InterfaceSettings().rate_hz


# ------------------------------------------------------------------ records and replays
def test_shifts_hold_the_first_voltage_before_the_record_and_count_a_simulators_own_delay():
    v = np.array([1.0, 2.0, 3.0, 4.0])
    np.testing.assert_array_equal(shifted(v, 2), [1.0, 1.0, 1.0, 2.0])
    np.testing.assert_array_equal(shifted(v, -1), [2.0, 3.0, 4.0, 4.0])
    np.testing.assert_array_equal(shifted(v, 0), v)
    rig = data.Record('rig', np.arange(4) * 1e-3, v, {'theta': v})
    sim = data.Record('sim', np.arange(4) * 1e-3, v, {'theta': v},
                      metadata={'actuation_delay': 2})
    slow = data.Record('slow', np.arange(4) * 5e-3, v, {'theta': v})
    assert data.recorded_delay(rig) == 0 and data.recorded_delay(sim) == 2
    # a simulator's record already carries its delay; a 5 ms record counts in its own periods
    assert fit.delay_shifts([rig, sim], 2) == [2, 0]
    assert fit.delay_shifts([slow, rig], 2) == [2, 10]


def rig_record(params, kind, duration, delay, seed=1, noise_seed=7, recorded='command'):
    """A record of ``params`` driven by the profile, the plant acting ``delay`` periods after
    each command, with the noise of the other twin tests (``twin_helpers.record_profile``)."""
    times, values = excitation.profile(kind, 4.0, duration, seed=seed)
    return record_profile(params, times, values, duration, noise_seed,
                          actuation_delay=delay, recorded=recorded)


def test_a_rig_record_carries_the_command_a_simulator_record_the_applied_voltage():
    true = truth(1)
    rig = rig_record(true, 'prbs', 1.0, DELAY)
    sim = rig_record(true, 'prbs', 1.0, DELAY, recorded='applied')
    # the plant was at rest at 0 V before the run
    np.testing.assert_array_equal(sim.applied, np.append([0.0] * DELAY, rig.applied[:-DELAY]))
    np.testing.assert_array_equal(sim.theta, rig.theta)  # one plant, one noise
    assert 'actuation_delay' not in rig.metadata and sim.metadata['actuation_delay'] == DELAY


@pytest.fixture(scope='module')
def records(tmp_path_factory):
    folder = tmp_path_factory.mktemp('delay')
    true = truth(1)
    rig_record(true, 'prbs', 20.0, DELAY).write_mcap(folder / 'prbs2.mcap')
    rig_record(true, 'chirp', 10.0, DELAY, noise_seed=9).write_mcap(folder / 'chirp2.mcap')
    rig_record(true, 'prbs', 20.0, 0).write_mcap(folder / 'prbs0.mcap')
    return folder


def fitted_values(path) -> dict:
    return yaml.safe_load(path.read_text())['conveyor_simulator']['ros__parameters']


def test_fit_finds_the_rigs_delay_prints_it_and_writes_it_and_validate_replays_with_it(
        records):
    out = records / 'fitted2.yaml'
    result = twin_cli('fit', '--data', records / 'prbs2.mcap', '--free', ','.join(SIX),
                      '--out', out)
    lines = result.stdout.splitlines()
    # the delay with the parameters, after their rows (which stay as they were)
    header = next(i for i, line in enumerate(lines) if line.startswith('parameter '))
    assert [line.split()[0] for line in lines[header + 1:header + 1 + len(SIX)]] == SIX
    delay_line = lines[header + 1 + len(SIX)]
    assert delay_line.startswith('actuation_delay: 2 periods (2 ms), estimated over 0..20'), \
        result.stdout
    assert 'NRMSE' in result.stdout and 'converged: yes' in result.stdout
    values = fitted_values(out)
    assert values['actuation_delay'] == 2 and isinstance(values['actuation_delay'], int)
    assert '#   actuation_delay = 2 periods' in out.read_text()
    true = truth(1)
    for name in SIX:
        assert values[name] == pytest.approx(getattr(true, name), rel=0.05), name

    # the chirp replayed with fitted.yaml's delay against the same model without it
    with_delay = json.loads(twin_cli('validate', '--data', records / 'chirp2.mcap',
                                     '--params', out, '--json').stdout)
    without = json.loads(twin_cli('validate', '--data', records / 'chirp2.mcap',
                                  '--params', out, '--json', '--delay', '0').stdout)
    assert (with_delay['actuation_delay'], without['actuation_delay']) == (2, 0)
    assert with_delay['records'][0]['delay_samples'] == 2
    fits, fits_0 = with_delay['records'][0]['fit_percent'], without['records'][0]['fit_percent']
    print(f'chirp fit with the delay {fits}, without {fits_0}')
    for name in fits:
        assert fits[name] > fits_0[name], (name, fits, fits_0)
    for name in ('theta', 'x_m'):  # the position error at least 15 % smaller
        assert 100 - fits[name] < 0.85 * (100 - fits_0[name]), (name, fits, fits_0)
    text = twin_cli('validate', '--data', records / 'chirp2.mcap', '--params', out).stdout
    assert 'actuation_delay: 2 periods of 1000 Hz (fitted2.yaml)' in text


def test_fit_finds_no_delay_where_there_is_none(records):
    out = records / 'fitted0.yaml'
    report = json.loads(twin_cli('fit', '--data', records / 'prbs0.mcap', '--free',
                                 ','.join(SIX), '--out', out, '--json').stdout)
    delay = report['actuation_delay']
    assert (delay['periods'], delay['fixed'], delay['simulator_periods']) == (0, False, 0)
    scan = delay['scan_cost']
    assert len(scan) == 21 and int(np.argmin(scan)) == 0
    assert fitted_values(out)['actuation_delay'] == 0


def test_fit_takes_delay_as_given(records):
    out = records / 'fitted3.yaml'
    result = twin_cli('fit', '--data', records / 'prbs2.mcap', '--free', ','.join(SIX),
                      '--out', out, '--delay', '3')
    assert fitted_values(out)['actuation_delay'] == 3
    line = next(line for line in result.stdout.splitlines()
                if line.startswith('actuation_delay:'))
    # as given, and the record's own preference said beside it
    assert line.startswith('actuation_delay: 3 periods (3 ms), given (--delay); the fitted '
                           'model replays the record best at 2'), line


def test_a_simulator_record_carries_its_delay_in_its_voltage(tmp_path):
    """The simulator's voltage_applied is what its plant got: its response does not lag it.
    The rig's delay is still its actuation_delay (the record's metadata), and validate
    replays such a record without shifting it again."""
    true = truth(1)
    rig_record(true, 'prbs', 10.0, DELAY, recorded='applied').write_mcap(tmp_path / 'sim.mcap')
    record = data.load(str(tmp_path / 'sim.mcap'))
    assert data.recorded_delay(record) == DELAY
    out = tmp_path / 'fitted.yaml'
    report = json.loads(twin_cli('fit', '--data', tmp_path / 'sim.mcap', '--free',
                                 'spring_k,coulomb_per_kg,resistance', '--params', _truth_file(
                                     tmp_path, true), '--out', out, '--json').stdout)
    assert report['actuation_delay']['periods'] == DELAY
    assert fitted_values(out)['actuation_delay'] == DELAY
    replay = json.loads(twin_cli('validate', '--data', tmp_path / 'sim.mcap', '--params', out,
                                 '--json').stdout)
    assert replay['records'][0]['delay_samples'] == 0


def _truth_file(folder, params) -> str:
    """config/conveyor.yaml's simulator entry with the true plant (the fit of a few)."""
    from conveyor_ros.twin import paramfile
    values = paramfile.read_simulator_parameters(paramfile.default_config())
    values.update({name: getattr(params, name) for name in SIX})
    path = folder / 'truth.yaml'
    path.write_text(yaml.safe_dump({'conveyor_simulator': {'ros__parameters': values}}))
    return str(path)


@pytest.mark.parametrize('args, words', [
    (('--delay', '-1'), "argument --delay: -1 is invalid: allowed integer in [0, 50] periods"),
    (('--delay', '1.5'), "argument --delay: '1.5' is not an integer"),
    (('--max-delay', '51'), 'argument --max-delay: 51 is invalid'),
])
def test_a_bad_delay_flag_is_one_line_and_exit_2(records, tmp_path, args, words):
    result = twin_cli('fit', '--data', records / 'prbs0.mcap', '--free', 'spring_k',
                      '--out', tmp_path / 'f.yaml', *args, check=False)
    assert result.returncode == 2 and words in result.stderr, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / 'f.yaml').exists()


def test_validate_refuses_a_bad_actuation_delay_in_the_params_file(records, tmp_path):
    path = tmp_path / 'bad.yaml'
    path.write_text(yaml.safe_dump({'conveyor_simulator': {'ros__parameters': {
        'actuation_delay': -1}}}))
    result = twin_cli('validate', '--data', records / 'chirp2.mcap', '--params', path,
                      check=False)
    assert result.returncode == 2, result.stderr
    assert "'actuation_delay' = -1 is invalid: allowed integer in [0, 50] periods" in \
        result.stderr and len(result.stderr.strip().splitlines()) == 1
