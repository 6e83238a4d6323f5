"""The emulated CiA 402 drive's PDO and SYNC exchange and its watchdogs: the PDO configuration
the master wrote over SDO taken into effect, RPDOs written into the object dictionary (a
synchronous one held until the next SYNC), TPDOs sampled and sent (after every N-th SYNC, or on
their event timer), and the supervision of the master's heartbeat (0x1016:01), the RPDO
deadline (0x1400:05) and the SYNC (sync loss), each a fault with its EMCY.
"""
from __future__ import annotations

import logging
import time

import can
from canopen.sdo.exceptions import SdoAbortedError

from conveyor_ros.drive.cia402.dictionary import CountCodec, pdo_struct
from conveyor_ros.drive.cia402.state import FAULT_STATES
from conveyor_ros.drive.emulation.cia402_dictionary import MODES_OF_OPERATION
from conveyor_ros.drive.emulation.cia402_faults import (
    EMCY_HEARTBEAT,
    EMCY_RPDO_TIMEOUT,
    EMCY_SYNC_LOSS,
    ERR_COMMUNICATION,
)

# the emulated drive's one logger, as before the split into modules
logger = logging.getLogger('conveyor_ros.drive.emulation.cia402')

#: transmission types of synchronous PDOs (CiA 301): 0 acyclic, 1..240 every N-th SYNC
SYNC_TYPES = range(0, 241)


class Cia402PdoExchange:
    """`Cia402DriveEmulator`'s PDOs, SYNC and watchdogs (a mixin: the state is the drive's,
    set in its ``__init__``)."""

    def _apply_pdo_config(self) -> None:
        """Read the PDO configuration the master wrote (via SDO) into the object dictionary."""
        for maps in (self.node.rpdo, self.node.tpdo):
            for pdo_map in maps.map.values():
                if pdo_map.cob_id is not None:
                    callbacks = self.network.subscribers.get(pdo_map.cob_id, [])
                    if pdo_map.on_message in callbacks:
                        self.network.unsubscribe(pdo_map.cob_id, pdo_map.on_message)
                pdo_map.read()
        self._rpdo_deadline = 0.0
        for pdo_map in self.node.rpdo.map.values():
            if pdo_map.enabled:
                if self._on_rpdo not in pdo_map.callbacks:
                    pdo_map.add_callback(self._on_rpdo)
                # CiA 301 v4.2: RPDO deadline monitoring, whatever the transmission type
                # (canopen's read() takes 0x14xx:05 for types 254 and 255 only)
                timer = pdo_map.event_timer
                if pdo_map.trans_type in SYNC_TYPES and 5 in pdo_map.com_record.od:
                    timer = pdo_map.com_record[5].raw
                if timer:
                    self._rpdo_deadline = timer / 1000.0
        self._rpdo_lengths = {m.cob_id: len(m.data) for m in self.node.rpdo.map.values()
                              if m.enabled}
        self._tpdos, self._sync_tpdos, self._tpdo_samplers = [], [], {}
        for pdo_map in self.node.tpdo.map.values():
            if not pdo_map.enabled:
                continue
            sampler = self._sampler(pdo_map)
            if sampler is not None:
                self._tpdo_samplers[pdo_map] = sampler
            if pdo_map.trans_type in SYNC_TYPES:
                self._sync_tpdos.append((pdo_map, max(1, pdo_map.trans_type)))
            else:
                period = (pdo_map.event_timer or 10) / 1000.0
                self._tpdos.append((pdo_map, period))
        self._sync_used = bool(self._sync_tpdos) or any(
            m.enabled and m.trans_type in SYNC_TYPES for m in self.node.rpdo.map.values())
        self._sync_rpdo, self._last_sync, self._sync_count = None, None, 0
        self._tpdo_sent.clear()
        self._pdo_dirty = False

    # RPDOs and SYNC --------------------------------------------------------------------------
    def _on_rpdo(self, pdo_map) -> None:
        """An RPDO writes its objects into the object dictionary as SDO downloads would, the
        mode of operation first and the controlword last: a frame that disables the drive
        leaves the command at 0, and a frame that changes the mode commands in the new one."""
        with self._lock:
            if self.node.nmt.state != 'OPERATIONAL':
                return
            order = {(MODES_OF_OPERATION, 0): -1, (0x6040, 0): 1}
            variables = sorted(pdo_map, key=lambda var: order.get((var.index, var.subindex), 0))
            writes = [(var.index, var.subindex, bytes(var.get_data())) for var in variables]
            self._last_rpdo = time.monotonic()
            if pdo_map.trans_type in SYNC_TYPES:
                self._sync_rpdo = writes  # a later one before the SYNC replaces it
                return
            self._write_objects(writes)

    def _on_sync(self, can_id, data, timestamp) -> None:
        """SYNC: apply the held synchronous RPDO, then sample and send the synchronous TPDOs
        due at this SYNC, all under the plant's lock (one consistent sample).

        As a drive in a cyclic synchronous mode does: the power stage takes the command at
        the SYNC's reception (not at the emulator's next plant step), and the actual values
        are those at that SYNC (the plant's latest step), sent right after it. So the TPDOs
        of the SYNC that applied a command are the first frames sent after it was applied;
        they cannot show its effect yet, the next SYNC's do (the plant integrates the new
        voltage from its next step on: a 1 ms zero-order hold)."""
        with self._lock:
            if self.node.nmt.state != 'OPERATIONAL':
                return
            self._last_sync = timestamp
            self._sync_count += 1
            writes, self._sync_rpdo = self._sync_rpdo, None
            if writes is not None:
                self._write_objects(writes)
            self.applied_voltage = self._voltage()  # the power stage, from this SYNC on
            plant = self.plant
            self.sync_log.append({
                'time': timestamp, 'count': self._sync_count,
                'applied_volts': None if writes is None else self._command_volts,
                'target_torque': None if writes is None else self._target_torque,
                'motor_angle': plant.motor_angle, 'motor_velocity': plant.motor_velocity,
                'armature_current': plant.armature_current})
            if not self._status_enabled:
                return
            due = [self._sampled(pdo_map) for pdo_map, every in self._sync_tpdos
                   if self._sync_count % every == 0]
        self._send_sync_status(due)

    def _send_sync_status(self, due) -> None:
        """The synchronous TPDOs sampled at this SYNC, sent right after it."""
        for frame in due:
            self._transmit(frame)

    # TPDOs -----------------------------------------------------------------------------------
    def _sampler(self, pdo_map):
        """(struct, readers) for a TPDO whose objects are all live ones (`_on_read`) in a
        struct's layout, else None."""
        packer = pdo_struct(pdo_map)
        if packer is None:
            return None
        readers = []
        for var in pdo_map:
            name = self._keys.get((var.index, var.subindex))
            if var.subindex == 0 and var.index in self._live:
                readers.append(self._live[var.index])
            elif name is not None:
                codec = CountCodec(var.od)
                readers.append(lambda codec=codec, name=name: codec.encode(self._counts(name)))
            else:
                return None
        return packer, readers

    def _sampled(self, pdo_map):
        """A TPDO sampled now (under the lock): its frame, or the map itself, sampled, for
        canopen to send."""
        sampler = self._tpdo_samplers.get(pdo_map)
        if sampler is None:
            self._sample(pdo_map)
            return pdo_map
        packer, readers = sampler
        return can.Message(arbitration_id=pdo_map.cob_id, is_extended_id=False,
                           data=packer.pack(*[read() for read in readers]))

    def _transmit(self, frame) -> None:
        if isinstance(frame, can.Message):
            self.bus.send(frame)  # a failure is counted by the bus
            return
        try:
            frame.transmit()
        except can.CanError:
            pass  # counted by the bus

    def _sample(self, pdo_map) -> None:
        for var in pdo_map:  # what an SDO upload of each object would return now
            try:
                var.set_data(self.node.get_data(var.index, var.subindex))
            except SdoAbortedError:
                pass  # nothing to read there (no value, no default): the field stays

    def _send_status(self, sim_time: float) -> None:
        if self.node.nmt.state != 'OPERATIONAL' or not self._tpdos:
            return
        for pdo_map, period in self._tpdos:
            last = self._tpdo_sent.get(pdo_map.cob_id)
            if last is not None and sim_time - last < period - 1e-9:
                continue
            self._tpdo_sent[pdo_map.cob_id] = sim_time
            self._transmit(self._sampled(pdo_map))

    # watchdogs -------------------------------------------------------------------------------
    def _on_master_heartbeat(self, can_id, data, timestamp) -> None:
        with self._lock:
            self._master_seen = timestamp  # receive time, monotonic clock (`_handle`)

    def _supervise(self, now: float) -> None:
        if self._pdo_dirty and self.node.nmt.state == 'OPERATIONAL':
            self._apply_pdo_config()
        if self.state == 'FAULT REACTION ACTIVE':
            self.state = 'FAULT'  # transition 14: the reaction (0 V) is immediate here
        if self.state in FAULT_STATES:
            return
        if self._consumer is not None and self._master_seen is not None \
                and now - self._master_seen > self._consumer[1]:
            silent = now - self._master_seen
            logger.warning('emulated drive: master heartbeat lost (silent %.3f s, limit %g s), '
                           'faulting', silent, self._consumer[1])
            self._master_seen = None
            self._note_fault('master heartbeat lost', now, silent, self._consumer[1])
            self._enter_fault(EMCY_HEARTBEAT, ERR_COMMUNICATION)
        elif self.state == 'OPERATION ENABLED' and self._rpdo_deadline and \
                self._last_rpdo is not None and now - self._last_rpdo > self._rpdo_deadline:
            silent = now - self._last_rpdo
            logger.warning('emulated drive: no command for %.3f s (RPDO deadline %g s), '
                           'faulting', silent, self._rpdo_deadline)
            self._note_fault('RPDO deadline', now, silent, self._rpdo_deadline)
            self._enter_fault(EMCY_RPDO_TIMEOUT, ERR_COMMUNICATION)
        elif self.state == 'OPERATION ENABLED' and self._sync_used and self.config.sync_timeout \
                and self._last_sync is not None \
                and now - self._last_sync > self.config.sync_timeout:
            silent = now - self._last_sync
            logger.warning('emulated drive: no SYNC for %.3f s (sync loss, limit %g s), '
                           'faulting', silent, self.config.sync_timeout)
            self._last_sync = None
            self._note_fault('sync loss', now, silent, self.config.sync_timeout)
            self._enter_fault(EMCY_SYNC_LOSS, ERR_COMMUNICATION)
