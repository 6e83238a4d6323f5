"""``ros2 run conveyor_ros driver``: a real DC motor drive over CAN behind the same conveyor
interface as the simulator (topics, services, parameters, diagnostics, watchdog, limits).

A lifecycle node: configure opens the bus and finds the drive; activate enables it at 0 V and
starts the control loop; deactivate, cleanup, shutdown and errors command 0 V and disable.
With ``autostart: true`` (default) it walks itself to active, so ``ros2 run`` just works.
Extra services: ``~/enable`` (configure if needed, then activate), ``~/disable`` (deactivate),
``~/recover`` (std_srvs/Trigger): enable and disable are the lifecycle transitions, so
``get_state`` always says whether the drive is enabled.
"""
from __future__ import annotations

import dataclasses
import functools
import sys

from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from std_srvs.srv import Trigger

from ..backend import BackendError, DriveNotFound
from ..config import ParameterError, Settings, setting, specs
from ..drive.backend import PROTOCOLS, make_backend
from ..drive.bus import BusConfig, BusFactory
from ..realtime import set_fifo
from .node_core import ConveyorNodeCore
from .params import declare, declare_settings, show_value
from .run import reason, run


@dataclasses.dataclass(frozen=True)
class DriverSettings(Settings):
    """The driver node's own settings; ``bus.*`` and ``drive.*`` come from the protocol's
    config dataclasses."""

    protocol: str = setting('cia402', 'drive protocol', choices=sorted(PROTOCOLS),
                            read_only=True)
    autostart: bool = setting(True, 'configure and activate at start', read_only=True)
    motor_file: str = setting('', "a simulator params file (conveyor-model fit's fitted.yaml, "
                              'config/conveyor.yaml) whose resistance, inductance, '
                              'back_emf_constant and torque_constant are the motor\'s: they '
                              'replace drive.resistance, drive.inductance, '
                              'drive.back_emf_constant and drive.torque_constant (empty: those)',
                              read_only=True)


#: the plant parameters that are the motor's armature: the same names as drive.* fields
MOTOR_CONSTANTS = ('resistance', 'inductance', 'back_emf_constant', 'torque_constant')


def motor_constants_from(path: str) -> dict:
    """The motor constants of a simulator params file ('' : none), checked as the plant's;
    ParameterError (naming motor_file) when the file cannot be read."""
    if not path:
        return {}
    from ..plant.parameters import PlantParameters
    from ..twin.paramfile import read_simulator_parameters
    try:
        params = PlantParameters.from_mapping(read_simulator_parameters(path))
    except ParameterError as error:
        raise ParameterError('motor_file', path, f'a simulator params file with valid motor '
                                                 f'constants ({error})') from None
    return {name: getattr(params, name) for name in MOTOR_CONSTANTS}


class DriverNode(LifecycleNode):
    NODE_NAME = 'conveyor_driver'

    def __init__(self, bus_factory: BusFactory | None = None, **node_options):
        """``bus_factory`` makes the python-can bus (default: ``can.Bus``); tests pass one whose
        buses fail on demand (``FaultInjector`` in test/helpers/drive_rigs.py)."""
        super().__init__(self.NODE_NAME, **node_options)
        self._bus_factory = bus_factory
        self.driver_settings = declare_settings(self, DriverSettings)
        self.core = ConveyorNodeCore(self, self._make_backend)
        self.backend = self.core.backend
        # the bus's threads judge the drive's feedback: as real-time as the loop they serve
        self.backend.realtime_priority = self.core.settings.realtime_priority
        self._active = False
        self._last_error = ''  # why the last transition failed (the services' answer)
        self._not_found = False  # the last configure found no drive at all (DriveNotFound)
        self._waiting_logged = False
        self._retry_timer = None
        for name, handler in (('enable', self._on_enable), ('disable', self._on_disable),
                              ('recover', self._on_recover)):
            self.create_service(Trigger, f'~/{name}', handler)

    def start(self) -> None:
        """``autostart``: configure and activate. After construction, so that a signal during
        configure (finding the drive can take seconds) still finds a node to shut down.

        A drive that is not there yet (not powered, or started at the same moment as this
        node, as two terminals or a launch file do) is waited for: configure is tried again
        every `AUTOSTART_RETRY` s until it answers, the services answering meanwhile. Any
        other configure failure (a drive that answers wrongly) stays as it is."""
        # this thread runs configure and activate, then the executor. From the enable on, the
        # bus's real-time threads feed and watch the drive, and they need the GIL this thread
        # holds: at normal scheduling another process preempting it stalled them past the
        # drive's RPDO deadline (priority inversion). So it runs as the interface's executor
        # thread will (one below the loop) from here on.
        self.core.prepare()  # before the drive is met: from the configure on, no GIL hold
        priority = self.core.settings.realtime_priority
        if priority:
            problem = set_fifo(max(1, priority - 1))
            if problem:
                self.get_logger().warning(f'realtime_priority {priority} not granted ({problem});'
                                          f' configure and enable run at normal scheduling')
        if self.driver_settings.autostart:
            self._autostart()

    #: s between two autostart configure attempts while no drive answers
    AUTOSTART_RETRY = 0.5

    def _autostart(self) -> None:
        if self._retry_timer is not None:
            self._retry_timer.cancel()
            self.destroy_timer(self._retry_timer)
            self._retry_timer = None
        if self._state() != 'unconfigured':
            return  # ~/enable got there first
        if self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
            self.trigger_activate()
        elif self._not_found:
            if not self._waiting_logged:
                self._waiting_logged = True
                self.get_logger().info(f'autostart: waiting for the drive, trying again every '
                                       f'{self.AUTOSTART_RETRY:g} s (further failures at debug '
                                       f'level)')
            self._retry_timer = self.create_timer(self.AUTOSTART_RETRY, self._autostart)

    def halt(self) -> None:
        """On a signal, at once: 0 V from the next control period on (the rest follows)."""
        self.core.halt()

    def _make_backend(self, period: float):
        protocol = self.driver_settings.protocol
        values = declare(self, specs(BusConfig, 'bus.') + specs(PROTOCOLS[protocol][1], 'drive.'))
        bus = {k[len('bus.'):]: v for k, v in values.items() if k.startswith('bus.')}
        drive = {k[len('drive.'):]: v for k, v in values.items() if k.startswith('drive.')}
        motor = motor_constants_from(self.driver_settings.motor_file)
        drive.update(motor)
        backend = make_backend(protocol, bus, drive, self._bus_factory, period)
        for name, value in motor.items():  # what the node uses, for all that reads them
            show_value(self, f'drive.{name}', float(value))
        return backend

    # --- lifecycle ---
    def on_configure(self, state) -> TransitionCallbackReturn:
        self.core.prepare()  # done in start(); here for a node driven by lifecycle calls alone
        try:
            self.backend.configure()
        except BackendError as error:
            self._last_error = f'configure failed: {reason(error)}'
            # waiting for a drive: its first failure said why, the retries say it at debug
            log = self.get_logger().debug if self._waiting_logged and isinstance(
                error, DriveNotFound) else self.get_logger().error
            log(self._last_error)
            self._not_found = isinstance(error, DriveNotFound)
            return TransitionCallbackReturn.FAILURE
        self._not_found = False
        self.get_logger().info(f'{self.backend.name} drive found on {self.backend.bus_config.interface}'
                               f' {self.backend.bus_config.channel}')
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state) -> TransitionCallbackReturn:
        try:
            self.backend.activate()
        except BackendError as error:
            self._last_error = f'activate failed: {reason(error)}'
            self.get_logger().error(self._last_error)
            return TransitionCallbackReturn.FAILURE
        self.core.start()
        self._active = True
        self.get_logger().info(f'drive enabled at {self.core.actuator.zero}; control loop running')
        return super().on_activate(state)

    def _zero_and_disable(self) -> None:
        """Zero volts first, then disable: on every way out."""
        if self._active:
            self.core.stop()
            self._active = False
        self.backend.deactivate()

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self._zero_and_disable()
        return super().on_deactivate(state)

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        self._zero_and_disable()
        self.backend.cleanup()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        self.shutdown_drive()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state) -> TransitionCallbackReturn:
        self._zero_and_disable()
        return TransitionCallbackReturn.SUCCESS

    def shutdown_drive(self) -> None:
        self._zero_and_disable()
        self.backend.cleanup()

    # --- services: ~/enable and ~/disable are the lifecycle transitions, so the node's
    # lifecycle state always says whether the drive is enabled ---
    def _state(self) -> str:
        return self._state_machine.current_state[1]

    def _on_enable(self, request, response):
        if self._state() == 'active':
            response.success, response.message = True, 'already enabled'
            return response
        self._last_error = ''
        if self._state() == 'unconfigured' and \
                self.trigger_configure() != TransitionCallbackReturn.SUCCESS:
            response.success = False
            response.message = self._last_error or 'configure failed'
            return response
        if self._state() != 'inactive':
            response.success, response.message = False, f'cannot enable from {self._state()}'
            return response
        if self.trigger_activate() != TransitionCallbackReturn.SUCCESS:
            response.success = False
            response.message = self._last_error or 'activate failed'
            return response
        response.success, response.message = True, f'drive enabled at {self.core.actuator.zero}'
        return response

    def _on_disable(self, request, response):
        if self._state() == 'active':
            self.trigger_deactivate()
        else:
            self._zero_and_disable()  # whatever the state: 0 V and disabled
        response.success, response.message = True, f'drive disabled at {self.core.actuator.zero}'
        return response

    def _on_recover(self, request, response):
        # the interface's travel-limit fault (refused while the load is outside), then the drive's
        response.success, response.message = self.core.recover()
        return response


def main(args=None, node_class: type[DriverNode] = DriverNode,
         bus_factory: BusFactory | None = None) -> int:
    """``node_class`` and ``bus_factory`` are seams for tests (a subclass that adds a fault, a
    bus that fails on demand); ``ros2 run`` uses the defaults."""
    return run(functools.partial(node_class, bus_factory=bus_factory), args,
               start=node_class.start, on_signal=node_class.halt,
               on_exit=node_class.shutdown_drive, node_name=node_class.NODE_NAME)


if __name__ == '__main__':
    sys.exit(main())
