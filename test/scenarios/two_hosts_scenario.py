"""Driver and controller on two hosts: two network namespaces joined by a veth pair.

``test/test_two_hosts.py`` runs this script twice, each in its own private network namespace
(``unshare -n``), one per role:

* ``controller`` ("the controller host", namespace B), started first::

      unshare -n python test/scenarios/two_hosts_scenario.py controller \\
          --controller-file controller.yaml

  waits for the veth end ``vb`` that the rig host moves into this namespace, gives it
  ``10.231.<n>.2/24`` and a multicast route (DDS discovery), then runs the
  ``state_feedback_controller`` and a probe, judges the hold from the joint states the probe
  receives across the link (their stamps: the driver's own time), runs ``conveyorctl status``,
  reads the link's counters and prints ``RESULT ok|fail: ...``; then keeps its namespace (and
  with it the link) until its stdin closes, which the test does once the rig host is done.
  Its first line (``controller host: waiting ...``) is printed inside the new namespace: only
  then may the rig host move the link to its pid.
* ``rig`` ("the rig host", namespace A)::

      unshare -n python test/scenarios/two_hosts_scenario.py rig --peer-pid <B's pid>

  brings ``lo`` up with a route for the CAN group only (python-can's udp_multicast stays on
  this namespace's loopback: CAN never leaves the rig host), creates the veth pair ``va`` /
  ``vb`` with ``vb`` in B's namespace, gives ``va`` ``10.231.<n>.1/24`` and the multicast
  route, then runs ``drive_emulator`` and ``driver`` until its stdin closes (the test closes it
  once B has its result), stops both with SIGTERM (exit status 0 expected) and prints its counters and
  ``RESULT ok|fail: ...``.

Both roles wait for the link to have carrier (both ends up, both addressed) before any DDS
participant starts: Fast DDS takes the interfaces it announces when a participant is created,
and one started while ``vb`` had no carrier announced 127.0.0.1 only and was never found from
the other host. Every ROS process here has ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` (or, with
``--discovery static``, ``LOCALHOST`` plus ``ROS_STATIC_PEERS`` naming the other end) and the
test's ``ROS_DOMAIN_ID``. The namespaces are private: the only addresses that exist are theirs,
so nothing reaches any other host or process, and both (with the veth pair) vanish with their
processes.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time

import _paths  # noqa: E402, F401  (sys.path: the repository, test/helpers)
from scenario_children import Child, child_ros_env  # noqa: E402

RIG_LINK, CONTROLLER_LINK = 'va', 'vb'
CAN_GROUP = '239.74.163.21'  # the emulated bus, on the rig host's loopback only
CAN_PORT = 43113  # python-can udp_multicast's default port
LINK_TIMEOUT = 30.0  # s, until the veth pair is up at both ends
SETPOINT = 0.3  # m, the controller file's (conveyor-model design --setpoint 0.3)
TOLERANCE = 0.01  # m
HOLD = 2.0  # s of the driver's stamps
#: the longest gap between two joint states received inside a hold: longer, and the hold
#: starts again (what the probe did not see cannot count as held)
MAX_GAP = 0.25  # s
HOLD_TIMEOUT = 120.0  # s from the controller's start: imports, discovery, settling, under load
ENABLED = '; control loop running'  # after 'drive enabled at 0 V' (0 N m on a torque drive)
#: the supervision limits the rig relaxes, so a stall of this shared 2-core machine (other
#: tests' SCHED_FIFO loops) cannot latch a fault: this test is about the two hosts, the limits
#: as shipped are test_shipped_defaults.py's and test_supervision_timing.py's
RELAXED_DRIVER = ('-p', 'drive.stale_min_time:=1.0', '-p', 'drive.drive_heartbeat_timeout:=1.0',
                  '-p', 'drive.master_heartbeat_timeout:=1.0', '-p', 'drive.command_timeout:=1.0')
RELAXED_EMULATOR_FILE = 'protocol: cia402\ndrive: {sync_timeout: 1.0}\n'


def address(subnet: int, host: int) -> str:
    return f'10.231.{subnet}.{host}'


def ip(*args: str) -> str:
    """``ip args``; its output. Raises with ip's own message on failure."""
    done = subprocess.run(['ip', *args], capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f'ip {" ".join(args)}: {done.stderr.strip() or done.returncode}')
    return done.stdout


def wait_until(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise RuntimeError(f'timed out after {timeout:g} s waiting for {what}')
        time.sleep(0.05)


def link_exists(name: str) -> bool:
    return subprocess.run(['ip', 'link', 'show', 'dev', name], capture_output=True).returncode == 0


def link_up(name: str) -> bool:
    """Carrier: both ends of the veth pair are up."""
    return 'LOWER_UP' in ip('-o', 'link', 'show', 'dev', name).split('>')[0]


def counters(name: str) -> dict:
    """The link's rx/tx counters (``ip -s``): rx_bytes, rx_packets, tx_bytes, tx_packets."""
    shown = json.loads(ip('-s', '-j', 'link', 'show', 'dev', name))[0]['stats64']
    return {f'{way}_{what}': shown[way][what] for way in ('rx', 'tx')
            for what in ('bytes', 'packets')}


def links() -> list[str]:
    return [entry['ifname'] for entry in json.loads(ip('-j', 'link', 'show'))]


def ros_env(discovery: str, peer: str) -> dict:
    """The children's environment (the test's ROS_DOMAIN_ID), discovery across the link; this
    process's own too (call before rclpy is imported)."""
    env = child_ros_env(os.environ['ROS_DOMAIN_ID'])
    if discovery == 'subnet':
        env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SUBNET'
        env.pop('ROS_STATIC_PEERS', None)
    else:  # discovery kept to this host, plus the other end of the link by name
        env.update(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_STATIC_PEERS=peer)
    for name in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_STATIC_PEERS'):
        if name in env:
            os.environ[name] = env[name]
        else:
            os.environ.pop(name, None)
    return env


# ---------------------------------------------------------------------- the rig host (A)
def rig(args) -> int:
    me, peer = address(args.subnet, 1), address(args.subnet, 2)
    children: dict[str, Child] = {}
    start = time.monotonic()
    why = ''
    emulator_lines = 0
    try:
        # the peer's pid must be in a namespace of its own already: never this one nor the
        # parent's (the machine's), where the link would otherwise land
        peer_ns = os.readlink(f'/proc/{args.peer_pid}/ns/net')
        if peer_ns in (os.readlink('/proc/self/ns/net'), os.readlink(f'/proc/{os.getppid()}/ns/net')):
            raise RuntimeError(f'process {args.peer_pid} is not in a network namespace of its own')
        ip('link', 'set', 'lo', 'up')
        # the CAN group on loopback only; every other multicast (DDS discovery) on the link
        ip('route', 'add', f'{CAN_GROUP}/32', 'dev', 'lo')
        ip('link', 'add', RIG_LINK, 'type', 'veth', 'peer', 'name', CONTROLLER_LINK,
           'netns', str(args.peer_pid))
        ip('addr', 'add', f'{me}/24', 'dev', RIG_LINK)
        ip('link', 'set', RIG_LINK, 'up')
        ip('route', 'add', '224.0.0.0/4', 'dev', RIG_LINK)
        wait_until(lambda: link_up(RIG_LINK), LINK_TIMEOUT, f'carrier on {RIG_LINK}')
        print(f'rig host: {RIG_LINK} {me}/24 up after {time.monotonic() - start:.1f} s; '
              f'links {links()}', flush=True)
        env = ros_env(args.discovery, peer)
        emulator_file = os.path.join(args.workdir, 'emulator.yaml')
        with open(emulator_file, 'w') as stream:
            stream.write(RELAXED_EMULATOR_FILE)
        python = sys.executable
        children['emulator'] = Child('emulator', [
            python, '-m', 'conveyor_ros.drive.emulator_cli', '--protocol', 'cia402',
            '--interface', 'udp_multicast', '--channel', CAN_GROUP,
            '--drive-file', emulator_file], env)
        children['driver'] = Child('driver', [
            python, '-m', 'conveyor_ros.nodes.driver', '--ros-args',
            '--params-file', 'config/drive_cia402.yaml', '-p', 'bus.interface:=udp_multicast',
            '-p', f'bus.channel:={CAN_GROUP}', '-p', 'rate_hz:=200.0',
            '-p', 'drive.tpdo2_sync_every:=1', *RELAXED_DRIVER], env)
        print('rig host: drive_emulator and driver started', flush=True)
        stdin_closed = threading.Event()

        def watch_stdin():
            sys.stdin.read()  # until the test closes it (or dies)
            stdin_closed.set()
        threading.Thread(target=watch_stdin, daemon=True).start()
        enabled_reported = False
        while not stdin_closed.wait(0.1):
            dead = [name for name, child in children.items() if not child.alive()]
            if dead:
                why = f'{", ".join(dead)} exited early'
                break
            if not enabled_reported and any(ENABLED in line for line in
                                             list(children['driver'].lines)):
                enabled_reported = True
                print(f'rig host: driver enabled {time.monotonic() - start:.1f} s after the '
                      f'start', flush=True)
        # the emulated drive's own faults while the driver ran (once the driver is gone, its
        # watchdogs rightly act)
        emulator_lines = len(children['emulator'].lines)
        for name in ('driver', 'emulator'):
            rc = children[name].stop(signal.SIGTERM)
            if rc != 0 and not why:
                why = f'{name} exit status {rc} on SIGTERM (0 expected)'
        print(f'COUNTERS {RIG_LINK} {json.dumps(counters(RIG_LINK))}', flush=True)
    except Exception as error:  # noqa: BLE001 - any failure is a RESULT fail line
        why = f'{type(error).__name__}: {error}'
    finally:
        for child in children.values():
            child.kill()
            child.close()
    lines = list(children['driver'].lines) if 'driver' in children else []
    if 'emulator' in children:
        lines += list(children['emulator'].lines)[:emulator_lines]
    faults = [line.strip() for line in lines if 'Traceback' in line or 'fault' in line.lower()]
    if not why and faults:
        why = f'fault on the rig host: {faults[0]}'
    if why:
        print(f'RESULT fail: {why}', flush=True)
        for name, child in children.items():
            print(f'--- rig host {name} (rc={child.poll()}) output tail ---\n{child.tail(60)}',
                  flush=True)
        return 1
    print(f'RESULT ok: rig host ran {time.monotonic() - start:.1f} s', flush=True)
    return 0


# ---------------------------------------------------------------------- the controller host (B)
def stamp(message) -> float:
    return message.header.stamp.sec + message.header.stamp.nanosec * 1e-9


def held(states: list) -> tuple[float, float] | None:
    """(first, last stamp) of the first HOLD seconds of the driver's stamps in which every
    joint state received put the load within TOLERANCE of SETPOINT, none more than MAX_GAP
    apart; None if there is none yet. ``states``: (stamp s, load position m), as received."""
    run_start = previous = None
    for at, x in sorted(states):
        if previous is not None and at - previous > MAX_GAP:
            run_start = None
        previous = at
        if not (math.isfinite(x) and abs(x - SETPOINT) <= TOLERANCE):
            run_start = None
            continue
        if run_start is None:
            run_start = at
        if at - run_start >= HOLD:
            return run_start, at
    return None


class CanListener:
    """A socket on the controller host joined to the rig's CAN group on its link: a CAN frame
    that crossed the link would land here."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(('', CAN_PORT))
        request = socket.inet_aton(CAN_GROUP) + struct.pack('@I', socket.INADDR_ANY)
        self.sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, request)
        self.sock.setblocking(False)

    def count(self) -> int:
        received = 0
        while True:
            try:
                self.sock.recv(65536)
            except BlockingIOError:
                break
            received += 1
        self.sock.close()
        return received


def trajectory(states: list, bucket: float = 0.5) -> list:
    """[stamp from the first s, min, max load position] per ``bucket`` s of the driver's stamps:
    how the load got to the setpoint, in a failure's output."""
    out: list = []
    if not states:
        return out
    states = sorted(states)
    first = states[0][0]
    for at, x in states:
        slot = round((at - first) // bucket * bucket, 2)
        if out and out[-1][0] == slot:
            out[-1][1], out[-1][2] = min(out[-1][1], round(x, 4)), max(out[-1][2], round(x, 4))
        else:
            out.append([slot, round(x, 4), round(x, 4)])
    return out


def controller(args) -> int:
    me, peer = address(args.subnet, 2), address(args.subnet, 1)
    start = time.monotonic()
    children: dict[str, Child] = {}
    probe = None
    why = ''
    lines: list[str] = []
    print(f'controller host: waiting for {CONTROLLER_LINK} (pid {os.getpid()})', flush=True)
    try:
        ip('link', 'set', 'lo', 'up')
        wait_until(lambda: link_exists(CONTROLLER_LINK), LINK_TIMEOUT,
                   f'{CONTROLLER_LINK} from the rig host')
        ip('addr', 'add', f'{me}/24', 'dev', CONTROLLER_LINK)
        ip('link', 'set', CONTROLLER_LINK, 'up')
        ip('route', 'add', '224.0.0.0/4', 'dev', CONTROLLER_LINK)
        wait_until(lambda: link_up(CONTROLLER_LINK), LINK_TIMEOUT,
                   f'carrier on {CONTROLLER_LINK}')
        here = links()
        print(f'controller host: {CONTROLLER_LINK} {me}/24 up after '
              f'{time.monotonic() - start:.1f} s; links {here}', flush=True)
        if sorted(here) != sorted(['lo', CONTROLLER_LINK]):
            raise RuntimeError(f'the controller host has links {here}, not only lo and '
                               f'{CONTROLLER_LINK}')
        can = CanListener()
        env = ros_env(args.discovery, peer)
        probe = Probe(int(env['ROS_DOMAIN_ID']))  # first: it sees the whole step
        children['controller'] = Child('controller', [
            sys.executable, '-m', 'conveyor_ros.nodes.state_feedback_controller', '--ros-args',
            '--params-file', args.controller_file], env)
        deadline = time.monotonic() + HOLD_TIMEOUT
        window = None
        while window is None:
            if not children['controller'].alive():
                raise RuntimeError('state_feedback_controller exited early')
            if time.monotonic() > deadline:
                raise RuntimeError(f'the load was not held within {TOLERANCE} m of {SETPOINT} m '
                                   f'for {HOLD:g} s within {HOLD_TIMEOUT:g} s')
            window = held(probe.states())
            time.sleep(0.1)
        first_state = probe.first_state_after
        print(f'controller host: first joint state {first_state:.1f} s after the start; held '
              f'{window[1] - window[0]:.2f} s of the driver\'s stamps '
              f'{time.monotonic() - start:.1f} s after the start', flush=True)
        status = subprocess.run(
            [sys.executable, '-m', 'conveyor_ros.conveyorctl.cli', 'status', '--once'], env=env,
            cwd=_paths.ROOT, capture_output=True, text=True, timeout=60)
        lines = status.stdout.splitlines()
        print('conveyorctl status:\n' + status.stdout + status.stderr, flush=True)
        print(f'STATUS {json.dumps({"rc": status.returncode, "lines": lines})}', flush=True)
        rc = children['controller'].stop(signal.SIGINT)
        if rc not in (0, -signal.SIGINT):
            why = f'state_feedback_controller exit status {rc} on SIGINT'
        seen = probe.counts()
        print(f'SEEN {json.dumps(seen)}', flush=True)
        print(f'CAN {json.dumps({"frames_on_link": can.count()})}', flush=True)
        print(f'COUNTERS {CONTROLLER_LINK} {json.dumps(counters(CONTROLLER_LINK))}', flush=True)
        if 'Traceback' in children['controller'].tail(200):
            why = why or 'state_feedback_controller raised'
    except Exception as error:  # noqa: BLE001 - any failure is a RESULT fail line
        why = f'{type(error).__name__}: {error}'
    finally:
        for child in children.values():
            child.kill()
            child.close()
        states = probe.states() if probe is not None else []
        if probe is not None:
            probe.close()
    # how the load went (0.5 s of the driver's stamps per row: from, min, max)
    print(f'TRAJECTORY {json.dumps(trajectory(states))}', flush=True)
    if 'controller' in children:
        print(f'--- controller host state_feedback_controller output ---\n'
              f'{children["controller"].tail(30)}', flush=True)
    if why:
        print(f'RESULT fail: {why} (last joint states received: '
              f'{[(round(t, 3), round(x, 4)) for t, x in states[-5:]]})', flush=True)
    else:
        print(f'RESULT ok: controller host ran {time.monotonic() - start:.1f} s', flush=True)
    # this namespace, and with it the link, stays until the test closes stdin (once the rig
    # host has stopped and read its counters)
    sys.stdin.read()
    return 1 if why else 0


class Probe:
    """An rclpy node in this process: the driver's joint_states, load_position and diagnostics as
    they arrive across the link."""

    def __init__(self, domain_id: int):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64
        self.rclpy = rclpy
        self.started = time.monotonic()
        self.first_state_after = None
        self.lock = threading.Lock()
        self._states: list[tuple[float, float]] = []
        self._counts = {'joint_states': 0, 'load_position': 0, 'diagnostics': 0}
        self.context = rclpy.context.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node('two_hosts_probe', context=self.context)
        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)

        def on_state(message):
            names = list(message.name)
            if 'load' not in names:
                return
            with self.lock:
                if self.first_state_after is None:
                    self.first_state_after = time.monotonic() - self.started
                self._states.append((stamp(message), float(message.position[names.index('load')])))
                self._counts['joint_states'] += 1

        def counter(topic):
            def on_message(_message):
                with self.lock:
                    self._counts[topic] += 1
            return on_message
        self.node.create_subscription(JointState, 'joint_states', on_state, reliable)
        self.node.create_subscription(Float64, 'load_position', counter('load_position'),
                                      reliable)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', counter('diagnostics'),
                                      10)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._running = True
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self):
        while self._running and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - shutting down
                return

    def states(self) -> list[tuple[float, float]]:
        with self.lock:
            return list(self._states)

    def counts(self) -> dict:
        with self.lock:
            return dict(self._counts)

    def close(self):
        self._running = False
        self._thread.join(timeout=2)
        self.executor.shutdown()
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.context)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('role', choices=['rig', 'controller'])
    parser.add_argument('--subnet', type=int, default=7, help='10.231.SUBNET.0/24 on the link')
    parser.add_argument('--discovery', choices=['subnet', 'static'], default='subnet')
    parser.add_argument('--peer-pid', type=int, help='rig: a process in the controller host')
    parser.add_argument('--controller-file', help='controller: the design')
    parser.add_argument('--workdir', default='/tmp')
    args = parser.parse_args()
    if not os.environ.get('ROS_DOMAIN_ID'):
        print('RESULT fail: ROS_DOMAIN_ID not set', flush=True)
        return 2
    return rig(args) if args.role == 'rig' else controller(args)


if __name__ == '__main__':
    sys.exit(main())
