"""The simulated conveyor as a backend of the shared ROS interface (no ROS here).

Sensor realism lives here, not in the node: a real drive's sensors are what they are. So does
a rig's actuation delay (``actuation_delay``): a real drive applies a command one or more
control periods after the node took it, and a twin fitted to it (``conveyor-model fit``) says
how many.
"""
from __future__ import annotations

import collections
import dataclasses
import math

import numpy as np

from ..backend import ConveyorBackend, Feedback, Health, MotorConstants, Status
from ..config import INF, ParameterError, Settings, setting, specs
from .parameters import PlantParameters
from .simulation import InitialState, Plant, SimulationSettings, steps_in

#: the check of SimulationSettings.actuation_delay, for a backend built without the node
_ACTUATION_DELAY = next(s for s in specs(SimulationSettings) if s.name == 'actuation_delay')


@dataclasses.dataclass(frozen=True)
class SensorModel(Settings):
    """How the simulated sensors differ from the true state."""

    encoder_resolution: int = setting(0, 'motor encoder counts per revolution (0 = ideal)',
                                      unit='counts/rev', min=0, max=1 << 30, read_only=True)
    motor_angle_noise: float = setting(0.0, 'std. dev. of white noise on the motor angle',
                                       unit='rad', min=0.0, max=INF, read_only=True)
    load_position_noise: float = setting(0.0, 'std. dev. of white noise on the load position',
                                         unit='m', min=0.0, max=INF, read_only=True)
    measurement_delay: float = setting(0.0, 'sensor delay, rounded to whole periods', unit='s',
                                       min=0.0, max=1.0, read_only=True)
    noise_seed: int = setting(0, 'seed of the noise generator (runs are repeatable)', min=0,
                              max=2**31 - 1, read_only=True)


class SimulatedConveyor(ConveyorBackend):
    """The paper's plant stepped in fixed steps; one ``update`` = one control period.

    ``actuation_delay`` d (whole periods): the command written in period k drives the plant in
    period k + d, through a FIFO of the last d + 1 commands (zeros after activate, deactivate
    and reset). ``applied_voltage()`` is what the plant really gets over the period: between a
    period's ``write`` and its ``update`` the voltage it is about to run on, after the
    ``update`` the one it ran on (the same value). Never delayed, "zero volts first": a fault
    and ``deactivate`` (0 V at once, the FIFO emptied), and a second write of 0 V within one
    period, which is how the shared interface stops on top of the period's command (travel
    limit, a signal, a failed cycle: ``Actuator.stop``); a command of 0 V, the one write of its
    period, is delayed like any other.
    """

    name = 'simulator'
    can_freeze_time = True

    def __init__(self, params: PlantParameters, model: str = 'nonlinear', step: float = 1e-3,
                 period: float = 1e-3, initial: InitialState = InitialState(),
                 sensors: SensorModel = SensorModel(), alpha: float = 0.0, q: float = 0.5,
                 actuation_delay: int = 0):
        self.actuation_delay = _ACTUATION_DELAY.check(actuation_delay)
        self.plant = Plant(params, model, step, initial, alpha, q)
        try:
            self.steps_per_period = steps_in(period, step)
        except ValueError:
            raise ParameterError('integration_step', step, f'a whole fraction of the period '
                                 f'1/rate_hz = {period!r} s') from None
        if self.steps_per_period < 1:
            raise ParameterError('integration_step', step,
                                 f'(0, {period!r}] s (at most one period)')
        self.period = period
        self.sensors = sensors
        layout = self.plant.layout  # where the measured quantities sit in the state vector
        self._measured_at = (layout.motor_angle, layout.motor_velocity, layout.armature_current,
                             layout.load_position, layout.load_velocity)
        self._torque_constant = params.torque_constant
        self._delay_periods = int(round(sensors.measurement_delay / period))
        # the commands of periods k - d .. k, oldest first; the plant runs on the oldest
        self._commands = collections.deque([0.0] * (self.actuation_delay + 1),
                                           maxlen=self.actuation_delay + 1)
        self._stepped = True  # the plant stepped since the last write: a write opens a period
        self._active = False
        self.cycles = 0  # never reset, so the simulation clock only moves forward
        self._fault = ''
        self.reset()

    # --- lifecycle: nothing to open for a simulation ---
    def configure(self) -> None:
        pass

    def activate(self) -> None:
        self._zero_commands()
        self._active = True

    def deactivate(self) -> None:
        self._zero_commands()  # 0 V at once, not after the commands still on their way
        self._active = False

    def cleanup(self) -> None:
        self.deactivate()

    # --- cycle ---
    def write(self, voltage: float) -> None:
        voltage = voltage if self._active else 0.0
        if self._stepped:  # the period's command: it enters the FIFO, the oldest leaves
            self._commands.append(voltage)
            self._stepped = False
        else:  # a later command of the same period replaces it
            self._commands[-1] = voltage

    def stop(self) -> None:
        """0 V at once: not behind the commands on their way (actuation_delay)."""
        self._zero_commands()
        self._stepped = False

    def update(self, period: float) -> None:
        self.cycles += 1
        if self._stepped:  # nothing written this period: the last command is held
            self._commands.append(self._commands[-1])
        self._stepped = True
        voltage = self.applied_voltage()
        if not self._fault:
            if not self.plant.advance_steps(voltage, self.steps_per_period):
                self._fault = self._non_finite()
                self._zero_commands()
        self._history.append(self._measure())

    def read(self) -> Feedback:
        return self._history[0]

    @property
    def update_count(self) -> int:
        return self.cycles

    def applied_voltage(self) -> float:
        return 0.0 if (self._fault or not self._active) else self._commands[0]

    def _zero_commands(self) -> None:
        self._commands.extend([0.0] * self._commands.maxlen)

    def fault(self) -> str:
        return self._fault

    def motor_constants(self) -> MotorConstants:
        params = self.plant.params
        return MotorConstants(params.resistance, params.inductance, params.back_emf_constant,
                              params.torque_constant)

    def _non_finite(self) -> str:
        """The fault's reason: when, and the largest component of the last finite state (the
        stepper keeps that one), which says what ran away."""
        state = self.plant.state
        index = int(np.argmax(np.abs(state)))
        name = self.plant.model.state_names[index]
        return (f'plant state became non-finite at t = {self.plant.time:.6f} s (largest '
                f'component of the last finite state: {name} = {state[index]:.6g}): stepping '
                f'stopped at 0 V; call ~/reset')

    def status(self) -> Status:
        values = {'model': self.plant.model_name, 'sections': self.plant.params.sections,
                  'integration_step': self.plant.step, 'actuation_delay': self.actuation_delay,
                  'plant_time': round(self.plant.time, 6)}
        if self._fault:
            return Status(Health.ERROR, self._fault, values, fault=self._fault)
        return Status(Health.OK, f'{self.plant.model_name} plant running', values)

    def reset(self) -> tuple[bool, str]:
        self.plant.reset()
        self._fault = ''
        self._zero_commands()  # the commands on their way were for the old run
        self._rng = np.random.default_rng(self.sensors.noise_seed)
        first = self._measure()
        self._history = collections.deque([first] * (self._delay_periods + 1),
                                          maxlen=self._delay_periods + 1)
        return True, 'plant back to its initial state'

    def _measure(self) -> Feedback:
        # every period: the state read by index (Plant's properties cost a call each)
        sensors, item = self.sensors, self.plant.state.item
        at = self._measured_at
        angle, velocity, current = item(at[0]), item(at[1]), item(at[2])
        load, load_velocity = item(at[3]), item(at[4])
        if sensors.encoder_resolution:
            count = 2.0 * math.pi / sensors.encoder_resolution
            angle = math.floor(angle / count) * count
        if sensors.motor_angle_noise:
            angle += self._rng.normal(0.0, sensors.motor_angle_noise)
        if sensors.load_position_noise:
            load += self._rng.normal(0.0, sensors.load_position_noise)
        return Feedback(time=self.cycles * self.period, period=self.cycles, motor_angle=angle,
                        motor_velocity=velocity, motor_current=current,
                        motor_torque=self._torque_constant * current, load_position=load,
                        load_velocity=load_velocity)
