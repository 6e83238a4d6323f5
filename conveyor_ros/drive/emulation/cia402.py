"""An emulated CiA 402 brushed-DC drive on a CAN bus, driving a simulated plant: a canopen
``LocalNode`` with the shared EDS. It uses the CiA 402 config, object-dictionary, network and
state modules, never the master. No ROS imports.

One object dictionary is behind SDO and PDO access, as in a real drive: the live objects
(statusword, controlword, error code and register, the mode of operation, the voltage and
torque commands and the actual values) are read through the LocalNode's SDO read callback,
which the TPDOs use too, and every write, by SDO or by RPDO, goes through its write callback.

Two modes of operation (0x6060 / 0x6061, advertised in 0x6502): the voltage mode (-1,
manufacturer specific, the power-up mode), where the power stage applies the vendor voltage
command (0x2000), and cyclic synchronous torque (CST, 10), where a current loop turns the
target torque 0x6071 into the armature voltage. What the drive does on mode changes and NMT
transitions, and its scaling, is described in docs/drive-setup.md ("The emulated drive's
object dictionary").
"""
from __future__ import annotations

import collections
import logging
import math
import struct
import threading
import time

import can
import canopen
from canopen.sdo.exceptions import SdoAbortedError

from conveyor_ros.drive.bus import BusConfig
from conveyor_ros.drive.cia402.config import Cia402Config
from conveyor_ros.drive.cia402.dictionary import (
    CountCodec,
    encode_count,
    load_dictionary,
    pdo_struct,
)
from conveyor_ros.drive.cia402.network import BusNetwork
from conveyor_ros.drive.cia402.state import (
    CW_FAULT_RESET,
    FAULT_STATES,
    MODE_CST,
    MODE_VOLTAGE,
    STATUSWORDS,
    SW_REMOTE,
    TRANSITIONS,
    controlword_command,
)
from conveyor_ros.drive.emulation.base import DriveEmulator
from conveyor_ros.plant.armature import CurrentLoop

logger = logging.getLogger(__name__)


class _SdoServerErrors(logging.Filter):
    """canopen's SDO server catches every exception a malformed request raises (a segment
    outside a transfer, ...), answers with an abort, as a drive should, and logs a traceback or an
    error line, which a drive would not. While an emulator hands a frame to canopen, such a
    record becomes one count in that emulator's `malformed` (logged throttled, one line per
    kind) instead."""

    _local = threading.local()
    _installed = False
    _install_lock = threading.Lock()

    def filter(self, record: logging.LogRecord) -> bool:
        emulator = getattr(self._local, 'emulator', None)
        if emulator is None or record.levelno < logging.WARNING:
            return True
        if record.exc_info:
            exc = record.exc_info[1]
            kind, detail = type(exc).__name__, f'{type(exc).__name__}: {exc}'
        else:  # e.g. 'Block download is not supported'
            kind = detail = record.getMessage()
        emulator._note_malformed(f'SDO request ({kind})', f'{detail}; answered with an abort')
        return False

    @classmethod
    def catching(cls, emulator):
        with cls._install_lock:
            if not cls._installed:
                logging.getLogger('canopen.sdo.server').addFilter(cls())
                cls._installed = True
        return _Catching(cls._local, emulator)


class _Catching:
    """Context manager: records of canopen's SDO server on this thread go to ``emulator``."""

    def __init__(self, local, emulator):
        self._local, self._emulator = local, emulator

    def __enter__(self):
        self._previous = getattr(self._local, 'emulator', None)
        self._local.emulator = self._emulator

    def __exit__(self, *exc):
        self._local.emulator = self._previous
        return False


EMCY_CURRENT = 0x2310  # continuous over-current
EMCY_HEARTBEAT = 0x8130  # life guard / heartbeat error
EMCY_RPDO_TIMEOUT = 0x8250
EMCY_SYNC_LOSS = 0x8100  # communication, generic: SYNC silent longer than sync_timeout
#: transmission types of synchronous PDOs (CiA 301): 0 acyclic, 1..240 every N-th SYNC
SYNC_TYPES = range(0, 241)
ERR_GENERIC, ERR_CURRENT, ERR_COMMUNICATION = 0x01, 0x02, 0x10
#: SDO abort: "data cannot be transferred or stored to the application because of the present
#: device state" (CiA 301)
ABORT_DEVICE_STATE = 0x08000022
ABORT_NO_OBJECT = 0x06020000  # object does not exist in the object dictionary
ABORT_NOT_MAPPABLE = 0x06040041  # object cannot be mapped to the PDO
ABORT_VALUE_RANGE = 0x06090030  # value range of parameter exceeded (an unsupported mode)
#: the modes of operation this drive has (0x6502 advertises them: bit 16 and bit 9)
MODES = (MODE_VOLTAGE, MODE_CST)
#: objects of the torque mode (CiA 402): target torque, max torque, rated torque, torque actual
TARGET_TORQUE, MAX_TORQUE, RATED_TORQUE, TORQUE_ACTUAL = 0x6071, 0x6072, 0x6076, 0x6077
MODES_OF_OPERATION, MODES_DISPLAY = 0x6060, 0x6061
SUPPORTED_MODES = 0x6502
#: the configured objects this drive computes from the plant (`_counts`); the torque mode's
#: objects are its own fixed ones above
_COUNTED = ('voltage', 'position', 'velocity', 'current', 'load')
SUPPLY_VOLTAGE = 24.0  # V, the power stage's supply: the current loop's voltage limit
#: CiA 301 communication profile area: what an NMT reset communication restores
COMMUNICATION_AREA = range(0x1000, 0x2000)
#: states a controlword may not command outside NMT OPERATIONAL (the power stage is off there)
_SWITCHED_ON_STATES = ('READY TO SWITCH ON', 'SWITCHED ON', 'OPERATION ENABLED',
                       'QUICK STOP ACTIVE')


class Cia402DriveEmulator(DriveEmulator):
    """A CiA 402 brushed-DC drive: canopen LocalNode with the shared EDS.

    Real state machine, commanded by the controlword over SDO or RPDO; heartbeat producer
    (0x1017); heartbeat consumer of the master (0x1016:01) that faults and stops the motor on
    loss; RPDO deadline (0x1400:05) likewise; EMCY on every fault; TPDOs as mapped by the master;
    the voltage command object written by SDO or RPDO; one object dictionary behind both.

    Modes of operation 0x6060 (by SDO or RPDO; 0x6061 shows the mode in effect): -1, the
    voltage mode, at power-up: the power stage applies the voltage command; 10, CST: a
    `CurrentLoop` (bandwidth ``config.current_loop_bandwidth``, voltage limit
    ``supply_voltage``) drives the armature current to target torque 0x6071 / K_m (the
    plant's torque constant), 0x6071 and the torque actual 0x6077 in per mille of the rated
    torque 0x6076, limited by the max torque 0x6072. A mode change takes effect at once in any
    state, both commands at 0; a mode the drive lacks is refused (SDO abort 0x06090030).

    Synchronous PDOs (transmission type 0..240) as CiA 301 has them: a synchronous RPDO is held
    and applied at the next SYNC (COB-ID 0x1005), a TPDO of type N is sampled and sent right
    after every N-th SYNC. While such PDOs are in use and the drive is enabled, SYNC silent
    longer than ``config.sync_timeout`` is a sync loss: 0 V, FAULT, EMCY 0x8100.

    Drives of other makes, for the master's bad-input tests (all off by default):
    ``supported_modes`` is what 0x6502 reads (e.g. 0x00010000: no CST bit; the drive still has
    both modes); ``mode_confirms=False``: a written 0x6060 is stored but never takes effect, so
    0x6061 keeps the mode in effect; ``rated_torque`` (N m) is what 0x6076 reads (e.g. 0: a drive
    that does not know its motor) and scales 0x6071 and 0x6077. `change_mode` is the drive
    leaving a mode by itself.
    """

    def __init__(self, plant, bus_config: BusConfig, config: Cia402Config | None = None,
                 supply_voltage: float = SUPPLY_VOLTAGE, supported_modes: int | None = None,
                 mode_confirms: bool = True, rated_torque: float | None = None):
        self.config = config = config or Cia402Config()
        self._supported_modes = supported_modes
        self._mode_confirms = mode_confirms
        self._rated_torque_override = rated_torque
        params = plant.params  # the motor the drive is tuned for: R, L, K_m of Table 1
        self._loop = CurrentLoop(params.resistance, params.inductance,
                                 config.current_loop_bandwidth, supply_voltage)
        self._torque_constant = params.torque_constant
        nid = config.node_id
        filters = [{'can_id': cob, 'can_mask': 0x7FF, 'extended': False}
                   for cob in (0x000, 0x600 + nid, 0x200 + nid, 0x300 + nid, 0x400 + nid,
                               0x500 + nid, 0x700 + config.master_node_id,
                               config.sync_cob_id)]
        super().__init__(plant, bus_config, filters, 'cia402')
        # the objects this drive computes, where the config puts them; the voltage object
        # whatever the master's command mode (a master in either mode finds it where the
        # config says); the torque mode's objects only as its EDS has them, never added
        objects = {name: entry for name, entry in config.objects().items() if name in _COUNTED}
        objects['voltage'] = (config.voltage_index, config.voltage_subindex,
                              config.voltage_data_type)
        dictionary, _objects = load_dictionary(config, objects)  # EdsError: one line
        self._keys = {(index, sub): name for name, (index, sub, _) in objects.items()}
        self.network = BusNetwork(self.bus)
        self.node = canopen.LocalNode(nid, dictionary)
        self.network.add_node(self.node)
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        self.network.subscribe(0x000, self._on_nmt)  # after the NMT slave's own handler
        self.network.subscribe(0x700 + config.master_node_id, self._on_master_heartbeat)
        self.network.subscribe(config.sync_cob_id, self._on_sync)
        self.state = 'NOT READY TO SWITCH ON'
        self._controlword = 0
        self._command_volts = 0.0
        self._mode = MODE_VOLTAGE  # 0x6061, the mode in effect: a change takes effect at once
        self._requested_mode = MODE_VOLTAGE  # 0x6060 as written (the same unless mode_confirms)
        self._target_torque = 0  # 0x6071, per mille of the rated torque
        self._max_torque = 0  # 0x6072, per mille of the rated torque
        self._rated_torque = 0.0  # N m, 0x6076
        self._loop_volts = 0.0  # what the current loop applies (CST)
        self._fault_persistent = False
        self._fault_code = 0
        self._error_register = 0
        self._consumer: tuple[int, float] | None = None  # (master node id, timeout s)
        self._master_seen: float | None = None
        self._last_rpdo: float | None = None
        self._rpdo_deadline = 0.0
        self._tpdos: list = []  # (pdo map, period s)
        self._tpdo_sent: dict[int, float] = {}
        self._pdo_dirty = True
        self._heartbeat_time_ms = 0
        self.last_controlword: int | None = None
        self._sync_rpdo: list[tuple[int, int, bytes]] | None = None  # held until the next SYNC
        self._sync_tpdos: list = []  # (pdo map, every N-th SYNC)
        #: TPDO -> (struct, one reader of each mapped object): sampled without canopen's
        #: per-variable machinery (TPDOs mapping other objects go through `_sample`)
        self._tpdo_samplers: dict = {}
        self._rpdo_lengths: dict[int, int] = {}  # COB-ID -> bytes mapped, enabled RPDOs
        self._sync_used = False
        self._sync_count = 0
        self._last_sync: float | None = None
        #: one record per SYNC received (tests and tools watch): its receive time, whether a
        #: command was applied at it (and the volts and the target torque in per mille then),
        #: the actual values sampled right after it
        self.sync_log: collections.deque = collections.deque(maxlen=10000)
        #: the live objects at sub-index 0 that are no configured object: their readers
        self._live = {0x6041: self._statusword, 0x6040: lambda: self._controlword,
                      0x603F: lambda: self._fault_code, 0x1001: lambda: self._error_register,
                      MODES_OF_OPERATION: lambda: self._requested_mode,
                      MODES_DISPLAY: lambda: self._mode,
                      TARGET_TORQUE: lambda: self._target_torque,
                      TORQUE_ACTUAL: self._torque_actual}
        if supported_modes is not None:
            self._live[SUPPORTED_MODES] = lambda: self._supported_modes
        if rated_torque is not None:
            self._live[RATED_TORQUE] = lambda: round(self._rated_torque * 1000.0)  # mN m
        self._load_parameters()

    def _stored(self, index: int, fallback):
        """An object's value in the data store, else in the EDS; ``fallback`` where the EDS
        lacks it (not the live value `_on_read` gives)."""
        try:
            obj = self.node.object_dictionary[index]
        except KeyError:
            return fallback
        raw = self.node.data_store.get(index, {}).get(0)
        if raw is not None:
            return obj.decode_raw(raw)
        value = obj.value if obj.value is not None else obj.default
        return fallback if value is None else value

    def _load_parameters(self) -> None:
        """The mode and the torque scaling from the object dictionary: at power-up and after
        a reset node (every object back to its EDS value)."""
        mode = self._stored(MODES_OF_OPERATION, MODE_VOLTAGE)
        self._mode = self._requested_mode = mode if mode in MODES else MODE_VOLTAGE
        self._max_torque = self._stored(MAX_TORQUE, 0)
        self._rated_torque = (self._stored(RATED_TORQUE, 0) / 1000.0  # mN m -> N m
                              if self._rated_torque_override is None
                              else self._rated_torque_override)
        self._zero_commands()

    # the object dictionary: live objects
    def _statusword(self) -> int:
        return STATUSWORDS[self.state] | SW_REMOTE

    def _counts(self, name: str) -> float:
        """The value of a configured object, in its counts: the command or an actual value."""
        cfg, plant = self.config, self.plant
        if name == 'voltage':
            return self._command_volts * cfg.voltage_counts_per_volt
        if name == 'position':
            return plant.motor_angle / (2 * math.pi) * cfg.position_counts_per_rev
        if name == 'velocity':
            return (plant.motor_velocity / (2 * math.pi) * cfg.velocity_counts_per_rev
                    * cfg.velocity_time_unit)
        if name == 'current':
            return plant.armature_current / cfg.current_amps_per_count
        return plant.load_position / cfg.load_metres_per_count  # 'load'

    def _torque_actual(self) -> int:
        """0x6077: K_m i_a in per mille of the rated torque (INTEGER16)."""
        if not self._rated_torque:
            return 0
        value = self._torque_constant * self.plant.armature_current / self._rated_torque * 1e3
        return int(min(max(round(value), -0x8000), 0x7FFF))

    def _on_read(self, index, subindex, od):
        """SDO read callback (SDO uploads and the TPDOs): the live objects, None for the rest
        (canopen then answers from its data store or the EDS default)."""
        with self._lock:
            reader = self._live.get(index) if subindex == 0 else None
            if reader is not None:
                return reader()
            name = self._keys.get((index, subindex))
            if name is None:
                return None
            return encode_count(od, self._counts(name))

    # boot / NMT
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

    def _on_write(self, index, subindex, od, data) -> None:
        """SDO write callback, for SDO downloads and RPDOs alike. An SdoAbortedError refuses
        the write (canopen answers an SDO with the abort; nothing is stored)."""
        with self._lock:
            name = self._keys.get((index, subindex))
            if index == 0x6040 and subindex == 0:
                self._on_controlword(od.decode_raw(data))
            elif name == 'voltage':
                volts = od.decode_raw(data) / self.config.voltage_counts_per_volt
                self._command_volts = volts
                self._record_command(volts)
            elif index == MODES_OF_OPERATION and subindex == 0:
                self._set_mode(od.decode_raw(data))
            elif index == TARGET_TORQUE and subindex == 0:
                self._target_torque = od.decode_raw(data)
                self._record_torque_command(self._target_torque / 1e3 * self._rated_torque)
            elif index == MAX_TORQUE and subindex == 0:
                self._max_torque = od.decode_raw(data)
            elif index == 0x1016 and subindex == 1:
                value = struct.unpack('<I', bytes(data).ljust(4, b'\0'))[0]
                node, ms = (value >> 16) & 0x7F, value & 0xFFFF
                self._consumer = (node, ms / 1000.0) if ms and node else None
                self._master_seen = None  # armed by the next heartbeat (CiA 301)
            elif index == 0x1017:
                self._heartbeat_time_ms = struct.unpack('<H', bytes(data)[:2])[0]
            elif 0x1400 <= index <= 0x1BFF:
                if (0x1600 <= index <= 0x17FF or 0x1A00 <= index <= 0x1BFF) and subindex:
                    self._check_mapping(od.decode_raw(data))
                self._pdo_dirty = True

    def _check_mapping(self, entry: int) -> None:
        """A PDO mapping entry (index << 16 | subindex << 8 | bits) for an object this drive
        lacks, or cannot map, is refused as a drive refuses it (CiA 301 abort codes)."""
        index, subindex = entry >> 16, (entry >> 8) & 0xFF
        if not entry or index < 0x1000:  # 0: unused entry; below 0x1000: dummy mapping
            return
        dictionary = self.node.object_dictionary
        try:
            var = dictionary[index]
            if not isinstance(var, canopen.objectdictionary.ODVariable):
                var = var[subindex]
        except KeyError:
            raise SdoAbortedError(ABORT_NO_OBJECT) from None
        if not var.pdo_mappable:
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)

    def _on_master_heartbeat(self, can_id, data, timestamp) -> None:
        with self._lock:
            self._master_seen = timestamp  # receive time, monotonic clock (`_handle`)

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

    # RPDO: controlword and voltage
    def _handle(self, msg: can.Message, stamp: float | None = None) -> bool:
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            return False
        cob_id = msg.arbitration_id
        if cob_id not in self.network.subscribers:
            return False
        # frames canopen's handlers would choke on (struct errors, SDO server tracebacks):
        # a real drive ignores them, so the emulator counts them instead
        expected = self._rpdo_lengths.get(cob_id)
        if expected is not None and len(msg.data) != expected:
            self._note_malformed('RPDO length', f'0x{cob_id:03X} with {len(msg.data)} bytes, '
                                 f'{expected} mapped')
            return False
        if cob_id == 0x000 and len(msg.data) != 2:
            self._note_malformed('NMT length', f'NMT command with {len(msg.data)} bytes, not 2')
            return False
        if cob_id == 0x600 + self.config.node_id:
            if len(msg.data) != 8:
                self._note_malformed('SDO length', f'SDO request with {len(msg.data)} bytes, '
                                     f'not 8')
                return False
            if self.node.nmt.state == 'STOPPED':
                return True  # CiA 301: a stopped node serves NMT and heartbeat only
        if cob_id == 0x700 + self.config.master_node_id and len(msg.data) != 1:
            self._note_malformed('heartbeat length', f'master heartbeat with {len(msg.data)} '
                                 f'bytes, not 1')
            return False
        with _SdoServerErrors.catching(self):
            try:
                self.network.notify(cob_id, bytearray(msg.data),
                                    time.monotonic() if stamp is None else stamp)
            except Exception as exc:  # noqa: BLE001 - one bad frame must not cost the drive
                self._note_malformed(f'{type(exc).__name__} in canopen',
                                     f'0x{cob_id:03X} {bytes(msg.data).hex()}: {exc}')
                return False
        return True

    def _set_mode(self, mode: int, confirm: bool | None = None) -> None:
        """0x6060 written: a mode this drive has takes effect at once, in any state, with
        both commands at 0 (enabled, the power stage applies 0 V, or holds 0 torque, until
        the master commands in the new mode); any other is refused. Without ``confirm``
        (``mode_confirms``) it is only stored."""
        if mode not in MODES:
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        self._requested_mode = mode
        if not (self._mode_confirms if confirm is None else confirm):
            return
        if mode != self._mode:
            self._mode = mode
            self._zero_commands()
            self.applied_voltage = self._voltage()

    def change_mode(self, mode: int) -> None:
        """The drive changes its mode of operation by itself (a local panel, its own reaction
        to an event): 0x6060 and 0x6061 show ``mode``, both commands at 0, as `_set_mode`."""
        with self._lock:
            self._set_mode(mode, confirm=True)

    def _zero_commands(self) -> None:
        """Both modes' commands to 0 and the current loop reset (an exit from OPERATION
        ENABLED, a fault, a mode change)."""
        self._command_volts = 0.0
        self._target_torque = 0
        self._loop.reset()
        self._loop_volts = 0.0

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

    def _write_objects(self, writes) -> None:
        for index, subindex, data in writes:
            try:
                self.node.set_data(index, subindex, data)
            except SdoAbortedError:
                pass  # refused (no answer to a PDO); the other objects still count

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
        """The synchronous TPDOs sampled at this SYNC, right after it (outside the lock)."""
        for frame in due:
            self._transmit(frame)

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

    # faults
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

    def state_name(self) -> str:
        return self.state

    # plant loop
    def _enabled(self) -> bool:
        return self.state == 'OPERATION ENABLED' and self.node.nmt.state == 'OPERATIONAL'

    def _voltage(self) -> float:
        if not self._enabled():
            return 0.0
        return self._loop_volts if self._mode == MODE_CST else self._command_volts

    def _power_stage(self, duration: float) -> float:
        """CST: the current loop's voltage for the next ``duration`` s, for the target torque
        (limited by 0x6072) over K_m, from the armature current the plant has now."""
        if self._mode != MODE_CST:
            return self._voltage()
        if not self._enabled():
            self._loop.reset()
            self._loop_volts = 0.0
            return 0.0
        limit = self._max_torque
        torque = min(max(self._target_torque, -limit), limit) / 1e3 * self._rated_torque
        self._loop_volts = self._loop.update(torque / self._torque_constant,
                                             self.plant.armature_current, duration)
        return self._loop_volts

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

    def _send_status(self, sim_time: float) -> None:
        if self.node.nmt.state != 'OPERATIONAL' or not self._tpdos:
            return
        for pdo_map, period in self._tpdos:
            last = self._tpdo_sent.get(pdo_map.cob_id)
            if last is not None and sim_time - last < period - 1e-9:
                continue
            self._tpdo_sent[pdo_map.cob_id] = sim_time
            self._transmit(self._sampled(pdo_map))

    # frames for injection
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
