"""Commands into the conveyor interface, a mixin for ``ConveyorNodeCore``: ``voltage_cmd`` (V)
and ``joint_commands`` (the motor joint's effort, N m) taken in, a non-finite one rejected and
counted, one over its limit clamped and counted, and each period the command to apply, as
limited now, or none (no command yet, the watchdog, a travel fault, a halt)."""
from __future__ import annotations

import math
import time

from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from ..actuation import TORQUE, VOLTAGE


class CommandIntake:
    """The commands of ``ConveyorNodeCore`` (its lock, settings, command state and recorder)."""

    def _throttled(self, key: str, message: str, every: float = 1.0) -> None:
        now = time.monotonic()
        if now - self._log_every.get(key, -math.inf) >= every:
            self._log_every[key] = now
            self.node.get_logger().warning(message)

    def _on_command(self, message: Float64) -> None:
        self._accept(message.data, 'voltage_cmd', VOLTAGE)

    def _on_joint_command(self, message: JointState) -> None:
        """The effort of the motor joint (by ``motor_joint_name``) as its torque command (N m,
        the unit of joint_states' effort); positions and velocities (TopicBasedSystem sends
        them empty) are not commands here."""
        joint = self.settings.motor_joint_name
        names, efforts = list(message.name), list(message.effort)
        effort = None
        if joint in names:
            if len(efforts) == len(names):
                effort = efforts[names.index(joint)]
            elif len(efforts) == 1:
                # TopicBasedSystem sends efforts only for the joints with an effort command
                # interface: one value, when the motor joint is the only one
                effort = efforts[0]
        if effort is None:
            with self._lock:
                self.command.ignored += 1
                ignored = self.command.ignored
            self._throttled('ignored', f'joint_commands without an effort for joint {joint!r} '
                                       f'(names {names}, {len(efforts)} efforts): ignored '
                                       f'({ignored} so far)')
            return
        self._accept(float(effort), 'joint_commands', TORQUE)

    def _limit(self, kind: str) -> tuple[float, str, str]:
        """(limit, unit, the setting's name) for commands of ``kind``."""
        if kind == TORQUE:
            return self.settings.effort_limit, 'N m', 'effort_limit'
        return self.settings.voltage_limit, 'V', 'voltage_limit'

    def _accept(self, requested: float, source: str, kind: str) -> None:
        """One command from either topic (``kind`` voltage: V, torque: N m): recorded as
        received, then limited."""
        value = requested
        recorder = self._recorder
        if recorder is not None and kind == VOLTAGE:  # as received, before any limit
            recorder.command(self._now_ns(), value)
        with self._lock:
            command = self.command
            limit, unit, limit_name = self._limit(kind)
            if not math.isfinite(value):
                command.rejected += 1
                rejected = command.rejected
            else:
                if abs(value) > limit:
                    command.clamped += 1
                    value = math.copysign(limit, value)
                command.requested = value
                command.kind = kind
                command.received_at = time.monotonic()
                command.count += 1
                command.source = source
                rejected = None
        if rejected is not None:
            self._throttled('rejected', f'rejected non-finite {kind} command {requested!r} on '
                                        f'{source} ({rejected} so far); holding the previous '
                                        f'command')
        elif value != requested:
            self._throttled('clamped', f'{kind} command {requested:g} {unit} on {source} '
                                       f'clamped to {value:g} {unit} ({limit_name})')

    def _command_to_apply(self, now: float) -> tuple[str, float] | None:
        """(kind, value) for this period, within the limits as they are now; None: stop (no
        command since the loop started, watchdog, travel limit, a signal)."""
        with self._lock:
            if self._halted:
                return None
            timeout = self.settings.command_timeout
            age = now - self.command.received_at
            tripped = timeout > 0.0 and age > timeout
            if tripped and not self._watchdog_tripped and self.command.count:
                self._throttled('watchdog', f'no command for {timeout:g} s: applying '
                                           f'{self.actuator.zero}')
                # its own account of how promptly it acted: the command's age at the first
                # period that saw it too old, at the period that checked before (a stall or
                # skipped periods can lie between), and how late that period ran
                self.watchdog_trip = {'time': now, 'age': age, 'lateness': self._cycle_lateness,
                                      'previous_age': self._checked_age}
                self._watchdog_trips += 1
            self._watchdog_tripped = tripped
            self._checked_age = age
            if tripped or self.command.count == self._commands_before_start \
                    or self._travel_fault:
                return None
            # the limit as it is now, every period: lowering it also limits the command held
            kind = self.command.kind
            limit, unit, limit_name = self._limit(kind)
            value = max(-limit, min(limit, self.command.requested))
            if value == self.command.requested:
                self._limited_at = None
            elif self._limited_at != (kind, limit):  # once per limit that cuts the command
                self._limited_at = (kind, limit)
                self.node.get_logger().warning(
                    f'held command {self.command.requested:g} {unit} limited to {value:g} '
                    f'{unit} ({limit_name} now {limit:g} {unit})')
            return kind, value
