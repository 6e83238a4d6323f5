"""Shared by the test_twin_* tests: the "true" conveyor and synthetic records of it."""
import os
import subprocess
import sys

import numpy as np

from conveyor_ros.plant.backend import SensorModel
from conveyor_ros.plant.parameters import PlantParameters
from conveyor_ros.twin import excitation, synthetic

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# Far from Table 1, the fit starts from Table 1 and must find these.
TRUE_FACTORS = {'spring_k': 1.3, 'spring_b': 0.6, 'coulomb_per_kg': 1.5, 'lugre_sigma1': 0.7,
                'viscous_friction': 1.4, 'resistance': 1.2}
SIX = list(TRUE_FACTORS)
# a 4096-count encoder on the motor, 0.1 mm of noise on the load position
SENSORS = dict(encoder_resolution=4096, load_position_noise=1e-4)
# The simulated sensors report the motor speed and current exactly; a drive does not. Its
# speed estimate from a 4096-count encoder read every 1 ms is off by about one count per
# period / sqrt(6), 0.6 rad/s (of a 23 rad/s spread in the PRBS records); its current ADC
# by some 20 mA (of 0.8 A). White noise of those sizes is put on both (`record_run`).
OMEGA_NOISE = 0.6  # rad/s
CURRENT_NOISE = 0.02  # A


def truth(sections: int) -> PlantParameters:
    table1 = PlantParameters(sections=sections)
    return table1.replace(**{k: getattr(table1, k) * f for k, f in TRUE_FACTORS.items()})


def record_run(params: PlantParameters, kind: str, duration: float, seed: int = 1,
               amplitude: float = 4.0, noise_seed: int = 7) -> synthetic.Run:
    """The conveyor `params` driven by an excitation profile, sampled as the node does."""
    times, values = excitation.profile(kind, amplitude, duration, seed=seed)
    return record_profile(params, times, values, duration, noise_seed)


def record_sine(params: PlantParameters, amplitude: float, frequency: float, duration: float,
                noise_seed: int = 7) -> synthetic.Run:
    """A slow sine amplitude sin(2 pi frequency t), V, sampled every 1 ms."""
    times = np.arange(int(round(duration * 1000))) * 1e-3
    return record_profile(params, times, amplitude * np.sin(2 * np.pi * frequency * times),
                          duration, noise_seed)


def record_profile(params, times, values, duration, noise_seed, **timing) -> synthetic.Run:
    """``timing``: synthetic.run's actuation_delay and recorded (default: the simulator's)."""
    run = synthetic.run(params, times, values, duration,
                        SensorModel(noise_seed=noise_seed, **SENSORS), **timing)
    noise = np.random.default_rng([noise_seed, 10])
    run.omega = run.omega + noise.normal(0.0, OMEGA_NOISE, run.omega.shape)
    run.effort = run.effort + params.torque_constant * noise.normal(0.0, CURRENT_NOISE,
                                                                    run.effort.shape)
    run.metadata = dict(run.metadata, omega_noise=OMEGA_NOISE, current_noise=CURRENT_NOISE)
    return run


def twin_cli(*args, check=True, timeout=600):
    """conveyor-model's excite/fit/validate as a user runs them: a separate process."""
    env = dict(os.environ, PYTHONPATH=ROOT)
    result = subprocess.run([sys.executable, '-m', 'conveyor_ros.twin.cli', *map(str, args)],
                            capture_output=True, text=True, env=env, timeout=timeout, cwd=ROOT)
    if check:
        assert result.returncode == 0, result.stderr
    return result
