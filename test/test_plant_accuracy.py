"""The real-time stepper against a tight stiff reference (Radau, rtol 1e-9), at the node's step.

Bounds from the issue: over 5 s, max error <= 1e-3 rad in theta and <= 1e-4 m in x_m, for the
zero-input case, a pulse and +-24 V steps held 2 s, for N = 1 and N = 10.
"""
import math

import numpy as np
import pytest

from conveyor_ros.plant import inputs
from conveyor_ros.plant.models import StateLayout
from conveyor_ros.plant.parameters import PlantParameters
from conveyor_ros.plant.simulation import DEFAULT_STEP, InitialState, reference, simulate

SCENARIOS = {
    'zero_input': (InitialState(load_position=0.1, motor_angle=math.pi / 4), inputs.zero()),
    'pulse': (InitialState(), inputs.pulse(12.0, 0.5, 0.5)),
    'steps_24V': (InitialState(), inputs.steps([(0.0, 24.0), (2.0, -24.0), (4.0, 0.0)])),
}


@pytest.mark.parametrize('sections', [1, 10])
@pytest.mark.parametrize('scenario', list(SCENARIOS))
def test_stepper_matches_stiff_reference(sections, scenario):
    params = PlantParameters(sections=sections)
    initial, signal = SCENARIOS[scenario]
    fixed = simulate('nonlinear', params, 5.0, signal, initial, step=DEFAULT_STEP)
    ref = reference('nonlinear', params, 5.0, signal, initial, times=fixed.time,
                    method='Radau', rtol=1e-9, atol=1e-12)
    layout = StateLayout(sections)
    theta_error = np.abs(fixed.states[:, layout.motor_angle] - ref.states[:, layout.motor_angle])
    x_error = np.abs(fixed.states[:, 0] - ref.states[:, 0])
    assert theta_error.max() <= 1e-3
    assert x_error.max() <= 1e-4
    if scenario == 'steps_24V':  # the stiff range was really reached: belt beyond 20 m/s
        assert np.abs(fixed.states[:, layout.load_velocity + sections]).max() > 20.0
