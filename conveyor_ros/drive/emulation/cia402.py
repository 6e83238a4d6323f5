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

`Cia402DriveEmulator` is composed of one mixin a concern, in sibling modules:

* `cia402_dictionary.Cia402Dictionary` - the object dictionary: live objects, the SDO read and
  write callbacks, mapping checks, the SDO server's errors;
* `cia402_state_machine.Cia402StateMachine` - NMT (boot, reset, pre-operational) and the
  CiA 402 state machine on the controlword;
* `cia402_power.Cia402PowerStage` - the modes of operation and the voltage the power stage
  applies: the voltage command, or the CST current loop;
* `cia402_pdo.Cia402PdoExchange` - the PDOs as mapped, SYNC, and the watchdogs (master
  heartbeat, RPDO deadline, sync loss);
* `cia402_faults.Cia402Faults` - the fault reaction (EMCY) and the fault reset; faults, EMCY,
  heartbeat loss and bad frames injected on demand.
"""
from __future__ import annotations

import collections
import threading
import time

import can
import canopen

from conveyor_ros.drive.bus import BusConfig
from conveyor_ros.drive.cia402.config import Cia402Config
from conveyor_ros.drive.cia402.dictionary import load_dictionary
from conveyor_ros.drive.cia402.network import BusNetwork
from conveyor_ros.drive.cia402.state import MODE_VOLTAGE
from conveyor_ros.drive.emulation.base import DriveEmulator
from conveyor_ros.drive.emulation.cia402_dictionary import (
    _COUNTED,
    ABORT_DEVICE_STATE,
    ABORT_NO_OBJECT,
    ABORT_NOT_MAPPABLE,
    ABORT_VALUE_RANGE,
    MAX_TORQUE,
    MODES,
    MODES_DISPLAY,
    MODES_OF_OPERATION,
    RATED_TORQUE,
    SUPPORTED_MODES,
    TARGET_TORQUE,
    TORQUE_ACTUAL,
    Cia402Dictionary,
    _SdoServerErrors,
)
from conveyor_ros.drive.emulation.cia402_faults import (
    EMCY_CURRENT,
    EMCY_HEARTBEAT,
    EMCY_RPDO_TIMEOUT,
    EMCY_SYNC_LOSS,
    ERR_COMMUNICATION,
    ERR_CURRENT,
    ERR_GENERIC,
    Cia402Faults,
)
from conveyor_ros.drive.emulation.cia402_pdo import SYNC_TYPES, Cia402PdoExchange
from conveyor_ros.drive.emulation.cia402_power import SUPPLY_VOLTAGE, Cia402PowerStage
from conveyor_ros.drive.emulation.cia402_state_machine import (
    COMMUNICATION_AREA,
    Cia402StateMachine,
)
from conveyor_ros.plant.armature import CurrentLoop

# importable from here as before the split into modules
__all__ = [
    'ABORT_DEVICE_STATE', 'ABORT_NO_OBJECT', 'ABORT_NOT_MAPPABLE', 'ABORT_VALUE_RANGE',
    'COMMUNICATION_AREA', 'EMCY_CURRENT', 'EMCY_HEARTBEAT', 'EMCY_RPDO_TIMEOUT', 'EMCY_SYNC_LOSS',
    'ERR_COMMUNICATION', 'ERR_CURRENT', 'ERR_GENERIC', 'MAX_TORQUE', 'MODES', 'MODES_DISPLAY',
    'MODES_OF_OPERATION', 'RATED_TORQUE', 'SUPPLY_VOLTAGE', 'SUPPORTED_MODES', 'SYNC_TYPES',
    'TARGET_TORQUE', 'TORQUE_ACTUAL', 'Cia402DriveEmulator',
]


def _serialize_heartbeat(nmt) -> None:
    """canopen's NmtSlave starts, updates and stops its heartbeat task from any thread without
    a lock: this drive's boot (PRE-OPERATIONAL) on its own thread and a master's SDO write of
    0x1017 on the receive thread can each start one at once. The task one of them replaced was
    then never stopped nor updated and went on sending the state it began with (a guest run:
    PRE-OPERATIONAL heartbeats between the OPERATIONAL ones, and the master faulted the
    drive). One lock over the three makes one task, carrying the current state."""
    lock = threading.RLock()
    for name in ('start_heartbeat', 'stop_heartbeat', 'update_heartbeat'):
        method = getattr(nmt, name)

        def locked(*args, _method=method, **kwargs):
            with lock:
                return _method(*args, **kwargs)
        setattr(nmt, name, locked)  # the instance's: canopen's own calls go through it too


class Cia402DriveEmulator(Cia402Dictionary, Cia402StateMachine, Cia402PowerStage,
                          Cia402PdoExchange, Cia402Faults, DriveEmulator):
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
        _serialize_heartbeat(self.node.nmt)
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

    # frames received -------------------------------------------------------------------------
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
