"""`CanDriveBackend`: a real conveyor behind a CAN motor drive, as a `ConveyorBackend`.

Wires one `DriveBus` to one `DriveProtocol` and supervises: every ``update(period)`` sends
exactly one command frame (fixed rate, never a burst: the drive's own command timeout stays a
watchdog) and checks, in this order, the bus (vanished interface, bus-off, error passive, send
failures), the drive (heartbeat, EMCY, CiA 402 fault, ...) and feedback freshness: stale after
`stale_periods` (default 3) feedback periods, or control periods if those are longer, but never
sooner than `stale_min_time` (default 0.1 s). Feedback times are the frames' receive times (the
kernel's), and while the drive is enabled a frame decoded later than that same limit after its
reception is a fault too: the driver itself stalled (e.g. SIGSTOP), and the backlog it decodes
afterwards must not pass for fresh feedback. For the same reason a gap between two updates
longer than that limit faults before the next frame goes out (the drive was left on an old
command meanwhile, and the backlog may be decoded only after that frame).

Any fault latches: the frame of that same period commands 0 V with the drive disabled,
`status()` is ERROR with the reason, `applied_voltage()` is 0, until `recover()` finds every
cause gone (and, for CiA 402, the drive accepted a fault reset). No ROS imports.
"""
from __future__ import annotations

import collections
import logging
import math
import pathlib
import threading
import time
import typing

import yaml

from conveyor_ros.backend import BackendError, ConveyorBackend, Feedback, Health, MotorConstants, Status
from conveyor_ros.config import ParameterError
from conveyor_ros.drive.bus import BusConfig, BusFactory, DriveBus
from conveyor_ros.drive.cia402 import Cia402Config, Cia402Protocol
from conveyor_ros.drive.protocol import DriveConfig, DriveProtocol, config_from_dict
from conveyor_ros.drive.vesc import VescConfig, VescProtocol

logger = logging.getLogger(__name__)

#: protocol name -> (protocol class, config class)
PROTOCOLS: dict[str, tuple[type[DriveProtocol], type[DriveConfig]]] = {
    'cia402': (Cia402Protocol, Cia402Config),
    'vesc': (VescProtocol, VescConfig),
}


class CanDriveBackend(ConveyorBackend):
    """Bus + protocol + supervision."""

    io_delay_is_lower_bound = True  # the drive's own processing is not seen from here

    def __init__(self, protocol: DriveProtocol, bus_config: BusConfig,
                 bus_factory: BusFactory | None = None):
        bus_config.validate()
        self.protocol = protocol
        self.bus_config = bus_config
        self.name = protocol.name
        self._bus_factory = bus_factory
        self.bus: DriveBus | None = None
        self._lock = threading.RLock()
        self._configured = False
        self._active = False
        self._voltage = 0.0  # V, what the node asked for (a voltage drive)
        self._torque = 0.0  # N m, what the node asked for (a torque drive)
        self._applied = 0.0  # V or N m, what the last frame commanded the drive to apply
        self._period = 0.0
        self._last_update: float | None = None  # monotonic time of the last update while active
        self._fault = ''
        self._fault_reasons: list[str] = []
        self._fault_count = 0
        self._load_prev: tuple[float, float] | None = None  # (time, position) of the sensor
        self._load_velocity = 0.0
        self.update_count = 0
        # (update_count, monotonic time its command frame (and SYNC) went out), newest last:
        # which update's period a feedback sample ends (the timing contract, conveyor_ros/backend.py)
        self._sent = collections.deque(maxlen=256)
        #: SCHED_FIFO priority of the bus's threads (receive, heartbeat, the master's own SYNC),
        #: 0 for normal scheduling: the owner's control loop priority (the driver node sets it)
        self.realtime_priority = 0

    @property
    def command_interface(self) -> str:
        """The drive's: voltage or torque (CiA 402 drive.command_mode, VESC duty or current)."""
        return self.protocol.command_interface

    def motor_constants(self) -> MotorConstants:
        config = self.protocol.config
        return MotorConstants(config.resistance, config.inductance, config.back_emf_constant,
                              config.torque_constant)

    def torque_limit(self) -> float:
        return self.protocol.torque_limit()

    def applying(self) -> bool:
        return self._active and not self._fault and self.protocol.enabled

    # lifecycle -------------------------------------------------------------------------------
    def configure(self) -> None:
        with self._lock:
            if self._configured:
                return
            bus = DriveBus(self.bus_config, self.protocol.filters(), self.protocol.handle,
                           self._bus_factory, name=self.protocol.name)
            bus.thread_priority = self.realtime_priority
            bus.open()
            try:
                self.protocol.connect(bus, self.protocol.config.connect_timeout)
            except BaseException as exc:
                self.protocol.close()
                bus.close()
                # a signal (KeyboardInterrupt) or exit ends the node: never a configure failure
                if isinstance(exc, BackendError) or not isinstance(exc, Exception):
                    raise
                # the reason, never empty: repr (the type) where the exception has no message
                why = str(exc).strip() or repr(exc)
                raise BackendError(f'{self.name} drive on {bus.where}: {why}') from exc
            self.bus = bus
            self._configured = True
            self._fault, self._fault_reasons = '', []

    def activate(self) -> None:
        with self._lock:
            if not self._configured:
                raise BackendError(f'{self.name}: activate before configure')
            if self._fault:
                raise BackendError(f'{self.name}: cannot activate while faulted ({self._fault}); '
                                   f'call recover first')
            causes = self._causes()
            if causes:
                raise BackendError(f'{self.name}: cannot activate: {causes[0]}')
            self._voltage = self._torque = 0.0
            # a stall while the drive was disabled endangered nothing; from now on it counts
            self.bus.reset_lateness()
            self._last_update = None
            self.protocol.enable()  # leaves the drive enabled at 0 V
            self._active = True

    def deactivate(self) -> None:
        with self._lock:
            self._voltage = self._torque = 0.0
            self._applied = 0.0
            if not self._configured:
                self._active = False
                return
            try:
                if self.protocol.enabled:
                    self.protocol.command_zero()
                if not self.protocol.disable(wait=True):
                    logger.warning('%s: drive did not confirm disable', self.name)
            except Exception:  # must not raise: log and carry on
                logger.exception('%s: deactivate failed', self.name)
            self._active = False

    def cleanup(self) -> None:
        with self._lock:
            if self._active:
                self.deactivate()
            if self._configured:
                try:
                    self.protocol.disable(wait=False)
                    self.protocol.command_zero()  # last frame: zero, disabled
                    self.protocol.close()
                except Exception:
                    logger.exception('%s: cleanup failed', self.name)
            if self.bus is not None:
                self.bus.close()
            self._configured = False

    # control ---------------------------------------------------------------------------------
    def write(self, voltage: float) -> None:
        voltage = float(voltage)
        self._voltage = voltage if math.isfinite(voltage) else 0.0
        # a torque drive is given a voltage only to stop: its zero
        self._torque = 0.0

    def write_torque(self, torque: float) -> None:
        torque = float(torque)
        self._torque = torque if math.isfinite(torque) else 0.0
        self._voltage = 0.0

    def update(self, period: float) -> None:
        with self._lock:
            if not self._configured:
                return
            self.update_count += 1
            self._period = period
            if not self._fault:
                causes = self._causes()
                stalled = self._stalled()
                if stalled:
                    causes.append(stalled)
                if causes:
                    self._enter_fault(causes)
            self._last_update = time.monotonic() if self._active else None
            drive = self._active and not self._fault
            # the command goes out as judged now: a protocol sends its zero instead if this
            # thread stands still from here to its send (DriveProtocol.stood_still)
            self.protocol.judged_at = time.monotonic()
            try:
                if self.protocol.command_interface == 'torque':
                    applied = self.protocol.command_torque(self._torque if drive else 0.0)
                else:
                    applied = self.protocol.command_voltage(self._voltage if drive else 0.0)
            finally:
                self.protocol.judged_at = None
            if applied is None and not self._fault:
                # the frame did not go out: the bus says why (ENOBUFS, vanished)
                causes = self._causes() or [f'could not send the command frame on '
                                            f'{self.bus.where}']
                self._enter_fault(causes)
            self._applied = applied if (applied is not None and drive
                                        and self.protocol.enabled) else 0.0
            self._sent.append((self.update_count, time.monotonic()))

    def _causes(self) -> list[str]:
        """Every reason not to drive now, bus first."""
        causes = list(self.bus.faults()) if self.bus is not None else []
        causes += self.protocol.faults()
        stale = self._stale()
        if stale:
            causes.append(stale)
        late = self._late()
        if late:
            causes.append(late)
        return causes

    def supply_voltage(self) -> float:
        return self.protocol.supply_voltage()

    def measurement_interval(self, period: float) -> float:
        """The drive's: a VESC's STATUS period (10 ms as shipped), CiA 402's TPDO2."""
        return max(period, self.protocol.current_interval(period))

    def _stale_limit(self) -> float:
        config = self.protocol.config
        feedback_period = self.protocol.feedback_period
        sync_periods = getattr(self.protocol, 'sync_periods', None)
        if sync_periods:  # CiA 402 sync mode: feedback comes after every N-th SYNC (update)
            feedback_period = max(feedback_period, sync_periods * self._period)
        return max(config.stale_periods * max(self._period, feedback_period),
                   config.stale_min_time)

    def _late(self) -> str:
        """A frame decoded longer after its reception than the stale limit, while enabled:
        this process stalled, so nothing supervised the drive meanwhile."""
        if self.bus is None or not self._active:
            return ''
        lateness, _ = self.bus.lateness()
        limit = self._stale_limit()
        if lateness > limit:
            return f'feedback stale: a frame was decoded {lateness * 1e3:.0f} ms after it ' \
                   f'arrived (limit {limit * 1e3:.0f} ms): the driver stalled'
        return ''

    def _stalled(self) -> str:
        """The control loop itself stopped longer than the stale limit while enabled."""
        if not self._active or self._last_update is None:
            return ''
        gap = time.monotonic() - self._last_update
        limit = self._stale_limit()
        if gap > limit:
            return f'control loop stalled: no update for {gap * 1e3:.0f} ms ' \
                   f'(limit {limit * 1e3:.0f} ms)'
        return ''

    def _stale(self) -> str:
        feedback = self.protocol.feedback()
        limit = self._stale_limit()
        if feedback is None:
            return f'no feedback from the {self.name} drive yet'
        age = time.monotonic() - feedback.time
        if age > limit:
            return f'feedback stale: no status from the drive for {age * 1e3:.0f} ms ' \
                   f'(limit {limit * 1e3:.0f} ms)'
        return ''

    def _enter_fault(self, reasons: list[str]) -> None:
        self._fault, self._fault_reasons = reasons[0], list(reasons)
        self._fault_count += 1
        # no frame here: this period's single command frame carries 0 V and "disabled"
        self.protocol.disable(wait=False)
        self._applied = 0.0
        logger.error('%s fault: %s', self.name, '; '.join(reasons))

    def _sample(self, received: float) -> tuple[float, int | None]:
        """(sample time, the update whose period ended at it) of feedback received at
        ``received`` (monotonic s). CiA 402 sync mode: the drive samples at the SYNC, which
        goes out right after the update's command; the command of that update starts the next
        period, so the period that ends at the SYNC is the update before's. Otherwise (event
        mode, the VESC) the drive samples as it sends: the receive time, in the period of the
        last command it had then (the one before, if the newest was sent under half a period
        before: most of the period was still the older one's)."""
        sent = self._sent
        for i in range(len(sent) - 1, -1, -1):
            count, at = sent[i]
            if at < received:
                if getattr(self.protocol, 'sync_periods', None):
                    return at, count - 1
                if received - at < 0.5 * self._period:
                    return received, count - 1
                return received, count
        return received, None

    def read(self) -> Feedback:
        with self._lock:
            feedback = self.protocol.feedback()
            config = self.protocol.config
            if feedback is None:
                return Feedback(time=time.monotonic(), motor_angle=0.0, motor_velocity=0.0,
                                motor_current=0.0, motor_torque=0.0, load_position=0.0,
                                load_velocity=0.0, load_is_estimate=True)
            if feedback.load_position is None:
                load_position = config.motor_radius * feedback.motor_angle
                load_velocity = config.motor_radius * feedback.motor_velocity
                estimate = True
            else:
                load_position, estimate = feedback.load_position, False
                stamp = feedback.load_time
                if self._load_prev is not None and stamp is not None \
                        and stamp > self._load_prev[0]:
                    self._load_velocity = (load_position - self._load_prev[1]) \
                        / (stamp - self._load_prev[0])
                if stamp is not None and (self._load_prev is None or stamp > self._load_prev[0]):
                    self._load_prev = (stamp, load_position)
                load_velocity = self._load_velocity
            sampled, period = self._sample(feedback.time)
            return Feedback(time=sampled, period=period, motor_angle=feedback.motor_angle,
                            motor_velocity=feedback.motor_velocity,
                            motor_current=feedback.motor_current,
                            motor_torque=(config.torque_constant * feedback.motor_current
                                          if feedback.motor_torque is None
                                          else feedback.motor_torque),
                            load_position=load_position, load_velocity=load_velocity,
                            load_is_estimate=estimate)

    def applied_voltage(self) -> float:
        with self._lock:
            if self.protocol.command_interface == 'torque':
                return 0.0  # a torque drive's voltage is its own (the node models it)
            return self._applied if (self._active and not self._fault) else 0.0

    def applied_torque(self) -> float:
        with self._lock:
            if self.protocol.command_interface != 'torque':
                return 0.0
            return self._applied if (self._active and not self._fault) else 0.0

    # supervision -----------------------------------------------------------------------------
    def status(self) -> Status:
        with self._lock:
            values: dict[str, typing.Any] = {
                'protocol': self.name, 'interface': self.bus_config.interface,
                'channel': self.bus_config.channel, 'active': self._active,
                'command_interface': self.protocol.command_interface,
                'commanded_voltage': self._voltage, 'applied_voltage': self.applied_voltage(),
                'commanded_torque': self._torque, 'applied_torque': self.applied_torque(),
                'faults_total': self._fault_count,
            }
            if self.bus is not None:
                values.update(self.bus.snapshot())
            try:
                values.update({f'drive.{k}': v for k, v in self.protocol.diagnostics().items()})
            except Exception as exc:  # diagnostics must never break the status
                values['drive.diagnostics_error'] = str(exc)
            if self._fault:
                values['fault_reasons'] = '; '.join(self._fault_reasons)
                return Status(Health.ERROR, f'fault: {self._fault}', values, fault=self._fault)
            if not self._configured:
                return Status(Health.WARN, 'not configured', values)
            causes = self._causes()
            if causes:
                return Status(Health.WARN if not self._active else Health.ERROR,
                              f'not ready: {causes[0]}', values)
            if not self._active:
                return Status(Health.OK, 'configured, drive disabled', values)
            return Status(Health.OK, 'drive enabled', values)

    def recover(self) -> tuple[bool, str]:
        with self._lock:
            if not self._configured:
                return False, f'{self.name}: not configured'
            if not self._fault and not self._causes():
                return True, 'nothing to recover'
            bus_faults = self.bus.acknowledge()
            if bus_faults:
                return False, f'cannot recover: {bus_faults[0]}'
            self.bus.reset_lateness()  # the stall is over; a new one will count again
            self._last_update = None
            ok, message = self.protocol.recover()
            if not ok:
                return False, f'cannot recover: {message}'
            # the drive may need a few feedback periods to report again
            deadline = time.monotonic() + max(0.25, 10 * self._stale_limit())
            causes = self._causes()
            while causes and time.monotonic() < deadline:
                time.sleep(min(0.01, self.protocol.feedback_period))
                causes = self._causes()
            if causes:
                return False, f'cannot recover: {causes[0]}'
            previous = self._fault or 'not ready'
            self._fault, self._fault_reasons = '', []
            self._voltage = self._torque = 0.0  # 0 V or 0 N m until a new command is written
            if self._active:
                try:
                    self.protocol.enable()
                except BackendError as exc:
                    self._enter_fault([str(exc)])
                    return False, f'cannot recover: {exc}'
            return True, f'recovered from: {previous}'


def make_backend(protocol: str, bus_config: BusConfig | typing.Mapping,
                 drive_config: DriveConfig | typing.Mapping | None = None,
                 bus_factory: BusFactory | None = None,
                 period: float = 0.0) -> CanDriveBackend:
    """The factory: choose the protocol by name ('cia402' | 'vesc').

    Configs may be dataclasses or plain mappings (as read from YAML or ROS parameters).
    ``period``: the control period (s) the backend will be updated at, 0 when not known.
    Raises ValueError naming a wrong parameter.
    """
    if protocol not in PROTOCOLS:
        raise ParameterError('protocol', protocol, 'one of ' + ', '.join(PROTOCOLS))
    protocol_cls, config_cls = PROTOCOLS[protocol]
    if not isinstance(bus_config, BusConfig):
        bus_config = config_from_dict(BusConfig, bus_config, prefix='bus.')
    if not isinstance(drive_config, config_cls):
        if isinstance(drive_config, DriveConfig):
            raise ValueError(f'drive config for {protocol!r} must be {config_cls.__name__}, not '
                             f'{type(drive_config).__name__}')
        drive_config = config_from_dict(config_cls, drive_config, prefix='drive.')
    bus_config.validate('bus.')
    drive_config.validate('drive.')
    drive = protocol_cls(drive_config)
    drive.cycle_period = period
    return CanDriveBackend(drive, bus_config, bus_factory)


def load_drive_config(path: str | pathlib.Path) -> tuple[str, BusConfig, DriveConfig]:
    """Read config/drive_*.yaml: ``protocol``, ``bus`` and ``drive`` groups.

    Accepts the ROS 2 parameter-file layout (``<node>: ros__parameters: {...}``) as well as the
    bare mapping, so one file serves the ROS node and the ROS-free tools.
    """
    with open(path) as stream:
        document = yaml.safe_load(stream) or {}
    if isinstance(document, dict) and len(document) == 1:
        (only,) = document.values()
        if isinstance(only, dict) and 'ros__parameters' in only:
            document = only['ros__parameters']
    if not isinstance(document, dict) or 'protocol' not in document:
        raise ValueError(f'{path}: expected a mapping with protocol, bus and drive')
    protocol = document['protocol']
    if protocol not in PROTOCOLS:
        raise ValueError(f'{path}: {ParameterError("protocol", protocol, "one of " + ", ".join(PROTOCOLS))}')
    bus = config_from_dict(BusConfig, document.get('bus'), prefix='bus.')
    drive = config_from_dict(PROTOCOLS[protocol][1], document.get('drive'), prefix='drive.')
    return protocol, bus, drive
