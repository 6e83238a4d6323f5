"""Test rigs and doubles for the drive layer: an emulated drive and a `CanDriveBackend` on one
private bus, and `FaultInjector`, a bus factory whose buses can report a full transmit queue
(ENOBUFS) or vanish (ENODEV).

Used by test/test_drive_*.py and test/scenarios/drive_rig.py (test/helpers is on their sys.path:
test/conftest.py, test/scenarios/_paths.py); not part of the installed package. Timing is generous
on purpose (heartbeat and staleness limits of hundreds of ms): tests check behaviour, never speed,
and must pass on a loaded machine. No ROS imports.
"""
from __future__ import annotations

import dataclasses
import errno
import itertools
import os
import threading
import time
import typing

import can

from conveyor_ros.drive.backend import CanDriveBackend, make_backend
from conveyor_ros.drive.bus import BusConfig
from conveyor_ros.drive.cia402.config import Cia402Config
from conveyor_ros.drive.emulation import make_emulator, make_plant
from conveyor_ros.drive.vesc.config import VescConfig

#: control period handed to update(); the stale limit is 3 of these, at least 0.5 s
PERIOD = 0.1
#: pause between update() calls in the rigs' loops
TICK = 0.02

_counter = itertools.count()


def unique_channel(name: str) -> str:
    """A virtual channel nobody else in this process uses."""
    return f'{name}-{os.getpid()}-{next(_counter)}'


def wait_until(condition: typing.Callable[[], typing.Any], timeout: float = 10.0,
               interval: float = 0.01, on_tick: typing.Callable[[], None] | None = None):
    """Poll ``condition`` until truthy (returned) or raise AssertionError after ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        if on_tick is not None:
            on_tick()
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f'condition not met within {timeout} s')
        time.sleep(interval)


def cia402_test_config(**changes) -> Cia402Config:
    """Defaults with timing slack for loaded machines (a stall of the test process longer
    than the stale limit, 0.5 s here, faults the drive: it is a stalled driver)."""
    values = dict(drive_heartbeat_period=0.05, drive_heartbeat_timeout=0.6,
                  master_heartbeat_period=0.05, master_heartbeat_timeout=0.6,
                  tpdo_period=0.01, command_timeout=0.8, state_timeout=3.0, connect_timeout=3.0,
                  stale_min_time=0.5, sync_timeout=0.6)
    values.update(changes)
    return Cia402Config(**values)


def vesc_test_config(**changes) -> VescConfig:
    # a bus voltage window wide enough for the 24 V and 36 V emulated supplies of the tests
    values = dict(status_period=0.01, state_timeout=3.0, connect_timeout=3.0,
                  max_bus_voltage=48.0, stale_min_time=0.5)
    values.update(changes)
    return VescConfig(**values)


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
        self._stall: tuple | None = None  # (seconds, then, thread name, arbitration id)
        self._lock = threading.Lock()

    def stall_next_send(self, seconds: float, then: typing.Callable[[], None] | None = None,
                        thread_name: str | None = None,
                        arbitration_id: int | None = None) -> None:
        """The next send (from the thread called ``thread_name``, if given: e.g. the control
        loop's, not a heartbeat's; of a frame with ``arbitration_id``, if given) blocks for
        ``seconds``, then ``then()`` runs: a stalled control cycle whose frame goes out late."""
        with self._lock:
            self._stall = (seconds, then, thread_name, arbitration_id)

    def _take_stall(self, msg: can.Message):
        with self._lock:
            stall = self._stall
            if stall is None or stall[2] not in (None, threading.current_thread().name) \
                    or stall[3] not in (None, msg.arbitration_id):
                return None
            self._stall = None
        return stall[:2]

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
        stall = self._injector._take_stall(msg)
        if stall is not None:
            seconds, then = stall
            time.sleep(seconds)
            if then is not None:
                then()
        error = self._injector._send_error()
        if error is not None:
            raise error
        self._bus.send(msg, timeout)

    def shutdown(self):
        self._bus.shutdown()


# rigs ------------------------------------------------------------------------------------------
@dataclasses.dataclass
class Rig:
    """An emulator and a backend on a private virtual channel."""

    protocol: str
    emulator: typing.Any
    backend: CanDriveBackend
    injector: FaultInjector
    plant: typing.Any

    def run(self, seconds: float, voltage: float | None = None, period: float = PERIOD) -> None:
        """Call write/update/read like the node does, every TICK, for ``seconds``."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.tick(voltage, period)
            time.sleep(TICK)

    def tick(self, voltage: float | None = None, period: float = PERIOD) -> None:
        if voltage is not None:
            self.backend.write(voltage)
        self.backend.update(period)
        self.backend.read()

    def wait(self, condition, timeout: float = 10.0, voltage: float | None = None):
        """Keep the node's loop running while waiting for ``condition``."""
        return wait_until(condition, timeout, interval=TICK,
                          on_tick=lambda: self.tick(voltage))

    def close(self) -> None:
        try:
            self.backend.cleanup()
        finally:
            self.emulator.close()


def make_rig(protocol: str, drive_config=None, *, real_time: bool = True, rate_hz: float = 200.0,
             name: str = 'rig', configure: bool = True, plant=None, period: float = 0.0,
             **emulator_kwargs) -> Rig:
    """Emulator (started in real time unless ``real_time`` is False) + configured backend whose
    bus comes from a `FaultInjector`; ``period``: the backend's control period (0: unknown)."""
    if drive_config is None:
        drive_config = cia402_test_config() if protocol == 'cia402' else vesc_test_config()
    bus_config = BusConfig(interface='virtual', channel=unique_channel(name),
                           reopen_delay_min=0.02, reopen_delay_max=0.2)
    plant = plant if plant is not None else make_plant()
    emulator = make_emulator(protocol, plant, bus_config, drive_config, **emulator_kwargs)
    emulator.open()
    if real_time:
        emulator.start(rate_hz)
    injector = FaultInjector()
    backend = make_backend(protocol, bus_config, drive_config, bus_factory=injector,
                           period=period)
    rig = Rig(protocol, emulator, backend, injector, plant)
    if configure:
        try:
            backend.configure()
        except BaseException:
            emulator.close()
            raise
    return rig


def own_stall(reason: str) -> bool:
    """A fault the driver explains by its own stall (a frame decoded past the stale limit
    after it arrived, no update for longer than it): the machine held the process, which the
    driver rightly answered. Anything else (an EMCY, sync loss, stale feedback while the driver
    ran on time, a refused SDO) is the product's."""
    return 'the driver stalled' in reason or 'control loop stalled' in reason
