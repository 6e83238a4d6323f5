"""``ros2 run conveyor_ros state_feedback_controller --ros-args --params-file controller.yaml``

Observer-based state feedback designed from the model (``conveyor-model design``; the law is
``conveyor_ros.control.law.StateFeedbackLaw``). It talks to the conveyor only through the
interface's topics, so it runs unchanged on the simulator and through the driver:
``joint_states`` in (the joints by ``motor_joint_name``/``load_joint_name``), ``voltage_cmd``
out, setpoint from ``setpoint`` or the ``load_position_setpoint`` topic.

One control step per joint state: the interface publishes one per period, so the design's
``rate_hz`` must be the interface's (a warning says when the joint states come at another
rate). The stamps keep the estimator on time: a joint state whose stamp is several periods
after the estimate's (states dropped, a loaded machine) first carries the estimate over the
missed periods; one with the stamp of the previous one (a drive whose feedback is slower than
the loop) is no new measurement, and the estimator's prediction stands in for it.

The estimator predicts with the voltage the plant really got, not with its own output: the
interface publishes ``voltage_applied`` in the same cycle as ``joint_states``, just before it
(a late interface catches up periods back to back with the command it had, older than the
controller's latest). The values published before a joint state (DDS source timestamps) are
those of the cycles up to it; which period each one is for is the design's
``applied_offset`` (-1 on both nodes); where one is missing the law's own command
stands in. Each callback works on the newest joint state waiting (a loop slower than the
interface's would otherwise fall a queue's depth behind).

The design is for one io delay (``input_delay``) and tolerates ``delay_tolerance`` periods more:
the interface reports the delay it measures (``io_delay`` in its diagnostics), and one warning
line at start says when it is outside that range.

Safety: a NaN/inf measurement publishes 0 V (and warns) and the estimate starts again from the
next finite one; no new joint state for ``measurement_timeout`` publishes 0 V (and warns);
SIGINT/SIGTERM publish 0 V at once and last.
"""
from __future__ import annotations

import collections
import dataclasses
import sys
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from ..config import specs
from ..control.law import NODE_NAME, StateFeedbackLaw, StateFeedbackSettings
from .controller_io import (
    SetpointInput,
    Staleness,
    Throttle,
    VoltageOutput,
    parse_joint_state,
    raise_priority,
    run_controller,
)
from .params import bind, declare_settings

RATE_CHECK_AFTER = 500  # joint states before their rate is compared with rate_hz (once)
RATE_TOLERANCE = 0.25  # relative
QUEUE_DEPTH = 50  # joint_states and voltage_applied
RESTART_GAP = 1.0  # s: a fresh state this long after the estimate's time starts it again


class StateFeedbackController(Node):
    NODE_NAME = NODE_NAME

    def __init__(self, **node_options):
        super().__init__(self.NODE_NAME, **node_options)
        self.settings = declare_settings(self, StateFeedbackSettings)
        self.law = StateFeedbackLaw(self.settings)  # ParameterError on an incomplete design
        self.measured = self.settings.measured
        bind(self, specs(StateFeedbackSettings), self._retune)
        self.output = VoltageOutput(self, self.settings.best_effort)
        self.setpoint = SetpointInput(self, self.settings.setpoint)
        self.staleness = Staleness(self, self.settings.measurement_timeout, 'new joint state')
        self.throttle = Throttle(self)
        self._last_stamp = None
        self._period_ns = int(round(1e9 / self.settings.rate_hz))
        self._prior_stamp = None  # ns: the time the estimator's prior is for
        self._fresh = None  # (stamp, monotonic ns it arrived at) of the last new joint state
        self._bad = False  # the last joint state was not usable (0 V published)
        self._arrivals = collections.deque(maxlen=RATE_CHECK_AFTER)
        self._rate_checked = False
        # V: voltage_applied since the last joint state, oldest first (as deep as the joint
        # states' queue: a stall drops the same periods of both)
        self._applied = collections.deque(maxlen=QUEUE_DEPTH)
        sensor_qos = QoSProfile(depth=QUEUE_DEPTH, reliability=ReliabilityPolicy.BEST_EFFORT)
        # created before joint_states: when both are waiting, the executor serves this first
        self._applied_sub = self.create_subscription(Float64, 'voltage_applied',
                                                     self._on_applied, sensor_qos)
        # best effort matches the interface's reliable publisher too, and never queues old states
        self._joint_sub = self.create_subscription(JointState, 'joint_states',
                                                   self._on_joint_state, sensor_qos)
        self.create_timer(min(0.05, self.settings.measurement_timeout / 4), self._watch)
        # the io delay of the node it drives, once: from that node's diagnostics
        self._diagnostics_sub = self.create_subscription(
            DiagnosticArray, '/diagnostics', self._on_diagnostics, 10)
        scheduling = raise_priority(self, self.settings.realtime_priority)
        self.get_logger().info(
            f'state feedback ({self.settings.design or "design"}; states '
            f'{self.settings.state_names}) on {", ".join(self.measured)}: setpoint '
            f'{self.setpoint.value:g} m, limit {self.settings.output_limit:g} V, {scheduling}')

    def _on_diagnostics(self, message: DiagnosticArray) -> None:
        """The first measured io_delay of a node that publishes this controller's joint_states:
        one warning line when the design does not cover it, then no more diagnostics."""
        names = {info.node_name for info in self.get_publishers_info_by_topic(
            self.resolve_topic_name('joint_states'))}
        for status in message.status:
            if status.name.split(':', 1)[0] not in names:
                continue
            values = {kv.key: kv.value for kv in status.values}
            try:
                delay = int(values['io_delay'])
            except (KeyError, ValueError):
                continue
            if delay < 0:
                return  # not measured yet: the next diagnostics
            self._check_delay(delay, status.name.split(':', 1)[0],
                              values.get('io_delay_is_lower_bound') == 'True')
            self.destroy_subscription(self._diagnostics_sub)
            self._diagnostics_sub = None
            return

    def _check_delay(self, delay: int, node: str, lower_bound: bool) -> None:
        """``lower_bound``: the node cannot see all of the delay (a drive's own processing,
        which a fit of its record includes): less than designed is then no evidence."""
        designed, tolerance = self.settings.input_delay, self.settings.delay_tolerance
        if tolerance < 0:
            return
        if lower_bound and delay < designed:
            self.get_logger().info(f'{node} io_delay {delay} periods (what it sees; the '
                                   f'drive\'s own delay adds to it): this design is for '
                                   f'{designed}, tolerates {designed}..{designed + tolerance}')
        elif not designed <= delay <= designed + tolerance:
            self.get_logger().warning(
                f'{node} reports io_delay {delay} periods; this design is for {designed} and '
                f'tolerates {designed}..{designed + tolerance}: design for it (conveyor-model '
                f'design --params fitted.yaml, or --input-delay {delay})')
        else:
            self.get_logger().info(f'{node} io_delay {delay} periods: within this design\'s '
                                   f'{designed}..{designed + tolerance}')

    def _retune(self, changes: dict) -> None:
        settings = dataclasses.replace(self.settings, **changes)
        if 'setpoint' in changes:
            self.setpoint.value = changes['setpoint']
        if 'measurement_timeout' in changes:
            self.staleness.timeout = changes['measurement_timeout']
        self.settings = settings
        self.law.settings = settings
        self.law.limit = settings.output_limit
        self.law.integral_limit = settings.integral_limit

    def _on_applied(self, message: Float64, info=None) -> None:
        self._applied.append((_source_ns(info), message.data))

    def _drain(self, subscription, callback) -> None:
        """Take what else is waiting on ``subscription`` now (the executor takes one message
        per wake-up: a loop slower than the interface's would otherwise work on ever older
        states, a queue's depth behind)"""
        with subscription.handle:
            while (taken := subscription.handle.take_message(subscription.msg_type,
                                                             False)) is not None:
                callback(*taken)

    def _take_applied(self, source_ns) -> list:
        """The voltages applied over the periods up to this joint state, oldest first: those
        the interface published before it (by the DDS source timestamps: the two topics may
        arrive in either order); later ones are kept for the next state."""
        self._drain(self._applied_sub, self._on_applied)
        if source_ns is None:
            values = [value for _, value in self._applied]
            self._applied.clear()
            return values
        values = [value for stamp, value in self._applied if stamp is None or stamp <= source_ns]
        later = [(stamp, value) for stamp, value in self._applied
                 if stamp is not None and stamp > source_ns]
        self._applied.clear()
        self._applied.extend(later)
        return values

    def _unusable(self, why: str) -> None:
        """0 V, a (throttled) warning; the estimate restarts from the next good state."""
        self.throttle.warn(why.split(':')[0], f'{why}: publishing 0 V')
        self._bad = True
        self.law.restart()
        self.output.publish(0.0)

    def _on_joint_state(self, message: JointState, info=None) -> None:
        self._note_arrival()
        newest = [message, info]

        def keep(later, later_info):
            self._note_arrival()
            newest[:] = later, later_info
        self._drain(self._joint_sub, keep)  # the newest state only: the rest are past
        message, info = newest
        sample = parse_joint_state(message, self.settings.motor_joint_name,
                                   self.settings.load_joint_name)
        if sample is None:
            self._unusable(f'joint state without the joints {self.settings.motor_joint_name!r} '
                           f'and {self.settings.load_joint_name!r} (names: {list(message.name)})')
            return
        if not sample.finite(self.measured):
            values = {name: getattr(sample, name) for name in self.measured}
            self._unusable(f'non-finite measurement: {values}')
            return
        new = sample.stamp_ns != self._last_stamp
        self._last_stamp = sample.stamp_ns
        if new:
            if self.staleness.fresh():
                self.law.restart()
            if self._bad:
                self._bad = False
                self.get_logger().info('measurements finite again: controlling')
        elif self.staleness.stale or self.law.prior is None:
            self._take_applied(_source_ns(info))
            return  # nothing new to start from: the watchdog keeps publishing 0 V
        arrival = time.monotonic_ns()
        if new:
            self._fresh = (sample.stamp_ns, arrival)
        periods = 1
        # taken in any case: none of it is for a later state
        applied = self._take_applied(_source_ns(info))
        if self.law.prior is not None and self._prior_stamp is not None:
            if new:
                target = sample.stamp_ns
            else:
                # the same state again (a drive's feedback slower than the interface's loop):
                # predict up to the time now, as far as this clock says since that state came
                # (never past it: the next state will not be earlier than that)
                target = self._fresh[0] + arrival - self._fresh[1]
            elapsed = (target - self._prior_stamp) / self._period_ns + 1  # periods, by stamps
            periods = round(elapsed)
            if new and applied and abs(elapsed - len(applied)) < 1.0:
                # the interface publishes one voltage_applied per cycle: the count of cycles,
                # where the stamps (a drive's receive times) jitter with the driver's loop
                periods = len(applied)
            if not new and periods < 1:
                self.output.publish(self.law.output)  # still within the period predicted
                return
            if periods * self._period_ns > RESTART_GAP * 1e9:
                self.law.restart()
                periods = 1
        y = np.array([getattr(sample, name) for name in self.measured]) if new else None
        if self.law.prior is None:
            applied = []  # the estimate starts from this measurement
        volts = self.law.step(y, self.setpoint.value, periods=max(1, periods), applied=applied)
        if new or self._prior_stamp is None:
            self._prior_stamp = sample.stamp_ns + self._period_ns
        else:
            self._prior_stamp += max(1, periods) * self._period_ns
        self.output.publish(volts)

    def _note_arrival(self) -> None:
        if self._rate_checked:
            return
        self._arrivals.append(time.monotonic())
        if len(self._arrivals) == RATE_CHECK_AFTER:
            self._rate_checked = True
            interval = float(np.median(np.diff(self._arrivals)))
            period = 1.0 / self.settings.rate_hz
            if abs(interval - period) > RATE_TOLERANCE * period:
                self.get_logger().warning(
                    f'joint states arrive every {interval * 1e3:.3g} ms, the design is for '
                    f'{period * 1e3:.3g} ms (rate_hz {self.settings.rate_hz:g}): design again '
                    f'with --rate-hz equal to the interface\'s rate_hz')

    def _watch(self) -> None:
        if self.staleness.check():
            self.law.restart()
            self.output.publish(0.0)


def _source_ns(info) -> int | None:
    """The publisher's time of a message (DDS source timestamp, ns), None where unknown."""
    stamp = info.get('source_timestamp') if info else None
    return stamp or None


def main(args=None) -> int:
    return run_controller(StateFeedbackController, args)


if __name__ == '__main__':
    sys.exit(main())
