"""``ros2 run conveyor_ros pid_controller``: an example external controller.

A PID on the load position that talks to the conveyor only through its topics
(``load_position`` in, ``voltage_cmd`` out), so it runs unchanged against the simulator or the
CAN driver. Setpoint from the ``setpoint`` parameter or the ``load_position_setpoint`` topic.

Default gains (kp 2 V/m, ki 1 V/(m s), kd 0) were chosen on the nonlinear plant; see the
README for their margins on the linearized model and why the frictionless linear model's
+-63.48j belt mode cannot be damped by any feedback of x_m.
"""
from __future__ import annotations

import math
import sys

from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64

from .params import declare, runtime_guard
from .run import run


def _gain(default, unit, description, low=0.0, high=1e6):
    return (default, {'unit': unit, 'description': description, 'min': low, 'max': high,
                      'min_inclusive': True})


PID_PARAMETERS = {
    'setpoint': _gain(0.0, 'm', 'load position setpoint (also: load_position_setpoint topic)',
                      -1e6),
    'kp': _gain(2.0, 'V/m', 'proportional gain'),
    'ki': _gain(1.0, 'V/(m s)', 'integral gain'),
    'kd': _gain(0.0, 'V s/m', 'derivative gain (on the measurement, filtered)'),
    'derivative_filter': _gain(0.02, 's', 'time constant of the derivative filter', 0.0, 10.0),
    'output_limit': _gain(24.0, 'V', 'output clamp; the integrator stops while clamped', 0.0, 1000.0),
    'rate_hz': (100.0, {'unit': 'Hz', 'description': 'control rate', 'min': 0.0, 'max': 10000.0}),
    'best_effort': (False, {'description': 'publish voltage_cmd best effort instead of reliable',
                            'type_of': bool}),
}


class PidLaw:
    """Discrete PID with clamped output and conditional-integration anti-windup."""

    def __init__(self, kp: float, ki: float, kd: float, limit: float, tau: float):
        self.kp, self.ki, self.kd, self.limit, self.tau = kp, ki, kd, limit, tau
        self.integral = 0.0
        self.derivative = 0.0
        self._previous = None

    def update(self, setpoint: float, measurement: float, dt: float) -> float:
        error = setpoint - measurement
        if self._previous is not None and dt > 0.0:
            # derivative of the measurement (no kick on setpoint steps), first-order filtered
            raw = -(measurement - self._previous) / dt
            self.derivative += dt / (self.tau + dt) * (raw - self.derivative)
        self._previous = measurement
        unclamped = self.kp * error + self.ki * self.integral + self.kd * self.derivative
        output = max(-self.limit, min(self.limit, unclamped))
        # integrate only when that does not push further into the clamp
        if output == unclamped or (unclamped > self.limit) != (error > 0.0):
            self.integral += error * dt
        return output


class PidController(Node):
    def __init__(self):
        super().__init__('pid_controller')
        self.settings = declare(self, PID_PARAMETERS, read_only=('rate_hz', 'best_effort'))
        self.add_on_set_parameters_callback(runtime_guard(PID_PARAMETERS, self._retune))
        self.law = self._make_law(self.settings)
        self.setpoint = self.settings['setpoint']
        self.measurement = None
        self._last_time = None
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT
                         if self.settings['best_effort'] else ReliabilityPolicy.RELIABLE)
        self.publisher = self.create_publisher(Float64, 'voltage_cmd', qos)
        self.create_subscription(Float64, 'load_position', self._on_measurement, 10)
        self.create_subscription(Float64, 'load_position_setpoint', self._on_setpoint, 10)
        self.create_timer(1.0 / self.settings['rate_hz'], self._tick)
        self.get_logger().info(f'PID on load_position: setpoint {self.setpoint:g} m, kp '
                               f'{self.law.kp:g}, ki {self.law.ki:g}, kd {self.law.kd:g}')

    @staticmethod
    def _make_law(s) -> PidLaw:
        return PidLaw(s['kp'], s['ki'], s['kd'], s['output_limit'], s['derivative_filter'])

    def _retune(self, changes: dict) -> None:
        self.settings.update(changes)
        if 'setpoint' in changes:
            self.setpoint = changes['setpoint']
        for name in ('kp', 'ki', 'kd', 'output_limit', 'derivative_filter'):
            if name in changes:
                setattr(self.law, {'output_limit': 'limit', 'derivative_filter': 'tau'}.get(name, name),
                        changes[name])

    def _on_measurement(self, message: Float64) -> None:
        if math.isfinite(message.data):
            self.measurement = message.data

    def _on_setpoint(self, message: Float64) -> None:
        if math.isfinite(message.data):
            self.setpoint = message.data

    def _tick(self) -> None:
        if self.measurement is None:
            return
        now = self.get_clock().now().nanoseconds * 1e-9
        dt = 0.0 if self._last_time is None else now - self._last_time
        self._last_time = now
        self.publisher.publish(Float64(data=self.law.update(self.setpoint, self.measurement, dt)))

    def stop_output(self) -> None:
        self.publisher.publish(Float64(data=0.0))


def main(args=None) -> int:
    return run(PidController, args, on_exit=lambda node: node.stop_output())


if __name__ == '__main__':
    sys.exit(main())
