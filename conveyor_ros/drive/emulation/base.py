"""What both drive emulators share: a `DriveBus`, the plant they drive, a real-time thread, the
command record and frame injection.

Each emulator owns a `DriveBus` and a plant with the API of ``conveyor_ros.plant.simulation.Plant``
(``advance(voltage, duration)``, ``time``, ``motor_angle``, ``motor_velocity``,
``armature_current``, ``load_position``, ``load_velocity``, ``reset()``). It runs either in real
time (`start`: a thread stepping the plant each period) or by hand (`step`, for deterministic
tests). The emulators use the protocols' own config, frame and object-dictionary modules (never
their masters), so both sides agree on scaling, and the CiA 402 one loads the same EDS.

Fault injection hooks (for tests): stop heartbeat / status frames, EMCY, fault state, garbage /
wrong-length / unknown-id frames, error frames (bus-off, error passive). Every emulator records
the last command frame it received, decoded to volts. No ROS imports.
"""
from __future__ import annotations

import abc
import collections
import logging
import threading
import time
import typing

import can

from conveyor_ros.drive.bus import BusConfig, DriveBus, LogThrottle, make_error_frame

logger = logging.getLogger(__name__)


def make_plant(params_file: str | None = None, step: float = 1e-3, model: str = 'nonlinear'):
    """The conveyor plant (``conveyor_ros.plant.simulation.Plant``) with parameters from
    ``params_file`` (config/conveyor.yaml; Table 1 defaults without one)."""
    # imported here: numba and the plant's kernels load only when an emulator needs a plant
    from conveyor_ros.plant.parameters import PlantParameters
    from conveyor_ros.plant.simulation import Plant
    params = PlantParameters.from_yaml(params_file) if params_file else PlantParameters()
    plant = Plant(params, model=model, step=step)
    # the first step loads or compiles the numba kernels (up to seconds): do it now, not while
    # the emulator must answer SDO requests in time
    plant.advance(0.0, step)
    plant.reset()
    return plant


class DriveEmulator(abc.ABC):
    """Shared by both emulators: bus, plant, real-time thread, command record, frame injection."""

    def __init__(self, plant, bus_config: BusConfig, filters: list[dict], name: str):
        self.plant = plant
        #: called with the volts of every command the drive receives (tests and tools watch)
        self.command_listeners: list[typing.Callable[[float], None]] = []
        self.bus = DriveBus(bus_config, filters, self._receive, name=f'{name}-emulator')
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._status_enabled = True
        #: decoded volts of the last command frame received, its monotonic time, and count
        self.last_command_volts: float | None = None
        #: N m of the last torque command received (a drive in a torque mode), None before one
        self.last_command_torque: float | None = None
        self.last_command_time: float | None = None
        self.commands_received = 0
        self._applied_voltage = 0.0
        #: monotonic times at which the power stage went from a voltage to none (the drive's
        #: own account of when it stopped applying: a fault, a disable, a 0 V command)
        self.stopped_applying: list[float] = []
        self.steps = 0
        #: the drive's own account of its faults: dicts with ``time`` (monotonic), ``reason``,
        #: and for a watchdog ``silent`` (s since what it watches last came), ``limit`` (s) and
        #: ``lateness`` (s the supervising step came after its schedule: the machine's share)
        self.fault_log: list[dict] = []
        self._step_due: float | None = None  # monotonic time the last step was due
        self._next_due: float | None = None  # the real-time schedule's next step (`start`)
        self._period = 0.0  # s, that schedule's step
        self._step_late = 0.0  # s the running step judges after its schedule
        self._step_now: float | None = None  # monotonic time the running step began
        self._applied_range: list[float] | None = None  # [min, max] V since `take_report`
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
        self._stop.clear()
        with self._lock:
            self._period = 1.0 / rate_hz
            self._next_due = time.monotonic()

        def run():
            while not self._stop.is_set():
                with self._lock:
                    self._run_due(time.monotonic(), steps=1)
                    delay = self._next_due - time.monotonic()
                self._stop.wait(max(0.0, delay))

        self._thread = threading.Thread(target=run, daemon=True, name='drive-emulator')
        self._thread.start()

    def _run_due(self, until: float, steps: int | None = None) -> None:
        """The plant steps of the real-time schedule due at or before ``until`` (monotonic s),
        at most ``steps`` of them; the caller holds the lock."""
        if self._next_due is None:
            return
        backlog = until - self._next_due
        if backlog > 0.1:
            # far behind (this thread or the machine stalled): the plant runs on over the
            # time missed, in one step at the voltage in force, as hardware does while its host
            # stalls; no burst of steps (and status frames) to catch up. Dropping that time
            # made a stalled rig's plant lag the clock its records are stamped with.
            # (judged at its end, when it runs: that much after the schedule)
            self.step(backlog, due=until, late=backlog)
            self._next_due = until
            return
        ran = 0
        while self._next_due <= until and (steps is None or ran < steps):
            self.step(self._period, due=self._next_due)
            self._next_due += self._period
            ran += 1

    def _receive(self, msg: can.Message, stamp: float) -> bool:
        """Receive thread: a frame takes effect at its receive time. The steps due before it
        run first, at the voltage in force before it: a stall of both threads (a loaded
        machine) must not apply a command that came late in the stall to the plant time
        before it, which hardware's power stage spent on the old one (a record then shows a
        voltage step earlier than the driver sent it, and no model fits it). The lock is held
        from the catch-up to the frame's effect: released between them, the stepping thread
        ran the steps due after the frame at the old voltage while this thread was preempted
        (a loaded CI run: a command applied 2.7 ms after it was sent, at 2 ms steps)."""
        with self._lock:
            if self._thread is not None and not self._stop.is_set():
                self._run_due(stamp)
            return self._handle(msg, stamp)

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

    def step(self, dt: float, due: float | None = None, late: float = 0.0) -> None:
        """Supervise, then advance the plant by ``dt`` (whole plant steps) at the voltage the
        drive applies, then send the status frames that are due. ``due``: when the real-time
        schedule has this step (monotonic s); its watchdogs judge at that time, and a stop in
        it holds from then, however late the thread runs it (``late``: s that judgement comes
        after the schedule, for a step that covers a stall). Without one (stepped by hand):
        now."""
        with self._lock:
            self._step_due, self._step_late = due, late
            now = self._step_now = time.monotonic() if due is None else due
            try:
                self._step(dt, now)
            finally:
                self._step_now = None

    def _step(self, dt: float, now: float) -> None:
        self._supervise(now)  # watchdogs act before the power stage
        plant_step = getattr(self.plant, 'step', dt) or dt
        duration = max(1, round(dt / plant_step)) * plant_step
        volts = self._power_stage(duration)
        self.applied_voltage = volts
        if self._applied_range is None:
            self._applied_range = [volts, volts]
        else:
            self._applied_range = [min(self._applied_range[0], volts),
                                   max(self._applied_range[1], volts)]
        self.plant.advance(self._terminal_voltage(volts, duration), duration)
        self.steps += 1
        if self._status_enabled:
            self._send_status(self.plant.time)

    def _terminal_voltage(self, volts: float, duration: float) -> float:
        """V at the motor's terminals over the next ``duration`` s while the power stage
        applies ``volts``: the same, for a stage that drives them."""
        return volts

    @property
    def applied_voltage(self) -> float:
        """V, what the power stage applies (the plant got it in the last step, or gets it from
        the next one on where a command or state change took effect between steps)."""
        return self._applied_voltage

    @applied_voltage.setter
    def applied_voltage(self, volts: float) -> None:
        if volts == 0.0 and self._applied_voltage != 0.0:
            # a stop within a step (its watchdog, its power stage) holds from the step's start:
            # stamped there, not when this thread got back from a preemption inside the step
            # (a loaded CI run put 5.6 ms between the two)
            at = self._step_now if self._step_now is not None else time.monotonic()
            self.stopped_applying.append(at)
        self._applied_voltage = volts

    def _note_fault(self, reason: str, now: float | None = None, silent: float | None = None,
                    limit: float | None = None) -> None:
        """Into `fault_log`; a watchdog gives how long its input was silent and its limit."""
        now = time.monotonic() if now is None else now
        entry = {'time': now, 'reason': reason}
        if silent is not None:
            entry.update(silent=silent, limit=limit, lateness=self._step_late)
        self.fault_log.append(entry)

    def take_report(self) -> dict:
        """The drive's own account since the last call: applied voltage range (V), state,
        commands received, faults (for `drive_emulator --report-period`)."""
        with self._lock:
            applied, self._applied_range = self._applied_range, None
            return {'applied_min': applied[0] if applied else self.applied_voltage,
                    'applied_max': applied[1] if applied else self.applied_voltage,
                    'state': self.state_name(), 'commands': self.commands_received,
                    'faults': len(self.fault_log)}

    def state_name(self) -> str:
        """The drive's state in its protocol's words."""
        return ''

    def _record_command(self, volts: float) -> None:
        self.last_command_volts = volts
        self.last_command_time = time.monotonic()
        self.commands_received += 1
        for listener in self.command_listeners:
            listener(volts)

    def _record_torque_command(self, torque: float) -> None:
        """A torque command (N m) received: counted with the voltage commands."""
        self.last_command_torque = torque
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

    def _power_stage(self, duration: float) -> float:
        """The voltage the power stage applies over the plant's next ``duration`` s (one
        `step`): `_voltage` unless the drive runs a loop of its own there (a current loop)."""
        return self._voltage()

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
