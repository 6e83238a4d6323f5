"""Driver node + drive emulator + PID controller over real SocketCAN ``vcan0``, with SocketCAN faults.

Run INSIDE the vcan_guest QEMU guest only (``test/test_socketcan_guest.py`` does)::

    tools/vcan_guest/run_in_guest.sh -- python test/socketcan_guest_scenario.py [cia402 vesc]

For each protocol in turn (one guest boot for all: every boot and every Python start is slow):
emulator, driver and PID controller as three processes on ``socketcan``/``vcan0``; wait until the
load holds within TOLERANCE of SETPOINT; stop the PID and, against the running driver, inject:

* ``busoff``: a CAN error frame with CAN_ERR_BUSOFF sent on vcan0 -> diagnostics ERROR;
  ``~/recover`` -> OK (frames arriving again after the bus-off let the bus fault be acknowledged);
* ``enobufs``: a tbf qdisc (10 kbit/s) on vcan0 plus a flood of frames from this process, so the
  transmit queue is full -> the driver's sends fail with ENOBUFS -> ERROR; qdisc removed ->
  ``~/recover`` -> OK;
* ``linkdown``: ``ip link set vcan0 down`` -> ERROR; ``up`` -> the buses reopen -> recover -> OK;
* ``recreate``: ``ip link del vcan0``, then ``ip link add dev vcan0 type vcan`` + up -> the old
  sockets are dead, driver and emulator must reopen their buses -> recover -> OK.

After each recovery a voltage command must be applied again (``voltage_applied`` follows it) and
the load must move in its direction (the emulator is in the loop again). Prints one
``RESULT <protocol>.<case> ok|fail: why`` line per step and exits 0 only when all are ok. Every
child is killed in ``finally``. The environment must carry ROS_DOMAIN_ID.
"""
from __future__ import annotations

import errno
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, 'test'))

from scenario_children import Child, ros_env, ros_node  # noqa: E402
CHANNEL = 'vcan0'
SETPOINT = 0.3
TOLERANCE = 0.01
SETTLED_FOR = 2.0
SETTLE_TIMEOUT = 60.0  # after the driver's first load_position
EMULATOR_TIMEOUT = 70.0  # until the emulator runs (~35 s in the guest: scipy, numba, EDS)
START_TIMEOUT = 60.0  # then until the driver's first load_position (Python starts ~20 s here)
FAULT_TIMEOUT = 15.0
RECOVER_TIMEOUT = 30.0
COMMAND_VOLTS = 1.0
DRIVER_NAME = 'conveyor_driver'

# The guest runs Python 15-20x slower than the host, on 2 vCPUs shared by 4 Python processes:
# slow loops and generous timeouts, so that only the injected faults fault the drive.
EMULATOR_RATE_HZ = '100'
RELAXED_DRIVER = {'rate_hz': 50.0, 'command_timeout': 2.0, 'diagnostics_period': 0.5,
                  'drive.connect_timeout': 60.0, 'drive.state_timeout': 5.0,
                  'bus.reopen_delay_max': 0.5}
RELAXED_DRIVE = {
    # stale after 3 TPDO periods: 300 ms
    'cia402': {'drive.tpdo_period': 0.1, 'drive.master_heartbeat_timeout': 3.0,
               'drive.drive_heartbeat_timeout': 3.0, 'drive.command_timeout': 2.0},
    # the emulator sends every 50 ms (drive file below); the driver expects 150 ms: stale 450 ms
    'vesc': {'drive.status_period': 0.15, 'drive.angle_source': 'pid_pos'},
}
VESC_EMULATOR_FILE = """\
protocol: vesc
bus: {interface: socketcan, channel: vcan0}
drive: {status_period: 0.05}
"""

results: list[tuple[str, bool, str]] = []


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


class Probe:
    """The test's ROS node: load_position, voltage_applied, /diagnostics in; voltage_cmd out."""

    def __init__(self, domain_id: int):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import qos_profile_sensor_data
        from diagnostic_msgs.msg import DiagnosticArray
        from std_msgs.msg import Float64
        from std_srvs.srv import Trigger
        self.rclpy = rclpy
        self.Float64, self.Trigger = Float64, Trigger
        self.lock = threading.Lock()
        self.load: list[tuple[float, float]] = []
        self.applied: list[tuple[float, float]] = []
        self.diag: list[tuple[float, int, str, dict]] = []
        self.context = rclpy.context.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node('socketcan_guest_probe', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.node.create_subscription(Float64, 'load_position', self._on_load,
                                      qos_profile_sensor_data)
        self.node.create_subscription(Float64, 'voltage_applied', self._on_applied,
                                      qos_profile_sensor_data)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 10)
        self.cmd_pub = self.node.create_publisher(Float64, 'voltage_cmd', 10)
        self.recover_client = self.node.create_client(Trigger, f'/{DRIVER_NAME}/recover')
        self.command: float | None = None  # None: this probe does not command (the PID does)
        self.spinning = True
        self.node.create_timer(0.1, self._send_command)
        self.spinner = threading.Thread(target=self._spin, daemon=True)
        self.spinner.start()

    def _spin(self):
        while self.spinning and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - shutting down
                return

    def _on_load(self, msg):
        with self.lock:
            self.load.append((time.monotonic(), msg.data))

    def _on_applied(self, msg):
        with self.lock:
            self.applied.append((time.monotonic(), msg.data))

    def _on_diag(self, msg):
        now = time.monotonic()
        for status in msg.status:
            if not status.name.startswith(DRIVER_NAME):
                continue
            level = status.level[0] if isinstance(status.level, (bytes, bytearray)) \
                else int(status.level)
            values = {kv.key: kv.value for kv in status.values}
            with self.lock:
                self.diag.append((now, level, status.message, values))

    def _send_command(self):
        if self.command is not None:
            self.cmd_pub.publish(self.Float64(data=float(self.command)))

    def clear(self):
        with self.lock:
            self.load.clear()
            self.applied.clear()
            self.diag.clear()

    def last_load(self):
        with self.lock:
            return self.load[-1] if self.load else (None, None)

    def wait_diag(self, want_error: bool, since: float, timeout: float):
        """The first driver status after ``since`` that is ERROR (want_error) or OK; None."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                for entry in self.diag:
                    if entry[0] >= since and (entry[1] == 2 if want_error else entry[1] == 0):
                        return entry
            time.sleep(0.05)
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

    def check_command(self, volts: float, timeout: float = 15.0) -> str:
        """Command ``volts``; '' once voltage_applied follows it and the load moves that way."""
        start_t, start_x = self.last_load()
        t0 = time.monotonic()
        self.command = volts
        try:
            deadline = t0 + timeout
            applied_ok = moved_ok = False
            while time.monotonic() < deadline and not (applied_ok and moved_ok):
                time.sleep(0.05)
                with self.lock:
                    applied = [v for t, v in self.applied if t > t0 + 0.1]
                    load = [v for t, v in self.load if t > t0]
                applied_ok = applied_ok or (len(applied) >= 3 and all(
                    abs(v - volts) < 0.05 for v in applied[-3:]))
                if applied_ok and load and start_x is not None:
                    moved_ok = (load[-1] - start_x) * volts > 0.002
            if not applied_ok:
                return (f'voltage_applied did not follow a {volts:+g} V command within '
                        f'{timeout:g} s (last {applied[-3:]})')
            if not moved_ok:
                return (f'{volts:+g} V applied but the load did not move that way (from {start_x}'
                        f' to {load[-1] if load else None})')
            return ''
        finally:
            self.command = 0.0

    def close(self):
        self.spinning = False
        self.spinner.join(timeout=2)
        self.executor.shutdown()
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.context)


# fault injections: (inject, remove) -----------------------------------------------------------
def open_bus():
    import can
    return can.Bus(interface='socketcan', channel=CHANNEL, receive_own_messages=False)


def inject_busoff(state):
    import can
    bus = open_bus()
    try:
        bus.send(can.Message(is_error_frame=True, arbitration_id=0x40, dlc=8, data=bytes(8),
                             is_extended_id=False))
    finally:
        bus.shutdown()


def remove_busoff(state):
    pass  # the emulator's frames keep arriving: the bus-off is over, recover acknowledges it


def inject_enobufs(state):
    import can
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
    time.sleep(1.0)
    sh('ip', 'link', 'set', CHANNEL, 'up')


def inject_recreate(state):
    sh('ip', 'link', 'del', CHANNEL)


def remove_recreate(state):
    time.sleep(1.0)
    sh('ip', 'link', 'add', 'dev', CHANNEL, 'type', 'vcan')
    sh('ip', 'link', 'set', CHANNEL, 'up')


CASES = {
    'busoff': (inject_busoff, remove_busoff, 'bus-off'),
    'enobufs': (inject_enobufs, remove_enobufs, 'ENOBUFS'),
    'linkdown': (inject_linkdown, remove_linkdown, ''),
    'recreate': (inject_recreate, remove_recreate, ''),
}


def run_case(probe: Probe, children: dict, protocol: str, case: str, sign: float) -> bool:
    inject, remove, expect = CASES[case]
    name = f'{protocol}.{case}'
    state: dict = {}
    t_case = time.monotonic()
    try:
        ok_now = probe.wait_diag(False, time.monotonic() - 0.1, 10.0)
        if ok_now is None:
            return result(name, False, f'driver not OK before the fault ({probe.last_diag()})')
        since = time.monotonic()
        inject(state)
        error = probe.wait_diag(True, since, FAULT_TIMEOUT)
        remove(state)
        if error is None:
            return result(name, False, f'no ERROR diagnostics within {FAULT_TIMEOUT:g} s of the '
                                       f'fault ({probe.last_diag()})')
        _, _, message, values = error
        detail = f'ERROR "{message}"'
        if expect == 'ENOBUFS':
            detail += (f' send_failures.ENOBUFS={values.get("send_failures.ENOBUFS", 0)}'
                       f' flood={state.get("counts")}')
            if 'ENOBUFS' not in message + values.get('fault_reasons', '') \
                    and int(values.get('send_failures.ENOBUFS', 0) or 0) == 0:
                return result(name, False, f'ERROR but no ENOBUFS send failure: {detail}')
        elif expect and expect not in message + values.get('fault_reasons', ''):
            return result(name, False, f'ERROR without {expect!r}: {detail}')
        ok, why = probe.recover(RECOVER_TIMEOUT)
        if not ok:
            return result(name, False, f'{detail}; ~/recover failed for {RECOVER_TIMEOUT:g} s: '
                                       f'{why} ({probe.last_diag()})')
        since = time.monotonic()
        back = probe.wait_diag(False, since, 10.0)
        if back is None:
            return result(name, False, f'{detail}; recovered ("{why}") but diagnostics not OK '
                                       f'({probe.last_diag()})')
        problem = probe.check_command(sign * COMMAND_VOLTS)
        if problem:
            return result(name, False, f'{detail}; recovered, but {problem}')
        dead = [n for n, c in children.items() if n != 'pid' and not c.alive()]
        if dead:
            return result(name, False, f'{", ".join(dead)} died')
        reopens = back[3].get('reopens', '?')
        return result(name, True, f'{detail} -> recover "{why}" -> OK, {sign * COMMAND_VOLTS:+g} '
                                  f'V applied (bus reopens={reopens}, '
                                  f'{time.monotonic() - t_case:.1f} s)')
    except Exception as exc:  # noqa: BLE001 - a failed case is a RESULT fail line
        return result(name, False, f'{type(exc).__name__}: {exc}')
    finally:
        try:
            if 'stop' in state and not state['stop'].is_set():
                remove_enobufs(state)
            restore_link()
        except Exception as exc:  # noqa: BLE001
            print(f'cleanup after {name}: {exc}', flush=True)


def run_protocol(probe: Probe, env: dict, protocol: str, cases: list[str], tmpdir: str) -> None:
    children: dict[str, Child] = {}
    probe.clear()
    probe.command = None
    t0 = time.monotonic()
    try:
        emulator = [sys.executable, '-m', 'conveyor_ros.drive.emulator_cli', '--protocol',
                    protocol, '--interface', 'socketcan', '--channel', CHANNEL, '--rate-hz',
                    EMULATOR_RATE_HZ]
        if protocol == 'vesc':
            path = os.path.join(tmpdir, 'vesc_emulator.yaml')
            with open(path, 'w') as stream:
                stream.write(VESC_EMULATOR_FILE)
            emulator += ['--drive-file', path]
        params = {'protocol': protocol, 'bus.interface': 'socketcan', 'bus.channel': CHANNEL,
                  **RELAXED_DRIVER, **RELAXED_DRIVE[protocol]}
        # emulator and driver at once (the guest has two CPUs; the driver's connect waits up to
        # drive.connect_timeout for the emulator); the PID once the emulator runs, so that three
        # slow Python starts do not share two CPUs
        children['emulator'] = Child('emulator', emulator, env)
        children['driver'] = Child('driver', ros_node('conveyor_ros.nodes.driver', params), env)
        deadline = time.monotonic() + EMULATOR_TIMEOUT
        while not any(line.startswith('drive_emulator:') for line in children['emulator'].lines):
            if not children['emulator'].alive() or time.monotonic() > deadline:
                result(f'{protocol}.settle', False, 'the emulator did not start within '
                       f'{EMULATOR_TIMEOUT:g} s')
                return
            time.sleep(0.1)
        print(f'{protocol}: emulator up after {time.monotonic() - t0:.1f} s', flush=True)
        children['pid'] = Child('pid', ros_node('conveyor_ros.nodes.pid_controller', {
            'setpoint': SETPOINT, 'rate_hz': 50.0}), env)

        # settle -------------------------------------------------------------------------------
        why = None
        first = None
        settled_since = None
        deadline = time.monotonic() + START_TIMEOUT
        while True:
            dead = [n for n, c in children.items() if not c.alive()]
            if dead:
                why = f'{", ".join(dead)} exited early'
                break
            t, value = probe.last_load()
            now = time.monotonic()
            if t is not None and first is None:
                first = now
                deadline = now + SETTLE_TIMEOUT
            if value is not None and abs(value - SETPOINT) <= TOLERANCE and now - t < 0.5:
                settled_since = settled_since or now
                if now - settled_since >= SETTLED_FOR:
                    break
            else:
                settled_since = None
            if now > deadline:
                why = (f'load_position did not stay within {TOLERANCE} m of {SETPOINT} for '
                       f'{SETTLED_FOR} s (last {value}, first sample after '
                       f'{(first or now) - t0:.0f} s)')
                break
            time.sleep(0.05)
        if why is None:
            with probe.lock:
                window = [v for t, v in probe.load if t >= settled_since]
            outside = [v for v in window if abs(v - SETPOINT) > TOLERANCE]
            if outside:
                why = f'{len(outside)} samples left the band while settled: {outside[:5]}'
        if not result(f'{protocol}.settle', why is None, why or (
                f'load {probe.last_load()[1]:.4f} m, first sample after {first - t0:.1f} s, '
                f'settled after {time.monotonic() - t0:.1f} s')):
            return

        # faults against the running driver; this probe commands from here on -----------------
        children['pid'].stop(signal.SIGINT)
        probe.command = 0.0
        for i, case in enumerate(cases):
            if not run_case(probe, children, protocol, case, 1.0 if i % 2 == 0 else -1.0):
                if any(not children[n].alive() for n in ('driver', 'emulator')):
                    for rest in cases[i + 1:]:
                        result(f'{protocol}.{rest}', False, 'not run: a child died')
                    break

        probe.command = None
        driver_rc = children['driver'].stop(signal.SIGTERM)
        emulator_rc = children['emulator'].stop(signal.SIGTERM)
        result(f'{protocol}.shutdown', driver_rc == 0 and emulator_rc == 0,
               f'driver rc={driver_rc} emulator rc={emulator_rc} (0 expected), protocol took '
               f'{time.monotonic() - t0:.1f} s')
    finally:
        failed = any(not ok for name, ok, _ in results if name.startswith(protocol + '.'))
        if failed:
            for child in children.values():  # PYTHONFAULTHANDLER: stacks in the tail
                if child.alive():
                    child.process.send_signal(signal.SIGABRT)
        for child in children.values():
            if failed:
                try:
                    child.process.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    pass
            child.kill()
            child._reader.join(timeout=2)
        if failed:
            for name, child in children.items():
                print(f'--- {protocol} {name} (rc={child.process.poll()}) output tail ---\n'
                      f'{child.tail()}', flush=True)


def main() -> int:
    # arguments: PROTOCOL[:CASE,CASE...] ...; no cases given: all of them
    plan = []
    for arg in sys.argv[1:] or ['cia402', 'vesc']:
        protocol, _, cases = arg.partition(':')
        cases = [c for c in cases.split(',') if c] if cases else list(CASES)
        unknown = [c for c in cases if c not in CASES]
        if protocol not in RELAXED_DRIVE or unknown:
            print(f'RESULT setup fail: bad argument {arg!r} (protocols {list(RELAXED_DRIVE)}, '
                  f'cases {list(CASES)})', flush=True)
            return 2
        plan.append((protocol, cases))
    domain_id = os.environ.get('ROS_DOMAIN_ID')
    if not domain_id:
        print('RESULT setup fail: ROS_DOMAIN_ID not set', flush=True)
        return 2
    if link_state() != 'up':
        print(f'RESULT setup fail: {CHANNEL} is {link_state()} (not in the vcan_guest?)',
              flush=True)
        return 2
    env = ros_env(domain_id)
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    os.environ.pop('ROS_LOCALHOST_ONLY', None)
    start = time.monotonic()
    probe = None
    try:
        with tempfile.TemporaryDirectory() as tmpdir:
            probe = Probe(int(domain_id))
            for protocol, cases in plan:
                run_protocol(probe, env, protocol, cases, tmpdir)
    except Exception as exc:  # noqa: BLE001
        result('setup', False, f'{type(exc).__name__}: {exc}')
    finally:
        if probe is not None:
            probe.close()
        try:
            restore_link()
        except Exception:  # noqa: BLE001
            pass
        print(f'scenario took {time.monotonic() - start:.1f} s', flush=True)
    failed = [name for name, ok, _ in results if not ok]
    print(f'SUMMARY {len(results) - len(failed)}/{len(results)} ok'
          + (f'; failed: {", ".join(failed)}' if failed else ''), flush=True)
    return 0 if results and not failed else 1


if __name__ == '__main__':
    sys.exit(main())
