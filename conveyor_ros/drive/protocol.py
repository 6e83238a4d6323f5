"""One small interface for motor-drive protocols on CAN, and generic, self-describing configs.

In the spirit of python-can's ``BusABC``: `CanDriveBackend` (this layer's backend) talks to any drive through
`DriveProtocol`; `cia402.Cia402Protocol` and `vesc.VescProtocol` are the back ends. The bus
(`bus.DriveBus`) owns the socket, the receive thread and error handling; a protocol only encodes
and decodes frames and keeps the drive's state.

Configs are dataclasses whose fields carry their own description, unit and allowed range in
``dataclasses.field(metadata=...)``, so the ROS node can declare one ROS parameter per field
without knowing the protocol (see `parameters`). No ROS imports here.

Units: V, s, rad, rad/s, A, m, N m/A.
"""
from __future__ import annotations

import abc
import dataclasses
import math
import time
import typing

import can

from conveyor_ros.backend import BackendError
from conveyor_ros.config import ParameterError, Settings, setting, specs

__all__ = [
    'BackendError', 'ConfigBase', 'DriveConfig', 'DriveFeedback', 'DriveProtocol', 'param',
    'parameters', 'config_from_dict',
]


def param(default, description: str, *, unit: str = '', min: float | None = None,
          max: float | None = None, choices: typing.Sequence | None = None):
    """A drive or bus setting: `config.setting`, read-only (the bus and drive are set up from
    it once, at configure)."""
    return setting(default, description, unit=unit, min=min, max=max, choices=choices,
                   read_only=True)


def parameters(config_cls_or_obj) -> list[dict]:
    """Describe every field: name, type, default, description, unit, min/max or choices."""
    return [dict(spec.meta, name=spec.name, type=spec.kind, default=spec.default)
            for spec in specs(config_cls_or_obj)]


def config_from_dict(cls, values: typing.Mapping | None, *, prefix: str = ''):
    """Build ``cls`` from a mapping, rejecting unknown keys; errors carry ``prefix + name``."""
    return cls.from_mapping(values, prefix=prefix)


@dataclasses.dataclass(frozen=True)
class ConfigBase(Settings):
    """A bus or drive config: a frozen `config.Settings` (checked when built), which can say
    its errors under the names the driver node gives its fields (``bus.``, ``drive.``)."""

    def validate(self, prefix: str = '') -> None:
        """Check again (e.g. after ``replace``); ParameterError names ``prefix + field``."""
        try:
            dataclasses.replace(self)
        except ParameterError as error:
            raise error.renamed(prefix + error.name) from None


@dataclasses.dataclass(frozen=True)
class DriveConfig(ConfigBase):
    """Fields every drive protocol has; protocol configs extend it (flat names)."""

    motor_radius: float = param(0.1, 'Radius r of the motor pulley driving the belt; the load '
                                'position estimate is r * motor_angle when there is no load sensor',
                                unit='m', min=1e-4, max=10.0)
    torque_constant: float = param(2.0, 'Motor torque constant K_m used for motor_torque = '
                                   'K_m * motor_current', unit='N m/A', min=0.0, max=100.0)
    # the armature (Table 1 defaults): how a voltage command becomes a torque on a torque drive
    # and a torque command a voltage on a voltage drive (conveyor_ros.actuation)
    resistance: float = param(1.0, 'Armature resistance R of the motor', unit='ohm', min=1e-6,
                              max=1e4)
    inductance: float = param(0.5, 'Armature inductance L of the motor', unit='H', min=1e-9,
                              max=1e3)
    back_emf_constant: float = param(0.1, 'Back-emf constant K_b of the motor', unit='V s/rad',
                                     min=0.0, max=100.0)
    connect_timeout: float = param(2.0, 'How long configure waits to find the drive (heartbeat '
                                   'or first status frame)', unit='s', min=0.01, max=60.0)
    state_timeout: float = param(0.5, 'How long enable, disable and recover wait for the drive '
                                 'to confirm a state change', unit='s', min=0.01, max=10.0)
    stale_periods: float = param(3.0, 'Feedback is stale (a fault) after this many feedback '
                                 'periods (or control periods, if longer) without a status '
                                 'frame, but never sooner than stale_min_time', unit='',
                                 min=1.0, max=1000.0)
    stale_min_time: float = param(0.1, 'Floor of the stale-feedback limit: stale after '
                                  'max(stale_periods periods, this); also the longest a frame '
                                  'may wait between reception and decoding while enabled. '
                                  'Shorter stops the motor sooner when feedback dies, but '
                                  'ordinary desktop stalls (tens of ms) would then fault the '
                                  'drive; the drive\'s own command timeout and heartbeat still '
                                  'stop the motor if the master dies', unit='s', min=0.0,
                                  max=10.0)


@dataclasses.dataclass(frozen=True)
class DriveFeedback:
    """The latest decoded measurement, before the backend adds estimates and torque."""

    time: float  # s, when the frame carrying motor_angle was received (time.monotonic clock)
    motor_angle: float  # rad
    motor_velocity: float  # rad/s
    motor_current: float  # A
    load_position: float | None = None  # m, None when the rig has no load sensor
    load_time: float | None = None  # s, receive time of load_position (monotonic clock)
    #: N m, the torque the drive itself reports (CiA 402 0x6077); None: torque_constant * current
    motor_torque: float | None = None


class DriveProtocol(abc.ABC):
    """A motor drive on a CAN bus, seen through its frames.

    Threads: `handle` runs on the bus's receive thread; everything else on the caller's.
    Implementations guard their shared state with a lock.
    """

    #: short name: 'cia402', 'vesc'
    name: str = 'drive'
    #: what the drive's command frame carries: 'voltage' (V at the motor terminals: CiA 402
    #: vendor voltage object, VESC duty) or 'torque' (N m at the shaft: CiA 402 CST target
    #: torque, VESC current). A protocol with a ``command_mode`` setting sets it per instance.
    command_interface: str = 'voltage'

    def __init__(self, config: DriveConfig):
        config.validate()
        self.config = config
        self.bus = None  # set by connect()
        #: the control period the node runs at (s), 0 when not known; set by the backend
        self.cycle_period = 0.0
        #: monotonic s at which the backend's update judged the drive fit to command (its
        #: fault checks passed); None outside an update, where a command counts from its start
        self.judged_at: float | None = None

    @abc.abstractmethod
    def filters(self) -> list[dict]:
        """python-can filter dicts for the drive's frames (kernel filters on SocketCAN)."""

    @abc.abstractmethod
    def connect(self, bus, timeout: float) -> None:
        """Find and configure the drive over ``bus`` (a `DriveBus`, already open).

        Raises BackendError naming interface, channel and node id when the drive is not found.
        """

    @abc.abstractmethod
    def enable(self) -> None:
        """Make the drive apply the commanded voltage, starting from 0 V. Raises BackendError."""

    @abc.abstractmethod
    def disable(self, wait: bool = True) -> bool:
        """Switch the power stage off. With ``wait`` send and wait for confirmation (bounded);
        without it only change the state carried by the next `command_voltage` frame (so a
        fault reaction inside `update` still sends one frame per period). Never raises."""

    @abc.abstractmethod
    def quick_stop(self) -> None:
        """Stop the motor as fast as the drive can; sends immediately. Never raises."""

    @abc.abstractmethod
    def recover(self) -> tuple[bool, str]:
        """Clear the drive's own fault if its cause is gone (fault reset, ...)."""

    @abc.abstractmethod
    def command_voltage(self, volts: float) -> float | None:
        """Send exactly one command frame: ``volts`` when enabled, else the disabled command.

        Returns the voltage the frame commands (after drive limits, 0 when disabled),
        or None when the frame could not be sent.
        """

    def command_torque(self, newton_metres: float) -> float | None:
        """Torque drives: send exactly one command frame, ``newton_metres`` when enabled, else
        the disabled command. Returns the torque the frame commands (after the drive's limits,
        0 when disabled), or None when the frame could not be sent."""
        raise BackendError(f'{self.name}: this drive takes {self.command_interface}, not torque')

    def torque_limit(self) -> float:
        """Torque drives: the most torque the drive applies (N m; e.g. CiA 402 0x6072), inf
        when it has no limit of its own."""
        return math.inf

    def command_zero(self) -> float | None:
        """One command frame of zero (0 V or 0 N m, whichever the drive takes): what every way
        out sends. Returns as `command_voltage` / `command_torque` do."""
        if self.command_interface == 'torque':
            return self.command_torque(0.0)
        return self.command_voltage(0.0)

    @abc.abstractmethod
    def handle(self, msg: can.Message, stamp: float | None = None) -> bool:
        """Decode one received frame; False when it is unexpected (unknown ID, wrong length,
        garbage), so the bus counts it. Must not raise for any frame. ``stamp``: its receive
        time on the ``time.monotonic`` clock (`bus.receive_time`); None: now."""

    @abc.abstractmethod
    def feedback(self) -> DriveFeedback | None:
        """The latest measurement, None before the first one."""

    @abc.abstractmethod
    def faults(self) -> list[str]:
        """Reasons the drive cannot be driven now (empty when fine)."""

    @property
    @abc.abstractmethod
    def feedback_period(self) -> float:
        """Expected time between feedback frames (s), for staleness supervision."""

    def supply_voltage(self) -> float:
        """V the drive can put on the motor at most, inf when unknown (a CiA 402 drive's DC
        link is not read)."""
        return math.inf

    def current_interval(self, period: float) -> float:
        """s between fresh armature-current measurements at control ``period`` (s): how old
        the current a loop closed on it sees. Default: the feedback period."""
        return self.feedback_period

    @property
    def enabled(self) -> bool:
        return False

    def diagnostics(self) -> dict:
        """Key/values for the diagnostics status."""
        return {}

    def close(self) -> None:
        """Stop background work (heartbeat producer, ...). The bus is closed by its owner."""

    # helpers shared by the protocols --------------------------------------------------------
    def stood_still(self, started: float) -> bool:
        """The caller's thread stood still longer than stale_min_time between judging the
        drive (`judged_at`; else ``started``, the command's own start, monotonic s) and now:
        a stopped or starved process. Its command is that old and went unsupervised, so a
        protocol sends its zero in its place (the next update faults on the stall). A stop
        after this check, inside the send itself, is not covered."""
        since = self.judged_at if self.judged_at is not None else started
        return time.monotonic() - since > self.config.stale_min_time

    def _where(self) -> str:
        """'interface X channel Y' for operator messages."""
        bus = self.bus
        if bus is None:
            return 'an unopened bus'
        return f'interface {bus.config.interface!r} channel {bus.config.channel!r}'
