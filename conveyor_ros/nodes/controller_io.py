"""What the example controllers (``pid_controller``, ``state_feedback_controller``) share: the
setpoint (parameter and ``load_position_setpoint`` topic), the ``voltage_cmd`` output with its
last 0 V, the staleness watchdog on the measurements, the joint-state parsing by the
interface's joint names, and main().

Both talk to the conveyor only through the interface's topics, so they run unchanged against
the simulator and the CAN driver.
"""
from __future__ import annotations

import dataclasses
import math
import os
import time

from rclpy.duration import Duration
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64

from ..realtime import set_fifo
from .run import run

STOP_ACK_TIMEOUT = 0.2  # s: the last 0 V is waited for this long at most
WARN_EVERY = 5.0  # s: a repeated warning (a joint missing, a bad value) at most this often


class SetpointInput:
    """The load position setpoint (m): the ``setpoint`` parameter, or the latest finite value on
    ``load_position_setpoint`` (whichever came last)."""

    def __init__(self, node, initial: float):
        self.value = float(initial)
        node.create_subscription(Float64, 'load_position_setpoint', self._on_message, 10)

    def _on_message(self, message: Float64) -> None:
        if math.isfinite(message.data):
            self.value = message.data


class VoltageOutput:
    """``voltage_cmd``. After ``halt`` (a signal: the node is going down) only 0 V goes out;
    ``stop`` sends the last 0 V and waits for reliable subscribers to acknowledge it."""

    def __init__(self, node, best_effort: bool = False):
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT if best_effort
                         else ReliabilityPolicy.RELIABLE)
        self.publisher = node.create_publisher(Float64, 'voltage_cmd', qos)
        self.halted = False
        self.last = None  # V, the last value published

    def publish(self, volts: float) -> None:
        volts = 0.0 if self.halted else float(volts)
        self.last = volts
        self.publisher.publish(Float64(data=volts))

    def halt(self) -> None:
        """Any thread (the signal watcher): 0 V now and from now on."""
        self.halted = True
        self.publish(0.0)

    def stop(self) -> None:
        self.halted = True
        self.publish(0.0)
        self.publisher.wait_for_all_acked(Duration(seconds=STOP_ACK_TIMEOUT))


class Staleness:
    """No fresh measurement for ``timeout`` s: stale. Warns once when it goes stale, says so
    once when measurements come back."""

    def __init__(self, node, timeout: float, what: str):
        self.node, self.timeout, self.what = node, timeout, what
        self.last_fresh = None  # monotonic s; None before the first
        self.stale = False

    def fresh(self, now: float | None = None) -> bool:
        """A fresh measurement arrived; True when it ends a stale episode."""
        self.last_fresh = time.monotonic() if now is None else now
        if self.stale:
            self.stale = False
            self.node.get_logger().info(f'{self.what} back: controlling again')
            return True
        return False

    def check(self, now: float | None = None) -> bool:
        """True while stale (measurements stopped after they had started)."""
        if self.last_fresh is None:
            return False
        now = time.monotonic() if now is None else now
        if not self.stale and now - self.last_fresh > self.timeout:
            self.stale = True
            self.node.get_logger().warning(f'no {self.what} for {self.timeout:g} s '
                                           f'(measurement_timeout): publishing 0 V')
        return self.stale


class Throttle:
    """One warning per key at most every ``every`` seconds."""

    def __init__(self, node, every: float = WARN_EVERY):
        self.node, self.every, self._at = node, every, {}

    def warn(self, key: str, message: str) -> None:
        now = time.monotonic()
        if now - self._at.get(key, -math.inf) >= self.every:
            self._at[key] = now
            self.node.get_logger().warning(message)


@dataclasses.dataclass(frozen=True)
class JointSample:
    """One joint_states message, as the controllers read it (SI; NaN where absent)."""

    stamp_ns: int
    motor_position: float  # rad
    motor_velocity: float  # rad/s
    motor_effort: float  # N m, K_m i_a
    load_position: float  # m

    def finite(self, names) -> bool:
        return all(math.isfinite(getattr(self, name)) for name in names)


def parse_joint_state(message, motor_joint: str, load_joint: str) -> JointSample | None:
    """The motor and load joints by name (the interface's motor_joint_name, load_joint_name);
    None when either is missing. Empty position/velocity/effort arrays read as NaN."""
    names = list(message.name)
    if motor_joint not in names or load_joint not in names:
        return None
    motor, load = names.index(motor_joint), names.index(load_joint)

    def entry(values, index):
        return float(values[index]) if index < len(values) else math.nan
    stamp = message.header.stamp
    return JointSample(stamp.sec * 10**9 + stamp.nanosec,
                       entry(message.position, motor), entry(message.velocity, motor),
                       entry(message.effort, motor), entry(message.position, load))


def raise_priority(node, priority: int) -> str:
    """SCHED_FIFO ``priority`` for every thread of this process (the executor's and the DDS
    threads that deliver its messages): at normal scheduling a loaded machine takes the CPU
    from the controller for tens, at times hundreds, of milliseconds while the interface's
    real-time loop keeps the plant running on the last command. 0: normal scheduling. Not
    granted: a warning, and it runs on. Returns what it got (for the log)."""
    if not priority:
        return 'normal scheduling (realtime_priority 0)'
    for thread in os.listdir('/proc/self/task'):
        problem = set_fifo(priority, int(thread))
        if problem:
            node.get_logger().warning(f'realtime_priority {priority} not granted ({problem}); '
                                      f'running with normal scheduling: on a loaded machine the '
                                      f'controller may miss periods')
            return f'normal scheduling (SCHED_FIFO {priority} not granted)'
    return f'SCHED_FIFO {priority}'


def run_controller(node_class, args=None) -> int:
    """main() of a controller node with an ``output`` (VoltageOutput): a signal halts the output
    at once (0 V), the exit sends the last 0 V."""
    return run(node_class, args, on_signal=lambda node: node.output.halt(),
               on_exit=lambda node: node.output.stop())
