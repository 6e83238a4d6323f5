"""A CANopen CiA 402 drive through the ``canopen`` library, on a `DriveBus`.

What the master does at connect (nothing is left to the drive's defaults):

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

``drive.command_mode: torque`` (cyclic synchronous torque, CiA 402 mode 10), before the PDOs,
over SDO: the supported drive modes 0x6502 must have bit 9 (where the drive has the object);
the rated torque 0x6076, the max torque 0x6072 and the rated current 0x6075 for the scaling
(unless ``drive.rated_torque`` / ``max_torque`` / ``rated_current`` give them; max_torque is
then written to the drive); 0x6060 = 10, and 0x6061 must show 10 within ``state_timeout``.
RPDO1 then carries the target torque 0x6071 in place of the voltage (per mille of the rated
torque), TPDO2 the torque actual 0x6077 beside the current, and the statusword's TPDO the mode
display 0x6061: a drive that leaves CST is a fault (`faults`) at the control rate. Every index,
subindex and data type is a ``drive.*`` parameter. The zero command (the keeper's, every way
out's) is then 0 torque.

In sync mode every command frame is followed by one SYNC (`command_voltage` or `command_torque`:
RPDO, then SYNC),
so the SYNC rate is the control rate and the feedback of each period is sampled at its SYNC.

The CiA 402 state machine (controlword / statusword, transition tables from
``canopen.profiles.p402.State402``) is driven through RPDO1, so every command frame also carries
the controlword: one frame per period does both "0 V" and "disable". The canopen ``Network`` is
fed by `DriveBus`'s receive thread (``Network.notify``) and sends through `DriveBus.send`, so
canopen never starts its own ``can.Notifier``. No ROS imports.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import struct
import threading
import time
import typing

import can
import canopen
from canopen.emcy import EmcyError
from canopen.nmt import NMT_STATES
from canopen.profiles.p402 import State402
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from conveyor_ros.drive.bus import DriveBus, PeriodicSender
from conveyor_ros.drive.cia402.config import Cia402Config
from conveyor_ros.drive.cia402.dictionary import (
    CountCodec,
    load_dictionary,
    pdo_struct,
    struct_format,
)
from conveyor_ros.drive.cia402.network import BusNetwork
from conveyor_ros.drive.cia402.state import (
    CW_FAULT_RESET,
    EMCY_ERROR_RESET_MASK,
    FAULT_STATES,
    MODE_CST,
    NMT_PRE_OPERATIONAL,
    NMT_START,
    OFF_STATES,
    SUPPORTED_CST,
    statusword_state,
)
from conveyor_ros.drive.protocol import DriveFeedback, DriveProtocol
from conveyor_ros.hardware import BackendError, DriveNotFound

logger = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class _Expected:
    """What a frame with one COB-ID must look like to be accepted."""

    length: int
    check: typing.Callable[[bytes], bool] | None = None


#: NMT states as a heartbeat carries them (CiA 301)
NMT_OPERATIONAL_STATE, NMT_PRE_OPERATIONAL_STATE = 5, 127
#: SDO aborts that mean the drive has no such object (CiA 301): object, sub-index
ABORT_NO_OBJECT = (0x06020000, 0x06090011)
#: the CiA 402 names of the torque mode's objects, for operator messages
OBJECT_NAMES = {'supported_modes': 'supported drive modes', 'mode': 'modes of operation',
                'mode_display': 'modes of operation display', 'rated_torque': 'motor rated torque',
                'max_torque': 'max torque', 'rated_current': 'motor rated current',
                'target_torque': 'target torque', 'torque': 'torque actual'}


class _TorqueSetupError(BackendError):
    """A torque-mode setup step failed; the message already names the object, the value and the
    parameter (not wrapped in 'configuring ... failed at')."""


def _heartbeat_ok(data: bytes) -> bool:
    return (data[0] & 0x7F) in NMT_STATES


class Cia402Protocol(DriveProtocol):
    """Master side of a CiA 402 drive."""

    name = 'cia402'
    config: Cia402Config
    #: SYNC period while waiting for a state change outside the control loop (s)
    STATE_SYNC_PERIOD = 0.002
    #: configure again after a boot-up seen while configuring, at most this many times in all
    CONFIGURE_ATTEMPTS = 3

    def __init__(self, config: Cia402Config):
        super().__init__(config)
        self._lock = threading.RLock()
        self._status_update = threading.Condition(self._lock)
        self._od, self._vars = load_dictionary(config)
        self.network: BusNetwork | None = None
        self.node: canopen.RemoteNode | None = None
        self._heartbeat: PeriodicSender | None = None
        self._expected: dict[int, _Expected] = {}
        self._keys: dict[tuple[int, int], str] = {
            (index, sub): name for name, (index, sub, _) in config.objects().items()}
        self._raw: dict[str, float] = {}
        self._raw_time: dict[str, float] = {}
        self._statusword: int | None = None
        self._status_seq = 0
        self._controlword = State402.CW_DISABLE_VOLTAGE
        self._enabled = False
        # the control loop has commanded since the drive was last enabled: until it has, the
        # keeper sends the 0 V command (and SYNC) for it (an enable or recover can take
        # seconds past OPERATION ENABLED on a slow machine before the loop's first command, and
        # the drive's RPDO deadline or sync loss would fault it)
        self._commanding = False
        self._enabled_confirmed = False
        self._emcy_faults: list[str] = []
        self._connected = False
        self._boots = 0  # boot-up messages of the drive received
        self._heartbeats = 0
        self._heartbeat_state: int | None = None  # NMT state of the drive's last heartbeat
        self.consumer_heartbeat_supported: bool | None = None
        self._sync = config.feedback_mode == 'sync'
        self._sync_msg = can.Message(arbitration_id=config.sync_cob_id, is_extended_id=False,
                                     data=b'')
        self._last_sync = -math.inf  # monotonic time of the last SYNC sent
        self._idle_sync: threading.Thread | None = None  # `_start_keeper`
        self._idle_stop = threading.Event()
        self._feed_lock = threading.Lock()  # the keeper's frame or the loop's, never both
        self._last_feed = -math.inf  # monotonic time of the last command frame sent
        #: SYNC periods between two position feedbacks in sync mode (None: event mode)
        self.sync_periods: int | None = None
        #: 'voltage' or 'torque' (drive.command_mode): what the command RPDO carries
        self.command_interface = config.command_mode
        self._torque = config.command_mode == 'torque'
        # the command object's codec and counts per unit (V, or N m: per mille of the rated
        # torque, known once it is read at configure unless drive.rated_torque gives it)
        command = 'target_torque' if self._torque else 'voltage'
        self._command_codec = CountCodec(self._vars[command])
        self._rated_torque = config.rated_torque  # N m, 0 until known
        self._max_torque: float | None = None  # N m, None: no limit but the data type's
        self._max_torque_permille: int | None = None
        self._command_scale = (config.voltage_counts_per_volt if not self._torque else
                               (1000.0 / config.rated_torque if config.rated_torque else 0.0))
        #: A per count of the current actual: per mille of the rated current where torque mode
        #: knows it (drive.rated_current or its object), else drive.current_amps_per_count
        self._amps_per_count = config.current_amps_per_count
        self._current_scaling = 'current_amps_per_count'
        self._rpdo_packer: struct.Struct | None = None  # RPDO1 (controlword, command)
        self._rpdo_cob_id = 0
        #: COB-ID -> (struct, names of its fields: 'statusword' or a configured object's):
        #: the TPDOs decoded in the receive thread without canopen's PDO machinery
        self._tpdo_decoders: dict[int, tuple[struct.Struct, tuple[str, ...]]] = {}
        self._feedback: DriveFeedback | None = None  # built from _raw once per new TPDO

    # frames ----------------------------------------------------------------------------------
    def filters(self) -> list[dict]:
        nid = self.config.node_id
        return [{'can_id': base + nid, 'can_mask': 0x7FF, 'extended': False}
                for base in (0x080, 0x180, 0x280, 0x380, 0x480, 0x580, 0x700)]

    def handle(self, msg: can.Message, stamp: float | None = None) -> bool:
        if msg.is_extended_id or msg.is_remote_frame or self.network is None:
            return False
        expected = self._expected.get(msg.arbitration_id)
        data = bytes(msg.data)
        if expected is None or len(data) != expected.length:
            return False
        if expected.check is not None and not expected.check(data):
            return False
        if stamp is None:
            stamp = time.monotonic()
        decoder = self._tpdo_decoders.get(msg.arbitration_id)
        if decoder is not None:  # feedback at the control rate: straight into _raw
            self._take_tpdo(decoder[1], decoder[0].unpack(data), stamp)
            return True
        # the receive time, on the monotonic clock: canopen keeps it as the heartbeat's and the
        # TPDO's timestamp, which the supervision compares with time.monotonic()
        self.network.notify(msg.arbitration_id, bytearray(data), stamp)
        return True

    def _take_tpdo(self, names: tuple[str, ...], values: tuple, stamp: float) -> None:
        with self._lock:
            raw, raw_time = self._raw, self._raw_time
            for name, value in zip(names, values):
                if name == 'statusword':
                    self._statusword = value
                    self._status_seq += 1
                else:
                    raw[name] = value
                    raw_time[name] = stamp
            self._feedback = None
            self._status_update.notify_all()

    def _on_tpdo(self, pdo_map) -> None:
        """A TPDO whose mapping `pdo_struct` cannot decode, through canopen."""
        now = pdo_map.timestamp if pdo_map.timestamp is not None else time.monotonic()
        with self._lock:
            for var in pdo_map:
                name = self._keys.get((var.index, var.subindex))
                if var.index == 0x6041 and var.subindex == 0:
                    self._statusword = int(var.raw)
                    self._status_seq += 1
                elif name is not None:
                    self._raw[name] = var.raw
                    self._raw_time[name] = now
            self._feedback = None
            self._status_update.notify_all()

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

    # connect ---------------------------------------------------------------------------------
    def connect(self, bus: DriveBus, timeout: float) -> None:
        self.bus = bus
        cfg = self.config
        nid = cfg.node_id
        with self._lock:  # nothing from an earlier connection counts
            self._raw.clear()
            self._raw_time.clear()
            self._feedback = None
            self._tpdo_decoders = {}
            self._statusword = None
            self._emcy_faults.clear()
            self._enabled = self._enabled_confirmed = False
            self._controlword = State402.CW_DISABLE_VOLTAGE
        network = BusNetwork(bus)
        node = canopen.RemoteNode(nid, self._od)
        network.add_node(node)
        node.emcy.add_callback(self._on_emcy)
        node.sdo.RESPONSE_TIMEOUT = cfg.sdo_timeout
        node.sdo.MAX_RETRIES = 3  # canopen counts the first attempt: two retries
        self._expected = {0x080 + nid: _Expected(8), 0x580 + nid: _Expected(8),
                          0x700 + nid: _Expected(1, _heartbeat_ok)}
        network.subscribe(0x700 + nid, self._on_heartbeat)  # beside canopen's own handler
        self.network, self.node = network, node
        for attempt in range(self.CONFIGURE_ATTEMPTS):
            # each attempt has the whole timeout to find and again to configure (as before
            # boots were counted): after a boot the drive needs its start again
            self._find(timeout)
            boots = self._boots  # from here on a boot-up resets what is being written
            try:
                self._configure_drive(timeout)
            except BackendError:
                if self._boots == boots or attempt == self.CONFIGURE_ATTEMPTS - 1:
                    raise
            if self._boots == boots:
                break
            # it booted while being configured (started with this master, or power-cycled):
            # its boot reset what was written, so wait for it to come up and start again
            logger.warning('drive node %d booted while being configured: configuring it '
                           'again after its boot', nid)
        else:
            raise BackendError(f'drive node {nid} on {self._where()} booted again while being '
                               f'configured, {self.CONFIGURE_ATTEMPTS} times: check its power')
        self._connected = True
        self._start_keeper()

    def _on_heartbeat(self, can_id, data, timestamp) -> None:
        """Every heartbeat of the drive: a boot-up (state 0) is counted, so that a drive that
        boots while being configured is configured again after its boot."""
        state = data[0] & 0x7F
        with self._lock:
            self._heartbeat_state = state
            self._heartbeats += 1
            if state == 0:
                self._boots += 1
            self._status_update.notify_all()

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
            names = {NMT_PRE_OPERATIONAL_STATE: 'PRE-OPERATIONAL', 4: 'STOPPED'}
            raise BackendError(
                f'drive node {self.config.node_id} on {self._where()} did not confirm NMT '
                f'OPERATIONAL within {timeout:.3g} s (its heartbeat says '
                f'{names.get(state, state) if confirmed else "nothing"})')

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
        cfg, node, nid = self.config, self.node, self.config.node_id
        self._check_pdo_sizes(*self.pdo_layout())  # a config error: before the drive is touched
        step = 'NMT pre-operational'
        try:
            node.nmt.send_command(NMT_PRE_OPERATIONAL)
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
            node.nmt.send_command(NMT_START)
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

    # torque mode (cyclic synchronous torque) ------------------------------------------------
    def _object_name(self, name: str) -> str:
        """'0x6502 supported drive modes' for a configured object (its index as configured)."""
        index = getattr(self.config, f'{name}_index')
        subindex = getattr(self.config, f'{name}_subindex')
        where = f'0x{index:04X}' + (f':{subindex:02X}' if subindex else '')
        return f'{where} {OBJECT_NAMES.get(name, name)}'

    def _drive_name(self) -> str:
        """'drive node 1 on interface X channel Y', for configure's one-line errors."""
        return f'drive node {self.config.node_id} on {self._where()}'

    def _read_object(self, name: str) -> int | float | None:
        """A configured object's value over SDO, in its data type; None where the drive has no
        such object (its SDO abort says so). Raises _TorqueSetupError naming it otherwise."""
        cfg = self.config
        fmt = struct_format(getattr(cfg, f'{name}_data_type'))
        size = struct.calcsize(fmt)
        try:
            data = self.node.sdo.upload(getattr(cfg, f'{name}_index'),
                                        getattr(cfg, f'{name}_subindex'))
        except SdoAbortedError as exc:
            if exc.code in ABORT_NO_OBJECT:
                return None
            raise _TorqueSetupError(f'{self._drive_name()} refused reading {self._object_name(name)} '
                                    f'(drive.{name}_index): SDO abort {exc}') from exc
        except (SdoCommunicationError, can.CanError) as exc:
            raise _TorqueSetupError(f'{self._drive_name()} did not answer reading '
                                    f'{self._object_name(name)} (drive.{name}_index): '
                                    f'{exc}') from exc
        return struct.unpack(fmt, bytes(data[:size]).ljust(size, b'\0'))[0]

    def _write_object(self, name: str, value: int) -> bool:
        """Write a configured object over SDO; False where the drive has no such object.
        Raises _TorqueSetupError naming it, the value and the parameter otherwise."""
        cfg = self.config
        data_type = getattr(cfg, f'{name}_data_type')
        try:
            data = struct.pack(struct_format(data_type), value)
        except struct.error:  # e.g. drive.max_torque beyond an INTEGER16 object's range
            raise _TorqueSetupError(f'{value} does not fit {self._object_name(name)} '
                                    f'({data_type}, drive.{name}_data_type)') from None
        try:
            self.node.sdo.download(getattr(cfg, f'{name}_index'),
                                   getattr(cfg, f'{name}_subindex'), data)
        except SdoAbortedError as exc:
            if exc.code in ABORT_NO_OBJECT:
                return False
            raise _TorqueSetupError(f'{self._drive_name()} refused {self._object_name(name)} = '
                                    f'{value} (drive.{name}_index): SDO abort {exc}') from exc
        except (SdoCommunicationError, can.CanError) as exc:
            raise _TorqueSetupError(f'{self._drive_name()} did not answer writing '
                                    f'{self._object_name(name)} = {value} '
                                    f'(drive.{name}_index): {exc}') from exc
        return True

    def _setup_torque_mode(self) -> None:
        """Torque mode at configure, over SDO, before the PDOs: CST advertised (where the drive
        has the supported drive modes object), the scaling (rated torque, max torque, rated
        current: parameters, else the drive's objects), then the mode 10 written and its
        display awaited (drive.state_timeout). Each failure is one line naming the object,
        its value and the parameter to set."""
        cfg, nid = self.config, self.config.node_id
        if cfg.supported_modes_index:
            modes = self._read_object('supported_modes')
            if modes is None:  # an optional object in CiA 402: nothing to check against
                logger.info('node %d has no %s: cyclic synchronous torque is not checked', nid,
                            self._object_name('supported_modes'))
            elif not int(modes) & SUPPORTED_CST:
                raise _TorqueSetupError(
                    f'{self._drive_name()} does not support cyclic synchronous torque: '
                    f"{self._object_name('supported_modes')} = 0x{int(modes):08X} lacks bit 9 "
                    f'(CST); set drive.command_mode: voltage')
        rated = cfg.rated_torque
        if not rated:
            raw = self._read_object('rated_torque')  # an index is there (check_fields)
            if not raw:
                name = self._object_name('rated_torque')
                what = f'has no {name}' if raw is None else f'reports {name} = {raw}'
                raise _TorqueSetupError(
                    f'{self._drive_name()} {what}: the target torque is per mille of it; set '
                    f"drive.rated_torque (N m, from the motor's data sheet)")
            rated = raw / 1000.0  # mN m
        limit = None  # per mille
        if cfg.max_torque:
            limit = cfg.max_torque
            # the drive enforces it too, so what a frame commands is what it applies
            if cfg.max_torque_index and not self._write_object('max_torque', limit):
                logger.info('node %d has no %s: drive.max_torque limits the commands only',
                            nid, self._object_name('max_torque'))
        elif cfg.max_torque_index:
            limit = self._read_object('max_torque')  # None: no limit of the drive's own
            if limit == 0:
                raise _TorqueSetupError(
                    f"{self._drive_name()} reports {self._object_name('max_torque')} = 0: it would "
                    f'apply no torque; set drive.max_torque (per mille of the rated torque)')
        amps, scaling = cfg.current_amps_per_count, 'drive.current_amps_per_count'
        if cfg.rated_current:
            amps, scaling = cfg.rated_current / 1000.0, 'drive.rated_current'
        elif cfg.rated_current_index:
            raw = self._read_object('rated_current')
            if raw == 0:
                raise _TorqueSetupError(
                    f"{self._drive_name()} reports {self._object_name('rated_current')} = 0: the "
                    f'current actual is per mille of it; set drive.rated_current (A), or '
                    f'drive.rated_current_index: 0 to scale by drive.current_amps_per_count')
            if raw is not None:
                amps, scaling = raw / 1e6, self._object_name('rated_current')  # mA, per mille
        if not self._write_object('mode', MODE_CST):
            raise _TorqueSetupError(f"{self._drive_name()} has no {self._object_name('mode')}: "
                                    f'set drive.mode_index, or drive.command_mode: voltage')
        # a drive takes the new mode in its own time: 0x6061 says when it is in effect
        deadline = time.monotonic() + cfg.state_timeout
        while True:
            shown = self._read_object('mode_display')
            if shown == MODE_CST:
                break
            if shown is None or time.monotonic() >= deadline:
                display = self._object_name('mode_display')
                raise _TorqueSetupError(
                    f'{self._drive_name()} has no {display}: set drive.mode_display_index'
                    if shown is None else
                    f'{self._drive_name()} did not confirm cyclic synchronous torque within '
                    f'{cfg.state_timeout:g} s (drive.state_timeout): {display} = {shown} '
                    f"after {self._object_name('mode')} = {MODE_CST}")
            time.sleep(0.01)
        with self._lock:
            self._rated_torque = rated
            self._command_scale = 1000.0 / rated
            self._max_torque_permille = limit
            self._max_torque = None if limit is None else limit * rated / 1000.0
            self._amps_per_count, self._current_scaling = amps, scaling

    def torque_limit(self) -> float:
        """Torque mode: the most torque a command frame asks for (N m): the max torque, else
        what the target torque's data type holds; inf in voltage mode or before configure."""
        if not self._torque or not self._command_scale:
            return math.inf
        if self._max_torque is not None:
            return self._max_torque
        codec = self._command_codec
        return math.inf if codec.real else min(-codec.lo, codec.hi) / self._command_scale

    def _mode_fault(self) -> str:
        """Torque mode: the mode display (beside the statusword) shows another mode than CST."""
        if not self._torque:
            return ''
        shown = self._raw.get('mode_display')
        if shown is None or shown == MODE_CST:
            return ''
        return (f'drive node {self.config.node_id} left cyclic synchronous torque: '
                f"{self._object_name('mode_display')} = {shown}, expected {MODE_CST}")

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

    # state machine ---------------------------------------------------------------------------
    @property
    def state(self) -> str:
        with self._lock:
            return statusword_state(self._statusword)

    @property
    def enabled(self) -> bool:
        return self._enabled

    def _send_command(self, value: float) -> float | None:
        """One command RPDO (the controlword and ``value``: V, or N m in torque mode, 0 while
        disabled), in sync mode with its SYNC; returns what it commands (after the max torque
        and the object's range), None if not sent."""
        if not self._command_scale:
            return None  # torque mode before the rated torque is known: nothing to scale by
        with self._lock:
            cw = self._controlword
            value = value if self._enabled else 0.0
            if self._max_torque is not None:  # the drive's own limit: say what it applies
                value = min(max(value, -self._max_torque), self._max_torque)
            counts = self._command_codec.encode(value * self._command_scale)
            if self._rpdo_packer is not None:
                data = self._rpdo_packer.pack(cw, counts)
            else:
                self._rpdo[0].raw = cw
                self._rpdo[1].raw = counts
                data = bytes(self._rpdo.data)
        self._last_feed = time.monotonic()
        ok = self.bus.send(can.Message(arbitration_id=self._rpdo_cob_id, is_extended_id=False,
                                       data=data))
        if self._sync and ok:
            # right after the command: the drive applies it and samples its feedback now
            ok = self._send_sync()
        return counts / self._command_scale if ok else None

    def _send_paced(self) -> None:
        """0 V with the current controlword, outside the control loop: in sync mode its SYNC
        no sooner than one `state_sync_period` after the last one."""
        if self._sync:
            time.sleep(self._sync_due_in(self.state_sync_period))
        self._send_command(0.0)

    def command_voltage(self, volts: float) -> float | None:
        if self._torque:
            # old paths stop the drive with 0 V: in torque mode that is 0 torque
            if volts == 0.0:
                return self.command_torque(0.0)
            raise BackendError(f'cia402 drive node {self.config.node_id} runs cyclic synchronous '
                               f'torque (drive.command_mode: torque): it takes a torque, not '
                               f'{volts:g} V')
        if self.network is None or self.bus is None:
            return None
        if not self._commanding:  # the loop takes over from the keeper: never both at once
            with self._feed_lock:
                self._commanding = True
        return self._send_command(volts)

    def command_torque(self, newton_metres: float) -> float | None:
        if not self._torque:
            return super().command_torque(newton_metres)
        if self.network is None or self.bus is None:
            return None
        if not math.isfinite(newton_metres):  # never a garbage command: stop instead
            newton_metres = 0.0
        if not self._commanding:  # the loop takes over from the keeper: never both at once
            with self._feed_lock:
                self._commanding = True
        return self._send_command(newton_metres)

    def _wait_status(self, seq: int, timeout: float) -> None:
        """Wait for a statusword newer than ``seq``."""
        self._wait_for(lambda: self._status_seq != seq, timeout)

    @property
    def state_sync_period(self) -> float:
        """Sync mode, outside the control loop (configure, enable, recover): the master's own
        SYNC period, the control period (`cycle_period`) or `STATE_SYNC_PERIOD` if shorter
        or unknown. Never faster than the cycle the drive is set up for: paced by the clock,
        not by the drive's answers (a SYNC per TPDO received, or per 2 ms without one, once
        flooded a drive slower than that: its backlog grew until it saw sync loss)."""
        return max(self.STATE_SYNC_PERIOD, self.cycle_period)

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

    def _sync_due_in(self, period: float, now: float | None = None) -> float:
        """Outside the control loop, the one rule for the master's own SYNC: seconds until
        one may go, ``period`` after the last SYNC anyone sent (0: now)."""
        return self._due_in(self._last_sync, period, now)

    @staticmethod
    def _due_in(last: float, period: float, now: float | None = None) -> float:
        now = time.monotonic() if now is None else now
        return max(0.0, last + period - now)

    def _send_sync(self) -> bool:
        self._last_sync = time.monotonic()
        return self.bus.send(self._sync_msg)

    @property
    def idle_sync_period(self) -> float:
        """Sync mode, while the drive is not enabled: the longest SYNC gap (s) before the
        master sends one by itself, a quarter of the shortest stale limit (stale_min_time)
        per position TPDO (every tpdo1_sync_every-th SYNC)."""
        return max(self.state_sync_period,
                   self.config.stale_min_time / (4 * self.config.tpdo1_sync_every))

    def _start_keeper(self) -> None:
        """The master's own frames while the control loop does not command the drive, on a
        thread (as real-time as the bus's):

        * drive enabled, the loop not commanding yet (from the enable to the loop's first
          command, also after a recover): the zero command (0 V, or 0 torque in torque mode), in
          sync mode with its SYNC, once per control period. On a loaded machine the loop's
          first period can come hundreds of milliseconds after the enable; until then the
          drive must see what the loop will send, or its RPDO deadline (and sync watchdog)
          trips.
        * sync mode, drive not enabled: feedback comes only after SYNC, and the loop sends SYNC
          only while it runs; configured but not active (a lifecycle node's inactive state,
          after a fault) the drive would fall silent, its feedback go stale and activate and
          recover refuse. So a SYNC whenever none went out for `idle_sync_period`.
        * the loop commands an enabled drive: nothing. A stalled loop must starve the drive
          (its RPDO deadline and sync loss stop the motor)."""
        if self._idle_sync is not None and self._idle_sync.is_alive():
            return
        self._idle_stop.clear()
        idle = self.idle_sync_period
        feed = self.cycle_period or self.STATE_SYNC_PERIOD
        bus = self.bus

        def run():
            bus.run_at_priority()
            while not self._idle_stop.wait(feed if self._enabled and not self._commanding
                                           else idle / 2):
                if self.bus is None:
                    continue
                with self._feed_lock:
                    if self._enabled and not self._commanding:
                        if not self._due_in(self._last_feed, feed):
                            self._send_command(0.0)
                    elif self._sync and not self._enabled and not self._sync_due_in(idle):
                        self._send_sync()
        self._idle_sync = threading.Thread(target=run, daemon=True, name='cia402-keeper')
        self._idle_sync.start()

    @property
    def _status_wait(self) -> float:
        """How long a statusword may take outside the control loop: three of its periods."""
        return max(3 * (self.config.tpdo_period if not self._sync else
                        self.state_sync_period * self.config.tpdo2_sync_every), 0.005)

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

    # supervision -----------------------------------------------------------------------------
    def _heartbeat_fault(self) -> str:
        if self.node is None:
            return ''
        stamp = self.node.nmt.timestamp
        age = math.inf if stamp is None else time.monotonic() - stamp
        if age > self.config.drive_heartbeat_timeout:
            return (f'drive heartbeat lost: node {self.config.node_id} silent for '
                    f'{age:.3g} s (limit {self.config.drive_heartbeat_timeout:g} s)')
        return ''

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

    def feedback(self) -> DriveFeedback | None:
        with self._lock:
            feedback = self._feedback
            if feedback is None and 'position' in self._raw:
                feedback = self._feedback = self._decode_feedback(self._raw, self._raw_time)
            return feedback

    def _decode_feedback(self, raw: dict, stamp: dict) -> DriveFeedback:
        cfg = self.config
        two_pi = 2.0 * math.pi
        load = raw.get('load')
        return DriveFeedback(
            time=stamp['position'],
            motor_angle=raw['position'] * two_pi / cfg.position_counts_per_rev,
            motor_velocity=raw.get('velocity', 0.0) * two_pi / (cfg.velocity_counts_per_rev
                                                                * cfg.velocity_time_unit),
            motor_current=raw.get('current', 0.0) * self._amps_per_count,
            load_position=None if load is None else load * cfg.load_metres_per_count,
            load_time=stamp.get('load'),
            motor_torque=(raw['torque'] * self._rated_torque / 1000.0 if 'torque' in raw
                          else None))

    @property
    def feedback_period(self) -> float:
        """Event mode: the TPDO event timer. Sync mode: the backend multiplies its control
        period by `sync_periods`; this is only the shortest it can be (one SYNC per 1 ms)."""
        if self.sync_periods:
            return 0.001 * self.sync_periods
        return self.config.tpdo_period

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

    def close(self) -> None:
        """Leave the drive quiet: consumer off (so it does not fault), pre-operational."""
        self._idle_stop.set()
        if self._idle_sync is not None and self._idle_sync is not threading.current_thread():
            self._idle_sync.join(timeout=2.0)
        self._idle_sync = None
        if self.node is not None and self._connected:
            try:
                self.node.sdo.RESPONSE_TIMEOUT, self.node.sdo.MAX_RETRIES = 0.1, 1
                if self.consumer_heartbeat_supported:
                    self._sdo_write(0x1016, 1, '<I', 0)
                self.node.nmt.send_command(NMT_PRE_OPERATIONAL)
            except (SdoAbortedError, SdoCommunicationError, can.CanError) as exc:
                logger.info('could not release node %d cleanly: %s', self.config.node_id, exc)
        self.stop_master_heartbeat()
        self._connected = False
