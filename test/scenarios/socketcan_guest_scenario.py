"""Driver nodes + drive emulators + PID controllers over real SocketCAN ``vcan0``, with faults.

Run INSIDE the vcan_guest QEMU guest only (``test/test_socketcan_guest.py`` does)::

    tools/vcan_guest/run_in_guest.sh -- python test/scenarios/socketcan_guest_scenario.py [cia402 vesc]
        [--cases busoff,enobufs,linkdown,recreate] [--tails]

All protocols at once, on one bus, as a rig with two drives would run (every Python start in the
guest is slow, so doing them side by side halves the run): per protocol an emulator, a driver
and a PID controller, three processes, the driver and PID in the namespace ``/<protocol>``.
The CiA 402 drive uses 11-bit and the VESC 29-bit identifiers, so they share vcan0 without
clashing. Wait until each load holds within TOLERANCE of SETPOINT; stop the PIDs and, against
the running drivers, inject (each fault hits the whole bus, so every driver must see it):

* ``busoff``: a CAN error frame with CAN_ERR_BUSOFF sent on vcan0 -> diagnostics ERROR;
  ``~/recover`` -> OK (frames arriving again after the bus-off let the bus fault be acknowledged);
* ``enobufs``: a tbf qdisc (10 kbit/s) on vcan0 plus a flood of frames from this process, so the
  transmit queue is full -> the drivers' sends fail with ENOBUFS -> ERROR; qdisc removed ->
  ``~/recover`` -> OK;
* ``linkdown``: ``ip link set vcan0 down`` -> ERROR; ``up`` -> the buses reopen -> recover -> OK;
* ``recreate``: ``ip link del vcan0``, then ``ip link add dev vcan0 type vcan`` + up -> the old
  sockets are dead, drivers and emulators must reopen their buses -> recover -> OK.

After each recovery a voltage command must be applied again (``voltage_applied`` follows it) and
the load must move in its direction (the emulator is in the loop again). Prints one
``RESULT <protocol>.<case> ok|fail: why`` line per protocol and step and exits 0 only when all
are ok. Every child is killed in ``finally``. The environment must carry ROS_DOMAIN_ID.
"""
from __future__ import annotations

import bisect
import errno
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

# the guest's clock since its kernel started (no suspend here: CLOCK_BOOTTIME runs with the
# monotonic clock): the phase table's time base, so boot and this Python's start count too
STARTED_AT = time.clock_gettime(time.CLOCK_BOOTTIME)


def calibration_workload() -> float:
    """A fixed pure-Python workload (about 0.02 s on the host, 0.3 s in an idle guest), timed:
    with the boot, the test's measure of how fast this guest runs now (its budget scales
    with it)."""
    began = time.monotonic()
    total = 0
    for i in range(300_000):
        total += i * i % 7
    return time.monotonic() - began


# before anything else runs in the guest: one vCPU's speed as the host gives it now
WORKLOAD = calibration_workload()
print(f'CALIBRATION boot {STARTED_AT:.2f} s, workload {WORKLOAD:.3f} s', flush=True)

import _paths  # noqa: E402, F401  (sys.path: the repository, test/helpers)

# here, before the fork servers: they inherit them (each costs seconds of guest CPU, once), and
# the first fault case does not spend ~10 s of guest CPU importing can in the middle of the timing
import can  # noqa: E402
import numpy  # noqa: E402, F401
from scenario_children import ForkServer, child_ros_env, ros_node  # noqa: E402

CHANNEL = 'vcan0'
SETPOINT = 0.3
TOLERANCE = 0.01
SETTLED_FOR = 2.0
SETTLE_TIMEOUT = 60.0  # after a driver's first load_position
EMULATOR_TIMEOUT = 90.0  # until the emulators run (26-40 s after the guest boots)
START_TIMEOUT = 60.0  # then until a driver's first load_position
FAULT_TIMEOUT = 15.0
RECOVER_TIMEOUT = 30.0
COMMAND_VOLTS = 1.0
DRIVER_NAME = 'conveyor_driver'

# The guest runs Python 15-20x slower than the host, on 2 vCPUs shared by 7 Python processes:
# slow loops and generous timeouts, so that only the injected faults fault the drives.
# plant steps of 25 ms (25 integration steps each): a VESC status every other step (50 ms); at
# 100 Hz the two emulators took 0.35 of a vCPU each
EMULATOR_RATE_HZ = '40'
# and at normal scheduling, as the drivers (--no-realtime; drive_emulator's default is SCHED_FIFO
# 60): at SCHED_FIFO a run saw both drivers starved at once for 6.65 s (heartbeat lost, VESC
# stale) on the guest's two vCPUs
RELAXED_DRIVER = {'rate_hz': 20.0, 'command_timeout': 2.0, 'diagnostics_period': 0.5,
                  'drive.connect_timeout': 60.0, 'drive.state_timeout': 5.0,
                  'bus.reopen_delay_max': 0.5,
                  # SCHED_FIFO drivers would starve the emulators on the two vCPUs they share
                  'realtime_priority': 0}
RELAXED_DRIVE = {
    # sync mode (the default): one SYNC per 20 Hz period, the master's own SYNC outside the
    # loop at that period too. Stale after 2 s (TCG stalls reach several hundred ms when seven
    # processes start, and passed 1.2 s on a loaded host)
    'cia402': {'drive.stale_periods': 10.0, 'drive.stale_min_time': 2.0,
               'drive.master_heartbeat_timeout': 5.0,
               'drive.drive_heartbeat_timeout': 5.0, 'drive.command_timeout': 2.0},
    # the emulator sends every 50 ms (drive file below); the driver expects 200 ms; stale (and
    # decoded too late: a driver stall) after 2 s, as the CiA 402's: TCG stalls passed 0.6 s, and
    # 1.17 s on a loaded host (a stale fault before the PID started: no settle)
    'vesc': {'drive.status_period': 0.2, 'drive.status4_period': 0.2,
             'drive.status5_period': 0.2, 'drive.angle_source': 'pid_pos',
             'drive.stale_min_time': 2.0},
}
# The PID detuned from its defaults (kp 2, ki 1) for the guest's feedback delay (feedback every
# 0.2 s, plus up to ~0.3 s of CPU stalls): on the nonlinear plant the defaults diverge with that
# delay, these settle in about 9 s (a simulation of the loop with that sampling and delay).
# 10 Hz, half the driver's rate: settles as fast in that simulation, at half the timer's CPU
PID_PARAMS = {'setpoint': SETPOINT, 'kp': 1.0, 'ki': 0.5, 'rate_hz': 10.0}
VESC_EMULATOR_FILE = """\
protocol: vesc
bus: {interface: socketcan, channel: vcan0}
drive: {status_period: 0.05, status4_period: 0.05, status5_period: 0.05}
"""
# the emulated CiA 402 drive's SYNC watchdog as relaxed as its command deadline (2 s): the
# guest's stalls must not pass for sync loss
CIA402_EMULATOR_FILE = """\
protocol: cia402
bus: {interface: socketcan, channel: vcan0}
drive: {sync_timeout: 2.0}
"""

results: list[tuple[str, bool, str]] = []
TAILS = False  # --tails
IMPORTED_AT = time.clock_gettime(time.CLOCK_BOOTTIME)
# monotonic -> the phase table's clock (s since the guest's kernel started), and wall -> it (the
# children's ROS log stamps)
BOOT_OFFSET = time.clock_gettime(time.CLOCK_BOOTTIME) - time.monotonic()
WALL_OFFSET = time.clock_gettime(time.CLOCK_BOOTTIME) - time.time()


class Phases:
    """Where the guest's time goes: named intervals, printed as ``PHASE <start> <duration>
    <name>`` lines (s since the guest's kernel started), which the test shows as a table."""

    def __init__(self):
        self.rows: list[tuple[float, float, str]] = []

    def add(self, name: str, start: float, end: float | None = None) -> None:
        """``start``, ``end`` on the monotonic clock (``end`` None: now)."""
        end = time.monotonic() if end is None else end
        self.add_boot(name, start + BOOT_OFFSET, end + BOOT_OFFSET)

    def add_boot(self, name: str, start: float, end: float) -> None:
        """``start``, ``end`` on the table's clock. Printed at once: a run that times out
        still shows where its time went."""
        self.rows.append((start, end, name))
        print(f'PHASE {start:7.1f} {end - start:6.1f} {name}', flush=True)


phases = Phases()


def log_stamp(child, text: str) -> float | None:
    """The monotonic time of the child's first ROS log line containing ``text``; None."""
    for line in child.lines:
        if text in line and line.startswith('['):
            try:
                wall = float(line.split('] [', 2)[1])
            except (IndexError, ValueError):
                continue
            return wall + WALL_OFFSET - BOOT_OFFSET
    return None


def result(name: str, ok: bool, why: str = '') -> bool:
    results.append((name, ok, why))
    print(f'RESULT {name} {"ok" if ok else "fail"}{": " + why if why else ""}', flush=True)
    return ok


def tool(name: str) -> str:
    return shutil.which(name) or next(
        (p for p in (f'/usr/sbin/{name}', f'/sbin/{name}', f'/bin/{name}') if os.path.exists(p)),
        name)


def sh(*args: str) -> None:
    """Run ip/tc; raise with its output on failure."""
    done = subprocess.run([tool(args[0]), *args[1:]], capture_output=True, text=True, timeout=20)
    if done.returncode != 0:
        raise RuntimeError(f'{" ".join(args)} failed ({done.returncode}): '
                           f'{(done.stderr or done.stdout).strip()}')


def link_state() -> str:
    flags = f'/sys/class/net/{CHANNEL}/flags'
    try:
        return 'up' if int(open(flags).read(), 16) & 1 else 'down'
    except OSError:
        return 'missing'


def restore_link() -> None:
    """Whatever a failed case left behind: vcan0 present, up, without a qdisc."""
    state = link_state()
    if state == 'missing':
        sh('ip', 'link', 'add', 'dev', CHANNEL, 'type', 'vcan')
    if state != 'up':
        sh('ip', 'link', 'set', CHANNEL, 'up')
    subprocess.run([tool('tc'), 'qdisc', 'del', 'dev', CHANNEL, 'root'], capture_output=True)


class GuestProbe:
    """The test's ROS node; one DriveView per protocol (namespace)."""

    def __init__(self, domain_id: int, protocols: list[str]):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        self.rclpy = rclpy
        self.context = rclpy.context.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node('socketcan_guest_probe', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.drives = {p: DriveView(self.node, p) for p in protocols}
        from diagnostic_msgs.msg import DiagnosticArray
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 10)
        self.spinning = True
        self.spinner = threading.Thread(target=self._spin, daemon=True)
        self.spinner.start()

    def _on_diag(self, msg):
        for view in self.drives.values():
            view.on_diag(msg)

    def _spin(self):
        while self.spinning and self.context.ok():
            try:
                # a long timeout: every wake-up of an idle executor costs ms of guest CPU
                self.executor.spin_once(timeout_sec=0.5)
            except Exception:  # noqa: BLE001 - shutting down
                return

    def close(self):
        self.spinning = False
        self.spinner.join(timeout=2)
        self.executor.shutdown()
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.context)


class DriveView:
    """One driver as a controller sees it: /<protocol>/load_position, voltage_applied, its
    /diagnostics status (hardware_id is the protocol), voltage_cmd out, ~/recover."""

    def __init__(self, node, protocol: str):
        from rclpy.qos import qos_profile_sensor_data
        from std_msgs.msg import Float64
        from std_srvs.srv import Trigger
        self.protocol = protocol
        self.Float64, self.Trigger = Float64, Trigger
        self.lock = threading.Lock()
        self.load: list[tuple[float, float]] = []
        self.applied: list[tuple[float, float]] = []
        self.diag: list[tuple[float, int, str, dict]] = []
        ns = f'/{protocol}'
        node.create_subscription(Float64, f'{ns}/load_position', self._on_load,
                                 qos_profile_sensor_data)
        node.create_subscription(Float64, f'{ns}/voltage_applied', self._on_applied,
                                 qos_profile_sensor_data)
        self.cmd_pub = node.create_publisher(Float64, f'{ns}/voltage_cmd', 10)
        self.recover_client = node.create_client(Trigger, f'{ns}/{DRIVER_NAME}/recover')
        self.node = node
        self._command: float | None = None  # None: the probe does not command (the PID does)
        self._timer = None  # made with the first command: a timer costs guest CPU even idle
        # the running command check: (volts, t0, start_x) or None
        self._check: tuple[float, float, float | None] | None = None

    def _on_load(self, msg):
        with self.lock:
            self.load.append((time.monotonic(), msg.data))

    def _on_applied(self, msg):
        with self.lock:
            self.applied.append((time.monotonic(), msg.data))

    def on_diag(self, msg):
        now = time.monotonic()
        for status in msg.status:
            if not status.name.startswith(DRIVER_NAME) or status.hardware_id != self.protocol:
                continue
            level = status.level[0] if isinstance(status.level, (bytes, bytearray)) \
                else int(status.level)
            values = {kv.key: kv.value for kv in status.values}
            with self.lock:
                self.diag.append((now, level, status.message, values))

    def last_values(self) -> dict:
        """The diagnostics key/values of the driver's last status."""
        with self.lock:
            return dict(self.diag[-1][3]) if self.diag else {}

    @property
    def command(self) -> float | None:
        return self._command

    @command.setter
    def command(self, volts: float | None) -> None:
        self._command = volts
        if volts is not None and self._timer is None:
            self._timer = self.node.create_timer(0.1, self._send_command)

    def _send_command(self):
        if self._command is not None:
            self.cmd_pub.publish(self.Float64(data=float(self._command)))

    def last_load(self):
        with self.lock:
            return self.load[-1] if self.load else (None, None)

    def trace(self, every: float = 1.0) -> str:
        """load_position and voltage_applied about once per ``every`` s, for a failure."""
        with self.lock:
            load, applied = list(self.load), list(self.applied)
        parts, next_t = [], None
        for t, x in load:
            if next_t is None or t >= next_t:
                volts = next((v for ta, v in reversed(applied) if ta <= t), None)
                parts.append(f'{x:+.3f} m/{volts if volts is None else round(volts, 2)} V')
                next_t = t + every
        with self.lock:
            values = self.diag[-1][3] if self.diag else {}
        rate = (len(load) - 1) / (load[-1][0] - load[0][0]) if len(load) > 1 else 0.0
        return (f'trace (every {every:g} s, load/voltage_applied): {" ".join(parts)}; '
                f'load_position at {rate:.1f} msg/s; last diagnostics {values}')

    def diag_since(self, want_error: bool, since: float):
        """The first status after ``since`` that is ERROR (want_error) or OK; None."""
        with self.lock:
            for entry in self.diag:
                if entry[0] >= since and (entry[1] == 2 if want_error else entry[1] == 0):
                    return entry
        return None

    def last_diag(self) -> str:
        with self.lock:
            if not self.diag:
                return 'no diagnostics received'
            _, level, message, values = self.diag[-1]
        return f'level {level}: {message}'

    def recover(self, timeout: float) -> tuple[bool, str]:
        """Call ~/recover until it succeeds (the bus may still be reopening)."""
        deadline = time.monotonic() + timeout
        message = 'service not available'
        while time.monotonic() < deadline:
            if not self.recover_client.service_is_ready():
                time.sleep(0.2)
                continue
            future = self.recover_client.call_async(self.Trigger.Request())
            end = min(deadline, time.monotonic() + 15.0)
            while not future.done() and time.monotonic() < end:
                time.sleep(0.02)
            if not future.done():
                future.cancel()
                message = 'recover call timed out'
                continue
            response = future.result()
            if response.success:
                return True, response.message
            message = response.message
            time.sleep(0.5)
        return False, message

    def start_command(self, volts: float) -> None:
        _, start_x = self.last_load()
        self._check = (volts, time.monotonic(), start_x)
        self.command = volts

    def command_problem(self, final: bool) -> str | None:
        """None while the check is undecided; '' once voltage_applied follows the command and
        the load moves that way; the reason when ``final`` and it has not."""
        volts, t0, start_x = self._check
        with self.lock:  # only the samples since t0 (the lists grow by 20 a second)
            applied = [v for _, v in self.applied[bisect.bisect_right(
                self.applied, t0 + 0.1, key=lambda e: e[0]):]]
            load = [v for _, v in self.load[bisect.bisect_right(self.load, t0,
                                                                key=lambda e: e[0]):]]
        applied_ok = len(applied) >= 3 and any(
            all(abs(v - volts) < 0.05 for v in applied[i:i + 3]) for i in range(len(applied) - 2))
        moved_ok = bool(load) and start_x is not None and (load[-1] - start_x) * volts > 0.002
        if applied_ok and moved_ok:
            return ''
        if not final:
            return None
        if not applied_ok:
            return f'voltage_applied did not follow a {volts:+g} V command (last {applied[-3:]})'
        return (f'{volts:+g} V applied but the load did not move that way (from {start_x} to '
                f'{load[-1] if load else None})')


def wait_all(predicate, views, timeout: float) -> dict:
    """Poll ``predicate(view)`` for every view until each gives a non-None answer or the time
    is up; the answers by protocol (None where none came)."""
    answers: dict = {v.protocol: None for v in views}
    deadline = time.monotonic() + timeout
    while True:
        for view in views:
            if answers[view.protocol] is None:
                answers[view.protocol] = predicate(view)
        if all(a is not None for a in answers.values()) or time.monotonic() > deadline:
            return answers
        time.sleep(0.05)


# fault injections: (inject, remove) -----------------------------------------------------------
def open_bus():
    return can.Bus(interface='socketcan', channel=CHANNEL, receive_own_messages=False)


def inject_busoff(state):
    bus = open_bus()
    try:
        bus.send(can.Message(is_error_frame=True, arbitration_id=0x40, dlc=8, data=bytes(8),
                             is_extended_id=False))
    finally:
        bus.shutdown()


def remove_busoff(state):
    pass  # the emulator's frames keep arriving: the bus-off is over, recover acknowledges it


def inject_enobufs(state):
    sh('tc', 'qdisc', 'add', 'dev', CHANNEL, 'root', 'tbf', 'rate', '10kbit', 'burst', '1600',
       'limit', '1600')
    bus = open_bus()
    stop = threading.Event()
    counts = {'sent': 0, 'enobufs': 0}

    def flood():  # keep the qdisc's queue full so every other sender gets ENOBUFS too
        msg = can.Message(arbitration_id=0x7F0, is_extended_id=False, data=bytes(8))
        while not stop.is_set():
            try:
                bus.send(msg)
                counts['sent'] += 1
            except can.CanError as exc:
                if getattr(exc, 'error_code', None) == errno.ENOBUFS:
                    counts['enobufs'] += 1
                    time.sleep(0.002)
                else:
                    time.sleep(0.01)
    thread = threading.Thread(target=flood, daemon=True)
    thread.start()
    state.update(bus=bus, stop=stop, thread=thread, counts=counts)


def remove_enobufs(state):
    if 'stop' in state:
        state['stop'].set()
        state['thread'].join(timeout=5)
        state['bus'].shutdown()
    sh('tc', 'qdisc', 'del', 'dev', CHANNEL, 'root')


def inject_linkdown(state):
    sh('ip', 'link', 'set', CHANNEL, 'down')


def remove_linkdown(state):
    time.sleep(0.3)  # the drivers saw ERROR already; a little while down, reopening
    sh('ip', 'link', 'set', CHANNEL, 'up')


def inject_recreate(state):
    sh('ip', 'link', 'del', CHANNEL)


def remove_recreate(state):
    time.sleep(0.3)
    sh('ip', 'link', 'add', 'dev', CHANNEL, 'type', 'vcan')
    sh('ip', 'link', 'set', CHANNEL, 'up')


CASES = {
    'busoff': (inject_busoff, remove_busoff, 'bus-off'),
    'enobufs': (inject_enobufs, remove_enobufs, 'ENOBUFS'),
    'linkdown': (inject_linkdown, remove_linkdown, ''),
    'recreate': (inject_recreate, remove_recreate, ''),
}


def run_case(views: list[DriveView], children: dict, case: str, sign: float) -> bool:
    """One fault on the bus, every driver's answer checked; one RESULT line per protocol."""
    inject, remove, expect = CASES[case]
    state: dict = {}
    t_case = time.monotonic()
    pending = {v.protocol: v for v in views}  # protocols still without a verdict
    details: dict[str, str] = {}

    stages: list[str] = []
    mark = [t_case]

    def stage(name: str) -> None:  # where a case's time goes, for the RESULT line
        now = time.monotonic()
        stages.append(f'{name} {now - mark[0]:.1f}')
        phases.add(f'{case}: {name}', mark[0], now)
        mark[0] = now

    def verdict(protocol: str, ok: bool, why: str) -> None:
        pending.pop(protocol, None)
        if not ok:  # the children's own last words, in the line a truncated log still shows
            why += ''.join(f' | {name}: ' + ' / '.join(
                line.strip() for line in children[name].lines[-6:])
                for name in (f'{protocol} driver', f'{protocol} emulator') if name in children)
        result(f'{protocol}.{case}', ok, f'{why} [s: {", ".join(stages)}]')

    try:
        before = wait_all(lambda v: v.diag_since(False, time.monotonic() - 0.1), views, 10.0)
        for view in views:
            if before[view.protocol] is None:
                verdict(view.protocol, False, f'driver not OK before the fault '
                                              f'({view.last_diag()})')
        stage('ok before')
        if not pending:
            return False
        since = time.monotonic()
        inject(state)
        errors = wait_all(lambda v: v.diag_since(True, since), list(pending.values()),
                          FAULT_TIMEOUT)
        stage('error')
        remove(state)
        stage('removed')
        for protocol, error in errors.items():
            view = pending[protocol]
            if error is None:
                verdict(protocol, False, f'no ERROR diagnostics within {FAULT_TIMEOUT:g} s of '
                                         f'the fault ({view.last_diag()})')
                continue
            _, _, message, values = error
            detail = f'ERROR "{message}"'
            reasons = message + values.get('fault_reasons', '')
            if expect == 'ENOBUFS':
                failures = int(values.get('send_failures.ENOBUFS', 0) or 0)
                detail += f' send_failures.ENOBUFS={failures} flood={state.get("counts")}'
                if 'ENOBUFS' not in reasons and failures == 0:
                    verdict(protocol, False, f'ERROR but no ENOBUFS send failure: {detail}')
                    continue
            elif expect and expect not in reasons:
                verdict(protocol, False, f'ERROR without {expect!r}: {detail}')
                continue
            details[protocol] = detail
        for protocol, view in list(pending.items()):
            ok, why = view.recover(RECOVER_TIMEOUT)
            if not ok:
                verdict(protocol, False, f'{details[protocol]}; ~/recover failed for '
                                         f'{RECOVER_TIMEOUT:g} s: {why} ({view.last_diag()})')
            else:
                details[protocol] += f' -> recover "{why}"'
        stage('recover')
        since = time.monotonic()
        back = wait_all(lambda v: v.diag_since(False, since), list(pending.values()), 10.0)
        stage('ok after')
        for protocol, entry in back.items():
            if entry is None:
                verdict(protocol, False, f'{details[protocol]}, but diagnostics not OK '
                                         f'({pending[protocol].last_diag()})')
            else:
                details[protocol] += f' -> OK (bus reopens={entry[3].get("reopens", "?")})'
        for view in pending.values():
            view.start_command(sign * COMMAND_VOLTS)
        checks = wait_all(lambda v: v.command_problem(False), list(pending.values()), 15.0)
        stage('command')
        for protocol, problem in checks.items():
            view = pending[protocol]
            view.command = 0.0
            if problem is None:
                problem = view.command_problem(True)
            if problem:
                verdict(protocol, False, f'{details[protocol]}; recovered, but {problem}')
                continue
            dead = [n for n, c in children.items()
                    if n.startswith(protocol + ' ') and 'pid' not in n and not c.alive()]
            if dead:
                verdict(protocol, False, f'{", ".join(dead)} died')
                continue
            verdict(protocol, True, f'{details[protocol]}, {sign * COMMAND_VOLTS:+g} V applied '
                                    f'({time.monotonic() - t_case:.1f} s)')
        return all(ok for name, ok, _ in results if name.endswith('.' + case))
    except Exception as exc:  # noqa: BLE001 - a failed case is a RESULT fail line
        for protocol in list(pending):
            verdict(protocol, False, f'{type(exc).__name__}: {exc}')
        return False
    finally:
        try:
            if 'stop' in state and not state['stop'].is_set():
                remove_enobufs(state)
            restore_link()
        except Exception as exc:  # noqa: BLE001
            print(f'cleanup after {case}: {exc}', flush=True)


def settle(views: list[DriveView], children: dict, t0: float) -> list[DriveView]:
    """Wait until each load holds within TOLERANCE of SETPOINT for SETTLED_FOR; the views that
    did (one RESULT <protocol>.settle line each)."""
    first: dict[str, float] = {}
    since: dict[str, float | None] = {v.protocol: None for v in views}
    deadline: dict[str, float] = {v.protocol: time.monotonic() + START_TIMEOUT for v in views}
    undecided = {v.protocol: v for v in views}
    settled = []
    while undecided:
        now = time.monotonic()
        for protocol, view in list(undecided.items()):
            why = None
            dead = [n for n, c in children.items() if n.startswith(protocol + ' ')
                    and not c.alive()]
            t, value = view.last_load()
            if dead:
                why = f'{", ".join(dead)} exited early'
            elif t is not None and protocol not in first:
                first[protocol] = now
                deadline[protocol] = now + SETTLE_TIMEOUT
            if why is None and value is not None and abs(value - SETPOINT) <= TOLERANCE \
                    and now - t < 0.5:
                since[protocol] = since[protocol] or now
                if now - since[protocol] < SETTLED_FOR:
                    continue
                with view.lock:
                    window = [v for t, v in view.load if t >= since[protocol]]
                outside = [v for v in window if abs(v - SETPOINT) > TOLERANCE]
                del undecided[protocol]
                if outside:
                    result(f'{protocol}.settle', False,
                           f'{len(outside)} samples left the band while settled: {outside[:5]}')
                elif protocol == 'cia402' and view.last_values().get('drive.feedback_mode') \
                        != 'sync':
                    result(f'{protocol}.settle', False, 'the driver does not run sync mode: '
                           f'{view.last_values().get("drive.feedback_mode")}')
                else:
                    settled.append(view)
                    phases.add(f'{protocol} settle: into the band', first[protocol],
                               since[protocol])
                    phases.add(f'{protocol} settle: hold {SETTLED_FOR:g} s', since[protocol], now)
                    result(f'{protocol}.settle', True,
                           f'load {value:.4f} m, first sample after {first[protocol] - t0:.1f} s,'
                           f' settled after {now - t0:.1f} s')
                continue
            since[protocol] = None
            if why is None and now > deadline[protocol]:
                why = (f'load_position did not stay within {TOLERANCE} m of {SETPOINT} for '
                       f'{SETTLED_FOR} s (last {value}, first sample after '
                       f'{first.get(protocol, now) - t0:.0f} s)')
            if why is not None:
                del undecided[protocol]
                result(f'{protocol}.settle', False, f'{why}; {view.trace()}')
        time.sleep(0.05)
    return settled


def cpu_report(children: dict) -> str:
    """CPU seconds used so far by each running child (where the guest's time goes)."""
    ticks = os.sysconf('SC_CLK_TCK')
    own = os.times()
    parts = [f'scenario (probe) {own.user + own.system:.1f} s']
    for name, child in children.items():
        try:
            with open(f'/proc/{child.pid}/stat') as stream:
                fields = stream.read().rsplit(')', 1)[1].split()
            parts.append(f'{name} {(int(fields[11]) + int(fields[12])) / ticks:.1f} s')
        except (OSError, IndexError, ValueError, AttributeError):
            pass
    return ', '.join(parts)


def run_all(probe: GuestProbe, servers: dict[str, ForkServer], env: dict, protocols: list[str],
            cases: list[str], tmpdir: str) -> None:
    children: dict = {}
    started: dict[str, float] = {}  # child name -> when it was asked for
    t0 = time.monotonic()

    def start(name: str, command: list[str], server: str):
        # command: [python, -m, module, args...] as it would run on the rig
        log = os.path.join(tmpdir, name.replace(' ', '_') + '.log')
        started[name] = time.monotonic()
        children[name] = servers[server].start(name, command[2], command[3:], env, log)

    def driver_phases(protocol: str) -> None:
        """The driver's start: configure (the drive found), activate, its first state here."""
        name = f'{protocol} driver'
        found = log_stamp(children[name], 'drive found')
        running = log_stamp(children[name], 'control loop running')
        with probe.drives[protocol].lock:
            first = probe.drives[protocol].load[0][0] if probe.drives[protocol].load else None
        if found is not None:
            phases.add(f'{name}: start, configure (drive found)', started[name], found)
            if running is not None:
                phases.add(f'{name}: activate (control loop running)', found, running)
                if first is not None:
                    phases.add(f'{name}: first load_position here', running, first)

    try:
        # drivers first, then the emulators: the nodes server is ready long before the
        # emulators server has loaded numba and the plant (the critical path), so the drivers'
        # slow rclpy starts overlap that (each driver's configure waits up to
        # drive.connect_timeout for its drive); the PIDs once the emulators are forked, beside
        # the drivers' configure (an idle rclpy node costs a third of a vCPU: started with the
        # drivers, the PIDs slowed the emulators server down by more than their start takes)
        for protocol in protocols:
            params = {'protocol': protocol, 'bus.interface': 'socketcan', 'bus.channel': CHANNEL,
                      **RELAXED_DRIVER, **RELAXED_DRIVE[protocol]}
            start(f'{protocol} driver', ros_node('conveyor_ros.nodes.driver', params,
                                                 namespace=f'/{protocol}'), 'nodes')
        for protocol in protocols:
            emulator = [sys.executable, '-m', 'conveyor_ros.drive.emulator_cli', '--protocol',
                        protocol, '--interface', 'socketcan', '--channel', CHANNEL, '--rate-hz',
                        EMULATOR_RATE_HZ, '--no-realtime', '--log-level', 'INFO']
            path = os.path.join(tmpdir, f'{protocol}_emulator.yaml')
            with open(path, 'w') as stream:
                stream.write({'vesc': VESC_EMULATOR_FILE, 'cia402': CIA402_EMULATOR_FILE}[protocol])
            emulator += ['--drive-file', path]
            start(f'{protocol} emulator', emulator, 'emulators')
        for protocol in protocols:  # each PID integrates once its driver applies what it asks
            start(f'{protocol} pid', ros_node('conveyor_ros.nodes.pid_controller', PID_PARAMS,
                                              namespace=f'/{protocol}'), 'nodes')
        deadline = time.monotonic() + EMULATOR_TIMEOUT
        waiting = list(protocols)
        while waiting:
            for protocol in list(waiting):
                child = children[f'{protocol} emulator']
                first = next((line for line in child.lines
                              if line.startswith('drive_emulator:')), None)
                if first is not None:
                    waiting.remove(protocol)
                    phases.add(f'{protocol} emulator: start (its first line)',
                               started[f'{protocol} emulator'])
                    print(f'{protocol}: emulator up after {time.monotonic() - t0:.1f} s: '
                          f'{first.strip()}', flush=True)
                elif not child.alive() or time.monotonic() > deadline:
                    for p in protocols:
                        result(f'{p}.settle', False, f'the {protocol} emulator did not start '
                                                     f'within {EMULATOR_TIMEOUT:g} s')
                    return
            time.sleep(0.1)
        # the PIDs side by side, each settle checked on its own
        views = settle([probe.drives[p] for p in protocols], children, t0)
        print(f'CPU after the settles: {cpu_report(children)}', flush=True)
        for protocol in protocols:
            pid_up = log_stamp(children[f'{protocol} pid'], 'PID on load_position')
            if pid_up is not None:
                phases.add(f'{protocol} pid: start (its first log line)',
                           started[f'{protocol} pid'], pid_up)
        stopping = time.monotonic()
        for protocol in protocols:  # both at once, then wait for each
            children[f'{protocol} pid'].send_signal(signal.SIGINT)
            probe.drives[protocol].command = 0.0
        for protocol in protocols:
            child = children[f'{protocol} pid']
            rc = child.wait(20.0)
            if rc is None:
                child.kill()
            print(f'{protocol} pid: SIGINT -> exit status {rc} in {time.monotonic() - stopping:.1f}'
                  f' s', flush=True)
        phases.add('pids: SIGINT to exit', stopping)
        for protocol in protocols:
            driver_phases(protocol)
        # faults against the running drivers; the probe commands from here on
        for i, case in enumerate(cases):
            began = time.monotonic()
            run_case(views, children, case, 1.0 if i % 2 == 0 else -1.0)
            phases.add(f'{case} (the whole case)', began)
            alive = [v for v in views if children[f'{v.protocol} driver'].alive()
                     and children[f'{v.protocol} emulator'].alive()]
            for view in views:
                if view not in alive:
                    for rest in cases[i + 1:]:
                        result(f'{view.protocol}.{rest}', False, 'not run: a child died')
            views = alive

        print(f'CPU after the faults: {cpu_report(children)}', flush=True)
        for protocol in protocols:
            probe.drives[protocol].command = None
        for protocol in protocols:
            if any(name == f'{protocol}.settle' and ok for name, ok, _ in results):
                stopping = time.monotonic()
                driver_rc = children[f'{protocol} driver'].stop(signal.SIGTERM)
                emulator_rc = children[f'{protocol} emulator'].stop(signal.SIGTERM)
                phases.add(f'{protocol} shutdown (SIGTERM driver, emulator)', stopping)
                result(f'{protocol}.shutdown', driver_rc == 0 and emulator_rc == 0,
                       f'driver rc={driver_rc} emulator rc={emulator_rc} (0 expected), after '
                       f'{time.monotonic() - t0:.1f} s')
    finally:
        failed = any(not ok for _, ok, _ in results)
        if failed:
            for child in children.values():  # faulthandler: stacks in the tail
                child.send_signal(signal.SIGABRT)
        for child in children.values():
            if failed:
                child.wait(5)
            child.kill()
            child.close()
        if failed or TAILS:
            for name, child in children.items():
                print(f'--- {name} (rc={child.poll()}) output tail ---\n{child.tail()}',
                      flush=True)


def enforce_budget(factor: float, minimum: float = 0.0) -> None:
    """The run's budget follows the machine: ``factor`` times the calibration (the boot and
    the workload, both timed before anything else ran), on the guest's clock from its kernel's
    start. Past it: a ``RESULT budget fail`` line and exit status 124 at once (the phase lines
    so far show where the time went; every child dies with its fork server, every server
    with this process). Never below ``minimum``: the boot alone varies (3-8 s at the same
    load), so the calibration only lets a slow machine have more."""
    budget = max(minimum, factor * (STARTED_AT + WORKLOAD))
    print(f'BUDGET {budget:.1f} s (the larger of {minimum:g} and {factor:g} x (boot '
          f'{STARTED_AT:.1f} s + workload {WORKLOAD:.2f} s))', flush=True)

    def over(signum, frame):
        print(f'RESULT budget fail: still running after {budget:.1f} s, the budget', flush=True)
        os._exit(124)

    signal.signal(signal.SIGALRM, over)
    signal.setitimer(signal.ITIMER_REAL, max(0.1, budget - time.clock_gettime(
        time.CLOCK_BOOTTIME)))


def main() -> int:
    # arguments: [PROTOCOL ...] [--cases CASE,CASE...] [--budget-factor F] [--budget-min S];
    # none given: all protocols and cases, no budget
    args = sys.argv[1:]
    global TAILS
    if '--tails' in args:  # the children's output tails even when every case passed
        TAILS = True
        args.remove('--tails')
    cases = list(CASES)
    if '--cases' in args:
        i = args.index('--cases')
        cases = [c for c in (args[i + 1] if i + 1 < len(args) else '').split(',') if c]
        del args[i:i + 2]
    minimum = 0.0
    if '--budget-min' in args:
        i = args.index('--budget-min')
        minimum = float(args[i + 1])
        del args[i:i + 2]
    if '--budget-factor' in args:
        i = args.index('--budget-factor')
        enforce_budget(float(args[i + 1]), minimum)
        del args[i:i + 2]
    protocols = args or list(RELAXED_DRIVE)
    bad = [p for p in protocols if p not in RELAXED_DRIVE] + [c for c in cases if c not in CASES]
    if bad or len(set(protocols)) != len(protocols):
        print(f'RESULT setup fail: bad arguments {sys.argv[1:]} (protocols '
              f'{list(RELAXED_DRIVE)}, --cases from {list(CASES)})', flush=True)
        return 2
    domain_id = os.environ.get('ROS_DOMAIN_ID')
    if not domain_id:
        print('RESULT setup fail: ROS_DOMAIN_ID not set', flush=True)
        return 2
    if link_state() != 'up':
        print(f'RESULT setup fail: {CHANNEL} is {link_state()} (not in the vcan_guest?)',
              flush=True)
        return 2
    env = child_ros_env(domain_id)
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    os.environ.pop('ROS_LOCALHOST_ONLY', None)
    start = time.monotonic()
    phases.add_boot('boot: kernel, init, Python start (to the scenario\'s first line)', 0.0,
                    STARTED_AT)
    phases.add_boot('scenario imports (can, rclpy-free helpers)', STARTED_AT, IMPORTED_AT)
    probe = None
    # before any thread exists: the servers are forks of this process. Two, so that both vCPUs
    # import at once (and this process imports rclpy for its probe beside them).
    servers = {
        'nodes': ForkServer(['conveyor_ros.nodes.driver', 'conveyor_ros.nodes.pid_controller'],
                            name='nodes'),
        'emulators': ForkServer(['conveyor_ros.drive.emulator_cli'],
                                warm='conveyor_ros.drive.emulation:make_plant', name='emulators'),
    }
    try:
        with tempfile.TemporaryDirectory() as tmpdir:
            began = time.monotonic()
            probe = GuestProbe(int(domain_id), protocols)
            phases.add('probe: rclpy import, init, node (beside the fork servers)', began)
            run_all(probe, servers, env, protocols, cases, tmpdir)
    except Exception as exc:  # noqa: BLE001
        result('setup', False, f'{type(exc).__name__}: {exc}')
    finally:
        if probe is not None:
            probe.close()
        closing = time.monotonic()
        for name, server in servers.items():
            server.close()
            print(f'fork server {name}: imports done after {server.ready_after} s', flush=True)
            if server.ready_after is not None:
                phases.add(f'fork server {name}: imports ' + ', '.join(
                    f'{module} {took:.1f}' for module, took in server.import_times.items()),
                    server.started, server.started + server.ready_after)
        phases.add('fork servers closed', closing)
        try:
            restore_link()
        except Exception:  # noqa: BLE001
            pass
        print(f'scenario took {time.monotonic() - start:.1f} s', flush=True)
        phases.add('scenario (all of main)', start)
    failed = [name for name, ok, _ in results if not ok]
    print(f'SUMMARY {len(results) - len(failed)}/{len(results)} ok'
          + (f'; failed: {", ".join(failed)}' if failed else ''), flush=True)
    return 0 if results and not failed else 1


if __name__ == '__main__':
    sys.exit(main())
