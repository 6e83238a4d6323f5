"""The CiA 402 state machine from the master's side: enable, disable, quick stop and recover
(fault reset), each a controlword sent in RPDO1 (so every command frame also carries it: one
frame per period does both "0 V" and "disable") and confirmed by a statusword received after it.
The transitions come from ``canopen.profiles.p402.State402``, the statusword decoding from
`state`. Outside the control loop the waits produce the SYNC the drive's feedback needs.
"""
from __future__ import annotations

import time
import typing

import can
from canopen.profiles.p402 import State402
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from conveyor_ros.backend import BackendError
from conveyor_ros.drive.cia402.state import (
    CW_FAULT_RESET,
    FAULT_STATES,
    OFF_STATES,
    statusword_state,
)


class Cia402StateMachine:
    """`Cia402Protocol`'s state machine (a mixin: the state is the protocol's, set in its
    ``__init__``): the transitions and the waits for the statuswords that confirm them."""

    @property
    def state(self) -> str:
        with self._lock:
            return statusword_state(self._statusword)

    @property
    def enabled(self) -> bool:
        return self._enabled

    # waits for statuswords -------------------------------------------------------------------
    @property
    def _status_wait(self) -> float:
        """How long a statusword may take outside the control loop: three of its periods."""
        return max(3 * (self.config.tpdo_period if not self._sync else
                        self.state_sync_period * self.config.tpdo2_sync_every), 0.005)

    def _wait_status(self, seq: int, timeout: float) -> None:
        """Wait for a statusword newer than ``seq``."""
        self._wait_for(lambda: self._status_seq != seq, timeout)

    def _wait_for(self, done: typing.Callable[[], bool], timeout: float) -> None:
        """Wait until ``done()`` (checked under the lock, at every TPDO). In sync mode the drive
        sends only after SYNC: while the control loop is not running (configure, enable,
        recover) this produces SYNC itself, one per `state_sync_period`."""
        deadline = time.monotonic() + timeout
        period = self.state_sync_period
        while True:
            with self._lock:
                now = time.monotonic()
                remaining = deadline - now
                if done() or remaining <= 0:
                    return
                wait = remaining
                if self._sync:
                    wait = min(remaining, self._sync_due_in(period, now))
                if wait > 0:
                    self._status_update.wait(wait)
                    if done():
                        return
            if self._sync and self.bus is not None and not self._sync_due_in(period):
                self._send_sync()

    def _send_paced(self) -> None:
        """0 V with the current controlword, outside the control loop: in sync mode its SYNC
        no sooner than one `state_sync_period` after the last one."""
        if self._sync:
            time.sleep(self._sync_due_in(self.state_sync_period))
        self._send_command(0.0)

    def _drive_to(self, done: typing.Callable[[str], bool], controlword_for, timeout: float):
        """Send controlwords until a statusword received after one of them shows ``done``;
        returns the last state seen. Never trusts a statusword older than the last command."""
        deadline = time.monotonic() + timeout
        resend = self._status_wait
        state = self.state
        while True:
            cw = controlword_for(state)
            with self._lock:
                if cw is not None:
                    self._controlword = cw
                seq = self._status_seq
            self._send_paced()
            # the statusword in flight may predate this command: take the second one
            for _ in range(2):
                self._wait_status(seq, min(resend, max(0.0, deadline - time.monotonic())))
                with self._lock:
                    seq = self._status_seq
            state = self.state
            if done(state) or time.monotonic() >= deadline:
                return state

    # transitions -----------------------------------------------------------------------------
    def enable(self) -> None:
        if self.network is None:
            raise BackendError('cia402 drive is not connected')
        nid = self.config.node_id

        def controlword_for(state):
            if state in FAULT_STATES:
                return None
            if state == 'OPERATION ENABLED':
                return State402.CW_OPERATION_ENABLED  # stay there
            following = State402.next_state_indirect(state)
            if state == 'QUICK STOP ACTIVE':
                following = 'OPERATION ENABLED'  # transition 16
            return State402.TRANSITIONTABLE.get((state, following))

        def done(state):
            return state == 'OPERATION ENABLED' or state in FAULT_STATES

        with self._lock:
            self._enabled = False
            mode = self._mode_fault()
        if mode:  # the drive would not apply the target torque: never enable it so
            raise BackendError(f'{mode} before enabling; call recover')
        state = self._drive_to(done, controlword_for, self.config.state_timeout)
        if state in FAULT_STATES:
            raise BackendError(f'drive node {nid} on {self._where()} is in {state} '
                               f'(statusword 0x{self._statusword or 0:04X}); call recover')
        if state != 'OPERATION ENABLED':
            raise BackendError(f'drive node {nid} on {self._where()} did not reach OPERATION '
                               f'ENABLED within {self.config.state_timeout:g} s (stuck in '
                               f'{state}, statusword 0x{self._statusword or 0:04X})')
        with self._lock:
            self._commanding = False
            self._enabled = True
            self._enabled_confirmed = True

    def disable(self, wait: bool = True) -> bool:
        with self._lock:
            self._enabled = False
            self._enabled_confirmed = False
            self._controlword = State402.CW_DISABLE_VOLTAGE
        if not wait or self.network is None:
            return True
        state = self._drive_to(lambda s: s in OFF_STATES, lambda s: None,
                               self.config.state_timeout)
        return state in OFF_STATES

    def quick_stop(self) -> None:
        with self._lock:
            self._enabled = False
            self._enabled_confirmed = False
            self._controlword = State402.CW_QUICK_STOP
        if self.network is not None:
            self._send_command(0.0)

    def recover(self) -> tuple[bool, str]:
        if self.network is None:
            return False, 'cia402 drive is not connected'
        nid = self.config.node_id
        lost = self._heartbeat_fault()
        if lost:
            return False, lost
        if self.node.nmt.state != 'OPERATIONAL':
            # a drive that rebooted lost our configuration: configure it again
            try:
                self._configure_drive(self.config.connect_timeout)
            except BackendError as exc:
                return False, str(exc)
        # the state from a statusword sent after this call: the last one may predate the
        # fault that is being recovered from (its EMCY comes at once, the TPDO on its period)
        with self._lock:
            seq = self._status_seq
        self._wait_status(seq, self._status_wait)
        if self.state in FAULT_STATES:
            with self._lock:
                self._controlword = State402.CW_DISABLE_VOLTAGE
            self._send_paced()  # bit 7 low first: the reset is its rising edge
            state = self._drive_to(lambda s: s not in FAULT_STATES,
                                   lambda s: CW_FAULT_RESET, self.config.state_timeout)
            with self._lock:
                self._controlword = State402.CW_DISABLE_VOLTAGE
            self._send_paced()
            if state in FAULT_STATES:
                return False, (f'fault reset refused: drive node {nid} still in {state} '
                               f'(statusword 0x{self._statusword or 0:04X}); its cause persists')
        with self._lock:
            left = self._mode_fault()
        if left:  # the drive left CST by itself: select it again, as configure does
            try:
                self._setup_torque_mode()
            except BackendError as exc:
                return False, str(exc)
            with self._lock:
                seq = self._status_seq
            # the next statusword carries the mode display: faults() reads it
            self._wait_status(seq, self._status_wait)
        try:
            register = self.node.sdo.upload(0x1001, 0)[0]
        except (SdoAbortedError, SdoCommunicationError, can.CanError, IndexError) as exc:
            return False, f'could not read error register 0x1001 of node {nid}: {exc}'
        if register:
            return False, f'drive node {nid} error register 0x1001 = 0x{register:02X} still set'
        with self._lock:
            self._emcy_faults.clear()
        return True, f'drive node {nid} fault cleared'
