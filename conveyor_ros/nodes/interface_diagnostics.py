"""Diagnostics of the conveyor interface: a mixin for ``ConveyorNodeCore``."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from ..actuation import TORQUE, VOLTAGE
from ..backend import Health
from .params import show_value


class InterfaceDiagnostics:
    """/diagnostics and the io-delay measurement of ``ConveyorNodeCore``."""

    def io_delay(self) -> tuple[int, int, int]:
        """(median, min, max) of the measured io delay in periods; -1s before any."""
        if not self._io_delays:
            return -1, -1, -1
        delays = sorted(self._io_delays)
        return delays[len(delays) // 2], delays[0], delays[-1]

    def _report_io_delay(self, delay: int) -> None:
        """The read-only io_delay parameter follows the measurement."""
        if delay == self._io_delay_reported:
            return
        self._io_delay_reported = delay
        show_value(self.node, 'io_delay', int(delay))

    def publish_diagnostics(self) -> None:
        now = time.monotonic()
        with self._lock:
            status = self.backend.status()
            command = dataclasses.replace(self.command)
            timeout = self.settings.command_timeout
            tripped = self._watchdog_tripped
            trip = self.watchdog_trip
            paused = self._paused
            cycles, stamp_ns = self._cycles, self._last_stamp_ns
            travel, travel_faults = self._travel_fault, self._travel_faults
            trip_position = self._travel_trip_position
            limits = self.settings
        io_delay, io_delay_min, io_delay_max = self.io_delay()
        self._report_io_delay(io_delay)
        lateness = np.array(self._lateness) if self._lateness else np.zeros(1)
        path = np.array(self._command_path) if self._command_path else np.zeros(1)
        level = int(status.health)
        messages = [status.message]
        if travel:
            level = max(level, int(Health.ERROR))
            messages.insert(0, travel)
        if tripped or (timeout > 0 and command.count == self._commands_before_start):
            level = max(level, int(Health.WARN))
            messages.append(f'watchdog: no command for > {timeout:g} s, holding '
                            f'{self.actuator.zero}')
        if paused:
            messages.append('paused')
        age = now - command.received_at
        values = {
            'backend': self.backend.name,
            'period': self.period,
            'cycles': cycles,
            'applied_voltage': self._applied,
            # the latest command as limited: V (voltage_cmd) or N m (joint_commands)
            'requested_voltage': command.requested if command.kind == VOLTAGE else math.nan,
            'requested_effort': command.requested if command.kind == TORQUE else math.nan,
            'command_kind': command.kind,
            'command_interface': self.backend.command_interface,
            'current_loop_bandwidth': self.actuator.bandwidth,
            # the armature the conversions between volts and newton metres use
            **{f'motor.{name}': value for name, value in
               dataclasses.asdict(self.backend.motor_constants()).items()},
            'command_age': round(age, 4) if math.isfinite(age) else 'never',
            'commands_received': command.count,
            'commands_rejected': command.rejected,
            'commands_clamped': command.clamped,
            'command_source': command.source,
            'joint_commands_ignored': command.ignored,
            'watchdog': 'tripped' if tripped else 'disabled' if timeout == 0 else 'ok',
            'watchdog_trips': self._watchdog_trips,
            # the last trip: the command's age when the watchdog acted, and how late that
            # period ran (age - lateness stays within command_timeout + one period)
            'watchdog_trip_age': round(trip['age'], 6) if trip else -1.0,
            'watchdog_trip_lateness': round(trip['lateness'], 6) if trip else -1.0,
            'lateness_p50': float(np.percentile(lateness, 50)),
            'lateness_p99': float(np.percentile(lateness, 99)),
            'lateness_max': self._max_lateness,
            'overruns': self._overruns,
            'io_delay': io_delay,
            'io_delay_min': io_delay_min,
            'io_delay_max': io_delay_max,
            'actuation_delay': self.backend.actuation_delay,
            'io_delay_is_lower_bound': self.backend.io_delay_is_lower_bound,
            'command_to_state_p99': float(np.percentile(path, 99)),
            'command_to_state_max': float(path.max()),
            'scheduling': self._scheduling,
            'spin_margin': round(self._spin_margin, 6),
            'skipped_periods': self._skipped,
            'drift_min': self._drift[0],
            'drift_max': self._drift[1],
            'paused': paused,
            'travel_limit': ('tripped' if travel else 'off' if limits.travel_limits() == 'off'
                             else 'ok'),
            'travel_limits': limits.travel_limits(),
            'travel_limit_fault': travel,
            'travel_limit_faults': travel_faults,
            'travel_limit_trip_position': trip_position,
        }
        # the backend's own values, but where it names one of the above (applied_voltage:
        # a torque drive's backend has none, 0) the interface's definition stands
        for key, value in status.values.items():
            values.setdefault(key, value)
        recorder = self._recorder
        if recorder is not None:
            values.update(recorder.status())
        diag = DiagnosticStatus(level=bytes([level]), name=f'{self.node.get_name()}: conveyor',
                                message='; '.join(messages), hardware_id=self.backend.name,
                                values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])
        array = DiagnosticArray(status=[diag])
        array.header.stamp = self.node.get_clock().now().to_msg()
        self._diag_pub.publish(array)
        if recorder is not None:
            recorder.diagnostics(stamp_ns, {
                'level': level, 'name': diag.name, 'message': diag.message,
                'hardware_id': diag.hardware_id, 'values': values})
