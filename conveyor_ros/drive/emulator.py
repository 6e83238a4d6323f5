"""Drive emulators: a CiA 402 drive and a VESC on a CAN bus, each driving a simulated plant.

Each emulator owns a `DriveBus` and a plant with the API of ``conveyor_ros.plant.simulation.Plant``
(``advance(voltage, duration)``, ``time``, ``motor_angle``, ``motor_velocity``,
``armature_current``, ``load_position``, ``load_velocity``, ``reset()``). It runs either in real
time (`start`: a thread stepping the plant each period) or by hand (`step`, for deterministic
tests). The emulators use the same config dataclasses as the master side, so both agree on
scaling, and the CiA 402 one loads the same EDS.

Fault injection hooks (for tests): stop heartbeat / status frames, EMCY, fault state, garbage /
wrong-length / unknown-id frames, error frames (bus-off, error passive); and for the driver side
`FaultInjector`, a bus factory whose buses can report a full transmit queue (ENOBUFS) or vanish
(ENODEV). Every emulator records the last command frame it received, decoded to volts.
No ROS imports.
"""
from __future__ import annotations

import abc
import collections
import dataclasses
import errno
import logging
import math
import struct
import threading
import time

import can
import canopen

from conveyor_ros.drive import vesc
from conveyor_ros.drive.bus import BusConfig, DriveBus, LogThrottle, make_error_frame
from conveyor_ros.drive.cia402 import (
    FAULT_STATES,
    BusNetwork,
    Cia402Config,
    encode_count,
    load_dictionary,
)
from conveyor_ros.drive.vesc import Packet, VescConfig

logger = logging.getLogger(__name__)


# plants ----------------------------------------------------------------------------------------
@dataclasses.dataclass
class DcMotorParams:
    """Stand-in plant parameters (SI): a DC motor with a rigidly coupled belt and load."""

    R: float = 2.0  # ohm, armature resistance
    L: float = 0.005  # H, armature inductance
    K_m: float = 0.05  # N m/A = V s/rad, torque / back-EMF constant
    J: float = 2e-4  # kg m^2, inertia seen by the motor
    b: float = 1e-4  # N m s/rad, viscous friction
    r: float = 0.1  # m, pulley radius


class DcMotorStandIn:
    """A tiny DC motor with the Plant API, used until conveyor_ros.plant.simulation exists.

    Semi-implicit Euler on di/dt = (V - R i - K w) / L, dw/dt = (K i - b w) / J.
    """

    def __init__(self, params: DcMotorParams | None = None, model: str = 'nonlinear',
                 step: float = 1e-3):
        self.params = params or DcMotorParams()
        self.model = model
        self.step = step
        self.reset()

    def reset(self) -> None:
        self._time = 0.0
        self._theta = 0.0
        self._omega = 0.0
        self._current = 0.0

    def advance(self, voltage: float, duration: float) -> None:
        p, h = self.params, self.step
        # the inductance is fast: sub-step it so the stand-in stays stable at any step
        sub = max(1, math.ceil(h / (0.2 * p.L / p.R)))
        dt = h / sub
        for _ in range(max(0, round(duration / h))):
            for _ in range(sub):
                self._current += dt * (voltage - p.R * self._current - p.K_m * self._omega) / p.L
                self._omega += dt * (p.K_m * self._current - p.b * self._omega) / p.J
                self._theta += dt * self._omega
            self._time += h

    time = property(lambda self: self._time)
    motor_angle = property(lambda self: self._theta)
    motor_velocity = property(lambda self: self._omega)
    armature_current = property(lambda self: self._current)
    load_position = property(lambda self: self.params.r * self._theta)
    load_velocity = property(lambda self: self.params.r * self._omega)


def make_plant(params_file: str | None = None, step: float = 1e-3, model: str = 'nonlinear'):
    """The conveyor plant (``conveyor_ros.plant.simulation.Plant``) with parameters from
    ``params_file`` (config/conveyor.yaml; Table 1 defaults without one); the DC motor
    stand-in only where the plant package cannot be imported."""
    try:
        from conveyor_ros.plant.parameters import PlantParameters
        from conveyor_ros.plant.simulation import Plant
    except ImportError as exc:
        logger.warning('conveyor_ros.plant not importable (%s): using the DC motor stand-in', exc)
        return DcMotorStandIn(step=step)
    params = PlantParameters.from_yaml(params_file) if params_file else PlantParameters()
    plant = Plant(params, model=model, step=step)
    # the first step loads or compiles the numba kernels (up to seconds): do it now, not while
    # the emulator must answer SDO requests in time
    plant.advance(0.0, step)
    plant.reset()
    return plant


# bus fault injection (driver side) -------------------------------------------------------------
class FaultInjector:
    """A bus factory for `DriveBus` whose buses can fail on demand.

    ``tx_full``: every send raises ENOBUFS (as SocketCAN does when the queue is full);
    ``fail_sends``: that many next sends raise ENOBUFS; ``vanish()``: recv and send raise ENODEV
    and reopening fails until ``restore()``.
    """

    def __init__(self):
        self.tx_full = False
        self.fail_sends = 0
        self.vanished = False
        self.opened = 0
        self._lock = threading.Lock()

    def __call__(self, **kwargs) -> 'InjectableBus':
        if self.vanished:
            raise can.CanInitializationError('No such device', errno.ENODEV)
        self.opened += 1
        kwargs.pop('can_filters', None)
        return InjectableBus(can.Bus(**kwargs), self)

    def vanish(self) -> None:
        self.vanished = True

    def restore(self) -> None:
        self.vanished = False

    def _send_error(self) -> can.CanOperationError | None:
        with self._lock:
            if self.vanished:
                return can.CanOperationError('Failed to transmit: No such device', errno.ENODEV)
            if self.tx_full or self.fail_sends > 0:
                self.fail_sends = max(0, self.fail_sends - 1)
                return can.CanOperationError('Failed to transmit: No buffer space available',
                                             errno.ENOBUFS)
        return None


class InjectableBus:
    """Wraps a python-can bus; raises what `FaultInjector` asks for."""

    def __init__(self, bus: can.BusABC, injector: FaultInjector):
        self._bus = bus
        self._injector = injector
        self.channel_info = getattr(bus, 'channel_info', 'injectable')

    def recv(self, timeout=None):
        if self._injector.vanished:
            time.sleep(min(timeout or 0.0, 0.01))
            raise can.CanOperationError('Failed to receive: No such device', errno.ENODEV)
        return self._bus.recv(timeout)

    def send(self, msg, timeout=None):
        error = self._injector._send_error()
        if error is not None:
            raise error
        self._bus.send(msg, timeout)

    def shutdown(self):
        self._bus.shutdown()


# emulators -------------------------------------------------------------------------------------
class DriveEmulator(abc.ABC):
    """Shared by both emulators: bus, plant, real-time thread, command record, frame injection."""

    def __init__(self, plant, bus_config: BusConfig, filters: list[dict], name: str):
        self.plant = plant
        self.bus = DriveBus(bus_config, filters, self._handle, name=f'{name}-emulator')
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._status_enabled = True
        #: decoded volts of the last command frame received, its monotonic time, and count
        self.last_command_volts: float | None = None
        self.last_command_time: float | None = None
        self.commands_received = 0
        self.applied_voltage = 0.0  # V, what the plant got in the last step
        self.steps = 0
        #: malformed frames received, by kind: counted, logged once per kind (throttled)
        self.malformed: collections.Counter = collections.Counter()
        self._malformed_log = LogThrottle(logger)

    def _note_malformed(self, kind: str, detail: str) -> None:
        self.malformed[kind] += 1
        self._malformed_log(kind, logging.WARNING, 'emulated drive: malformed frame ignored '
                            '(%s): %s', kind, detail)

    # lifecycle
    def open(self) -> None:
        self.bus.open()
        self._boot()

    def start(self, rate_hz: float = 1000.0) -> None:
        """Step the plant in real time on a thread at ``rate_hz``."""
        if self._thread is not None:
            return
        period = 1.0 / rate_hz
        self._stop.clear()

        def run():
            next_time = time.monotonic()
            while not self._stop.is_set():
                self.step(period)
                next_time += period
                delay = next_time - time.monotonic()
                if delay < -0.1:  # far behind (machine stalled): do not race to catch up
                    next_time = time.monotonic()
                self._stop.wait(max(0.0, delay))

        self._thread = threading.Thread(target=run, daemon=True, name='drive-emulator')
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def close(self) -> None:
        self.stop()
        self._shutdown()
        self.bus.close()

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()

    def step(self, dt: float) -> None:
        """Supervise, then advance the plant by ``dt`` (whole plant steps) at the voltage the
        drive applies, then send the status frames that are due."""
        with self._lock:
            self._supervise(time.monotonic())  # watchdogs act before the power stage
            volts = self._voltage()
            self.applied_voltage = volts
            plant_step = getattr(self.plant, 'step', dt) or dt
            self.plant.advance(volts, max(1, round(dt / plant_step)) * plant_step)
            self.steps += 1
            if self._status_enabled:
                self._send_status(self.plant.time)

    def _record_command(self, volts: float) -> None:
        self.last_command_volts = volts
        self.last_command_time = time.monotonic()
        self.commands_received += 1

    def _send(self, msg: can.Message) -> bool:
        return self.bus.send(msg)

    # injection shared by both
    def stop_status(self) -> None:
        """Stop sending feedback frames (heartbeats go on)."""
        self._status_enabled = False

    def resume_status(self) -> None:
        self._status_enabled = True

    def send_error_frame(self, *, bus_off: bool = False, error_passive: bool = False,
                         error_active: bool = False, restarted: bool = False) -> None:
        """What the kernel delivers on controller state changes (linux/can/error.h)."""
        self._send(make_error_frame(bus_off=bus_off, error_passive=error_passive,
                                    error_active=error_active, restarted=restarted))

    def send_garbage(self) -> None:
        self._send(self.garbage_frame())

    def send_wrong_length(self) -> None:
        self._send(self.wrong_length_frame())

    def send_unknown_id(self) -> None:
        self._send(self.unknown_id_frame())

    # protocol specific
    @abc.abstractmethod
    def _handle(self, msg: can.Message) -> bool:
        """Receive thread: decode one frame addressed to the drive."""

    @abc.abstractmethod
    def _voltage(self) -> float:
        """The voltage the power stage applies now."""

    @abc.abstractmethod
    def _supervise(self, now: float) -> None:
        """Watchdogs (command timeout, heartbeat consumer)."""

    @abc.abstractmethod
    def _send_status(self, sim_time: float) -> None:
        """Send the feedback frames that are due at plant time ``sim_time``."""

    def _boot(self) -> None:
        """Announce the drive on the bus."""

    def _shutdown(self) -> None:
        """Stop background senders."""

    @abc.abstractmethod
    def garbage_frame(self) -> can.Message:
        """A frame with an expected id and length but a payload no drive sends."""

    @abc.abstractmethod
    def wrong_length_frame(self) -> can.Message:
        """A feedback frame with the wrong length."""

    @abc.abstractmethod
    def unknown_id_frame(self) -> can.Message:
        """A frame that passes the master's filters but that it does not know."""


# CiA 402 ---------------------------------------------------------------------------------------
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


_STATUSWORDS = {
    'NOT READY TO SWITCH ON': 0x0000, 'SWITCH ON DISABLED': 0x0040,
    'READY TO SWITCH ON': 0x0031, 'SWITCHED ON': 0x0033, 'OPERATION ENABLED': 0x0037,
    'QUICK STOP ACTIVE': 0x0017, 'FAULT REACTION ACTIVE': 0x000F, 'FAULT': 0x0008,
}
_REMOTE = 0x0200  # statusword bit 9: controlled over the bus

EMCY_CURRENT = 0x2310  # continuous over-current
EMCY_HEARTBEAT = 0x8130  # life guard / heartbeat error
EMCY_RPDO_TIMEOUT = 0x8250
ERR_GENERIC, ERR_CURRENT, ERR_COMMUNICATION = 0x01, 0x02, 0x10


def _command(controlword: int) -> str:
    """The CiA 402 device control command in bits 0-3 (fault reset handled apart)."""
    if controlword & 0x02 == 0:
        return 'disable voltage'
    if controlword & 0x06 == 0x02:
        return 'quick stop'
    if controlword & 0x07 == 0x06:
        return 'shutdown'
    if controlword & 0x0F == 0x07:
        return 'switch on'
    if controlword & 0x0F == 0x0F:
        return 'enable operation'
    return ''


_TRANSITIONS = {
    ('SWITCH ON DISABLED', 'shutdown'): 'READY TO SWITCH ON',  # 2
    ('READY TO SWITCH ON', 'switch on'): 'SWITCHED ON',  # 3
    ('READY TO SWITCH ON', 'enable operation'): 'SWITCHED ON',  # 3 (4 needs its own frame)
    ('READY TO SWITCH ON', 'disable voltage'): 'SWITCH ON DISABLED',  # 7
    ('READY TO SWITCH ON', 'quick stop'): 'SWITCH ON DISABLED',  # 7
    ('SWITCHED ON', 'enable operation'): 'OPERATION ENABLED',  # 4
    ('SWITCHED ON', 'shutdown'): 'READY TO SWITCH ON',  # 6
    ('SWITCHED ON', 'disable voltage'): 'SWITCH ON DISABLED',  # 10
    ('SWITCHED ON', 'quick stop'): 'SWITCH ON DISABLED',  # 10
    ('OPERATION ENABLED', 'switch on'): 'SWITCHED ON',  # 5
    ('OPERATION ENABLED', 'shutdown'): 'READY TO SWITCH ON',  # 8
    ('OPERATION ENABLED', 'disable voltage'): 'SWITCH ON DISABLED',  # 9
    ('OPERATION ENABLED', 'quick stop'): 'QUICK STOP ACTIVE',  # 11
    ('QUICK STOP ACTIVE', 'disable voltage'): 'SWITCH ON DISABLED',  # 12
    ('QUICK STOP ACTIVE', 'enable operation'): 'OPERATION ENABLED',  # 16
}


class Cia402DriveEmulator(DriveEmulator):
    """A CiA 402 brushed-DC drive: canopen LocalNode with the shared EDS.

    Real state machine; heartbeat producer (0x1017); heartbeat consumer of the master (0x1016:01)
    that faults and stops the motor on loss; RPDO deadline (0x1400:05) likewise; EMCY on every
    fault; TPDOs as mapped by the master; voltage from the mapped RPDO object.
    """

    def __init__(self, plant, bus_config: BusConfig, config: Cia402Config | None = None):
        self.config = config = config or Cia402Config()
        nid = config.node_id
        filters = [{'can_id': cob, 'can_mask': 0x7FF, 'extended': False}
                   for cob in (0x000, 0x600 + nid, 0x200 + nid, 0x300 + nid, 0x400 + nid,
                               0x500 + nid, 0x700 + config.master_node_id)]
        super().__init__(plant, bus_config, filters, 'cia402')
        dictionary, self._vars = load_dictionary(config)  # EdsError: one line
        self._keys = {(index, sub): name for name, (index, sub, _) in config.objects().items()}
        self.network = BusNetwork(self.bus)
        self.node = canopen.LocalNode(nid, dictionary)
        self.network.add_node(self.node)
        self.node.add_write_callback(self._on_write)
        self.network.subscribe(0x000, self._on_nmt)  # after the NMT slave's own handler
        self.network.subscribe(0x700 + config.master_node_id, self._on_master_heartbeat)
        self.state = 'NOT READY TO SWITCH ON'
        self._controlword = 0
        self._command_volts = 0.0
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

    # object dictionary helpers
    def _store(self, index: int, subindex: int, value) -> None:
        obj = self.node.object_dictionary[index]
        if not isinstance(obj, canopen.objectdictionary.ODVariable):
            obj = obj[subindex]
        self.node.data_store.setdefault(index, {})[subindex] = obj.encode_raw(value)

    def _statusword(self) -> int:
        return _STATUSWORDS[self.state] | _REMOTE

    # boot / NMT
    def _boot(self) -> None:
        with self._lock:
            self.state = 'SWITCH ON DISABLED'  # transition 1 happens by itself
            self._store(0x1001, 0, 0)
            self._store(0x6041, 0, self._statusword())
            self._command_volts = 0.0
        self.node.nmt.send_command(0x81)  # INITIALISING: sends the boot-up message
        self.node.nmt.send_command(0x80)  # PRE-OPERATIONAL: starts the 0x1017 heartbeat

    def _shutdown(self) -> None:
        self.node.nmt.stop_heartbeat()
        self.network.disconnect()

    def _on_nmt(self, can_id, data, timestamp) -> None:
        if len(data) < 2 or data[1] not in (0, self.config.node_id):
            return
        command = data[0]
        with self._lock:
            if command in (0x81, 0x82):  # reset node / communication: reboot
                self._consumer, self._master_seen = None, None
                if command == 0x81:
                    self.node.data_store.clear()
                self._pdo_dirty = True
                self.state = 'NOT READY TO SWITCH ON'
            elif self.node.nmt.state == 'OPERATIONAL':
                self._apply_pdo_config()
            else:
                # PDOs stop outside OPERATIONAL: the drive can no longer be commanded
                if self.state in ('OPERATION ENABLED', 'QUICK STOP ACTIVE', 'SWITCHED ON',
                                  'READY TO SWITCH ON'):
                    self.state = 'SWITCH ON DISABLED'
                self._tpdos = []
        if command in (0x81, 0x82):
            self._boot()

    def _on_write(self, index, subindex, od, data) -> None:
        if index == 0x1016 and subindex == 1:
            value = struct.unpack('<I', bytes(data).ljust(4, b'\0'))[0]
            node, ms = (value >> 16) & 0x7F, value & 0xFFFF
            with self._lock:
                self._consumer = (node, ms / 1000.0) if ms and node else None
                self._master_seen = None  # armed by the next heartbeat (CiA 301)
        elif index == 0x1017:
            self._heartbeat_time_ms = struct.unpack('<H', bytes(data)[:2])[0]
        elif 0x1400 <= index <= 0x1BFF:
            self._pdo_dirty = True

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
                if pdo_map.event_timer:  # CiA 301 v4.2: RPDO deadline monitoring
                    self._rpdo_deadline = pdo_map.event_timer / 1000.0
        self._tpdos = []
        for pdo_map in self.node.tpdo.map.values():
            if pdo_map.enabled:
                period = (pdo_map.event_timer or 10) / 1000.0
                self._tpdos.append((pdo_map, period))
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
        expected = None
        for pdo_map in self.node.rpdo.map.values():
            if pdo_map.enabled and pdo_map.cob_id == cob_id:
                expected = len(pdo_map.data)
        if expected is not None and len(msg.data) != expected:
            self._note_malformed('RPDO length', f'0x{cob_id:03X} with {len(msg.data)} bytes, '
                                 f'{expected} mapped')
            return False
        if cob_id == 0x000 and len(msg.data) != 2:
            self._note_malformed('NMT length', f'NMT command with {len(msg.data)} bytes, not 2')
            return False
        if cob_id == 0x600 + self.config.node_id and len(msg.data) != 8:
            self._note_malformed('SDO length', f'SDO request with {len(msg.data)} bytes, not 8')
            return False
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

    def _on_rpdo(self, pdo_map) -> None:
        with self._lock:
            if self.node.nmt.state != 'OPERATIONAL':
                return
            volts = None
            controlword = None
            for var in pdo_map:
                name = self._keys.get((var.index, var.subindex))
                if var.index == 0x6040:
                    controlword = int(var.raw)
                elif name == 'voltage':
                    volts = var.raw / self.config.voltage_counts_per_volt
            if controlword is not None:
                self._on_controlword(controlword)
            if volts is not None:
                self._command_volts = volts
                self._record_command(volts)
            self._last_rpdo = time.monotonic()

    def _on_controlword(self, controlword: int) -> None:
        previous, self._controlword = self._controlword, controlword
        self.last_controlword = controlword
        if self.state in FAULT_STATES:
            if controlword & 0x80 and not previous & 0x80 and self.state == 'FAULT' \
                    and not self._fault_persistent:
                self._clear_fault()
            return
        target = _TRANSITIONS.get((self.state, _command(controlword)))
        if target == 'QUICK STOP ACTIVE':
            self._command_volts = 0.0
            option = self.node.sdo[0x605A].raw if 0x605A in self.node.object_dictionary else 6
            if 1 <= option <= 4:  # stop, then switch on disabled
                target = 'SWITCH ON DISABLED'
        if target is not None:
            self.state = target
            self._store(0x6041, 0, self._statusword())

    # faults
    def inject_fault(self, code: int = EMCY_CURRENT, register: int = ERR_CURRENT,
                     persistent: bool = False) -> None:
        """Enter FAULT REACTION ACTIVE (then FAULT) and send EMCY ``code``. A ``persistent``
        fault refuses fault resets until `clear_fault_cause`."""
        with self._lock:
            self._fault_persistent = persistent
            self._enter_fault(code, register)

    def clear_fault_cause(self) -> None:
        with self._lock:
            self._fault_persistent = False

    def _enter_fault(self, code: int, register: int) -> None:
        if self.state not in FAULT_STATES:
            self.state = 'FAULT REACTION ACTIVE'
        self._command_volts = 0.0
        self._fault_code = code
        self._error_register |= register | ERR_GENERIC
        self._store(0x603F, 0, code)
        self._store(0x1001, 0, self._error_register)
        self._store(0x6041, 0, self._statusword())
        try:
            self.node.emcy.send(code, self._error_register)
        except can.CanError:
            logger.warning('emulated drive could not send EMCY 0x%04X', code)

    def _clear_fault(self) -> None:
        self.state = 'SWITCH ON DISABLED'  # transition 15
        self._fault_code = 0
        self._error_register = 0
        self._store(0x603F, 0, 0)
        self._store(0x1001, 0, 0)
        self._store(0x6041, 0, self._statusword())
        try:
            self.node.emcy.reset()  # EMCY 0x0000: error reset / no error
        except can.CanError:
            pass

    def send_emcy(self, code: int, register: int = ERR_GENERIC) -> None:
        """An EMCY (and error register bits) without a state change."""
        with self._lock:
            self._error_register |= register
            self._store(0x1001, 0, self._error_register)
        self.node.emcy.send(code, register)

    def clear_emcy(self) -> None:
        """Clear the error register and send the EMCY error reset."""
        with self._lock:
            if self.state not in FAULT_STATES:
                self._error_register = 0
                self._store(0x1001, 0, 0)
        self.node.emcy.reset()

    def stop_heartbeat(self) -> None:
        self.node.nmt.stop_heartbeat()

    def resume_heartbeat(self) -> None:
        ms = self._heartbeat_time_ms or self.node.sdo[0x1017].raw
        self.node.nmt.start_heartbeat(ms)

    @property
    def error_register(self) -> int:
        return self._error_register

    # plant loop
    def _voltage(self) -> float:
        if self.state == 'OPERATION ENABLED' and self.node.nmt.state == 'OPERATIONAL':
            return self._command_volts
        return 0.0

    def _supervise(self, now: float) -> None:
        if self._pdo_dirty and self.node.nmt.state == 'OPERATIONAL':
            self._apply_pdo_config()
        if self.state == 'FAULT REACTION ACTIVE':
            self.state = 'FAULT'  # transition 14: the reaction (0 V) is immediate here
            self._store(0x6041, 0, self._statusword())
        if self.state in FAULT_STATES:
            return
        if self._consumer is not None and self._master_seen is not None \
                and now - self._master_seen > self._consumer[1]:
            logger.warning('emulated drive: master heartbeat lost, faulting')
            self._master_seen = None
            self._enter_fault(EMCY_HEARTBEAT, ERR_COMMUNICATION)
        elif self.state == 'OPERATION ENABLED' and self._rpdo_deadline and \
                self._last_rpdo is not None and now - self._last_rpdo > self._rpdo_deadline:
            logger.warning('emulated drive: no command for %.3f s, faulting',
                           now - self._last_rpdo)
            self._enter_fault(EMCY_RPDO_TIMEOUT, ERR_COMMUNICATION)

    def _send_status(self, sim_time: float) -> None:
        if self.node.nmt.state != 'OPERATIONAL' or not self._tpdos:
            return
        cfg, plant = self.config, self.plant
        values = {
            'position': plant.motor_angle / (2 * math.pi) * cfg.position_counts_per_rev,
            'velocity': plant.motor_velocity / (2 * math.pi) * cfg.velocity_counts_per_rev
            * cfg.velocity_time_unit,
            'current': plant.armature_current / cfg.current_amps_per_count,
            'load': plant.load_position / cfg.load_metres_per_count,
        }
        for pdo_map, period in self._tpdos:
            last = self._tpdo_sent.get(pdo_map.cob_id)
            if last is not None and sim_time - last < period - 1e-9:
                continue
            for var in pdo_map:
                if var.index == 0x6041:
                    var.raw = self._statusword()
                    continue
                name = self._keys.get((var.index, var.subindex))
                if name in values:
                    var.raw = encode_count(self._vars[name], values[name])
            self._tpdo_sent[pdo_map.cob_id] = sim_time
            try:
                pdo_map.transmit()
            except can.CanError:
                pass  # counted by the bus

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


# VESC ------------------------------------------------------------------------------------------
class VescEmulator(DriveEmulator):
    """A VESC: SET_DUTY / SET_CURRENT / SET_CURRENT_BRAKE in, STATUS / STATUS_4 / STATUS_5 out,
    and its own command timeout (app config ``timeout_msec``) that drops the duty to 0."""

    def __init__(self, plant, bus_config: BusConfig, config: VescConfig | None = None,
                 bus_voltage: float = 24.0, command_timeout: float = 0.5,
                 status_period: float | None = None):
        self.config = config = config or VescConfig()
        super().__init__(plant, bus_config,
                         [{'can_id': config.controller_id, 'can_mask': 0xFF, 'extended': True}],
                         'vesc')
        self.bus_voltage = bus_voltage  # V, input voltage reported in STATUS_5
        self.command_timeout = command_timeout  # s
        self.status_period = status_period or config.status_period  # s
        self.mode = 'released'  # 'duty', 'released', 'brake', 'timeout'
        self.duty = 0.0
        self._last_command = None
        self._last_status = None
        self.last_command_packet: Packet | None = None

    def _handle(self, msg: can.Message, stamp: float | None = None) -> bool:
        cid = self.config.controller_id
        if not msg.is_extended_id or msg.is_error_frame or (msg.arbitration_id & 0xFF) != cid:
            return False
        packet = msg.arbitration_id >> 8
        data = bytes(msg.data)
        if packet not in (Packet.SET_DUTY, Packet.SET_CURRENT, Packet.SET_CURRENT_BRAKE):
            return False
        if len(data) < 4:
            self._note_malformed('command length', f'packet {packet} with {len(data)} bytes')
            return False
        with self._lock:
            self._last_command = time.monotonic() if stamp is None else stamp
            self.last_command_packet = Packet(packet)
            if packet == Packet.SET_DUTY:
                duty = vesc.decode_int32_command(data, 1e5)
                self.duty = max(-0.95, min(0.95, duty))  # the VESC's own l_max_duty
                self.mode = 'duty'
                self._record_command(self.duty * self.bus_voltage)
            elif packet == Packet.SET_CURRENT and vesc.decode_int32_command(data, 1e3) == 0.0:
                self.duty, self.mode = 0.0, 'released'
                self._record_command(0.0)
            else:  # brake, or a current command we treat as "no voltage"
                self.duty, self.mode = 0.0, 'brake'
                self._record_command(0.0)
        return True

    def _voltage(self) -> float:
        return self.duty * self.bus_voltage if self.mode == 'duty' else 0.0

    def _supervise(self, now: float) -> None:
        if self.mode == 'duty' and self.command_timeout and self._last_command is not None \
                and now - self._last_command > self.command_timeout:
            logger.warning('emulated VESC: no command for %.3f s, releasing the motor',
                           now - self._last_command)
            self.mode, self.duty = 'timeout', 0.0

    def _send_status(self, sim_time: float) -> None:
        if self._last_status is not None and sim_time - self._last_status < \
                self.status_period - 1e-9:
            return
        self._last_status = sim_time
        cfg, plant = self.config, self.plant
        cid = cfg.controller_id
        current = plant.armature_current
        erpm = cfg.motor_velocity_to_erpm(plant.motor_velocity)
        rotor_deg = math.degrees(plant.motor_angle * cfg.gear_ratio) % 360.0
        frames = [
            (Packet.STATUS, vesc.encode_status(erpm, current, self._voltage() / self.bus_voltage)),
            (Packet.STATUS_4, vesc.encode_status_4(30.0, 30.0, current * abs(self.duty),
                                                   rotor_deg)),
            (Packet.STATUS_5, vesc.encode_status_5(cfg.motor_angle_to_tacho(plant.motor_angle),
                                                   self.bus_voltage)),
        ]
        for packet, payload in frames:
            self._send(can.Message(arbitration_id=vesc.can_id(packet, cid), is_extended_id=True,
                                   data=payload))
        if cfg.load_can_id:
            payload = bytearray(8)
            value = vesc.encode_scalar(plant.load_position / cfg.load_metres_per_count,
                                       cfg.load_data_type, cfg.load_byte_order)
            payload[cfg.load_byte_offset:cfg.load_byte_offset + len(value)] = value
            self._send(can.Message(arbitration_id=cfg.load_can_id,
                                   is_extended_id=cfg.load_extended_id, data=bytes(payload)))

    def garbage_frame(self) -> can.Message:
        # STATUS claiming 3000 % duty
        return can.Message(arbitration_id=vesc.can_id(Packet.STATUS, self.config.controller_id),
                           is_extended_id=True, data=struct.pack('>ihh', 0, 0, 30000))

    def wrong_length_frame(self) -> can.Message:
        return can.Message(arbitration_id=vesc.can_id(Packet.STATUS, self.config.controller_id),
                           is_extended_id=True, data=bytes(3))

    def unknown_id_frame(self) -> can.Message:
        # STATUS_2 (amp hours): this master does not use it
        return can.Message(arbitration_id=vesc.can_id(14, self.config.controller_id),
                           is_extended_id=True, data=bytes(8))


def make_emulator(protocol: str, plant, bus_config: BusConfig, drive_config=None,
                  **kwargs) -> DriveEmulator:
    """'cia402' | 'vesc' -> an emulator on ``bus_config`` driving ``plant``."""
    if protocol == 'cia402':
        return Cia402DriveEmulator(plant, bus_config, drive_config, **kwargs)
    if protocol == 'vesc':
        return VescEmulator(plant, bus_config, drive_config, **kwargs)
    raise ValueError(f'parameter protocol={protocol!r} is not allowed: choose cia402 or vesc')
