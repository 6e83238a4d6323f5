"""Command state and publishers (outlets) of the conveyor interface."""

from __future__ import annotations

import dataclasses
import math

from rclpy.event_handler import PublisherEventCallbacks, UnsupportedEventTypeError

from ..actuation import VOLTAGE


@dataclasses.dataclass
class CommandState:
    """The latest command as received, and what the limits did to it."""

    requested: float = 0.0  # V or N m (by kind), after clamping
    kind: str = VOLTAGE  # voltage (voltage_cmd) or torque (joint_commands)
    received_at: float = -math.inf  # monotonic s
    count: int = 0
    clamped: int = 0
    rejected: int = 0
    source: str = 'none'  # the topic of the latest command: voltage_cmd or joint_commands
    ignored: int = 0  # joint_commands without an effort for the motor joint


class Outlet:
    """One published topic, and whether anyone listens to it: a period builds and sends no
    message on a topic nobody subscribes to (sending was most of a period's cost).

    DDS's matched event keeps ``listened`` current from the executor thread, so a subscriber
    gets the period after it matched (what it would have got anyway: these topics are volatile,
    a late joiner sees nothing older). A middleware without the event is asked every period.
    """

    def __init__(self, node, msg_type, topic: str, qos, on_new_reader=None):
        """``on_new_reader()``: called (in the executor) when a subscriber matches."""
        self._on_new_reader = on_new_reader
        try:
            self.publisher = node.create_publisher(
                msg_type, topic, qos, event_callbacks=PublisherEventCallbacks(
                    matched=self._on_matched))
            self._ask = False
        except UnsupportedEventTypeError:
            self.publisher = node.create_publisher(msg_type, topic, qos)
            self._ask = True
        self._listened = self.publisher.get_subscription_count() > 0

    def _on_matched(self, status) -> None:
        self._listened = status.current_count > 0
        if status.current_count_change > 0 and self._on_new_reader is not None:
            self._on_new_reader()

    def listened(self) -> bool:
        if self._ask:
            return self.publisher.get_subscription_count() > 0
        return self._listened

    def publish(self, message) -> None:
        self.publisher.publish(message)

