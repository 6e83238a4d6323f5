"""The driver node and a drive emulator in ONE process on python-can's virtual bus.

    python test/scenarios/drive_rig.py PROTOCOL CHANNEL [ros args...]

The emulator runs the simulated plant in real time. Lines on stdin inject faults:
`stop_status`, `resume_status`, `garbage`, `bus_off`, `bus_restarted`, `tx_full`, `tx_ok`
(the driver's transmit queue full: ENOBUFS), `explode` (the next voltage_cmd callback raises),
`stall` (the next control cycle takes 0.5 s; `STALL_END=<monotonic>` after it),
`stall_torque` (the same stall, then `STALL_TORQUE before=<N m> after=<N m> gap=<s>
speed=<rad/s>`: the torques the driver wrote to its drive backend in the stalled cycle and in
the next, the time between the two writes, and the motor speed the second was computed from),
`late_torque` (the control loop's next sleep ends 0.5 s late, a late wake-up before a cycle,
then the same `STALL_TORQUE` line),
`count`
(`COMMANDS_RECEIVED=<n> AT=<monotonic>`: command frames the drive has received),
and for CiA 402 `stop_heartbeat`, `resume_heartbeat`, `emcy`, `clear_emcy`, `drive_fault`,
`clear_drive_fault`. `last` and the exit print `LAST_COMMAND_VOLTS=<volts>` so tests can see
what the drive was told last, then `EMULATOR_APPLIED=<volts>` (what its power stage applies)
and, last, `EMULATOR_STATE=<state>` (CiA 402: its state machine's state; VESC: its mode,
`duty`, `released`, `brake` or `timeout`). `report` prints the same once the drive has taken
in every frame sent before it was asked (two more command frames received: the bus keeps their
order), or after 3 s without them (no frame gets out). `threads` prints `THREAD_CPU <json>`:
the CPU seconds (utime + stime) each thread of this process has used, by its Python name (one
Python does not know, such as a DDS thread, as `tid <n>`), so a benchmark can tell the
driver's threads from the emulated drive's.

The driver runs at normal scheduling, and so does the emulated drive, unless the ros args give
it a ``realtime_priority`` N > 0: then the driver's loop runs at SCHED_FIFO N and the emulated
drive's threads at N + 1 (`RIG_PRIORITY not granted (...)` on stdout where the machine refuses).
"""
import collections
import json
import os
import sys
import threading
import time

import _paths  # noqa: E402, F401  (sys.path: the repository, test/helpers)
from drive_rigs import FaultInjector  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from conveyor_ros.actuation import Actuator  # noqa: E402
from conveyor_ros.drive.backend import CanDriveBackend  # noqa: E402
from conveyor_ros.drive.bus import BusConfig  # noqa: E402
from conveyor_ros.drive.cia402 import Cia402Config  # noqa: E402
from conveyor_ros.drive.emulation import make_emulator, make_plant  # noqa: E402
from conveyor_ros.nodes import driver, node_core  # noqa: E402
from conveyor_ros.realtime import set_fifo  # noqa: E402

INJECTOR = FaultInjector()
ARMED = {'explode': False}


class RigDriver(driver.DriverNode):
    """The driver node with one more voltage_cmd callback, which raises once armed: an
    exception out of a callback of the node's executor."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.create_subscription(Float64, 'voltage_cmd', self._maybe_explode, 10)

    def _maybe_explode(self, message):
        if ARMED['explode']:
            raise RuntimeError('injected failure in the voltage_cmd callback')


#: (monotonic s, N m, rad/s) of each torque the driver writes to its drive backend, with the
#: motor speed its actuator was given (`stall_torque` reads them); newest last
WRITTEN_TORQUES = collections.deque(maxlen=4096)


def record_torque_writes() -> None:
    """Watch (never change) what the driver's actuator writes to its drive backend, from now
    on: installed by the first `stall_torque` / `late_torque` only, so no other run pays for it
    in its control loop (can_timing.py measures this rig's CPU); returns once one write is
    recorded, so the stall that follows has the write before it."""
    if getattr(Actuator.write, 'watched', False):
        return
    write, write_torque = Actuator.write, CanDriveBackend.write_torque
    speed = [float('nan')]

    def watched_write(self, kind, value, feedback, *args, **kwargs):
        speed[0] = feedback.motor_velocity
        return write(self, kind, value, feedback, *args, **kwargs)

    def watched_write_torque(self, torque):
        WRITTEN_TORQUES.append((time.monotonic(), float(torque), speed[0]))
        return write_torque(self, torque)

    watched_write.watched = True
    Actuator.write, CanDriveBackend.write_torque = watched_write, watched_write_torque
    deadline = time.monotonic() + 10.0
    while not WRITTEN_TORQUES and time.monotonic() < deadline:
        time.sleep(0.001)


class LateWake:
    """node_core's ``time`` module, with a sleep of the control loop's that can be made to end
    late once (`arm`): a late wake-up, the loop held before its cycle rather than inside it."""

    def __init__(self):
        self._armed = None  # (seconds late, then) for the loop's next sleep

    def __getattr__(self, name):
        return getattr(time, name)

    def arm(self, seconds: float, then) -> None:
        self._armed = (seconds, then)
        node_core.time = self  # from now on (only this rig's process, only this module)

    def sleep(self, seconds: float) -> None:
        armed = self._armed
        if armed is None or threading.current_thread().name != 'conveyor-loop':
            time.sleep(seconds)
            return
        self._armed = None
        time.sleep(seconds + armed[0])
        armed[1]()


LATE_WAKE = LateWake()


def torque_after_stall() -> None:
    """At a stall's end (in the control loop's thread, before its next cycle): once the driver
    has written its next torque, print the two around the stall (`stall_torque`)."""
    end = time.monotonic()
    before = WRITTEN_TORQUES[-1] if WRITTEN_TORQUES else None

    def wait():
        deadline = end + 10.0
        while time.monotonic() < deadline:
            # the first write after the stall's end, however late this thread looks
            after = next((w for w in list(WRITTEN_TORQUES) if w[0] > end), None)
            if before is not None and after is not None:
                emit(f'STALL_TORQUE before={before[1]!r} after={after[1]!r} '
                     f'gap={after[0] - before[0]!r} speed={after[2]!r}')
                return
            time.sleep(0.0005)
        emit(f'STALL_TORQUE none: no torque written around the stall ({before!r})')
    threading.Thread(target=wait, daemon=True).start()


def emit(line: str) -> None:
    """One line to stdout in one write: print() writes the text and its newline apart, and
    with the tests' PYTHONUNBUFFERED a log line from another thread (stderr, the same pipe)
    landed between them ("LAST_COMMAND_VOLTS=4.0send failed on ...")."""
    sys.stdout.write(line + '\n')
    sys.stdout.flush()


def report(emulator):
    emit(f'LAST_COMMAND_VOLTS={emulator.last_command_volts}')
    emit(f'EMULATOR_APPLIED={emulator.applied_voltage}')
    state = emulator.state if hasattr(emulator, 'state') else emulator.mode
    emit(f'EMULATOR_STATE={state}')  # last: the report is complete


def settled_report(emulator, frames=2, timeout=3.0):
    """`report`: what the drive says once it has received ``frames`` more command frames, so
    every frame the driver sent before the request has been taken in (however far behind the
    drive's receive thread was: the bus keeps their order); after ``timeout`` s without them
    (the driver sends none), what it says then."""
    start = emulator.commands_received
    deadline = time.monotonic() + timeout
    while emulator.commands_received < start + frames and time.monotonic() < deadline:
        time.sleep(0.005)
    report(emulator)


def task_cpu() -> dict[int, float]:
    """CPU seconds (utime + stime) each thread of this process has used, by thread id."""
    tick = os.sysconf('SC_CLK_TCK')
    used = {}
    for tid in os.listdir('/proc/self/task'):
        try:
            fields = open(f'/proc/self/task/{tid}/stat').read().rsplit(')', 1)[1].split()
        except OSError:
            continue  # the thread ended meanwhile
        used[int(tid)] = (int(fields[11]) + int(fields[12])) / tick
    return used


def thread_cpu() -> dict[str, float]:
    """`task_cpu` by Python thread name (``tid <n>`` for a thread Python does not know)."""
    names = {t.native_id: t.name for t in threading.enumerate()}
    used = {}
    for tid, seconds in task_cpu().items():
        name = names.get(tid, f'tid {tid}')
        used[name] = used.get(name, 0.0) + seconds
    return used


def commands(emulator):
    actions = {
        'stop_status': emulator.stop_status, 'resume_status': emulator.resume_status,
        'garbage': lambda: [emulator.send_garbage(), emulator.send_wrong_length(),
                            emulator.send_unknown_id()],
        'last': lambda: report(emulator),
        'report': lambda: settled_report(emulator),
        'bus_off': lambda: emulator.send_error_frame(bus_off=True),
        'bus_restarted': lambda: emulator.send_error_frame(restarted=True),
        'tx_full': lambda: setattr(INJECTOR, 'tx_full', True),
        'tx_ok': lambda: setattr(INJECTOR, 'tx_full', False),
        'explode': lambda: ARMED.__setitem__('explode', True),
        # the next command frame's send blocks: that control cycle takes 0.5 s
        'stall': lambda: INJECTOR.stall_next_send(
            0.5, then=lambda: emit(f'STALL_END={time.monotonic()}'),
            thread_name='conveyor-loop'),
        'stall_torque': lambda: (record_torque_writes(), INJECTOR.stall_next_send(
            0.5, then=torque_after_stall, thread_name='conveyor-loop')),
        'late_torque': lambda: (record_torque_writes(), LATE_WAKE.arm(0.5, torque_after_stall)),
        'count': lambda: emit(f'COMMANDS_RECEIVED={emulator.commands_received} '
                              f'AT={time.monotonic()}'),
        'threads': lambda: emit(f'THREAD_CPU {json.dumps(thread_cpu())}'),
    }
    if hasattr(emulator, 'inject_fault'):
        actions['drive_fault'] = lambda: emulator.inject_fault(persistent=True)
        actions['clear_drive_fault'] = emulator.clear_fault_cause
    for name in ('stop_heartbeat', 'resume_heartbeat', 'clear_emcy'):
        if hasattr(emulator, name):
            actions[name] = getattr(emulator, name)
    if hasattr(emulator, 'send_emcy'):
        actions['emcy'] = lambda: emulator.send_emcy(0x2310)
    for line in sys.stdin:
        action = actions.get(line.strip())
        if action is not None:
            action()
            emit(f'INJECTED {line.strip()}')


def rig_priority(ros_args) -> int:
    """The driver's realtime_priority among the caller's ros args (the last one), else 0."""
    values = [arg.split(':=', 1)[1] for arg in ros_args if arg.startswith('realtime_priority:=')]
    return int(values[-1]) if values else 0


def main(argv=None, on_emulator=None, on_exit=None):
    """``on_emulator(emulator)`` before the driver starts, ``on_exit(emulator)`` after the
    report at exit: what test/scenarios/signal_rig.py adds to this rig."""
    argv = sys.argv if argv is None else argv
    protocol, channel, ros_args = argv[1], argv[2], argv[3:]
    bus = BusConfig(interface='virtual', channel=channel)
    # a drive.status_period the test gives is also the emulated VESC's status rate (else the
    # emulator's default, 10 ms: the rig's own 0.2 s below only widens the driver's stale limit)
    status_period = [arg.split(':=', 1)[1] for arg in ros_args
                     if arg.startswith('drive.status_period:=')]
    extra = {'status_period': float(status_period[-1])} if protocol == 'vesc' and status_period \
        else {}
    # the drive's own SYNC watchdog gets the same room as its heartbeat and command watchdogs
    # below: a stall of this whole process (emulator included) must not count as sync loss
    # RIG_PLANT_PARAMS: a params file whose plant the emulated drive runs (a plant the test
    # does not tell the fit); Table 1 without it
    emulator = make_emulator(protocol, make_plant(os.environ.get('RIG_PLANT_PARAMS') or None), bus,
                             Cia402Config(sync_timeout=1.0) if protocol == 'cia402' else None,
                             **extra)
    if on_emulator is not None:
        on_emulator(emulator)
    # the emulated drive shares this process and its GIL: a SCHED_FIFO driver loop and
    # executor would starve it (a real drive is other hardware). So the driver runs at normal
    # scheduling unless the caller gives it a realtime_priority; then the emulated drive's
    # threads run one above it, as hardware would be, started from a thread at that priority
    # (they inherit it), which goes back to normal before the node (and DDS) starts.
    priority = rig_priority(ros_args)
    if priority:
        refused = set_fifo(priority + 1)
        if refused:
            emit(f'RIG_PRIORITY not granted ({refused}): the rig runs at normal scheduling')
    emulator.open()
    emulator.start(1000.0)
    threading.Thread(target=commands, args=(emulator,), daemon=True).start()
    if priority:
        set_fifo(0)
    args = ['driver', '--ros-args', '-p', f'protocol:={protocol}', '-p', 'bus.interface:=virtual',
            '-p', f'bus.channel:={channel}', '-p', f'realtime_priority:={priority}']
    # Feedback is stale after 3 feedback periods but at least drive.stale_min_time (0.1 s),
    # shorter than this shared machine's stalls when emulator and driver share a process (and
    # a stall of this whole process longer than that limit faults the driver). Tests check
    # behaviour, not timing: give every supervision limit room (0.6 s and more). Enable and
    # recover step the CiA 402 state machine one statusword at a time (0.1 s TPDOs in event
    # mode): the default 0.5 s state_timeout has no room left on a loaded machine.
    args += ['-p', 'drive.state_timeout:=3.0', '-p', 'drive.stale_min_time:=0.6']
    if protocol == 'vesc':
        # every status frame expected at 0.2 s (each has its own period)
        args += ['-p', 'drive.status_period:=0.2', '-p', 'drive.status4_period:=0.2',
                 '-p', 'drive.status5_period:=0.2']
    else:
        # CiA 402 in sync mode (the default) sends RPDO + SYNC each period and the drive its
        # TPDOs after each SYNC: at 1 kHz driver and drive in this one process and GIL would
        # take most of a core, so 200 Hz here (feedback every 5 ms; a real drive is other
        # hardware), unless the caller sets rate_hz. tpdo_period is for a test that asks for
        # event mode.
        if not any(arg.startswith('rate_hz:=') for arg in ros_args):
            args += ['-p', 'rate_hz:=200.0']
        args += ['-p', 'drive.tpdo_period:=0.1', '-p', 'drive.command_timeout:=1.0',
                 '-p', 'drive.drive_heartbeat_timeout:=2.0',
                 '-p', 'drive.master_heartbeat_timeout:=2.0']
    args += ros_args
    try:
        # the driver's bus can be made to fail on demand
        code = driver.main(args, node_class=RigDriver, bus_factory=INJECTOR)
    finally:
        report(emulator)  # what the drive was told last, after the node is gone
        if on_exit is not None:
            on_exit(emulator)
        emulator.close()
    sys.exit(code)


if __name__ == '__main__':
    main()
