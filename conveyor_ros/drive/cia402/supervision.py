"""What the CiA 402 master watches and reports of its drive: EMCY (latched until the drive's
error reset), the drive's heartbeat and NMT state, the CiA 402 state of its statusword, and in
torque mode the mode display beside it (a drive that leaves CST), as `faults`; and the
`diagnostics` key/values.
"""
from __future__ import annotations

import logging
import math
import time

from canopen.emcy import EmcyError

from conveyor_ros.drive.cia402.state import (
    EMCY_ERROR_RESET_MASK,
    FAULT_STATES,
    MODE_CST,
    statusword_state,
)

# the master's one logger, as before the split into modules
logger = logging.getLogger('conveyor_ros.drive.cia402.master')


class Cia402Supervision:
    """`Cia402Protocol`'s supervision (a mixin: the state is the protocol's, set in its
    ``__init__``): fault reasons and diagnostics."""

    def _on_emcy(self, error: EmcyError) -> None:
        with self._lock:
            if error.code & EMCY_ERROR_RESET_MASK == 0:
                self._emcy_faults.clear()
                return
            reason = (f'EMCY 0x{error.code:04X} {error.get_desc()} from node '
                      f'{self.config.node_id} (error register 0x{error.register:02X})')
            if reason not in self._emcy_faults:
                self._emcy_faults.append(reason)
        logger.error('%s', reason)

    def _heartbeat_fault(self) -> str:
        if self.node is None:
            return ''
        stamp = self.node.nmt.timestamp
        age = math.inf if stamp is None else time.monotonic() - stamp
        if age > self.config.drive_heartbeat_timeout:
            return (f'drive heartbeat lost: node {self.config.node_id} silent for '
                    f'{age:.3g} s (limit {self.config.drive_heartbeat_timeout:g} s)')
        return ''

    def _mode_fault(self) -> str:
        """Torque mode: the mode display (beside the statusword) shows another mode than CST."""
        if not self._torque:
            return ''
        shown = self._raw.get('mode_display')
        if shown is None or shown == MODE_CST:
            return ''
        return (f'drive node {self.config.node_id} left cyclic synchronous torque: '
                f"{self._object_name('mode_display')} = {shown}, expected {MODE_CST}")

    def faults(self) -> list[str]:
        with self._lock:
            out = list(self._emcy_faults)
            statusword = self._statusword
            enabled = self._enabled_confirmed
        if not self._connected:
            return out
        lost = self._heartbeat_fault()
        if lost:
            out.append(lost)
        elif self.node.nmt.state != 'OPERATIONAL':
            out.append(f'drive node {self.config.node_id} NMT state {self.node.nmt.state}, '
                       f'expected OPERATIONAL')
        state = statusword_state(statusword)
        if state in FAULT_STATES:
            out.append(f'drive in CiA 402 {state} (statusword 0x{statusword:04X})')
        elif enabled and state != 'OPERATION ENABLED':
            out.append(f'drive left OPERATION ENABLED by itself (now {state})')
        with self._lock:
            mode = self._mode_fault()
        if mode:  # enabled, it no longer applies the target torque; disabled, it would not
            out.append(mode)
        return out

    def diagnostics(self) -> dict:
        stamp = self.node.nmt.timestamp if self.node is not None else None
        return {
            'node_id': self.config.node_id,
            'feedback_mode': self.config.feedback_mode,
            'nmt_state': self.node.nmt.state if self.node is not None else 'not connected',
            'cia402_state': self.state,
            'statusword': f'0x{self._statusword or 0:04X}',
            'controlword': f'0x{self._controlword:04X}',
            'drive_heartbeat_age': (time.monotonic() - stamp) if stamp else -1.0,
            'drive_heartbeat_consumer': {None: 'unknown', True: 'set',
                                         False: 'refused by drive'}[
                self.consumer_heartbeat_supported],
            'emcy_received': len(self.node.emcy.log) if self.node is not None else 0,
            'command_mode': self.config.command_mode,
            **(self._torque_diagnostics() if self._torque else {}),
        }

    def _torque_diagnostics(self) -> dict:
        with self._lock:
            shown = self._raw.get('mode_display')
            torque = self._raw.get('torque')
        return {
            'mode_display': 'unknown' if shown is None else int(shown),
            'rated_torque': self._rated_torque,
            'max_torque': self._max_torque if self._max_torque is not None else 'none',
            'max_torque_per_mille': (self._max_torque_permille
                                     if self._max_torque_permille is not None else 'none'),
            'current_scaling': f'{self._amps_per_count:g} A per count ({self._current_scaling})',
            'torque_actual': (torque * self._rated_torque / 1000.0 if torque is not None
                              else 'unknown' if 'torque' in self._vars else 'not mapped'),
        }
