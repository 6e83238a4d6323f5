"""Shared by the test_twin_* tests: the "true" conveyor and synthetic records of it."""
import json
import os
import subprocess
import sys

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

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


def validate_theta(record, params) -> float:
    """``conveyor-model validate``: the record replayed through ``params``, theta fit %."""
    replay = twin_cli('validate', '--data', record, '--params', params, '--json')
    return json.loads(replay.stdout)['records'][0]['fit_percent']['theta']


def run_account(path) -> tuple[dict, float]:
    """The node's last recorded diagnostics values (its own account of the run), and the longest
    gap between the feedback its states came from (s; a drive stamps each state with the receive
    time of its feedback frame, so a stalled drive or bus shows as a gap)."""
    last, stamps = None, []
    with open(path, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _schema, channel, _message, decoded in reader.iter_decoded_messages(
                topics=['/diagnostics', '/joint_states']):
            if channel.topic == '/diagnostics':
                last = decoded
            else:
                stamps.append(decoded.header.stamp.sec * 10**9 + decoded.header.stamp.nanosec)
    gap = float(np.diff(np.unique(stamps)).max()) * 1e-9 if len(stamps) > 1 else float('nan')
    if last is None:
        return {}, gap
    status = last.status[0]
    return {'message': status.message, **{kv.key: kv.value for kv in status.values}}, gap


def health(path) -> str:
    """What the machine did to a run, for a failure message: faults, skipped periods, stalls."""
    try:
        values, gap = run_account(path)
    except Exception as error:  # noqa: BLE001 - a file cut off by a crash: say so, go on
        return f'{os.path.basename(str(path))}: unreadable ({error!r})'
    keys = ('message', 'cycles', 'faults_total', 'skipped_periods', 'overruns', 'lateness_max',
            'record_dropped')
    return f'{os.path.basename(str(path))}: ' + ', '.join(
        f'{k} {values[k]}' for k in keys if k in values) + f', longest feedback gap {gap:.3f} s'
