"""Between a controller's command and what the plant takes: volts or newton metres, either way.

A controller commands the motor with a voltage (``voltage_cmd``, V at the motor terminals) or a
torque (the motor joint's effort on ``joint_commands``, N m at the shaft, REP 103). A backend
takes one of the two natively (`ConveyorBackend.command_interface`); `Actuator` turns the other
into it, each control period, with the motor's own constants (`ConveyorBackend.motor_constants`):

* a torque on a voltage-taking plant (the simulator, a CiA 402 drive in voltage mode, a VESC in
  duty mode): a current loop on the measured armature current to torque / K_m
  (`plant.armature.CurrentLoop`), its voltage within the node's ``voltage_limit``;
* a voltage on a torque-taking drive (CiA 402 CST, a VESC in current mode): the paper's armature
  equation integrated from that voltage and the measured speed (`plant.armature.ArmatureModel`),
  K_m times its current commanded as the torque.

A stop (no command yet, watchdog, travel limit, a signal) is the zero of the plant's own
interface: 0 V, or 0 N m (a torque drive's safe state). No ROS imports.
"""
from __future__ import annotations

import math

from .backend import ConveyorBackend, Feedback
from .plant.armature import ArmatureModel, CurrentLoop

#: the two kinds of command, by the quantity they carry
VOLTAGE, TORQUE = 'voltage', 'torque'
KINDS = (VOLTAGE, TORQUE)


class Actuator:
    """One backend's commands, whichever kind the controller sends."""

    def __init__(self, backend: ConveyorBackend, period: float,
                 current_loop_bandwidth: float):
        """``current_loop_bandwidth`` (Hz): of the node's current loop for torque commands on
        a voltage-taking plant, at most `bandwidth`."""
        if backend.command_interface not in KINDS:
            raise ValueError(f'{backend.name}: command_interface '
                             f'{backend.command_interface!r} is not one of {KINDS}')
        self.backend = backend
        self.period = period
        motor = backend.motor_constants()
        self.torque_constant = motor.torque_constant
        self._requested_bandwidth = current_loop_bandwidth
        self._loop = CurrentLoop(motor.resistance, motor.inductance, self.bandwidth, 1.0)
        self._model = ArmatureModel(motor.resistance, motor.inductance, motor.back_emf_constant)
        self._kind = VOLTAGE  # the kind of the last command written
        self._stopped = True  # nothing written since the last stop (the drive holds 0)
        self._behind = 0.0  # s of wall time the armature model lags (see `write`'s elapsed)
        self._voltage = 0.0  # V: over the period written last (what the plant got or stood for)
        self._commanded = 0.0  # V: the last voltage command (on a torque drive, the model's input)

    @property
    def bandwidth(self) -> float:
        """Hz: the current loop's, as asked but at most a tenth of the rate at which the
        current it closes on is measured: the control rate, or a drive's slower feedback (a
        VESC's STATUS every 10 ms: 10 Hz). A sampled loop is only as fast as it samples;
        above that it rings on the measurement's lag, and on a 10 ms STATUS a 50 Hz loop
        swung between the voltage limits."""
        return min(self._requested_bandwidth,
                   0.1 / self.backend.measurement_interval(self.period))

    @property
    def native(self) -> str:
        return self.backend.command_interface

    @property
    def zero(self) -> str:
        """What a stop holds, for messages: '0 V', or '0 N m' on a torque drive."""
        return '0 V' if self.native == VOLTAGE else '0 N m'

    def stop(self, feedback: Feedback | None = None) -> None:
        """The zero of the plant's own interface, now: 0 V, or 0 N m. Forgets the loop's and
        the model's state (no current is left to follow). ``feedback``: the latest
        measurement, when there is one. 0 N m holds the armature current at 0 while the motor
        turns on, so on a torque drive the voltage it stands for is the back-emf K_b w (0 V
        at the terminals would brake the motor with K_b w / R): a 0 N m torque command, for
        the voltage reported. Without feedback, 0 V."""
        self.backend.stop()
        self._loop.reset()
        if self.native == TORQUE and feedback is not None:
            # the current falls to 0 as fast as the drive's supply lets it: the model follows
            self._voltage = self._model.voltage_for(0.0, feedback.motor_velocity, self.period,
                                                    self.backend.supply_voltage())
        else:
            self._model.reset()
            self._voltage = 0.0
        self._stopped = True
        self._behind = 0.0

    def write(self, kind: str, value: float, feedback: Feedback, voltage_limit: float,
              elapsed: float | None = None) -> None:
        """This period's command: ``value`` in V (``kind`` voltage) or N m (torque), already
        within the node's limits; ``feedback`` is the latest measurement (speed, current).
        ``elapsed``: wall time (s) since the last write, for a plant that lives in wall time
        (a drive); None: one period (a plant on its own clock, or a caller that knows no
        better)."""
        backend, period = self.backend, self.period
        if elapsed is not None:
            self._behind += elapsed - period
        if not self.applying():  # disabled or faulted: nothing flows, start afresh after
            self._loop.reset()
            self._model.reset()
            self._behind = 0.0
        elif self._behind > 0.5 * period:
            if self.native == TORQUE and self._kind == VOLTAGE and not self._stopped:
                # the loop fell behind wall time (a late wake-up, a stall, skipped periods):
                # the model runs on over that time at the last voltage, as a motor at that
                # voltage would have (the drive held the last torque meanwhile), so the first
                # torque after it steps to what the voltage has built by now; a model that
                # fell behind lagged the voltage, and its lag destabilised the controller
                self._model.step(self._commanded, feedback.motor_velocity, self._behind,
                                 self.current_limit())
            self._behind = 0.0
        if kind == TORQUE and self._kind != TORQUE:
            # bumpless: the loop starts from the voltage the plant had
            self._loop.integral = max(-voltage_limit, min(voltage_limit, self._voltage))
        self._kind = kind
        if self._stopped:  # a fresh start: nothing to catch up
            self._behind = 0.0
            # the drive's feedback rates are set by now (a CiA 402 drive's at its configure)
            self._loop.retune(self.bandwidth)
        self._stopped = False
        if self.native == VOLTAGE:
            if kind == VOLTAGE:
                voltage = value
            else:
                self._loop.voltage_limit = voltage_limit if voltage_limit > 0 else 1e-9
                voltage = self._loop.update(value / self.torque_constant,
                                            feedback.motor_current, period)
            self._voltage = voltage
            backend.write(voltage)
            return
        limit = self.current_limit()
        if kind == VOLTAGE:
            self._commanded = value
            start = self._model.current
            current = self._model.step(value, feedback.motor_velocity, period, limit)
            # at the drive's torque limit the motor gets less than the voltage would drive: the
            # voltage that takes the current where the limit held it at the period's end (a
            # twin replays voltage_applied; in the period that reaches the limit, its mean
            # current differs from the one written by the part of the period before)
            self._voltage = self._model.voltage_between(
                start, self._model.current, feedback.motor_velocity, period) \
                if self._model.limited else value
        else:
            current = max(-limit, min(limit, value / self.torque_constant))
            # within the drive's supply (the torque goes to the drive, which has its own)
            self._voltage = self._model.voltage_for(current, feedback.motor_velocity, period,
                                                    backend.supply_voltage())
            self._behind = 0.0  # the model follows the current commanded: nothing lags
        backend.write_torque(self.torque_constant * current)

    def current_limit(self) -> float:
        """A: the torque drive's own torque limit as armature current (inf when it has none)."""
        limit = self.backend.torque_limit()
        return limit / self.torque_constant if self.torque_constant > 0 else math.inf

    def applying(self) -> bool:
        return self.backend.applying()

    def applied_voltage(self) -> float:
        """The voltage over the period the plant just ran (after ``update``): the plant's own
        on a voltage-taking plant; the armature model's on a torque drive (the voltage that
        the torque it was given stands for, or that would produce the torque commanded)."""
        if self.native == VOLTAGE:
            return self.backend.applied_voltage()
        return self._voltage if self.applying() else 0.0
