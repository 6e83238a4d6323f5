"""The CiA 402 master's configure: find the drive and set it up over SDO, nothing left to the
drive's defaults.

1. find the drive: its heartbeat, or an SDO reply to 0x1000 (device type, must be profile 402);
2. NMT pre-operational, then via SDO: the drive's heartbeat producer 0x1017, the drive's
   heartbeat consumer 0x1016:01 watching the master (so the drive faults and stops by itself if
   the master dies; skipped with a warning if the drive refuses), and all PDOs:

   * RPDO1 (0x200 + id): controlword 0x6040 + the voltage command object (configurable index,
     subindex, type, counts per volt), with the RPDO event timer 0x1400:05 as the drive's
     command deadline (CiA 301 v4.2 deadline monitoring);
   * ``drive.feedback_mode: sync`` (the default): the SYNC COB-ID 0x1005; RPDO1 synchronous
     (transmission type 1: the drive applies it at the next SYNC); TPDO1 (0x180 + id):
     position + velocity, type ``tpdo1_sync_every``; TPDO2 (0x280 + id): statusword + current,
     type ``tpdo2_sync_every`` (where position + velocity do not fit in 8 bytes, the event
     layout below with these synchronous types);
   * ``event``: RPDO1 event-driven; TPDO1: statusword 0x6041 + position; TPDO2: velocity +
     current; all on the event timer ``tpdo_period``;
   * TPDO3 (0x380 + id): the load position object when the rig has one (same trigger as TPDO1);
   * every other PDO disabled;
3. start the master's heartbeat, NMT operational, wait for the first statusword.

``drive.command_mode: torque``: the cyclic synchronous torque mode is set up before the PDOs
(`torque_mode`).
"""
from __future__ import annotations

import logging
import struct
import time

import can
from canopen.nmt import COMMAND_TO_STATE, NMT_STATES
from canopen.profiles.p402 import State402
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from conveyor_ros.backend import BackendError, DriveNotFound
from conveyor_ros.drive.bus import PeriodicSender
from conveyor_ros.drive.cia402.cyclic import _Expected
from conveyor_ros.drive.cia402.dictionary import pdo_struct
from conveyor_ros.drive.cia402.state import NMT_PRE_OPERATIONAL, NMT_START, statusword_state
from conveyor_ros.drive.cia402.torque_mode import _TorqueSetupError

# the master's one logger, as before the split into modules
logger = logging.getLogger('conveyor_ros.drive.cia402.master')

#: NMT states as a heartbeat carries them (CiA 301)
NMT_OPERATIONAL_STATE, NMT_PRE_OPERATIONAL_STATE = 5, 127


class Cia402Configure:
    """`Cia402Protocol`'s configure (a mixin: the state is the protocol's, set in its
    ``__init__``): find the drive, its heartbeats, the torque mode, the PDOs, over SDO."""

    # find and configure ----------------------------------------------------------------------
    def _on_heartbeat(self, can_id, data, timestamp) -> None:
        """Every heartbeat of the drive: a boot-up (state 0) is counted, so that a drive that
        boots while being configured is configured again after its boot."""
        state = data[0] & 0x7F
        with self._lock:
            previous, self._heartbeat_state = self._heartbeat_state, state
            self._heartbeats += 1
            if state == 0:
                self._boots += 1
            self._status_update.notify_all()
        if previous is not None and previous != state:
            # the drive's own word on an NMT change, with its receive time: one this master did
            # not command (a boot, a reset, another master) is what a fault it causes needs
            names = {**NMT_STATES, 0: 'BOOT-UP'}
            commanded = self._nmt_commanded
            level = logging.WARNING if self._connected and state != commanded else logging.INFO
            logger.log(level, 'drive node %d heartbeat: NMT %s, was %s (this master last '
                       'commanded %s; received %.3f s ago)', self.config.node_id,
                       names.get(state, state), names.get(previous, previous),
                       names.get(commanded, 'nothing'), time.monotonic() - timestamp)

    def _command_nmt(self, code: int) -> None:
        """Send NMT ``code`` to the drive, and remember the state it commands (a heartbeat
        change to another state is the drive's own: `_on_heartbeat` warns of it)."""
        self._nmt_commanded = COMMAND_TO_STATE[code]
        self.node.nmt.send_command(code)

    def _confirm_operational(self, timeout: float) -> None:
        """After NMT start: wait for a heartbeat that says OPERATIONAL. A heartbeat in flight
        when the start went out (or one the drive's heartbeat thread sent late) still says
        PRE-OPERATIONAL, and canopen takes it as the state until the next one: enabled then,
        that read as a drive that rebooted. Only a drive that produces a heartbeat (0x1017,
        written above) can confirm; a boot-up meanwhile is left to `connect`."""
        with self._lock:
            seen = self._heartbeats
        self._wait_for(lambda: self._heartbeats != seen and self._heartbeat_state in (
            NMT_OPERATIONAL_STATE, 0), timeout)
        with self._lock:
            state, confirmed = self._heartbeat_state, self._heartbeats != seen
        if state == 0:
            return  # booted: connect configures again
        if not confirmed or state != NMT_OPERATIONAL_STATE:
            raise BackendError(
                f'drive node {self.config.node_id} on {self._where()} did not confirm NMT '
                f'OPERATIONAL within {timeout:.3g} s (its heartbeat says '
                f'{NMT_STATES.get(state, state) if confirmed else "nothing"})')

    def _find(self, timeout: float) -> None:
        cfg, node = self.config, self.node
        deadline = time.monotonic() + timeout
        found = False
        while time.monotonic() < deadline and not found:
            if node.nmt.timestamp is not None:
                found = True
                break
            try:
                node.sdo.upload(0x1000, 0)
                found = True
            except SdoAbortedError:
                found = True  # it answered, which is all we need to know here
            except (SdoCommunicationError, can.CanError):
                pass
        if not found:
            raise DriveNotFound(
                f'no CiA 402 drive found: node id {cfg.node_id} sent no heartbeat '
                f'(0x{0x700 + cfg.node_id:X}) and no SDO reply to 0x1000 on {self._where()} '
                f'within {timeout:g} s; check power, wiring, termination, bit rate and the '
                f"drive's node id")
        try:
            device_type = struct.unpack('<I', node.sdo.upload(0x1000, 0)[:4].ljust(4, b'\0'))[0]
        except (SdoAbortedError, SdoCommunicationError, can.CanError) as exc:
            raise BackendError(f'node {cfg.node_id} on {self._where()} did not report its device '
                               f'type (0x1000): {exc}') from exc
        if device_type & 0xFFFF != 402:
            raise BackendError(f'node {cfg.node_id} on {self._where()} is not a CiA 402 drive: '
                               f'device type 0x{device_type:08X} (profile {device_type & 0xFFFF})')

    def _sdo_write(self, index: int, subindex: int, fmt: str, value: int) -> None:
        self.node.sdo.download(index, subindex, struct.pack(fmt, value))

    def _configure_drive(self, timeout: float) -> None:
        cfg, nid = self.config, self.config.node_id
        self._check_pdo_sizes(*self.pdo_layout())  # a config error: before the drive is touched
        step = 'NMT pre-operational'
        try:
            self._command_nmt(NMT_PRE_OPERATIONAL)
            step = 'drive heartbeat 0x1017'
            self._sdo_write(0x1017, 0, '<H', max(1, round(cfg.drive_heartbeat_period * 1000)))
            self.start_master_heartbeat()
            step = 'drive heartbeat consumer 0x1016:01'
            try:
                self._sdo_write(0x1016, 1, '<I', (cfg.master_node_id << 16)
                                | max(1, round(cfg.master_heartbeat_timeout * 1000)))
                self.consumer_heartbeat_supported = True
            except SdoAbortedError as exc:
                # not every drive lets the master set this; then only the master watches
                self.consumer_heartbeat_supported = False
                logger.warning('node %d refused heartbeat consumer 0x1016:01 (%s): the drive '
                               'will not stop by itself if this master dies', nid, exc)
            if self._torque:  # before the PDOs: the mode and the scaling they carry
                step = 'cyclic synchronous torque'
                self._setup_torque_mode()
            step = 'PDO configuration'
            self._configure_pdos()
            step = 'NMT start'
            self._command_nmt(NMT_START)
        except _TorqueSetupError:
            # the drive stays as it was, disabled: it must not fault on this master's silence
            # once the configure fails (its consumer was armed above)
            self._release_consumer()
            raise  # already one line naming the object, the value and the parameter
        except (SdoAbortedError, SdoCommunicationError, can.CanError, BackendError) as exc:
            raise BackendError(f'configuring node {nid} on {self._where()} failed at {step}: '
                               f'{exc}') from exc
        with self._lock:
            seq = self._status_seq
        self._wait_status(seq, timeout)
        with self._lock:
            if self._status_seq == seq:
                raise BackendError(
                    f'node {nid} on {self._where()} was configured but sent no statusword '
                    f'(TPDO 0x{self._status_cob_id:X}) within {timeout:g} s')
        if self._sync:  # and the first position, which may come only every N-th SYNC
            self._wait_for(lambda: 'position' in self._raw, timeout)
        self._confirm_operational(timeout)
        # the drive starts disabled; command frames now carry the controlword
        self._controlword = State402.CW_DISABLE_VOLTAGE
        self.command_zero()

    def _drive_name(self) -> str:
        """'drive node 1 on interface X channel Y', for configure's one-line errors."""
        return f'drive node {self.config.node_id} on {self._where()}'

    def start_master_heartbeat(self) -> None:
        """Produce the master heartbeat (again, after `stop_master_heartbeat`)."""
        if self._heartbeat is None or not self._heartbeat.running:
            msg = can.Message(arbitration_id=0x700 + self.config.master_node_id,
                              is_extended_id=False, data=bytes([0x05]))  # OPERATIONAL
            self._heartbeat = PeriodicSender(self.bus, msg, self.config.master_heartbeat_period,
                                             name='cia402-master-heartbeat')

    def stop_master_heartbeat(self) -> None:
        """Stop producing the master heartbeat (what a dead master looks like to the drive)."""
        if self._heartbeat is not None:
            self._heartbeat.stop()

    def _release_consumer(self) -> None:
        """The drive's heartbeat consumer of this master off (best effort: a configure that
        fails must not leave a drive that faults when this master goes)."""
        if not self.consumer_heartbeat_supported:
            return
        try:
            self._sdo_write(0x1016, 1, '<I', 0)
        except (SdoAbortedError, SdoCommunicationError, can.CanError) as exc:
            logger.info('could not switch node %d\'s heartbeat consumer off: %s',
                        self.config.node_id, exc)

    # PDOs ------------------------------------------------------------------------------------
    def pdo_layout(self) -> tuple[dict, dict]:
        """(RPDO number -> [(index, subindex)], TPDO number -> [(index, subindex)]) of the
        mode: in sync mode position + velocity share TPDO1 where they fit in 8 bytes. Torque
        mode: the target torque in place of the voltage; the torque actual (where mapped)
        beside the current, and the mode display beside the statusword, so a drive leaving CST
        shows at the control rate, without SDO polling."""
        cfg, v = self.config, self._vars
        command = ((cfg.target_torque_index, cfg.target_torque_subindex) if self._torque
                   else (cfg.voltage_index, cfg.voltage_subindex))
        rpdos = {1: [(0x6040, 0), command]}
        position = (cfg.position_index, cfg.position_subindex)
        velocity = (cfg.velocity_index, cfg.velocity_subindex)
        current = (cfg.current_index, cfg.current_subindex)
        packed = self._sync and (len(v['position']) + len(v['velocity'])) <= 64
        if packed:
            tpdos = {1: [position, velocity], 2: [(0x6041, 0), current]}
        else:
            tpdos = {1: [(0x6041, 0), position], 2: [velocity, current]}
        if self._torque:
            if 'torque' in v:
                tpdos[2].append((cfg.torque_index, cfg.torque_subindex))
            status = next(n for n, objects in tpdos.items() if (0x6041, 0) in objects)
            tpdos[status].append((cfg.mode_display_index, cfg.mode_display_subindex))
        if 'load' in v:
            tpdos[3] = [(cfg.load_index, cfg.load_subindex)]
        return rpdos, tpdos

    def _check_pdo_sizes(self, rpdos: dict, tpdos: dict) -> None:
        """Every PDO fits in one CAN frame (8 bytes), or a one-line error naming its objects
        (torque mode adds objects, and a drive's wider data types may not fit)."""
        by_key = {(var.index, var.subindex): var for var in self._vars.values()}
        for kind, layout in (('RPDO', rpdos), ('TPDO', tpdos)):
            for number, objects in layout.items():
                # controlword and statusword: 16 bits (UNSIGNED16 in CiA 402)
                bits = [len(by_key[o]) if o in by_key else 16 for o in objects]
                if sum(bits) > 64:
                    named = ', '.join(f'0x{index:04X}:{subindex:02X} '
                                      f'({self._chosen_by(index, subindex)}, {size // 8} bytes)'
                                      for (index, subindex), size in zip(objects, bits))
                    raise BackendError(
                        f'{self._drive_name()}: {kind}{number} would carry {sum(bits) // 8} '
                        f'bytes, more than a CAN frame holds (8): {named}; choose smaller data '
                        f'types' + (' or drive.torque_index: 0' if self._torque else ''))

    def _configure_pdos(self) -> None:
        cfg, node = self.config, self.node
        rpdos, tpdos = self.pdo_layout()
        if self._sync:
            # SYNC consumer (bit 30 clear: the drive does not produce SYNC itself)
            self._sdo_write(0x1005, 0, '<I', cfg.sync_cob_id)
        every = {1: cfg.tpdo1_sync_every, 2: cfg.tpdo2_sync_every, 3: cfg.tpdo1_sync_every}
        for maps, wanted, timer in ((node.rpdo, rpdos, cfg.command_timeout),
                                    (node.tpdo, tpdos, cfg.tpdo_period)):
            for number, pdo_map in maps.map.items():
                pdo_map.clear()
                pdo_map.cob_id = pdo_map.predefined_cob_id or (pdo_map.com_record.od.index & 0x7FF)
                if not self._sync:
                    pdo_map.trans_type = 255  # event-driven (manufacturer specific): on timer
                elif maps is node.rpdo:
                    pdo_map.trans_type = 1  # synchronous: applied at the next SYNC
                else:
                    pdo_map.trans_type = every.get(number, 1)  # after every N-th SYNC
                pdo_map.enabled = number in wanted
                pdo_map.event_timer = None
                if number in wanted:
                    for index, subindex in wanted[number]:
                        if pdo_map.add_variable(index, subindex) is None:
                            raise BackendError(f'object 0x{index:04X}:{subindex:02X} '
                                               f'({self._chosen_by(index, subindex)}) is not '
                                               f'in the EDS {cfg.eds!r}')
                    # the RPDO deadline in both modes; the TPDO event timer in event mode only
                    if 5 in pdo_map.com_record.od and (maps is node.rpdo or not self._sync):
                        pdo_map.event_timer = round(timer * 1000)
                try:
                    pdo_map.save()
                except SdoAbortedError as exc:
                    # the drive refused the mapping: say which objects, and who chose them
                    kind = 'RPDO' if maps is node.rpdo else 'TPDO'
                    objects = wanted.get(number, [])
                    missing = [o for o in objects if self._missing_on_drive(*o)]
                    named = ', '.join(f'0x{index:04X}:{subindex:02X} '
                                      f'({self._chosen_by(index, subindex)})'
                                      for index, subindex in (missing or objects))
                    what = (f'object {named} does not exist on the drive' if missing else
                            f'the drive refused {kind}{number} mapping {named}')
                    raise BackendError(f'{what} (SDO abort {exc}); set the parameter to an '
                                       f"object the drive's EDS or manual lists") from exc
        self._expected.update({tpdo.cob_id: _Expected(len(tpdo.data), self._tpdo_check(tpdo))
                               for number, tpdo in node.tpdo.map.items() if number in tpdos})
        decoders = {}
        for number in tpdos:
            tpdo = node.tpdo.map[number]
            packer = pdo_struct(tpdo)
            if packer is None:
                tpdo.add_callback(self._on_tpdo)
            else:
                decoders[tpdo.cob_id] = (packer, tuple(
                    'statusword' if (var.index, var.subindex) == (0x6041, 0)
                    else self._keys.get((var.index, var.subindex), '') for var in tpdo))
        self._rpdo = node.rpdo.map[1]
        self._rpdo_packer, self._rpdo_cob_id = pdo_struct(self._rpdo), self._rpdo.cob_id
        with self._lock:
            self._tpdo_decoders = decoders
        self._status_cob_id = next(node.tpdo.map[n].cob_id for n, m in tpdos.items()
                                   if (0x6041, 0) in m)
        self.sync_periods = cfg.tpdo1_sync_every if self._sync else None

    def _missing_on_drive(self, index: int, subindex: int) -> bool:
        """The drive answers an SDO upload of the object with 'does not exist'."""
        try:
            self.node.sdo.upload(index, subindex)
        except SdoAbortedError as exc:
            return exc.code in (0x06020000, 0x06090011)  # object / subindex does not exist
        except (SdoCommunicationError, can.CanError):
            return False
        return False

    def _chosen_by(self, index: int, subindex: int) -> str:
        """Which parameter put object index:subindex into a PDO (or what it is)."""
        for name, (i, sub, _) in self.config.objects().items():
            if (i, sub) == (index, subindex):
                return f'drive.{name}_index / drive.{name}_subindex'
        return {0x6040: 'controlword', 0x6041: 'statusword'}.get(index, 'fixed')

    @staticmethod
    def _tpdo_check(tpdo):
        """A garbage check for TPDOs carrying the statusword: it must show a CiA 402 state."""
        for var in tpdo:
            if var.index == 0x6041:
                offset = var.offset // 8

                def check(data: bytes, offset=offset) -> bool:
                    word = int.from_bytes(data[offset:offset + 2], 'little')
                    return statusword_state(word) != 'UNKNOWN'
                return check
        return None
