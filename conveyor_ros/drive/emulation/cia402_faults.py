"""The emulated CiA 402 drive's faults: the EMCY codes and error register bits it reports them
by, the fault reaction (FAULT REACTION ACTIVE, the commands at 0, EMCY) and the fault reset;
and fault injection, for the master's tests: a fault (persistent until its cause is cleared),
an EMCY without a state change, the heartbeat stopped, and frames no drive should send
(garbage, wrong length, unknown id).
"""
from __future__ import annotations

import logging

import can

from conveyor_ros.drive.cia402.state import FAULT_STATES

# the emulated drive's one logger, as before the split into modules
logger = logging.getLogger('conveyor_ros.drive.emulation.cia402')

EMCY_CURRENT = 0x2310  # continuous over-current
EMCY_HEARTBEAT = 0x8130  # life guard / heartbeat error
EMCY_RPDO_TIMEOUT = 0x8250
EMCY_SYNC_LOSS = 0x8100  # communication, generic: SYNC silent longer than sync_timeout
ERR_GENERIC, ERR_CURRENT, ERR_COMMUNICATION = 0x01, 0x02, 0x10


class Cia402Faults:
    """`Cia402DriveEmulator`'s faults and their injection (a mixin: the state is the drive's,
    set in its ``__init__``)."""

    def _enter_fault(self, code: int, register: int) -> None:
        if self.state not in FAULT_STATES:
            self._set_state('FAULT REACTION ACTIVE')
        self._zero_commands()
        self._fault_code = code
        self._error_register |= register | ERR_GENERIC
        try:
            self.node.emcy.send(code, self._error_register)
        except can.CanError:
            logger.warning('emulated drive could not send EMCY 0x%04X', code)

    def _clear_fault(self) -> None:
        self.state = 'SWITCH ON DISABLED'  # transition 15
        self._fault_code = 0
        self._error_register = 0
        try:
            self.node.emcy.reset()  # EMCY 0x0000: error reset / no error
        except can.CanError:
            pass

    # injection -------------------------------------------------------------------------------
    def inject_fault(self, code: int = EMCY_CURRENT, register: int = ERR_CURRENT,
                     persistent: bool = False) -> None:
        """Enter FAULT REACTION ACTIVE (then FAULT) and send EMCY ``code``. A ``persistent``
        fault refuses fault resets until `clear_fault_cause`."""
        with self._lock:
            self._note_fault(f'injected EMCY 0x{code:04X}')
            self._fault_persistent = persistent
            self._enter_fault(code, register)

    def clear_fault_cause(self) -> None:
        with self._lock:
            self._fault_persistent = False

    def send_emcy(self, code: int, register: int = ERR_GENERIC) -> None:
        """An EMCY (and error register bits) without a state change."""
        with self._lock:
            self._error_register |= register
        self.node.emcy.send(code, register)

    def clear_emcy(self) -> None:
        """Clear the error register and send the EMCY error reset."""
        with self._lock:
            if self.state not in FAULT_STATES:
                self._error_register = 0
        self.node.emcy.reset()

    def stop_heartbeat(self) -> None:
        self.node.nmt.stop_heartbeat()

    def resume_heartbeat(self) -> None:
        ms = self._heartbeat_time_ms or self.node.sdo[0x1017].raw
        self.node.nmt.start_heartbeat(ms)

    @property
    def error_register(self) -> int:
        return self._error_register

    # frames for injection --------------------------------------------------------------------
    def garbage_frame(self) -> can.Message:
        # TPDO1 with a statusword no CiA 402 state has (0x0001: ready to switch on alone)
        return can.Message(arbitration_id=0x180 + self.config.node_id, is_extended_id=False,
                           data=bytes([0x01, 0x00, 0, 0, 0, 0]))

    def wrong_length_frame(self) -> can.Message:
        return can.Message(arbitration_id=0x180 + self.config.node_id, is_extended_id=False,
                           data=bytes([0x37, 0x02]))

    def unknown_id_frame(self) -> can.Message:
        # TPDO4 of this node: passes the master's filters, but the master disabled it
        return can.Message(arbitration_id=0x480 + self.config.node_id, is_extended_id=False,
                           data=bytes(8))
