"""Synthetic records: the simulated conveyor run as the simulator node runs it, period by
period, with its sensor realism, and written as the recorder writes (for tests, benchmarks and
trying the workflow without hardware).

With ``actuation_delay`` d the plant gets each command d periods late, as a rig does. Which
voltage the record then carries is ``recorded``: ``'applied'``, what the plant got (as the
simulator node records it; its metadata says actuation_delay d), or ``'command'``, what the
node was told (a logger of the commands sent, as the CAN driver recorded before the timing
contract: the record's response lags its voltage by d periods, which ``conveyor-model fit``
finds).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..plant.backend import SensorModel, SimulatedConveyor
from ..plant.parameters import PlantParameters
from ..plant.simulation import InitialState
from . import record_format as rf
from .data import Record, center_quantization
from .excitation import held


@dataclasses.dataclass
class Run:
    """One sample per control period k = 1..K, as the node publishes them."""

    stamps_ns: np.ndarray  # period end, ns
    applied: np.ndarray  # V held during the period ending at the stamp
    theta: np.ndarray
    omega: np.ndarray
    effort: np.ndarray  # K_m i_a, N m
    x_m: np.ndarray
    v_m: np.ndarray
    metadata: dict

    def write_mcap(self, path) -> None:
        rf.write_arrays(path, self.stamps_ns, self.applied, self.theta, self.omega, self.effort,
                        self.x_m, self.v_m, self.metadata, diagnostics_every=1000)

    def write_csv(self, path, signals=('theta', 'x_m')) -> None:
        """time,voltage,<signals>: the voltage of a row held until the next (data.py)."""
        record = self.record()
        with open(path, 'w', encoding='utf-8') as stream:
            stream.write(','.join(['time', 'voltage', *signals]) + '\n')
            for k in range(record.samples):
                values = [record.time[k], record.voltage[k]] + [record.signals[s][k]
                                                                for s in signals]
                stream.write(','.join(f'{v:.12g}' for v in values) + '\n')

    def record(self, source: str = 'synthetic') -> Record:
        """The same as reading the MCAP back (data.load), without the file."""
        km = self.metadata['torque_constant']
        return center_quantization(Record(
            source=source, time=(self.stamps_ns - self.stamps_ns[0]) * 1e-9,
            voltage=np.append(self.applied[1:], self.applied[-1]),
            signals={'theta': self.theta, 'omega': self.omega, 'current': self.effort / km,
                     'x_m': self.x_m},
            v_m=self.v_m, metadata=dict(self.metadata)))


RECORDED = ('applied', 'command')


def run(params: PlantParameters, times: np.ndarray, values: np.ndarray, duration: float,
        sensors: SensorModel = SensorModel(), rate_hz: float = 1000.0, step: float = 1e-3,
        model: str = 'nonlinear', initial: InitialState = InitialState(),
        actuation_delay: int = 0, recorded: str = 'applied') -> Run:
    """The profile (times, values held from each time on) through the simulated conveyor."""
    if recorded not in RECORDED:
        raise ValueError(f'recorded {recorded!r}: allowed one of {", ".join(RECORDED)}')
    period = 1.0 / rate_hz
    plant = SimulatedConveyor(params, model, step, period, initial, sensors,
                              actuation_delay=actuation_delay)
    plant.activate()
    count = int(round(duration * rate_hz))
    volts = held(np.asarray(times), np.asarray(values), np.arange(count) * period)
    out = np.empty((count, 6))
    applied = np.empty(count)
    for k in range(count):
        plant.write(float(volts[k]))
        applied[k] = plant.applied_voltage() if recorded == 'applied' else volts[k]
        plant.update(period)
        f = plant.read()
        out[k] = (f.motor_angle, f.motor_velocity, f.motor_torque, f.load_position,
                  f.load_velocity, f.time)
    stamps = np.rint(out[:, 5] * 1e9).astype(np.int64)
    metadata = rf.plant_metadata(params, model, rate_hz, step, **{
        'encoder_resolution': sensors.encoder_resolution,
        'motor_angle_noise': sensors.motor_angle_noise,
        'load_position_noise': sensors.load_position_noise, 'noise_seed': sensors.noise_seed,
        'initial_load_position': initial.load_position,
        'initial_motor_angle': initial.motor_angle})
    if actuation_delay and recorded == 'applied':  # the node's parameter, as it records them
        metadata['actuation_delay'] = int(actuation_delay)
    return Run(stamps, applied, out[:, 0], out[:, 1], out[:, 2], out[:, 3], out[:, 4], metadata)
