"""The paper's three models: printed numbers, structure, and the behaviour section 6 reports."""
import math

import numpy as np
import pytest
import scipy.linalg

from conveyor_ros.plant import inputs
from conveyor_ros.plant.models import (
    LinearizedModel,
    LinearModel,
    NonlinearModel,
    StateLayout,
    equilibrium,
)
from conveyor_ros.plant.parameters import ParameterError, PlantParameters
from conveyor_ros.plant.simulation import InitialState, Plant, simulate

TABLE1 = PlantParameters()
R = TABLE1.motor_radius
PAPER_INITIAL = InitialState(load_position=0.1, motor_angle=math.pi / 4)


def assert_printed(computed, printed):
    """Each printed eigenvalue matches one computed value to the printed digits."""
    remaining = list(computed)
    for value, digits in printed:
        tolerance = 10.0 ** -digits
        best = min(remaining, key=lambda c: abs(c - value))
        assert abs(best.real - value.real) <= tolerance and abs(best.imag - value.imag) <= tolerance, \
            f'printed {value} not matched (closest {best})'
        remaining.remove(best)
    assert not remaining


def test_linear_eigenvalues_match_paper():
    printed = [(63.48j, 2), (-63.48j, 2), (-0.2006 + 10.34j, 2), (-0.2006 - 10.34j, 2),
               (-0.800 + 4.65j, 2), (-0.800 - 4.65j, 2), (0j, 6)]
    assert_printed(LinearModel(TABLE1).eigenvalues(), printed)


def test_linearized_eigenvalues_match_paper():
    printed = [(-352.03 + 0j, 2), (-11.8311 + 0j, 4), (-1.76 + 9.73j, 2), (-1.76 - 9.73j, 2),
               (-3.86 + 6.68j, 2), (-3.86 - 6.68j, 2), (-0.46 + 0j, 2), (0j, 6), (0j, 6)]
    assert_printed(LinearizedModel(TABLE1).eigenvalues(), printed)


def test_eq25_matrices_exactly():
    model = LinearModel(TABLE1)
    expected_a = np.array([
        [0, 0, 1, 0, 0, 0, 0],
        [0, 0, 0, 1, 0, 0, 0],
        [-80, 40, 0, 0, 4, 0, 0],
        [2000, -4000, 0, 0, 200, 0, 0],
        [0, 0, 0, 0, 0, 1, 0],
        [200, 200, 0, 0, -40, 0, 200],
        [0, 0, 0, 0, 0, -0.2, -2],
    ], dtype=float)
    np.testing.assert_allclose(model.A, expected_a, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(model.B[:, 0], [0, 0, 0, 0, 0, 0, 2])
    np.testing.assert_array_equal(model.C, [[1, 0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 1, 0, 0]])
    np.testing.assert_array_equal(model.D, [[0], [0]])
    assert model.state_names == ['x_m', 'x_1', 'v_m', 'v_1', 'theta', 'omega', 'i_a']


@pytest.mark.parametrize('sections', [1, 3, 10])
def test_linearized_independent_of_alpha_and_one_sided_jacobians_agree(sections):
    params = PlantParameters(sections=sections)
    reference = np.sort_complex(LinearizedModel(params, alpha=0.0).eigenvalues())
    for alpha in (-3.0, 0.25, 7.5):
        for q in (0.0, 0.3, 1.0):
            model = LinearizedModel(params, alpha=alpha, q=q)
            np.testing.assert_array_equal(model.J_minus, model.J_plus)
            np.testing.assert_allclose(np.sort_complex(model.eigenvalues()), reference,
                                       atol=1e-8)


def test_one_sided_jacobians_are_computed_not_assumed():
    """Away from eq. 15 (a body at rest with a loaded bristle) J- and J+ differ, and each is
    the one-sided derivative."""
    model = NonlinearModel(TABLE1)
    layout = model.layout
    z = equilibrium(TABLE1, 0.1)
    z[layout.bristles] = 2e-3  # load bristles deflected while the load is at rest
    j_minus, j_plus = model.jacobian(z, side=-1), model.jacobian(z, side=+1)
    column = layout.load_velocity
    assert not np.allclose(j_minus[:, column], j_plus[:, column])
    for side, jac in ((-1, j_minus), (+1, j_plus)):
        h = side * 1e-9
        dz = np.zeros_like(z)
        dz[column] = h
        numeric = (model.rhs(z + dz, 0.0) - model.rhs(z, 0.0)) / h
        np.testing.assert_allclose(jac[:, column], numeric, rtol=1e-4, atol=1e-3)
    mixed = LinearizedModel(TABLE1, q=0.25, operating_point=z)
    np.testing.assert_allclose(mixed.A, 0.75 * j_minus + 0.25 * j_plus)


@pytest.mark.parametrize('sections', [1, 2, 5, 10, 20])
def test_zero_eigenvalue_counts(sections):
    params = PlantParameters(sections=sections)
    linear = LinearModel(params)
    linearized = LinearizedModel(params)
    assert linear.n_states == 2 * sections + 5
    assert linearized.n_states == 3 * sections + 6
    # rank deficiency of A is the number of zero eigenvalues (all zero modes are semisimple)
    assert linear.n_states - np.linalg.matrix_rank(linear.A) == 1
    assert linearized.n_states - np.linalg.matrix_rank(linearized.A) == sections + 1
    assert np.sum(np.abs(linear.eigenvalues()) < 1e-7) == 1
    assert np.sum(np.abs(linearized.eigenvalues()) < 1e-7) == sections + 1


def test_spring_forces_balance():
    """Action = reaction: with friction off, the springs' forces on the bodies and the motor
    (torque / r) sum to zero in any state, cubic terms included."""
    params = PlantParameters(sections=4)
    model = NonlinearModel(params, friction=False)
    layout = model.layout
    rng = np.random.default_rng(1)
    masses = np.array(params.masses)
    for _ in range(20):
        z = rng.normal(scale=0.3, size=model.n_states)
        dz = model.rhs(z, 0.0)
        body_forces = masses * dz[layout.load_velocity:layout.load_velocity + layout.bodies]
        motor_torque = (params.hub_inertia * dz[layout.motor_velocity]
                        - params.torque_constant * z[layout.armature_current])
        assert abs(body_forces.sum() + motor_torque / params.motor_radius) < 1e-9


@pytest.mark.parametrize('sections', [1, 4])
def test_nonlinear_without_friction_and_cubic_equals_linear(sections):
    params = PlantParameters(sections=sections, spring_b=0.0)
    frictionless = NonlinearModel(params, friction=False)
    linear = LinearModel(params)
    z = np.zeros(frictionless.n_states)
    z[0], z[frictionless.layout.motor_angle] = 0.1, math.pi / 4
    n = linear.n_states
    rng = np.random.default_rng(2)
    for _ in range(10):  # same vector field, p aside
        state = rng.normal(size=frictionless.n_states)
        np.testing.assert_allclose(frictionless.rhs(state, 3.0)[:n],
                                   linear.rhs(state[:n], 3.0), rtol=1e-12, atol=1e-9)
    zl = z[:n].copy()
    # a fine step, so that what is compared is the models, not the stepper's 4th-order error
    stepper, exact = frictionless.stepper(2e-4), linear.stepper(1e-3)
    signal = inputs.pulse(6.0, 0.2, 0.3)
    worst = 0.0
    for k in range(3000):
        u = signal(k * 1e-3)
        stepper.advance(z, u, 5)
        exact.advance(zl, u)
        worst = max(worst, np.abs(z[:n] - zl).max())
    assert worst < 1e-7
    assert np.abs(zl).max() > 1.0  # it really moved


def test_small_signals_nonlinear_approaches_linearized():
    """Relative gap between nonlinear and linearized shrinks with the amplitude."""
    gaps = []
    for amplitude in (1e-3, 1e-4, 1e-5):
        signal = inputs.pulse(amplitude, 0.0, 0.05)
        nonlinear = simulate('nonlinear', TABLE1, 2.0, signal)
        linearized = simulate('linearized', TABLE1, 2.0, signal)
        x_n, x_l = nonlinear.column('x_m'), linearized.column('x_m')
        gaps.append(np.abs(x_n - x_l).max() / np.abs(x_l).max())
    assert gaps[0] > gaps[1] > gaps[2]
    assert gaps[2] < 0.01


def test_zero_input_nonlinear_rests_at_ratio_r():
    trajectory = simulate('nonlinear', TABLE1, 60.0, inputs.zero(), PAPER_INITIAL, record_every=100)
    tail = trajectory.time >= 50.0
    assert np.abs(trajectory.column('v_m')[tail]).max() < 1e-8  # at rest
    assert np.abs(trajectory.column('omega')[tail]).max() < 1e-7
    ratio = trajectory.column('x_m')[-1] / trajectory.column('theta')[-1]
    assert abs(ratio / R - 1.0) < 0.01


def test_zero_input_linear_average_ratio_r():
    trajectory = simulate('linear', TABLE1, 30.0, inputs.zero(), PAPER_INITIAL)
    tail = trajectory.time >= 25.0
    assert np.abs(trajectory.column('v_1')[tail]).max() > 1e-3  # never quite rests (+-63.48j)
    ratio = trajectory.column('x_m')[tail].mean() / trajectory.column('theta')[tail].mean()
    assert abs(ratio / R - 1.0) < 0.01


def test_zero_input_linearized_rests_where_its_equations_say():
    """p' = v makes p_k - x_k invariant; the rest state is the point of ker(A) with the
    initial invariants (not ratio r)."""
    model = LinearizedModel(TABLE1)
    layout = model.layout
    z0 = PAPER_INITIAL.vector(TABLE1.sections, model.n_states)
    kernel = scipy.linalg.null_space(model.A)
    invariants = np.zeros((layout.bodies, model.n_states))
    for k in range(layout.bodies):
        invariants[k, layout.bristles + k] = 1.0
        invariants[k, k] = -1.0
    np.testing.assert_allclose(invariants @ model.A, 0.0, atol=1e-12)
    coefficients = np.linalg.solve(invariants @ kernel, invariants @ z0)
    predicted = kernel @ coefficients
    trajectory = simulate('linearized', TABLE1, 60.0, inputs.zero(), PAPER_INITIAL, record_every=100)
    np.testing.assert_allclose(trajectory.states[-1], predicted, atol=1e-7)
    ratio = predicted[0] / predicted[layout.motor_angle]
    assert abs(ratio / R - 1.0) > 0.05  # the rest ratio is genuinely not r


def test_pulse_linear_travels_farthest_and_rings_longest():
    signal = inputs.pulse(12.0, 0.5, 0.5)
    runs = {m: simulate(m, TABLE1, 10.0, signal, record_every=10)
            for m in ('nonlinear', 'linearized', 'linear')}
    final = {m: abs(tr.column('x_m')[-1]) for m, tr in runs.items()}
    assert final['linear'] > final['nonlinear'] > final['linearized']

    def ringing_time(tr):
        """Last time the load speed exceeds 1 % of its peak."""
        speed = np.abs(tr.column('v_m'))
        return tr.time[np.nonzero(speed > 0.01 * speed.max())[0][-1]]
    rings = {m: ringing_time(tr) for m, tr in runs.items()}
    assert rings['linear'] > rings['nonlinear'] and rings['linear'] > rings['linearized']
    assert rings['linear'] > 9.0


@pytest.mark.parametrize('name, value', [
    ('sections', 0), ('load_mass', -0.5), ('section_mass', 0.0), ('inductance', 0.0),
    ('hub_inertia', -1.0), ('resistance', float('nan')), ('stiction_ratio', 0.5),
    ('sections', 2.5), ('spring_k', 'stiff'),
])
def test_bad_parameters_name_parameter_and_range(name, value):
    with pytest.raises(ParameterError) as caught:
        PlantParameters(**{name: value})
    message = str(caught.value)
    assert repr(name) in message and 'allowed' in message


def test_plant_steps_resets_and_stops_on_non_finite_state():
    plant = Plant(TABLE1, 'nonlinear', 1e-3, PAPER_INITIAL)
    assert plant.load_position == 0.1
    assert plant.advance(12.0, 0.5)
    assert plant.time == pytest.approx(0.5) and plant.motor_velocity > 1.0
    plant.reset()
    assert plant.time == 0.0 and plant.motor_angle == pytest.approx(math.pi / 4)
    with pytest.raises(ValueError):
        plant.advance(12.0, 0.0005)  # not a whole number of steps
    with pytest.raises(ValueError):
        plant.advance(float('nan'), 0.001)
    blown = Plant(TABLE1.replace(spring_b=-1e9), 'nonlinear', 1e-3, InitialState(load_position=1.0))
    finite = all(blown.advance_steps(0.0) for _ in range(200))
    assert not finite and not blown.finite
    assert np.all(np.isfinite(blown.state))  # last finite state kept
    assert not blown.advance_steps(0.0)  # stays stopped until reset
    blown.reset()
    assert blown.finite


def test_state_layout_names():
    layout = StateLayout(2)
    assert layout.names() == ['x_m', 'x_1', 'x_2', 'v_m', 'v_1', 'v_2', 'theta', 'omega', 'i_a',
                              'p_m', 'p_1', 'p_2']
    assert layout.motor_angle == 6 and layout.bristles == 9
