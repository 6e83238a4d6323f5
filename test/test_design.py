"""conveyor-model design: what it prints is the discrete closed loop, its observer converges on
the nonlinear plant, its params file is the node's configuration, bad input is one line."""
import json
import os

import numpy as np
import pytest
import yaml

from conveyor_ros.cli.main import main
from conveyor_ros.control.design import (
    DesignOptions,
    design,
    metrics,
    run_on_plant,
    state_feedback_controller,
)
from conveyor_ros.control.law import StateFeedbackLaw, StateFeedbackSettings
from conveyor_ros.plant.parameters import PlantParameters, load_ros_parameters


def run_design(capsys, tmp_path, *args):
    out = tmp_path / 'controller.yaml'
    code = main(['design', *args, '--rate-hz', '1000', '--out', str(out), '--json'])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    return json.loads(captured.out), out


def stepped_closed_loop(settings: StateFeedbackSettings) -> np.ndarray:
    """The closed loop's matrix from the law itself: each column is one period of (design
    model, StateFeedbackLaw.step) from a unit state [plant x, prior estimate, the voltages
    commanded for the next input_delay periods, integrator], with the setpoint 0 and nothing
    clamped; the plant holds what the law commanded for the period. Nothing of the design's
    formulas is used."""
    law = StateFeedbackLaw(settings.replace(setpoint_rate=0.0, integral_limit=1000.0,
                                            output_limit=1000.0))
    n, d = law.n, law.delay
    size = 2 * n + d + 1
    columns = []
    for j in range(size):
        start = np.zeros(size)
        start[j] = 1e-6  # small: nothing clamps
        x = start[:n]
        law.prior, law.integral = start[n:2 * n].copy(), start[-1]
        law.commanded, law.held = list(start[2 * n:2 * n + d]), 0.0
        law.step(law.C @ x, 0.0)
        columns.append(np.concatenate([law.Ad @ x + law.Bd * law.held, law.prior,
                                       law.commanded, [law.integral]]) / 1e-6)
    return np.array(columns).T


def as_complex(pairs):
    return np.array([complex(re, im) for re, im in pairs])


@pytest.mark.parametrize('model, method, delay', [('linear', 'lqr', 0), ('linearized', 'lqr', 0),
                                                  ('linear', 'poles', 0), ('linear', 'lqr', 2),
                                                  ('linear', 'poles', 1)])
def test_printed_poles_are_those_of_the_discrete_closed_loop(capsys, tmp_path, model, method,
                                                             delay):
    # --force: the linearized design does not settle on the nonlinear plant (below)
    report, out = run_design(capsys, tmp_path, '--model', model, '--method', method,
                             '--input-delay', str(delay), *(['--force'] * (model != 'linear')))
    settings = StateFeedbackSettings.from_mapping(load_ros_parameters(str(out)))
    printed = np.concatenate([as_complex(report['controller_poles']),
                              as_complex(report['observer_poles'])])
    actual = np.linalg.eigvals(stepped_closed_loop(settings))
    assert len(printed) == len(actual)
    # each eigenvalue of the loop is one that was printed, compared as s = ln z / T (rad/s):
    # poles placed close together are ill-conditioned, to some 1e-4 in z
    # (poles at the origin, the delay's, compare in z: ln z is ill-conditioned there)
    origin = np.abs(printed) < 1e-3
    s_printed = np.log(printed[~origin]) * 1000.0
    for z in actual:
        if abs(z) < 1e-3:
            assert origin.any(), (z, printed)
            continue
        pole = np.log(z) * 1000.0
        assert np.min(np.abs(s_printed - pole)) < 0.05 + 0.02 * abs(pole), (pole, s_printed)
    assert np.sum(np.abs(actual) < 1e-3) == np.sum(origin)
    assert np.all(np.abs(actual) < 1.0)  # and the loop is stable
    margins = report['margins']
    assert margins['phase_margin_deg'] > 30.0 and margins['delay_margin'] > 0.002
    plant_step = report['step']['nonlinear_plant']
    assert plant_step['peak_voltage'] <= 24.0 + 1e-9
    if model == 'linear':  # the linearized one holds only within the bristles' 5 cm (docs)
        assert plant_step['settling_time'] < 6.0


def test_linearized_design_leaves_out_the_bristle_states(capsys, tmp_path):
    report, _ = run_design(capsys, tmp_path, '--model', 'linearized', '--sections', '2',
                           '--force')
    assert report['states'] == ['x_m', 'x_1', 'x_2', 'v_m', 'v_1', 'v_2', 'theta', 'omega', 'i_a']
    assert [line.split(':')[0] for line in report['left_out']] == ['p_m', 'p_1', 'p_2']
    assert all('uncontrollable' in line for line in report['left_out'])


def test_observer_converges_from_a_wrong_initial_state_on_the_nonlinear_plant():
    params = PlantParameters()
    d = design(params, DesignOptions(model='linear'))
    law = d.law()
    names = d.model.states
    wrong = np.zeros(len(names))
    wrong[names.index('x_1')] = 0.05  # m: the unmeasured belt section 5 cm off
    wrong[names.index('v_m')] = 0.3  # m/s: the unmeasured load velocity, though it is at rest
    wrong[names.index('x_m')] = -0.02
    law.prior = wrong
    index = {name: names.index(name) for name in ('x_m', 'x_1', 'v_m')}
    errors = []

    def truth(plant):
        errors.append([law.estimate[index['x_m']] - plant.load_position,
                       law.estimate[index['x_1']] - plant.state[1],
                       law.estimate[index['v_m']] - plant.load_velocity])
        return 0.0
    run_on_plant(state_feedback_controller(law, 0.0), params, 1000.0, 3.0, truth=truth)
    errors = np.abs(np.array(errors))
    assert errors[1, 1] > 0.04 and errors[1, 2] > 0.2  # it did start wrong
    late = errors[-1000:]  # the last second: a tenth of the start's error at most
    assert late[:, 0].max() < 1e-3 and late[:, 1].max() < 5e-3 and late[:, 2].max() < 2e-2


def test_params_file_round_trips_into_the_node_settings(capsys, tmp_path):
    report, out = run_design(capsys, tmp_path, '--model', 'linear', '--setpoint', '0.3',
                             '--voltage-limit', '12')
    text = out.read_text()
    assert text.splitlines()[0].startswith('# State-feedback controller')
    values = load_ros_parameters(str(out))
    settings = StateFeedbackSettings.from_mapping(values)
    settings.check()
    assert settings.setpoint == 0.3 and settings.output_limit == 12.0
    assert list(settings.feedback_gain) == report['feedback_gain']  # exactly: floats round-trip
    assert settings.integral_gain == report['integral_gain']
    # every value is one the node declares, and every number list is all floats (a ROS array)
    fields = set(StateFeedbackSettings.__dataclass_fields__)
    assert set(values) == fields
    for name in ('plant_a', 'output_c', 'observer_gain', 'reference_state'):
        assert values[name] and all(isinstance(v, float) for v in values[name])


@pytest.mark.parametrize('args, words', [
    (['--weights', 'p_m=1'], "weight 'p_m' is invalid"),
    (['--weights', 'x_m'], 'expected NAME=NUMBER'),
    (['--method', 'poles', '--poles=-1,-2'], '2 poles given: allowed 8'),
    (['--poles=-1+2j', '--method', 'poles'], 'conjugate'),
    (['--measure', 'load_force'], 'measurements'),
    (['--noise', 'motor_position=-1'], 'allowed a number >= 0'),
])
def test_bad_design_input_is_one_line_and_writes_nothing(capsys, tmp_path, args, words):
    out = tmp_path / 'controller.yaml'
    code = main(['design', '--model', 'linear', '--out', str(out), *args])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and words in err, err
    assert not os.path.exists(out)


def design_cli(capsys, tmp_path, *args):
    """(exit status, stdout, stderr lines, the params file or None) of a design run."""
    out = tmp_path / 'controller.yaml'
    code = main(['design', *args, '--out', str(out)])
    captured = capsys.readouterr()
    return code, captured.out, captured.err.strip().splitlines(), \
        out.read_text() if out.exists() else None


def test_a_design_that_does_not_settle_on_the_plant_exits_1_and_writes_nothing(capsys, tmp_path):
    # the linearized model's friction is a spring: settling inf, 30 cm overshoot (docs/control.md)
    code, printed, err, written = design_cli(capsys, tmp_path, '--model', 'linearized')
    assert code == 1 and written is None
    assert 'nonlinear plant' in printed  # the report is still printed
    warnings = [line for line in err if 'warning' in line]
    assert len(warnings) == 1 and 'does not settle to 1 cm on the nonlinear plant' in warnings[0]
    assert 'not written' in err[-1] and '--force' in err[-1], err


def test_force_writes_the_failing_design_with_the_warning_and_exits_0(capsys, tmp_path):
    code, _, err, written = design_cli(capsys, tmp_path, '--model', 'linearized', '--force')
    assert code == 0 and written is not None
    assert any('warning' in line and 'does not settle' in line for line in err), err
    assert not any('error' in line for line in err), err
    assert 'WARNING: the 0.5 m step does not settle' in written  # and the file says so


def test_a_design_clamped_at_its_voltage_limit_is_a_failure_too(capsys, tmp_path):
    code, _, err, written = design_cli(capsys, tmp_path, '--model', 'linear', '--voltage-limit',
                                       '0.5', '--json')
    assert code == 1 and written is None
    assert any('needs more than the 0.5 V voltage limit' in line for line in err), err


@pytest.mark.parametrize('args', [
    ('--model', 'linear', '--rate-hz', '200'),
    # the README's design for the drive, on Table 1 in place of its fitted.yaml
    ('--model', 'linear', '--rate-hz', '200', '--measure',
     'motor_position,motor_velocity,motor_effort', '--voltage-limit', '12'),
])
def test_the_readme_designs_settle_and_exit_0_without_a_warning(capsys, tmp_path, args):
    code, _, err, written = design_cli(capsys, tmp_path, *args)
    assert code == 0 and written is not None
    assert err == [f'wrote {tmp_path / "controller.yaml"}'], err


def test_the_parser_s_copies_of_the_design_names_agree_with_control():
    from conveyor_ros.cli import control
    from conveyor_ros.control.design import DESIGN_MODELS, METHODS
    from conveyor_ros.control.law import MEASUREMENTS
    assert (control.DESIGN_MODELS, control.METHODS, control.MEASUREMENTS) == \
        (DESIGN_MODELS, METHODS, MEASUREMENTS)


def test_nonlinear_model_is_refused_with_the_choices(capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        main(['design', '--model', 'nonlinear', '--out', str(tmp_path / 'c.yaml')])
    assert exit_info.value.code == 2
    assert "invalid choice: 'nonlinear'" in capsys.readouterr().err


def test_the_estimator_predicts_with_the_voltage_really_applied():
    """A drive's loop: a new measurement every 5 periods (no load sensor) and each command
    applied 3 periods late (as a late interface applies an older command). Told the voltage
    really applied (voltage_applied), the estimator stays right and the step settles as
    designed; predicting with its own output it chatters at the limit."""
    d = design(PlantParameters(), DesignOptions(
        model='linear', measurements=('motor_position', 'motor_velocity', 'motor_effort')))

    def run(told):
        law = d.law()
        sent, applied = [0.0] * 4, [0.0]

        def controller(feedback):
            y = np.array([feedback.motor_angle, feedback.motor_velocity, feedback.motor_torque])
            measured = len(sent) % 5 == 0
            sent.append(law.step(y if measured else None, 0.5,
                                 applied=applied[-1:] if told else ()))
            applied.append(sent[-4])  # the plant gets the command of 3 periods before
            return applied[-1]
        return metrics(run_on_plant(controller, PlantParameters(), 1000.0, 6.0))
    told, untold = run(True), run(False)
    assert told['settling_time'] < 1.5 and told['peak_voltage'] < 5.0, told
    assert untold['peak_voltage'] > 20.0, untold  # the defect this guards against


def test_the_setpoint_ramp_keeps_time_when_the_loop_steps_late():
    """A loaded machine: the node steps only every g-th period (each step told periods=g).
    The reference ramp (setpoint_rate) must advance by the time that passed, not by one
    period a step: it used to ramp g times slower (1.7 s to settle at g = 2, never at 10)."""
    d = design(PlantParameters(), DesignOptions(model='linear'))

    def run(every):
        law, state = d.law(), {'k': 0, 'u': 0.0}

        def controller(feedback):
            if state['k'] % every == 0:
                y = np.array([feedback.motor_angle, feedback.motor_velocity,
                              feedback.load_position, feedback.motor_torque])
                state['u'] = law.step(y, 0.5, periods=every if state['k'] else 1)
            state['k'] += 1
            return state['u']
        return metrics(run_on_plant(controller, PlantParameters(), 1000.0, 6.0))
    every_period, every_tenth = run(1), run(10)
    assert every_period['settling_time'] < 1.5, every_period
    assert every_tenth['settling_time'] < every_period['settling_time'] + 0.2, every_tenth


def test_the_design_is_for_the_io_delay_in_its_params_file_and_says_what_it_tolerates(
        capsys, tmp_path):
    """fitted.yaml carries the rig's delay (actuation_delay): the design is for it without a
    flag, writes how many periods more it tolerates (delay_tolerance, from its delay margin)
    and prints both; --input-delay overrides the file."""
    fitted = tmp_path / 'fitted.yaml'
    fitted.write_text('conveyor_simulator:\n  ros__parameters:\n    actuation_delay: 2\n')
    code, printed, _, written = design_cli(capsys, tmp_path, '--model', 'linear', '--rate-hz',
                                           '200', '--params', str(fitted))
    assert code == 0
    values = yaml.safe_load(written)['state_feedback_controller']['ros__parameters']
    assert values['input_delay'] == 2 and len(values['delay_gain']) == 2
    margin = float(printed.split('delay margin ')[1].split(' ms')[0]) * 1e-3
    tolerance = values['delay_tolerance']
    assert tolerance >= 1 and tolerance * 0.005 < margin <= (tolerance + 1) * 0.005
    assert (f'designed for an io_delay of 2 periods (actuation_delay 2 of {fitted}); tolerates '
            f'{tolerance} more') in printed
    code, printed, _, written = design_cli(capsys, tmp_path, '--model', 'linear', '--rate-hz',
                                           '200', '--params', str(fitted), '--input-delay', '0')
    assert code == 0 and yaml.safe_load(written)['state_feedback_controller'][
        'ros__parameters']['input_delay'] == 0
    assert 'designed for an io_delay of 0 periods (--input-delay)' in printed


def test_a_delay_recorded_at_another_rate_is_the_same_time_at_the_design_s(capsys, tmp_path):
    """fitted.yaml's actuation_delay counts periods of its rate_hz (the rig's when it was
    recorded): 10 periods at 1 kHz are 2 at a 200 Hz design."""
    fitted = tmp_path / 'fitted.yaml'
    fitted.write_text('conveyor_simulator:\n  ros__parameters:\n    actuation_delay: 10\n'
                      '    rate_hz: 1000.0\n')
    code, printed, _, written = design_cli(capsys, tmp_path, '--model', 'linear', '--rate-hz',
                                           '200', '--params', str(fitted))
    assert code == 0, printed
    values = yaml.safe_load(written)['state_feedback_controller']['ros__parameters']
    assert values['input_delay'] == 2
    assert f'(actuation_delay 10 at 1000 Hz of {fitted})' in printed
