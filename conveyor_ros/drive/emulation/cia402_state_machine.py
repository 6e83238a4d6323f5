"""The emulated CiA 402 drive's state machines: NMT (boot-up, reset node and reset
communication; leaving OPERATIONAL disables the power stage) and the CiA 402 device state
machine, commanded by the controlword (the tables in `drive.cia402.state`); a fault reset
clears a fault whose cause is gone (`cia402_faults`).
"""
from __future__ import annotations

import logging
import time

from canopen.sdo.exceptions import SdoAbortedError

from conveyor_ros.drive.cia402.state import (
    CW_FAULT_RESET,
    FAULT_STATES,
    TRANSITIONS,
    controlword_command,
)
from conveyor_ros.drive.emulation.cia402_dictionary import ABORT_DEVICE_STATE

logger = logging.getLogger('conveyor_ros.drive.emulation.cia402')

#: CiA 301 communication profile area: what an NMT reset communication restores
COMMUNICATION_AREA = range(0x1000, 0x2000)
#: states a controlword may not command outside NMT OPERATIONAL (the power stage is off there)
_SWITCHED_ON_STATES = ('READY TO SWITCH ON', 'SWITCHED ON', 'OPERATION ENABLED',
                       'QUICK STOP ACTIVE')


class Cia402StateMachine:
    """`Cia402DriveEmulator`'s NMT and CiA 402 state machines (a mixin: the state is the
    drive's, set in its ``__init__``)."""

    # NMT -------------------------------------------------------------------------------------
    def _boot(self) -> None:
        with self._lock:
            if self.state == 'NOT READY TO SWITCH ON':
                self.state = 'SWITCH ON DISABLED'  # transition 1 happens by itself
            self._zero_commands()
        self.node.nmt.send_command(0x81)  # INITIALISING: sends the boot-up message
        self.node.nmt.send_command(0x80)  # PRE-OPERATIONAL: starts the 0x1017 heartbeat

    def reboot(self) -> None:
        """A power cycle: every object back to its EDS value, boot-up message, PRE-OPERATIONAL
        (as an NMT reset node does)."""
        self._on_nmt(0x000, bytes([0x81, self.config.node_id]), time.monotonic())

    def _shutdown(self) -> None:
        self.node.nmt.stop_heartbeat()
        self.network.disconnect()

    def _on_nmt(self, can_id, data, timestamp) -> None:
        if len(data) < 2 or data[1] not in (0, self.config.node_id):
            return
        command = data[0]
        # what changed the drive's NMT state, and when (its heartbeat carries only the state)
        logger.info('emulated drive: NMT command 0x%02X for node %d (received %.3f s ago), '
                    'now %s', command, data[1], time.monotonic() - timestamp,
                    self.node.nmt.state)
        refault = None
        with self._lock:
            # a reset leaves OPERATIONAL whatever canopen's state says yet (`reboot` calls this
            # directly, before canopen's NMT handler has seen the command)
            if self.node.nmt.state == 'OPERATIONAL' and command not in (0x81, 0x82):
                self._apply_pdo_config()
            else:
                # PDOs stop outside OPERATIONAL: the drive can no longer be commanded, so it
                # disables its power stage (transitions 7, 9, 10, 12: as abort connection
                # option code 0x6007 = 2, "disable voltage"); a fault stays
                self._leave_operational()
            if command in (0x81, 0x82):  # reset node / communication: reboot
                self._consumer, self._master_seen = None, None
                self._heartbeat_time_ms = 0
                self._pdo_dirty = True
                if command == 0x81:  # every object back to its EDS value, the fault cleared
                    self.node.data_store.clear()
                    self._load_parameters()  # the power-up mode, the EDS max torque
                    if self.state in FAULT_STATES and self._fault_persistent:
                        refault = (self._fault_code, self._error_register)  # cause persists
                    self._fault_code = self._error_register = 0
                    self.state = 'NOT READY TO SWITCH ON'
                else:  # the communication objects back to their EDS values
                    for index in [i for i in self.node.data_store if i in COMMUNICATION_AREA]:
                        del self.node.data_store[index]
        if command in (0x81, 0x82):
            self._boot()
        if refault is not None:
            with self._lock:
                self._enter_fault(*refault)

    def _leave_operational(self) -> None:
        if self.state in _SWITCHED_ON_STATES:
            self._set_state('SWITCH ON DISABLED')
        self._zero_commands()
        self._tpdos = []
        self._sync_tpdos = []
        self._sync_rpdo, self._last_sync = None, None

    # CiA 402 ---------------------------------------------------------------------------------
    def _on_controlword(self, controlword: int) -> None:
        if self.state not in FAULT_STATES and self.node.nmt.state != 'OPERATIONAL':
            # no switching on where no PDO can command or stop the drive
            target = TRANSITIONS.get((self.state, controlword_command(controlword)))
            if target in _SWITCHED_ON_STATES:
                raise SdoAbortedError(ABORT_DEVICE_STATE)
        previous, self._controlword = self._controlword, controlword
        self.last_controlword = controlword
        if self.state in FAULT_STATES:
            if controlword & CW_FAULT_RESET and not previous & CW_FAULT_RESET \
                    and self.state == 'FAULT' and not self._fault_persistent:
                self._clear_fault()
            return
        target = TRANSITIONS.get((self.state, controlword_command(controlword)))
        if target == 'QUICK STOP ACTIVE':
            option = self.node.sdo[0x605A].raw if 0x605A in self.node.object_dictionary else 6
            if 0 <= option <= 4:  # (disable or) stop, then switch on disabled
                target = 'SWITCH ON DISABLED'
        if target is not None:
            self._set_state(target)

    def _set_state(self, state: str) -> None:
        """Every exit from OPERATION ENABLED sets the command to 0: enabling again starts at
        0 V unless the master writes a new command."""
        if state != 'OPERATION ENABLED':
            if self.state == 'OPERATION ENABLED' or state in FAULT_STATES:
                self._zero_commands()
            # the power stage is off from this moment, not from the next plant step
            self.applied_voltage = 0.0
        self.state = state

    def state_name(self) -> str:
        return self.state
