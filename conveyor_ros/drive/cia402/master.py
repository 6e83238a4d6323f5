"""A CANopen CiA 402 drive through the ``canopen`` library, on a `DriveBus`: `Cia402Protocol`,
the master side, composed of one mixin a concern:

* `configure.Cia402Configure` - find the drive and set it up over SDO: heartbeats, the PDO
  mapping, NMT;
* `torque_mode.Cia402TorqueMode` - configure's cyclic synchronous torque part: the mode's checks
  and the torque and current scaling, over SDO;
* `state_machine.Cia402StateMachine` - enable, disable, quick stop, recover (fault reset),
  driven by the controlword and awaited in the statusword;
* `cyclic.Cia402Cyclic` - the cyclic exchange: the command RPDO and its SYNC, the keeper
  thread, the TPDOs decoded into feedback;
* `supervision.Cia402Supervision` - the drive's faults (heartbeat, NMT state, EMCY, CiA 402
  state, mode display) and diagnostics.

The canopen ``Network`` is fed by `DriveBus`'s receive thread (``Network.notify``) and sends
through `DriveBus.send`, so canopen never starts its own ``can.Notifier``. No ROS imports.
"""
from __future__ import annotations

import logging
import math
import struct
import threading

import can
import canopen
from canopen.profiles.p402 import State402
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from conveyor_ros.backend import BackendError
from conveyor_ros.drive.bus import DriveBus, PeriodicSender
from conveyor_ros.drive.cia402.config import Cia402Config
from conveyor_ros.drive.cia402.configure import (
    NMT_OPERATIONAL_STATE,
    NMT_PRE_OPERATIONAL_STATE,
    Cia402Configure,
)
from conveyor_ros.drive.cia402.cyclic import Cia402Cyclic, _Expected, _heartbeat_ok
from conveyor_ros.drive.cia402.dictionary import CountCodec, load_dictionary
from conveyor_ros.drive.cia402.network import BusNetwork
from conveyor_ros.drive.cia402.state import NMT_PRE_OPERATIONAL
from conveyor_ros.drive.cia402.state_machine import Cia402StateMachine
from conveyor_ros.drive.cia402.supervision import Cia402Supervision
from conveyor_ros.drive.cia402.torque_mode import ABORT_NO_OBJECT, OBJECT_NAMES, Cia402TorqueMode
from conveyor_ros.drive.protocol import DriveFeedback, DriveProtocol

# the names this module had before the split into mixins, importable from here still
__all__ = ['ABORT_NO_OBJECT', 'NMT_OPERATIONAL_STATE', 'NMT_PRE_OPERATIONAL_STATE',
           'OBJECT_NAMES', 'Cia402Protocol']

logger = logging.getLogger(__name__)


class Cia402Protocol(Cia402Configure, Cia402TorqueMode, Cia402StateMachine, Cia402Cyclic,
                     Cia402Supervision, DriveProtocol):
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
        self._nmt_commanded: int | None = None  # the NMT state this master last commanded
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
                self._command_nmt(NMT_PRE_OPERATIONAL)
            except (SdoAbortedError, SdoCommunicationError, can.CanError) as exc:
                logger.info('could not release node %d cleanly: %s', self.config.node_id, exc)
        self.stop_master_heartbeat()
        self._connected = False
