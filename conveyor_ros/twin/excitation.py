"""Voltage profiles that make the plant's parameters visible in a record (``conveyor-model
excite``). Each is piecewise constant: rows of ``time,voltage`` (s, V), each voltage held until
the next row, as ``play`` and ``conveyor-model simulate --input csv`` hold them.

Which kind for which parameters:

- ``prbs``: random holds of 50-400 ms at levels +-A and +-0.4 A (signs and levels from a seeded
  generator). Every hold is a step response: the belt rings (spring_k, spring_b from the large
  levels' larger stretch, the masses), the load starts and stops again and again (the LuGre
  parameters: lugre_sigma0/sigma1 in pre-sliding, coulomb_per_kg, stiction_ratio,
  stribeck_velocity at breakaway), and the motor's current and speed settle (resistance,
  back_emf_constant, torque_constant, viscous_friction). The default for a fit of several
  parameters at once.
- ``chirp``: a sine of amplitude A swept logarithmically from 0.2 Hz to 20 Hz (sampled at
  ``rate_hz``): the belt resonance and the electrical pole by frequency (spring_k, the masses,
  hub_inertia, inductance), little stick-slip. Good for validation against a PRBS-fitted model.
- ``steps``: long holds (duration / 8 each) through +A, 0, -A, 0, +A/2, 0, -A/2, 0: steady
  speeds and currents (viscous_friction and coulomb_per_kg from speed against voltage,
  resistance and back_emf_constant from the steady current and speed) and breakaway
  (stiction_ratio). Its few edges show the belt dynamics only briefly; use it beside a PRBS.

What no profile can do: without a current signal, torque_constant, resistance and inductance
scaled together leave theta and x_m as they are (the torque K_m (V - K_b omega) / (L s + R) does
not change), so only two of the three can be fitted; ``fit`` flags that. Note also that a
section's mass is seen through its Coulomb level (coulomb_per_kg x mass), not only through its
inertia, so even slow records show section_mass.
"""
from __future__ import annotations

import math

import numpy as np

from conveyor_ros.errors import ConveyorError

KINDS = ('prbs', 'chirp', 'steps')


class ExcitationError(ConveyorError, ValueError):
    pass


def _check(amplitude: float, duration: float, rate_hz: float) -> None:
    if not (math.isfinite(amplitude) and amplitude > 0):
        raise ExcitationError(f'--amplitude {amplitude!r} is invalid: allowed (0, inf) V')
    if not (math.isfinite(duration) and duration > 0):
        raise ExcitationError(f'--duration {duration!r} is invalid: allowed (0, inf) s')
    if not (math.isfinite(rate_hz) and 0 < rate_hz <= 1e5):
        raise ExcitationError(f'--rate-hz {rate_hz!r} is invalid: allowed (0, 100000] Hz')


def prbs(amplitude: float, duration: float, seed: int = 0, min_hold: float = 0.05,
         max_hold: float = 0.4, rate_hz: float = 1000.0) -> tuple[np.ndarray, np.ndarray]:
    """Random holds of min_hold..max_hold s (on the rate_hz grid), levels +-A or +-0.4 A."""
    _check(amplitude, duration, rate_hz)
    rng = np.random.default_rng(seed)
    period = 1.0 / rate_hz
    times, values, t, sign = [], [], 0.0, 1.0
    while t < duration - 1e-12:
        times.append(t)
        sign = sign if rng.random() < 0.3 else -sign  # mostly alternating: limited travel
        values.append(sign * amplitude * (1.0 if rng.random() < 0.5 else 0.4))
        hold = round(rng.uniform(min_hold, max_hold) / period) * period
        t = round((t + max(hold, period)) / period) * period
    times.append(duration)
    values.append(0.0)
    return np.array(times), np.array(values)


def chirp(amplitude: float, duration: float, f0: float = 0.2, f1: float = 20.0,
          rate_hz: float = 1000.0) -> tuple[np.ndarray, np.ndarray]:
    """A logarithmic sine sweep f0 -> f1 Hz, one row per 1/rate_hz, 0 V at the end."""
    _check(amplitude, duration, rate_hz)
    count = max(1, int(round(duration * rate_hz)))
    t = np.arange(count) / rate_hz
    ratio = f1 / f0
    phase = 2 * math.pi * f0 * duration / math.log(ratio) * (ratio ** (t / duration) - 1.0)
    return np.append(t, duration), np.append(amplitude * np.sin(phase), 0.0)


def steps(amplitude: float, duration: float, rate_hz: float = 1000.0
          ) -> tuple[np.ndarray, np.ndarray]:
    """Eight equal holds: +A, 0, -A, 0, +A/2, 0, -A/2, 0."""
    _check(amplitude, duration, rate_hz)
    levels = [1.0, 0.0, -1.0, 0.0, 0.5, 0.0, -0.5, 0.0]
    times = np.arange(len(levels)) * duration / len(levels)
    return np.append(times, duration), np.append(amplitude * np.array(levels), 0.0)


def profile(kind: str, amplitude: float, duration: float, seed: int = 0,
            rate_hz: float = 1000.0) -> tuple[np.ndarray, np.ndarray]:
    if kind == 'prbs':
        return prbs(amplitude, duration, seed, rate_hz=rate_hz)
    if kind == 'chirp':
        return chirp(amplitude, duration, rate_hz=rate_hz)
    if kind == 'steps':
        return steps(amplitude, duration, rate_hz=rate_hz)
    raise ExcitationError(f'--kind {kind!r} is invalid: allowed one of {", ".join(KINDS)}')


def write_csv(path: str, times: np.ndarray, values: np.ndarray) -> None:
    with open(path, 'w', encoding='utf-8') as stream:
        stream.write('time,voltage\n')
        for t, v in zip(times, values):
            stream.write(f'{t:.6f},{v:.9g}\n')


def held(times: np.ndarray, values: np.ndarray, sample_times: np.ndarray) -> np.ndarray:
    """The profile's voltage at each sample time (held from each row on; 0 before the first)."""
    index = np.searchsorted(times, sample_times + 1e-12, side='right') - 1
    return np.where(index >= 0, values[np.clip(index, 0, None)], 0.0)
