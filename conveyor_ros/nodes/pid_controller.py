"""``ros2 run conveyor_ros pid_controller``: an example external controller.

A PID on the load position that talks to the conveyor only through its topics
(``load_position`` in, ``voltage_cmd`` out), so it runs unchanged against the simulator or the
CAN driver. Setpoint from the ``setpoint`` parameter or the ``load_position_setpoint`` topic.

It integrates only while the plant applies what it asks: ``voltage_applied`` (the conveyor
interface publishes it every period) within ``applied_tolerance`` of the range of its own
outputs of the last ``APPLIED_WINDOW`` s (the plant's report lags by its feedback delay). A
faulted, disabled or limited drive applies something else (0 V), and integrating the error
then would only wind the integrator up.

Default gains (kp 2 V/m, ki 1 V/(m s), kd 0) were chosen on the nonlinear plant; see
docs/interface.md for their margins on the linearized model and why the frictionless linear
model's +-63.48j belt mode cannot be damped by any feedback of x_m.
"""
from __future__ import annotations

import collections
import dataclasses
import math
import sys

from rclpy.node import Node
from std_msgs.msg import Float64

from ..config import Settings, setting, specs
from ..control.law import PidLaw
from .controller_io import SetpointInput, Staleness, VoltageOutput, run_controller
from .params import bind, declare_settings

__all__ = ['PidController', 'PidLaw', 'main']


def _gain(default, unit, description, low=0.0, high=1e6):
    return setting(default, description, unit=unit, min=low, max=high)


@dataclasses.dataclass(frozen=True)
class PidSettings(Settings):
    setpoint: float = _gain(0.0, 'm', 'load position setpoint (also: load_position_setpoint '
                            'topic)', -1e6)
    kp: float = _gain(2.0, 'V/m', 'proportional gain')
    ki: float = _gain(1.0, 'V/(m s)', 'integral gain')
    kd: float = _gain(0.0, 'V s/m', 'derivative gain (on the measurement, filtered)')
    derivative_filter: float = _gain(0.02, 's', 'time constant of the derivative filter', 0.0,
                                     10.0)
    output_limit: float = _gain(24.0, 'V', 'output clamp; the integrator stops while clamped',
                                0.0, 1000.0)
    measurement_timeout: float = _gain(0.5, 's', 'no finite load_position for this long: 0 V '
                                       'and a warning', 0.0, 60.0)
    rate_hz: float = setting(100.0, 'control rate', unit='Hz', min=0.0, max=10000.0,
                             min_inclusive=False, read_only=True)
    best_effort: bool = setting(False, 'publish voltage_cmd best effort instead of reliable',
                                read_only=True)
    applied_tolerance: float = _gain(0.05, 'V', 'voltage_applied this close to our recent '
                                     'outputs: the plant applies what we ask, so the '
                                     'integrator runs', 0.0, 1000.0)


APPLIED_WINDOW = 1.0  # s: outputs this recent may be what voltage_applied reports (latency)
APPLIED_STALE = 1.0  # s: no voltage_applied for this long: the plant is not known to apply
HOLD_LOG_AFTER = 1.0  # s: a hold this long is logged (a step or a fast approach holds briefly)
HOLD_LOG_EVERY = 10.0  # s: at most one such line this often


class PidController(Node):
    NODE_NAME = 'pid_controller'

    def __init__(self, **node_options):
        super().__init__(self.NODE_NAME, **node_options)
        self.settings = declare_settings(self, PidSettings)
        bind(self, specs(PidSettings), self._retune)
        self.law = self._make_law(self.settings)
        self.setpoint = SetpointInput(self, self.settings.setpoint)
        self.staleness = Staleness(self, self.settings.measurement_timeout,
                                   'finite load_position')
        self.measurement = None
        self._last_time = None
        self._applied = None  # (volts, time s) of the latest voltage_applied
        self._outputs = collections.deque()  # (time s, volts) of our recent outputs
        self._held_since = None  # time the integrator was first held in this episode
        self._hold_logged = False
        self._hold_logged_at = -math.inf
        self.output = VoltageOutput(self, self.settings.best_effort)
        self.create_subscription(Float64, 'load_position', self._on_measurement, 10)
        self.create_subscription(Float64, 'voltage_applied', self._on_applied, 10)
        self.create_timer(1.0 / self.settings.rate_hz, self._tick)
        self.get_logger().info(f'PID on load_position: setpoint {self.setpoint.value:g} m, kp '
                               f'{self.law.kp:g}, ki {self.law.ki:g}, kd {self.law.kd:g}')

    @staticmethod
    def _make_law(s: PidSettings) -> PidLaw:
        return PidLaw(s.kp, s.ki, s.kd, s.output_limit, s.derivative_filter)

    def _retune(self, changes: dict) -> None:
        self.settings = self.settings.replace(**changes)
        if 'setpoint' in changes:
            self.setpoint.value = changes['setpoint']
        if 'measurement_timeout' in changes:
            self.staleness.timeout = changes['measurement_timeout']
        for name in ('kp', 'ki', 'kd', 'output_limit', 'derivative_filter'):
            if name in changes:
                setattr(self.law, {'output_limit': 'limit', 'derivative_filter': 'tau'}.get(name, name),
                        changes[name])

    def _on_measurement(self, message: Float64) -> None:
        if math.isfinite(message.data):
            self.measurement = message.data
            self.staleness.fresh()

    def _on_applied(self, message: Float64) -> None:
        self._applied = (message.data, self._now())

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _why_not_applied(self, now: float) -> str:
        """'' while the plant applies one of our recent outputs, else what it does instead."""
        # the last output always counts (at a low rate_hz it is older than the window)
        while len(self._outputs) > 1 and self._outputs[0][0] < now - APPLIED_WINDOW:
            self._outputs.popleft()
        if not self._outputs:
            return ''  # nothing asked yet
        if self._applied is None or now - self._applied[1] > APPLIED_STALE:
            return f'no voltage_applied from the plant for {APPLIED_STALE:g} s'
        applied = self._applied[0]
        tolerance = self.settings.applied_tolerance
        asked = [volts for _, volts in self._outputs]
        if min(asked) - tolerance <= applied <= max(asked) + tolerance:
            return ''
        return (f'the plant applies {applied:g} V, not the {self._outputs[-1][1]:g} V asked '
                f'(drive faulted, disabled or limited?)')

    def _note_hold(self, why: str, now: float) -> None:
        """Log a hold once per episode, once it has lasted HOLD_LOG_AFTER (and not more often
        than every HOLD_LOG_EVERY)."""
        if not why:
            if self._hold_logged:
                self.get_logger().info('the plant applies what is asked again: integrating')
            self._held_since, self._hold_logged = None, False
            return
        if self._held_since is None:
            self._held_since = now
        if not self._hold_logged and now - self._held_since >= HOLD_LOG_AFTER \
                and now - self._hold_logged_at >= HOLD_LOG_EVERY:
            self._hold_logged, self._hold_logged_at = True, now
            self.get_logger().warning(f'integrator held: {why}')

    def _tick(self) -> None:
        if self.measurement is None:
            return
        if self.staleness.check():
            self.output.publish(0.0)  # the integrator holds: nothing to integrate
            self._last_time = None
            return
        now = self._now()
        dt = 0.0 if self._last_time is None else now - self._last_time
        self._last_time = now
        why = self._why_not_applied(now)
        self._note_hold(why, now)
        output = self.law.update(self.setpoint.value, self.measurement, dt, integrate=not why)
        self._outputs.append((now, output))
        self.output.publish(output)


def main(args=None) -> int:
    return run_controller(PidController, args)


if __name__ == '__main__':
    sys.exit(main())
