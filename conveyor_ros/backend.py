"""The backend contract: one small ABC between the shared ROS node and a conveyor backend.

In the spirit of ros2_control's hardware interfaces (and python-can's ``BusABC``): the ROS node
(`conveyor_ros.nodes.node_core`) owns topics, services, parameters, limits, watchdog and
diagnostics; a backend owns the plant. Two backends implement this: the simulated plant
(`conveyor_ros.plant.backend.SimulatedConveyor`) and a CAN motor drive
(`conveyor_ros.drive.backend.CanDriveBackend`). No ROS imports here, so both stay ROS-free.

The node calls, once per control period, in this order::

    backend.write(voltage)   # already limited and watchdog-checked by the node
    backend.update(period)   # simulator: advance the plant; drive: send, receive, supervise
    feedback = backend.read()

The contract both keep (docs/interface.md, "Timing"): a `Feedback` is stamped with the time its
values were sampled and names (``period``) the update whose period ended at that sample; the
node publishes with it the voltage applied over that period. `actuation_delay` says how many
updates after its write a command is first applied (a simulated rig's delay; a drive applies
the command its update sends).

Units are SI throughout: volts, seconds, radians, metres, amperes, newton metres.
"""
from __future__ import annotations

import abc
import dataclasses
import enum
import math

from conveyor_ros.errors import ConveyorError


class BackendError(ConveyorError, RuntimeError):
    """A backend could not do what was asked (open the bus, find the drive, ...).

    The message is meant for the operator: it names what was tried (interface, channel,
    node id, parameter) and what to check.
    """


class DriveNotFound(BackendError):
    """Nothing answered where the drive should be (not powered yet, not wired, wrong id): the
    one configure failure that waiting can cure (the driver's autostart tries again)."""


class Health(enum.IntEnum):
    """Matches diagnostic_msgs/DiagnosticStatus levels, without importing ROS."""

    OK = 0
    WARN = 1
    ERROR = 2


@dataclasses.dataclass(frozen=True)
class MotorConstants:
    """The DC motor's armature (the paper's L di/dt = V - R i - K_b omega, torque K_m i);
    defaults are Table 1's."""

    resistance: float = 1.0  # ohm, R
    inductance: float = 0.5  # H, L
    back_emf_constant: float = 0.1  # V s/rad, K_b
    torque_constant: float = 2.0  # N m/A, K_m


@dataclasses.dataclass(frozen=True)
class Feedback:
    """One measurement of the conveyor, as a controller sees it."""

    time: float  # s, when the values were sampled: simulation time, or (a drive) monotonic time
    motor_angle: float  # rad
    motor_velocity: float  # rad/s
    motor_current: float  # A (armature)
    motor_torque: float  # N m (K_m * current)
    load_position: float  # m
    load_velocity: float  # m/s
    load_is_estimate: bool = False  # True when load_position is r * motor_angle, not a sensor
    #: the backend's `update_count` of the update whose period ended at this sample (the
    #: voltage published with it is that period's); None: the latest update's
    period: int | None = None


@dataclasses.dataclass(frozen=True)
class Status:
    """What a backend says about itself for diagnostics."""

    health: Health
    message: str
    values: dict  # str -> str|int|float, shown as diagnostic key/values
    fault: str = ''  # non-empty while a fault holds the plant at 0 V


class ConveyorBackend(abc.ABC):
    """A conveyor the shared ROS interface can drive: simulated or real."""

    #: short name shown in diagnostics ("simulator", "cia402", "vesc")
    name: str = 'backend'
    #: its time is its own (simulated): it can stop while paused, run faster or slower than the
    #: wall clock and be published as /clock. A real drive's time is the wall clock's.
    can_freeze_time: bool = False

    @abc.abstractmethod
    def configure(self) -> None:
        """Open resources and find the plant; raise BackendError with a clear reason."""

    @abc.abstractmethod
    def activate(self) -> None:
        """Make the plant accept commands, starting at 0 V."""

    @abc.abstractmethod
    def deactivate(self) -> None:
        """Command 0 V, then stop accepting commands (disable a drive). Must not raise."""

    @abc.abstractmethod
    def cleanup(self) -> None:
        """Release resources (close the bus). Calls deactivate first if still active."""

    #: number of `update` calls so far (the periods `Feedback.period` counts in)
    update_count: int = 0
    #: updates between a `write` and the first period that applies it (0: that update's)
    actuation_delay: int = 0
    #: the node's io delay measurement is only a lower bound: a real drive's own time from a
    #: frame's arrival to its power stage is not seen by the node (the fit of a record finds it)
    io_delay_is_lower_bound: bool = False

    #: what the plant takes natively: 'voltage' (V at the motor terminals) or 'torque' (N m
    #: at the motor shaft, a torque drive). The node turns the other kind into it
    #: (`conveyor_ros.actuation.Actuator`), so a controller never needs to know which.
    command_interface: str = 'voltage'

    @abc.abstractmethod
    def write(self, voltage: float) -> None:
        """Set the voltage held over the next period (V). Already within limits. A torque
        backend only gets 0 here (its way of stopping); commands go to `write_torque`."""

    def stop(self) -> None:
        """Zero now, whatever is on its way (a stop: no command, the watchdog, a travel limit,
        a signal, a failed cycle): 0 V, or 0 N m on a torque drive. A backend that delays
        its commands (the simulator's actuation_delay) must not delay this one."""
        self.write(0.0)

    def write_torque(self, torque: float) -> None:
        """Torque backends: set the motor torque held over the next period (N m)."""
        raise NotImplementedError(f'{self.name} takes {self.command_interface}, not torque')

    def applied_torque(self) -> float:
        """Torque backends: the torque the drive was last told to apply (0 while faulted or
        disabled)."""
        return 0.0

    def torque_limit(self) -> float:
        """Torque backends: the largest torque the drive applies (N m; its own limit, e.g.
        CiA 402 0x6072), inf when it has none."""
        return math.inf

    def applying(self) -> bool:
        """The plant takes commands now (enabled, not faulted)."""
        return not self.fault()

    def motor_constants(self) -> 'MotorConstants':
        """The motor's electrical constants, for turning one kind of command into the other."""
        return MotorConstants()

    def supply_voltage(self) -> float:
        """Torque backends: the largest voltage the drive can put on the motor (V; its supply
        times its largest duty), inf where the driver does not know it."""
        return math.inf

    def measurement_interval(self, period: float) -> float:
        """s between fresh measurements of the armature current at control ``period`` (s), at
        least ``period``: a current loop closed on it must be slow against that. Default: a
        new one each period."""
        return period

    @abc.abstractmethod
    def update(self, period: float) -> None:
        """Advance one control period (s)."""

    @abc.abstractmethod
    def read(self) -> Feedback:
        """The latest measurement."""

    @abc.abstractmethod
    def status(self) -> Status:
        """Health for diagnostics; ERROR with a fault reason while faulted."""

    def recover(self) -> tuple[bool, str]:
        """Try to clear a fault; returns (success, message). Default: nothing to recover."""
        return True, 'nothing to recover'

    def reset(self) -> tuple[bool, str]:
        """Return to the initial state where that means something (the simulator)."""
        return False, f'{self.name} cannot be reset'

    def applied_voltage(self) -> float:
        """The voltage the plant really receives now (0 while faulted or disabled)."""
        return 0.0

    def fault(self) -> str:
        """The latched fault's reason, '' if none. Called every period, so it must be cheap;
        the node logs each new one once. Default '': a backend that logs its faults itself."""
        return ''
