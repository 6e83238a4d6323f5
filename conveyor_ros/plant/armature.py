"""The DC motor's armature, the paper's L di/dt = V - R i - K_b omega with torque K_m i, as the
two pieces that turn one kind of motor command into the other (pure Python, no ROS, no CAN):

* `CurrentLoop`: torque (current) to voltage, a drive's PI current loop on the measured current.
  Used by the emulated torque drives, and by the node when a voltage-taking plant is given a
  torque (the simulator, a CiA 402 drive in voltage mode, a VESC in duty mode).
* `ArmatureModel`: voltage to torque. A torque drive given a voltage command integrates the
  armature equation from that voltage and the measured speed and commands K_m i, so the motor
  behaves (to within the drive's current loop) as if the voltage were at its terminals.

Units SI: V, A, ohm, H, V s/rad, N m/A, rad/s, s.
"""
from __future__ import annotations

import math


class CurrentLoop:
    """A drive's current loop: a PI on the armature current whose output is the armature
    voltage, limited to +-``voltage_limit`` (the supply), with anti-windup.

    Tuned as drives tune theirs, by pole-zero cancellation on the motor's R and L, here exactly
    for the zero-order hold of one step of ``h`` s (the voltage is held over each step): the
    PI's zero cancels the armature's pole a = exp(-R h / L), and the closed loop from target
    to current is first order with its pole at exp(-2 pi ``bandwidth`` h), so the current
    follows a step of the target with the time constant 1 / (2 pi ``bandwidth``) and no
    overshoot, at any step length. The back-emf K_b omega is a disturbance the integrator
    takes up. While the voltage is at its limit the integrator holds where integrating would
    push it further (conditional integration)."""

    def __init__(self, resistance: float, inductance: float, bandwidth: float,
                 voltage_limit: float):
        for name, value in (('resistance', resistance), ('inductance', inductance),
                            ('bandwidth', bandwidth), ('voltage_limit', voltage_limit)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f'current loop: {name} {value!r} must be positive and finite')
        self.resistance, self.inductance = resistance, inductance
        self.bandwidth, self.voltage_limit = bandwidth, voltage_limit
        self._gains: dict[float, tuple[float, float]] = {}
        self.integral = 0.0  # V

    def gains(self, h: float) -> tuple[float, float]:
        """(proportional gain V/A, integral gain V/A per step) for steps of ``h`` s."""
        gains = self._gains.get(h)
        if gains is None:
            a = math.exp(-self.resistance * h / self.inductance)
            p = math.exp(-2.0 * math.pi * self.bandwidth * h)
            gains = self._gains[h] = (self.resistance * (1.0 - p) / (1.0 - a),
                                      self.resistance * (1.0 - p))
        return gains

    def retune(self, bandwidth: float) -> None:
        """A new ``bandwidth`` (Hz), the integral kept."""
        if not (math.isfinite(bandwidth) and bandwidth > 0):
            raise ValueError(f'current loop: bandwidth {bandwidth!r} must be positive and finite')
        if bandwidth != self.bandwidth:
            self.bandwidth = bandwidth
            self._gains.clear()

    def reset(self) -> None:
        self.integral = 0.0

    def update(self, target: float, current: float, h: float) -> float:
        """The voltage to hold over the next ``h`` s for the ``target`` current (A), from the
        measured ``current`` (A)."""
        kp, ki = self.gains(h)
        error = target - current
        wanted = kp * error + self.integral
        limit = self.voltage_limit
        volts = min(max(wanted, -limit), limit)
        if volts == wanted or (wanted > limit) != (error > 0):
            self.integral = min(max(self.integral + ki * error, -limit), limit)
        return volts


class ArmatureModel:
    """The armature current a voltage would drive, integrated exactly over each period with
    the voltage and the measured speed held (zero-order hold): i' = (V - R i - K_b omega) / L.

    `step` returns the period's mean current (what a torque drive should hold over the period
    to deliver the same impulse as the voltage would) and leaves `current` at the period's end.
    With Table 1's L/R = 0.5 s the current lags the voltage by that time constant; with a real
    motor's L/R of a millisecond it nearly is R^-1 (V - K_b omega) at once."""

    def __init__(self, resistance: float, inductance: float, back_emf_constant: float):
        for name, value in (('resistance', resistance), ('inductance', inductance)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f'armature model: {name} {value!r} must be positive and finite')
        if not math.isfinite(back_emf_constant) or back_emf_constant < 0:
            raise ValueError(f'armature model: back_emf_constant {back_emf_constant!r} must be '
                             f'finite and not negative')
        self.resistance, self.inductance = resistance, inductance
        self.back_emf_constant = back_emf_constant
        self.current = 0.0  # A, at the end of the last period
        self.limited = False  # the last step's end current was held at its limit
        self._decay: dict[float, tuple[float, float]] = {}

    def reset(self, current: float = 0.0) -> None:
        self.current = current

    def _factors(self, h: float) -> tuple[float, float]:
        """(e^{-h R/L}, the mean of e^{-t R/L} over [0, h]) for periods of ``h`` s."""
        factors = self._decay.get(h)
        if factors is None:
            x = h * self.resistance / self.inductance
            decay = math.exp(-x)
            factors = (decay, (1.0 - decay) / x if x > 1e-12 else 1.0)
            if len(self._decay) < 8:  # the period, and a few stall lengths: not every one
                self._decay[h] = factors
        return factors

    def step(self, voltage: float, speed: float, h: float,
             current_limit: float = math.inf) -> float:
        """Advance ``h`` s at ``voltage`` (V) and motor ``speed`` (rad/s); the period's mean
        current (A), within +-``current_limit`` (a drive's torque limit: the model's current
        saturates with it, as the motor's would)."""
        decay, mean = self._factors(h)
        steady = (voltage - self.back_emf_constant * speed) / self.resistance
        start = self.current
        average = steady + (start - steady) * mean
        end = steady + (start - steady) * decay
        self.current = min(max(end, -current_limit), current_limit)
        self.limited = self.current != end
        return min(max(average, -current_limit), current_limit)

    def voltage_between(self, start: float, end: float, speed: float, h: float) -> float:
        """The voltage (V) held over ``h`` s at ``speed`` that takes the current from
        ``start`` to ``end`` (A); the model is left as it is."""
        decay, _ = self._factors(h)
        steady = (end - start * decay) / (1.0 - decay) if decay < 1.0 else end
        return self.resistance * steady + self.back_emf_constant * speed

    def voltage_for(self, current: float, speed: float, h: float,
                    voltage_limit: float = math.inf) -> float:
        """The inverse: the voltage (V) held over ``h`` s that takes the current from where it
        is to ``current`` at the period's end at ``speed``; advances the model there. What a
        torque drive's terminals saw, when the command was a torque. Within +-``voltage_limit``
        (the drive's supply): a step the limit cannot make in one period gets the limit, and
        the model goes only as far as that takes it (the rest is for the next periods), as a
        drive's current follows a large step at the rate its supply allows."""
        voltage = self.voltage_between(self.current, current, speed, h)
        if not abs(voltage) > voltage_limit:  # within it (a NaN is not clamped into a number)
            self.current = current
            return voltage
        voltage = math.copysign(voltage_limit, voltage)
        self.step(voltage, speed, h)
        return voltage
