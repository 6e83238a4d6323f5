"""The one ROS interface of the conveyor, shared by the simulator and the CAN driver.

It owns everything a controller sees: the ``voltage_cmd`` (V) and ``joint_commands`` (the motor
joint's effort in N m, as topic_based_ros2_control publishes it) subscriptions, the published
``joint_states``, ``motor_angle``, ``load_position``, ``voltage_applied``, ``/diagnostics``
(and ``/clock`` in simulation), the ``~/reset`` and ``~/pause`` services, voltage limits, the
command watchdog, travel limits (end stops on the load position) and real-time pacing. The
plant behind it is a ``ConveyorBackend`` (``conveyor_ros.backend``): swap the backend, keep
the controller. Whichever of volts and newton metres the backend takes, the other is turned
into it by ``conveyor_ros.actuation.Actuator``.

Timing: a dedicated thread runs the control loop against ``time.monotonic``. Deadlines advance
by exactly one period (divided by ``real_time_factor``), so a late wake-up is caught up by
running the missed cycles back to back: no simulated time is lost and results do not depend on
scheduling jitter. Lateness (wake-up minus deadline) is measured every cycle and reported.
"""
from __future__ import annotations

import collections
import gc
import math
import os
import sys
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from std_srvs.srv import SetBool, Trigger

from ..actuation import Actuator
from ..backend import ConveyorBackend, Feedback
from ..config import ParameterError, specs
from .command_intake import CommandIntake
from .interface_diagnostics import InterfaceDiagnostics
from .interface_outlets import CommandState, Outlet
from .interface_settings import (  # noqa: F401 (re-exported)
    APPLIED_LOG,
    JOINT_NAMES,
    LATENESS_WINDOW,
    SENSOR_QOS,
    SIMULATED_SPIN_QUANTILE,
    SPIN_MARGIN,
    SPIN_QUANTILE,
    SPIN_STEP,
    TRAVEL_OFF,
    InterfaceSettings,
    SimulatedTimeSettings,
    _name,
)
from .params import bind, declare_settings
from .recorder import LoopRecorder


class ConveyorNodeCore(CommandIntake, InterfaceDiagnostics):
    """Wires one backend to the shared topics, services and parameters of ``node``."""

    def __init__(self, node, make_backend, *, travel_limit_clears_inside: bool = False):
        """Declare the shared parameters, then build the backend with
        ``make_backend(period)`` (it may declare its own parameters and raise ParameterError);
        a backend that can freeze time gets the simulated-time parameters too.

        A travel-limit fault (the load outside ``load_position_min``/``max``) holds 0 V until
        `recover` (the driver's ``~/recover``) or a ``~/reset`` that succeeds; with
        ``travel_limit_clears_inside`` (the simulator) also as soon as the load is back inside."""
        self.node = node
        self._travel_clears_inside = travel_limit_clears_inside
        self._lock = threading.RLock()  # cycle() holds it while reading the command
        self.settings = declare_settings(node, InterfaceSettings)
        self._diag_timer = None
        self._running = threading.Event()  # the loop runs (the callbacks below ask)
        self.period = 1.0 / self.settings.rate_hz
        self.backend: ConveyorBackend = make_backend(self.period)
        self.actuator = Actuator(self.backend, self.period, self.settings.current_loop_bandwidth)
        self._feedback: Feedback | None = None  # the last period's measurement
        self._commands_before_start = 0  # commands received before the loop last started
        # (update_count, voltage applied over that update's period): the voltage published with
        # a state is the one of the period that ended at its sample, which a drive's feedback
        # names some periods back (VESC status every 10 ms at 1 kHz: ten)
        self._applied_log = collections.deque(maxlen=APPLIED_LOG)
        self._published_period: int | None = None  # Feedback.period of the last state out
        # per period: periods from the newest published state's sample to the first period a
        # command answering it can drive (what a model-based design calls its input delay)
        self._io_delays = collections.deque(maxlen=LATENESS_WINDOW)
        self._io_delay_reported = -1
        # measured, not set: read-only, and the measurement replaces any value given
        node.declare_parameter('io_delay', -1, ParameterDescriptor(
            description='measured, periods from the sample of the newest joint state to the '
                        'first period a command answering it drives (the median of the last '
                        f'{LATENESS_WINDOW} periods; -1 until measured): the input delay a '
                        'model-based design needs', read_only=True))
        self.simulated_clock = self.backend.can_freeze_time
        self.time_settings = (declare_settings(node, SimulatedTimeSettings)
                              if self.simulated_clock else SimulatedTimeSettings())
        bind(node, specs(InterfaceSettings), self._apply_settings, check=self._check_settings)
        if self.simulated_clock:
            bind(node, specs(SimulatedTimeSettings), self._apply_time_settings)
        self.command = CommandState()
        self._applied = 0.0
        self._halted = False  # a signal: 0 V from now on, whatever the command
        self._limited_at = None  # the voltage_limit last logged as cutting the held command
        self._fault_logged = ''  # the backend fault last logged (once per fault)
        self._paused = False
        self._watchdog_tripped = False
        self._watchdog_trips = 0
        self._checked_age = math.inf  # s: the command's age when the last period checked it
        self._travel_fault = ''  # why the travel limit holds 0 V ('' while it does not)
        self._travel_faults = 0
        self._travel_trip_position = math.nan  # m: the load position that tripped it last
        self._travel_logged = ''
        #: the last trip: monotonic time, the command's age then, that period's lateness (s)
        self.watchdog_trip: dict | None = None
        self._cycle_lateness = 0.0
        self._lateness = collections.deque(maxlen=LATENESS_WINDOW)
        self._overruns = 0
        self._cycles = 0
        self._max_lateness = 0.0
        self._drift = (0.0, 0.0)
        self._scheduling = 'not started'
        self._spin_margin = SPIN_MARGIN  # s: the loop's, for diagnostics
        self._executor_thread = threading.get_native_id()  # the thread that spins the node
        self._loop_thread = None  # native id, once the loop runs
        # command received -> state published with it (s): at most one period by design
        self._command_path = collections.deque(maxlen=LATENESS_WINDOW)
        self._last_count = 0
        self._skipped = 0  # periods a drive's loop skipped after a stall
        self._last_write = None  # monotonic s of the last cycle (the actuator's gap)
        self._thread = None
        self._prepared = False  # `prepare` done (once per process and node)
        self._monotonic_to_wall = time.time() - time.monotonic()
        self._origin_ns = 0 if self.time_settings.publish_clock else time.time_ns()
        self._log_every = {}
        self._recorder: LoopRecorder | None = None
        # files made so far per record_file name: the next one is numbered after them (a new
        # name starts from the name itself)
        self._recorded_files: dict[str, int] = {}
        self._last_stamp_ns = self._origin_ns

        # Best effort matches both reliable and best-effort publishers.
        command_qos = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST,
                                 reliability=ReliabilityPolicy.BEST_EFFORT)
        node.create_subscription(Float64, 'voltage_cmd', self._on_command, command_qos)
        # what topic_based_ros2_control's TopicBasedSystem publishes: the motor joint's effort
        # is a torque command in N m (same watchdog and counters; the later command wins)
        node.create_subscription(JointState, 'joint_commands', self._on_joint_command,
                                 command_qos)
        self._joint_pub = Outlet(node, JointState, 'joint_states', SENSOR_QOS)
        self._angle_pub = Outlet(node, Float64, 'motor_angle', SENSOR_QOS)
        self._load_pub = Outlet(node, Float64, 'load_position', SENSOR_QOS)
        self._applied_pub = Outlet(node, Float64, 'voltage_applied', SENSOR_QOS)
        # a new reader (conveyorctl status, a monitor) gets a status at once, not up to a
        # diagnostics_period later
        self._diag_pub = Outlet(node, DiagnosticArray, '/diagnostics', 10,
                                on_new_reader=self._on_diagnostics_reader)
        self._clock_pub = (Outlet(node, Clock, '/clock', 10)
                           if self.time_settings.publish_clock else None)
        # the period's messages, built once and refilled (rclpy copies a message when it
        # publishes it, and only the loop thread touches these)
        self._joints = JointState(position=[0.0, 0.0], velocity=[0.0, 0.0],
                                  effort=[0.0, math.nan])  # no force sensor on the load
        self._joint_names_of = None  # the settings the JointState names were taken from
        self._angle = Float64()
        self._load = Float64()
        self._applied_msg = Float64()
        self._clock = Clock()
        node.create_service(Trigger, '~/reset', self._on_reset)
        node.create_service(SetBool, '~/pause', self._on_pause)

    # ------------------------------------------------------------------ parameters
    def _check_settings(self, changes: dict) -> None:
        """A runtime change, refused (ParameterError) unless the settings it makes are valid;
        min >= max is blamed on the travel limit the change set."""
        try:
            self.settings.replace(**changes)
        except ParameterError as error:
            if error.name == 'load_position_max' and 'load_position_max' not in changes \
                    and 'load_position_min' in changes:
                raise InterfaceSettings.travel_limit_error(
                    'load_position_min', changes['load_position_min'],
                    self.settings.load_position_max) from None
            raise

    def _apply_settings(self, changes: dict) -> None:
        """An accepted change (post-set): the new settings, then their side effects."""
        with self._lock:
            self.settings = self.settings.replace(**changes)
        if self._running.is_set() and 'record_file' in changes:
            self._stop_recording()
            self._start_recording()
        if self._diag_timer is not None and 'diagnostics_period' in changes:
            # a new timer: rcl's change of period would only count after the next old-period call
            self.node.destroy_timer(self._diag_timer)
            self._diag_timer = self.node.create_timer(self.settings.diagnostics_period,
                                                      self.publish_diagnostics)

    def _on_diagnostics_reader(self) -> None:
        if self._diag_timer is not None:  # running: there is something to report
            self.publish_diagnostics()

    def _apply_time_settings(self, changes: dict) -> None:
        with self._lock:
            self.time_settings = self.time_settings.replace(**changes)
        if 'real_time_factor' in changes and self._loop_thread is not None:
            self._schedule()

    def _judge_travel(self, position: float) -> None:
        """The period's load position (measured, or a drive's r * theta estimate) against the
        travel limits as they are now (under the lock, after the feedback is read): outside
        latches the fault, 0 V first (the next command frame is 0 V, or 0 N m); back inside
        clears it only where ``travel_limit_clears_inside``."""
        outside = self.settings.travel_outside(position)
        if outside:
            if not self._travel_fault:
                # 0 V first: the backend's zero before anything else is done about it; the
                # actuator's stop follows in the next cycle, with that period's feedback (on a
                # torque drive its armature model follows the current down from where it is)
                self.backend.stop()
                until = ('~/reset or the load back inside' if self._travel_clears_inside
                         else '~/recover')
                self._travel_fault = (f'travel limit: {outside}: holding {self.actuator.zero} '
                                      f'until {until}')
                self._travel_faults += 1
                self._travel_trip_position = position
        elif self._travel_fault and self._travel_clears_inside:
            self._travel_fault = ''

    def recover(self) -> tuple[bool, str]:
        """``~/recover`` (the driver's): clear a travel-limit fault, refused while the load is
        still outside the limits as they are now (move it back, or widen the limit at runtime),
        then the backend's own faults (``ConveyorBackend.recover``); success only once every
        cause is gone."""
        with self._lock:
            travel = self._travel_fault
            outside = self.settings.travel_outside(self.backend.read().load_position) \
                if travel else ''
        if outside:
            return False, (f'cannot recover: {outside} (move the load back inside, or widen the '
                           f'limit: ros2 param set)')
        # not under the lock: the drive's recover can wait for it, and the loop must go on
        ok, message = self.backend.recover()
        if not ok or not travel:
            return ok, message
        with self._lock:
            outside = self.settings.travel_outside(self.backend.read().load_position)
            if outside:  # it left again meanwhile
                return False, f'cannot recover: {outside}'
            self._travel_fault = ''
        previous = travel.split(': holding ', 1)[0]
        return True, f'recovered from: {previous}' + (
            '' if message == 'nothing to recover' else f'; {message}')

    def halt(self) -> None:
        """0 V from the next period on, for good (a signal: the node is going down). Called
        from any thread; the loop keeps running until ``stop``."""
        self._halted = True
        with self._lock:  # not inside a cycle's write: its command would go out after this
            self.actuator.stop()

    # ------------------------------------------------------------------ services
    def _on_reset(self, request, response):
        with self._lock:
            ok, message = self.backend.reset()
            if ok:
                self._travel_fault = ''  # the next period judges the position afresh
                # the plant starts afresh: so do the current loop and the armature model, and
                # the next cycle measures it anew
                self.actuator.stop()
                self._feedback = None
            if ok and self._recorder is not None:  # one continuous run per file
                self._recorder.next_file()
                message += f'; recording goes on in the next file after {self._recorder.path}'
        response.success, response.message = ok, message
        return response

    def _on_pause(self, request, response):
        with self._lock:
            self._paused = bool(request.data)
        response.success = True
        response.message = 'paused' if request.data else 'running'
        return response

    # ------------------------------------------------------------------ recording
    def _start_recording(self) -> None:
        path = self.settings.record_file
        if not path:
            return
        from .recorder import numbered
        node = self.node
        metadata = {name: (list(p.value) if isinstance(p.value, (list, tuple)) or
                           type(p.value).__name__ == 'array' else p.value)
                    for name, p in node.get_parameters_by_prefix('').items()}
        metadata.update(node=node.get_fully_qualified_name(), backend=self.backend.name,
                        namespace=node.get_namespace(),
                        # a drive without a load sensor publishes r * theta as load_position
                        load_position_is_estimate=bool(self.backend.read().load_is_estimate))
        self._recorder = LoopRecorder(numbered(path, self._recorded_files.get(path, 0)),
                                      metadata, node.get_namespace(), node.get_logger(), path)
        node.get_logger().info(f'recording every period to {self._recorder.path}')

    def _stop_recording(self) -> None:
        recorder, self._recorder = self._recorder, None
        if recorder is not None:
            recorder.close()
            name = recorder.name
            self._recorded_files[name] = self._recorded_files.get(name, 0) + len(recorder.files)
            self.node.get_logger().info(
                f'recorded {recorder.periods} periods to {", ".join(recorder.files)}'
                f'{f" ({recorder.dropped} records dropped)" if recorder.dropped else ""}')

    # ------------------------------------------------------------------ loop
    def prepare(self) -> None:
        """The slow part of a start, once, BEFORE the backend meets its plant (a drive
        configured, then enabled): a full collection holds the GIL for tens of milliseconds, up
        to 0.13 s on a loaded machine, and from the configure on the bus threads must take the
        drive's status in (its staleness is judged at the enable) and, once it is enabled, feed
        its command deadline (0.1 s as shipped)."""
        if self._prepared:
            return
        # The loop thread shares the GIL with the executor; Python's default 5 ms switch interval
        # would let a callback hold the loop off for five periods: 1/20 of a period instead.
        sys.setswitchinterval(min(sys.getswitchinterval(), self.period / 20))
        try:  # the MCAP writer's import (0.1 s), which a recording started later would do
            import mcap_ros2.writer  # noqa: F401
        except ImportError:
            pass  # a recording says so when it starts
        # What exists now (modules, the node, the plant) lives as long as the process: move it
        # out of the collector's reach, so a full collection stays short inside a period.
        gc.collect()
        gc.freeze()
        self._prepared = True

    def start(self) -> None:
        """Start the control loop and diagnostics (backend already active; `prepare` done
        before the backend met its plant, here where it was not)."""
        self.prepare()
        self._start_recording()
        with self._lock:
            # a start is at 0 V (0 N m): a command held from before it (the watchdog off, or
            # not yet tripped) waits for the controller's next one
            self._commands_before_start = self.command.count
            self._feedback = None  # what was measured before is no longer the motor's state
        self._running.set()
        self._thread = threading.Thread(target=self._loop, name='conveyor-loop', daemon=True)
        self._thread.start()
        self._diag_timer = self.node.create_timer(self.settings.diagnostics_period,
                                                  self.publish_diagnostics)

    def stop(self) -> None:
        """Stop the loop; the backend is left at 0 V."""
        self._running.clear()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None
        if self._diag_timer is not None:
            self.node.destroy_timer(self._diag_timer)
            self._diag_timer = None
        with self._lock:
            self.actuator.stop()
        self._applied = 0.0
        self._stop_recording()

    def _raise_priority(self) -> None:
        self._loop_thread = threading.get_native_id()
        self._schedule()

    def _schedule(self) -> None:
        """SCHED_FIFO for the loop (and the executor one below) unless realtime_priority is 0
        or the plant runs as fast as possible: a loop that never sleeps would hold a core at
        real-time priority and starve the machine, with no deadline to gain from it."""
        priority = self.settings.realtime_priority
        if not priority or self.time_settings.real_time_factor == 0:
            for thread in {self._loop_thread, self._executor_thread}:
                try:
                    os.sched_setscheduler(thread, os.SCHED_OTHER, os.sched_param(0))
                except OSError:
                    pass  # a thread that is gone
            self._scheduling = ('normal (realtime_priority 0)' if not priority else
                                'normal (as fast as possible: real_time_factor 0)')
            return
        try:
            os.sched_setscheduler(self._loop_thread, os.SCHED_FIFO, os.sched_param(priority))
            # the executor's thread too, one below: it holds the GIL the loop needs, and at
            # normal priority another process can preempt it while it does (priority inversion)
            if self._executor_thread != self._loop_thread:
                os.sched_setscheduler(self._executor_thread, os.SCHED_FIFO,
                                      os.sched_param(max(1, priority - 1)))
            self._scheduling = f'SCHED_FIFO {priority}'
            self.node.get_logger().info(f'control loop at SCHED_FIFO priority {priority}')
        except (PermissionError, OSError) as error:
            self._scheduling = f'normal (SCHED_FIFO {priority} not granted: {error.strerror})'
            self.node.get_logger().warning(f'realtime_priority {priority} not granted ({error}); '
                                           f'running with normal scheduling, so wake-ups may be '
                                           f'late by milliseconds (see lateness in diagnostics)')

    def _loop(self) -> None:
        self._raise_priority()
        deadline = time.monotonic()
        anchor = None  # (cycles, monotonic s) where the drift measurement starts again
        margin = SPIN_MARGIN  # s before the deadline the sleep ends (adapts, see SPIN_QUANTILE)
        quantile = SIMULATED_SPIN_QUANTILE if self.simulated_clock else SPIN_QUANTILE
        while self._running.is_set():
            rtf = self.time_settings.real_time_factor
            now = time.monotonic()
            if rtf > 0.0 and now < deadline:
                # sleep to just short of the deadline (the kernel wakes us late), then spin the
                # rest: lateness stays at the machine's noise, not the sleep's
                wake = deadline - margin
                if now < wake:
                    if wake - now > 0.05:  # a long wait: look at _running and rtf again soon
                        time.sleep(0.05)
                        continue
                    time.sleep(wake - now)
                    oversleep = time.monotonic() - wake
                    margin += SPIN_STEP * (quantile - (oversleep <= margin))
                    margin = min(max(margin, 0.0), SPIN_MARGIN)
                    self._spin_margin = margin
                continue
            lateness = max(0.0, now - deadline) if rtf > 0.0 else 0.0
            self._cycle_lateness = lateness
            self._lateness.append(lateness)
            self._max_lateness = max(self._max_lateness, lateness)
            if lateness > self.period:
                self._overruns += 1
            try:
                self.cycle(now)
            except Exception as error:  # noqa: BLE001 - never leave the plant powered
                self.node.get_logger().error(f'control cycle failed: {error!r}; applying '
                                             f'{self.actuator.zero}')
                with self._lock:
                    self.actuator.stop()
                self._applied = 0.0
            if rtf > 0.0:
                deadline += self.period / rtf
            else:
                deadline = now
            behind = time.monotonic() - deadline
            if not self.simulated_clock and behind > 0.0:
                # a drive lives in wall time: periods missed in a stall are skipped, never sent
                # to the bus as a burst of commands (simulated time catches up instead)
                missed = math.ceil(behind / self.period)
                deadline += missed * self.period
                self._skipped += missed
            if self.simulated_clock and rtf == 1.0 and not self._paused:
                # simulated minus wall time (s) since the loop started, or since it last ran
                # in real time: time paused, or run at another real_time_factor, is not drift
                if anchor is None:
                    anchor = (self._cycles, time.monotonic())
                drift = (self._cycles - anchor[0]) * self.period - (time.monotonic() - anchor[1])
                self._drift = (min(self._drift[0], drift), max(self._drift[1], drift))
            else:
                anchor = None

    def cycle(self, now: float) -> None:
        """One control period: command in, plant advanced, state out."""
        with self._lock:
            if self._paused and getattr(self.backend, 'can_freeze_time', False):
                return
            command = None if self._paused else self._command_to_apply(now)
            # a drive lives in wall time: the actuator's armature model follows it
            elapsed = None if self.simulated_clock or self._last_write is None \
                else now - self._last_write
            if self._feedback is None or (elapsed is not None and elapsed > 2 * self.period):
                # late (or the first cycle since a start): the feedback read at the end of the
                # last cycle is that old
                self._feedback = self.backend.read()
            if command is None:
                self.actuator.stop(self._feedback)
            else:
                self.actuator.write(command[0], command[1], self._feedback,
                                    self.settings.voltage_limit, elapsed)
            self._last_write = now
            backend = self.backend
            if self._published_period is not None:
                # a command answering the newest published state is written in this update
                self._io_delays.append(backend.update_count + backend.actuation_delay
                                       - self._published_period)
            backend.update(self.period)
            trip = self.watchdog_trip
            if command is None and trip is not None and trip['time'] == now:
                trip['sent'] = time.monotonic()  # the period that tripped: its 0 V is out
            count = backend.update_count
            self._applied_log.append((count, self.actuator.applied_voltage()))
            feedback = self._feedback = backend.read()
            self._judge_travel(feedback.load_position)
            period = count if feedback.period is None else feedback.period
            self._published_period = period
            # what the plant got over the period this state ends, a trip's own included: 0 V
            # after it, or a torque drive's coast (`Actuator.stop`)
            applied = self._applied_over(period)
            fault = self.backend.fault()
            travel = self._travel_fault
            self._cycles += 1
            # the stamp of this period's state, with the count (diagnostics read both together)
            stamp_ns = self.stamp_ns(feedback)
            # the period's own time: the simulated time, or a drive's wall clock at this cycle
            period_ns = self._last_stamp_ns = stamp_ns if self.simulated_clock else int(
                round((now + self._monotonic_to_wall) * 1e9))
            received = self.command.received_at
            fresh = self.command.count != self._last_count
            self._last_count = self.command.count
        self._applied = applied
        if fault != self._fault_logged:  # once per fault, not only in diagnostics
            if fault:
                self.node.get_logger().error(fault)
            self._fault_logged = fault
        if travel != self._travel_logged:
            if travel:
                self.node.get_logger().error(travel)
            else:
                self.node.get_logger().info(f'travel limit fault cleared: load back within '
                                            f'{self.settings.travel_limits()}')
            self._travel_logged = travel
        self.publish_state(feedback, applied, stamp_ns, period_ns)
        if fresh:  # a command that arrived since the last cycle: its way to the published state
            self._command_path.append(time.monotonic() - received)

    def _applied_over(self, period: int) -> float:
        """The voltage applied over update ``period`` (0 when it is older than the log)."""
        for count, voltage in reversed(self._applied_log):
            if count == period:
                return voltage
            if count < period:
                break
        return 0.0

    # ------------------------------------------------------------------ output
    def stamp_ns(self, feedback: Feedback) -> int:
        """Simulation: origin + simulated time (origin 0 with /clock, else the start's wall
        time, so stamps stay comparable with other nodes' clocks). Drive: its receive time.
        Integer nanoseconds: a float of epoch seconds would blur the 1 ms steps."""
        if self.simulated_clock:
            return self._origin_ns + int(round(feedback.time * 1e9))
        # a drive's feedback time is time.monotonic() at reception
        return int(round((feedback.time + self._monotonic_to_wall) * 1e9))

    def _now_ns(self) -> int:
        """Now on the periods' clock: the last period's simulated time, or the wall clock."""
        return self._last_stamp_ns if self.simulated_clock else time.time_ns()

    def publish_state(self, feedback: Feedback, applied: float, nanoseconds: int,
                      period_ns: int) -> None:
        """``nanoseconds``: the state's stamp; ``period_ns``: this period's time (recorded)."""
        recorder = self._recorder
        if recorder is not None:
            recorder.period(nanoseconds, applied, feedback.motor_angle, feedback.motor_velocity,
                            feedback.motor_torque, feedback.load_position, feedback.load_velocity,
                            period_ns)
        sec, nanosec = divmod(nanoseconds, 10**9)
        clock = self._clock_pub
        if clock is not None and clock.listened():
            stamp = self._clock.clock
            stamp.sec, stamp.nanosec = sec, nanosec
            clock.publish(self._clock)
        if self._applied_pub.listened():
            self._applied_msg.data = applied
            self._applied_pub.publish(self._applied_msg)
        if self._joint_pub.listened():
            joints = self._joints
            settings = self.settings
            if settings is not self._joint_names_of:  # a name changed (or first period)
                joints.name = [settings.motor_joint_name, settings.load_joint_name]
                self._joint_names_of = settings
            stamp = joints.header.stamp
            stamp.sec, stamp.nanosec = sec, nanosec
            position, velocity = joints.position, joints.velocity
            position[0], position[1] = feedback.motor_angle, feedback.load_position
            velocity[0], velocity[1] = feedback.motor_velocity, feedback.load_velocity
            joints.effort[0] = feedback.motor_torque
            self._joint_pub.publish(joints)
        if self._angle_pub.listened():
            self._angle.data = feedback.motor_angle
            self._angle_pub.publish(self._angle)
        if self._load_pub.listened():
            self._load.data = feedback.load_position
            self._load_pub.publish(self._load)
