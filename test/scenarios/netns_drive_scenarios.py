"""Drive-layer scenarios over udp_multicast, for a private network namespace only.

    unshare -n sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && \\
        exec python test/scenarios/netns_drive_scenarios.py SCENARIO [PROTOCOL]'

(``test/test_drive_netns.py`` runs them.) Each prints one ``RESULT ok ...`` or
``RESULT fail: ...`` line and exits 0 only on success.

* ``garbage``: undecodable datagrams must not hold up the frames queued behind them. 200 of
  them, then one CAN frame: the receive thread must hand the frame on at once (python-can's
  udp_multicast raises on each undecodable datagram; a 10 ms pause per error made that 2 s).
* ``stall PROTOCOL``: the driver node (its own process) drives the emulated drive (this
  process) at 6 V; it is stopped with SIGSTOP for 1 s while the drive keeps sending, then
  continued. From then on every command it sends must be 0 V until ``~/recover``, however
  fresh the backlog it decodes looks; after ``~/recover`` it drives again; SIGTERM exits 0.
  Needs ROS_DOMAIN_ID. A fault before the stall is recovered only as a load effect (see
  `load_effect`), at most `MAX_START_UP_RECOVERIES` times, each printed as a ``RECOVERED``
  line and listed in the RESULT line (``recovered=<JSON list>``, last); any other is a fault
  of the product: RESULT fail at once, with its reasons.
"""
from __future__ import annotations

import json
import re
import signal
import socket
import sys
import threading
import time

import _paths  # noqa: E402, F401  (sys.path: the repository, test/helpers)

GROUP = '239.74.163.4'  # multicast group on the namespace's loopback only
PORT = 43113  # python-can's udp_multicast default


def garbage() -> int:
    import can

    from conveyor_ros.drive.bus import BusConfig, DriveBus

    seen = {}
    got = threading.Event()

    def handler(msg):
        if msg.arbitration_id == 0x123:
            seen['at'] = time.monotonic()
            got.set()
        return True

    bus = DriveBus(BusConfig(interface='udp_multicast', channel=GROUP), handler=handler)
    bus.open()
    peer = can.Bus(interface='udp_multicast', channel=GROUP)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
    try:
        # the path works: a frame arrives
        peer.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b'\x01'))
        if not got.wait(10.0):
            print('RESULT fail: no frame arrived at all over udp_multicast', flush=True)
            return 1
        got.clear()
        count = 200
        start = time.monotonic()
        for i in range(count):  # 0xC1 is never valid msgpack
            raw.sendto(b'\xc1not a CAN frame' + bytes([i]), (GROUP, PORT))
        peer.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b'\x02'))
        sent = time.monotonic()
        if not got.wait(30.0):
            print(f'RESULT fail: the frame after {count} undecodable datagrams did not arrive '
                  f'within 30 s', flush=True)
            return 1
        delay = seen['at'] - sent
        errors = bus.counters['receive_errors']
        summary = (f'delay={delay * 1e3:.0f}ms sending={(sent - start) * 1e3:.0f}ms '
                   f'receive_errors={errors} '
                   f'undecodable={bus.counters.get("undecodable_inputs")}')
        # a pause of 10 ms per undecodable datagram would hold the frame back 2 s
        if delay > 1.0:
            print(f'RESULT fail: the frame behind {count} undecodable datagrams was held back '
                  f'{delay:.2f} s ({summary})', flush=True)
            return 1
        if errors != count or bus.faults():
            print(f'RESULT fail: {errors} receive errors counted for {count} undecodable '
                  f'datagrams, faults {bus.faults()} ({summary})', flush=True)
            return 1
        print(f'RESULT ok {summary}', flush=True)
        return 0
    finally:
        raw.close()
        peer.shutdown()
        bus.close()


# the drive's own watchdogs (heartbeat consumer, command deadline, VESC timeout) get 5 s: the
# driver alone must notice its 1 s stall. Feedback and loop timing are relaxed for this shared
# machine (stale after 0.6 s in both protocols), still well below the stall. The emulated drive
# shares this process with the probe node, so on a loaded machine its feedback can still pause
# long enough to fault the driver before the stall: such start-up faults are load effects
# (`load_effect`), recovered, and each reported with its cause, since what is tested is the
# stall; any other fault is the product's and fails the scenario at once.
STALL = 1.0
#: start-up faults recovered as load effects before the scenario gives up
MAX_START_UP_RECOVERIES = 3
DRIVER = {'rate_hz': 200.0, 'command_timeout': 0.0, 'realtime_priority': 0,
          'drive.connect_timeout': 20.0, 'diagnostics_period': 0.2}
DRIVE = {
    'cia402': {'drive.tpdo_period': 0.1, 'drive.stale_periods': 6, 'drive.stale_min_time': 0.6,
               'drive.command_timeout': 5.0, 'drive.state_timeout': 3.0,
               'drive.master_heartbeat_timeout': 5.0, 'drive.drive_heartbeat_timeout': 5.0},
    'vesc': {'drive.status_period': 0.2, 'drive.status4_period': 0.2,
             'drive.status5_period': 0.2},
}


#: the driver's report of feedback that stopped coming (backend: the protocol's feedback;
#: VESC: a status frame of its own period), with its age and limit
_STALE_FEEDBACK = re.compile(r'feedback stale: no (?:status from the drive|\w+ from VESC \d+) '
                             r'for (\d+) ms \(limit (\d+) ms')


def load_effect(reason: str, longest_pause: float) -> str | None:
    """Why a start-up fault ``reason`` (one of the driver's fault reasons) is a load effect,
    or None where it is a fault of the product. ``longest_pause``: the longest this process
    (the emulated drive) stood still between the last recovery and the fault (s).

    Load effects: a stall of a process as the driver reports it; its own ("... the driver
    stalled", "control loop stalled"; what this scenario tests, here before SIGSTOP), or
    feedback that stopped coming while this process, which sends it, paused at least half the
    stale limit. Anything else (sync loss, a refused SDO, an EMCY, stale feedback while this
    process ran, ...) is the product's."""
    if reason.startswith('control loop stalled') or reason.endswith('the driver stalled'):
        return 'the driver reports its own stall'
    stale = _STALE_FEEDBACK.search(reason)
    if stale and longest_pause >= int(stale.group(2)) / 2e3:
        return f'the emulated drive (this process) paused {longest_pause * 1e3:.0f} ms'
    return None


def stall(protocol: str) -> int:
    from scenario_children import Child, ros_node, scenario_ros_env
    env = scenario_ros_env()
    if env is None:
        return 2

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Float64
    from std_srvs.srv import Trigger

    from conveyor_ros.drive.bus import BusConfig
    from conveyor_ros.drive.cia402 import Cia402Config
    from conveyor_ros.drive.emulation import make_emulator, make_plant

    extra = {'command_timeout': 5.0} if protocol == 'vesc' else {}
    # CiA 402 (sync mode, the default): the drive's SYNC watchdog gets 5 s as its others
    config = Cia402Config(sync_timeout=5.0) if protocol == 'cia402' else None
    emulator = make_emulator(protocol, make_plant(),
                             BusConfig(interface='udp_multicast', channel=GROUP), config, **extra)
    commands: list[tuple[float, float]] = []  # (receive time, volts the drive applies)
    emulator.command_listeners.append(lambda volts: commands.append((time.monotonic(), volts)))
    # this process standing still, as its emulated drive's plant thread and a watcher thread
    # (the drive's receive thread sends the CiA 402 TPDOs at each SYNC) see it: (start, end)
    pauses: list[tuple[float, float]] = []
    last_seen = {'step': None, 'watch': None}
    step = emulator.step

    def note(who):
        now = time.monotonic()
        if last_seen[who] is not None and now - last_seen[who] > 0.05:
            pauses.append((last_seen[who], now))
        last_seen[who] = now

    def timed_step(dt, **schedule):
        note('step')
        step(dt, **schedule)
    emulator.step = timed_step  # the plant thread calls it from here on
    watching = threading.Event()

    def watch():
        while not watching.wait(0.01):
            note('watch')
    threading.Thread(target=watch, daemon=True).start()
    emulator.open()
    emulator.start(500.0)

    context = rclpy.context.Context()
    rclpy.init(context=context, domain_id=int(env['ROS_DOMAIN_ID']))
    node = rclpy.create_node('netns_stall_probe', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    publisher = node.create_publisher(Float64, 'voltage_cmd', 10)
    node.create_timer(0.05, lambda: publisher.publish(Float64(data=6.0)))
    recover = node.create_client(Trigger, '/conveyor_driver/recover')
    # the driver's fault reasons and when this process first saw them (its diagnostics); after
    # a recovery only once a report without the fault came (not the old fault's late report)
    fault_seen: dict = {'armed': True}

    def on_diagnostics(array):
        for status in array.status:
            values = {kv.key: kv.value for kv in status.values}
            level = status.level[0] if isinstance(status.level, bytes) else status.level
            if level != 2:
                fault_seen['armed'] = True
            elif 'fault_reasons' in values and fault_seen.get('armed') \
                    and 'fault' not in fault_seen:
                fault_seen['fault'] = (time.monotonic(), values['fault_reasons'])
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diagnostics, 10)
    spinning = True

    def spin():
        while spinning and context.ok():
            try:
                executor.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - shutting down
                return
    spinner = threading.Thread(target=spin, daemon=True)
    spinner.start()

    def wait(condition, timeout):
        deadline = time.monotonic() + timeout
        while not condition():
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True

    def volts_since(t):
        return [v for at, v in list(commands) if at > t]

    driver = Child('driver', ros_node('conveyor_ros.nodes.driver', {
        'protocol': protocol, 'bus.interface': 'udp_multicast', 'bus.channel': GROUP,
        **DRIVER, **DRIVE[protocol]}), env)
    start_up_faults: list[str] = []  # every one recovered: its reasons and why a load effect

    def steady_6v(timeout):
        """6 V for a whole second, recovering start-up faults on the way that are load
        effects (`load_effect`). Returns None, or why not (a product fault, too many)."""
        since = time.monotonic()  # the last recovery (or the start)
        deadline = since + timeout
        while time.monotonic() < deadline:
            if wait(lambda: emulator.last_command_volts == 6.0, 3.0):
                before = time.monotonic()
                time.sleep(1.0)
                steady = volts_since(before)
                if steady and all(v == 6.0 for v in steady):
                    return None
            if 'fault' not in fault_seen:
                continue  # not faulted: not there yet
            seen_at, reasons = fault_seen['fault']
            longest = max((end - start for start, end in list(pauses)
                           if end > since and start < seen_at), default=0.0)
            evidence = [load_effect(reason, longest) for reason in reasons.split('; ')]
            cause = f'{reasons} ({", ".join(e or "NOT a load effect" for e in evidence)})'
            if not all(evidence):
                return f'start-up fault of the product, not recovered: {cause}'
            if len(start_up_faults) >= MAX_START_UP_RECOVERIES:
                return f'{len(start_up_faults) + 1} start-up faults, more than ' \
                       f'{MAX_START_UP_RECOVERIES} recovered as load effects: {cause}'
            if recover.service_is_ready():
                future = recover.call_async(Trigger.Request())
                if wait(future.done, 5.0) and future.result().success:
                    start_up_faults.append(cause)
                    print(f'RECOVERED start-up fault {len(start_up_faults)}: {cause}',
                          flush=True)
                    fault_seen.clear()
                    since = time.monotonic()
        return f'no steady 6 V from the driver within {timeout:g} s (last ' \
               f'{emulator.last_command_volts} V)'

    why = None
    summary = ''
    try:
        why = steady_6v(90.0)
        if why is None:
            driver.send_signal(signal.SIGSTOP)
            stopped = time.monotonic()
            time.sleep(STALL)
            driver.send_signal(signal.SIGCONT)
            time.sleep(1.0)
            # whatever arrived after the stall's midpoint was sent after SIGCONT
            after = volts_since(stopped + STALL / 2)
            summary = f'commands after SIGCONT: {len(after)}, volts {sorted(set(after))}'
            if not after:
                why = 'no command frames after SIGCONT'
            elif any(v != 0.0 for v in after):
                first = next(i for i, v in enumerate(after) if v != 0.0)
                why = f'{after[first]} V commanded after the stall (frame {first + 1} after ' \
                      f'SIGCONT): the stall went unnoticed'
        if why is None:
            if not recover.wait_for_service(timeout_sec=10.0):
                why = '~/recover not available'
            else:
                deadline = time.monotonic() + 20.0
                recovered = False
                while not recovered and time.monotonic() < deadline:
                    future = recover.call_async(Trigger.Request())
                    if wait(future.done, 5.0) and future.result().success:
                        recovered = True
                    else:
                        time.sleep(0.2)
                if not recovered:
                    why = 'recover did not succeed within 20 s'
                elif not wait(lambda: emulator.last_command_volts == 6.0, 10.0):
                    why = 'no 6 V again after recover'
        if why is None:
            code = driver.stop(signal.SIGTERM)
            if code != 0:
                why = f'driver exit status {code} on SIGTERM'
            elif emulator.last_command_volts != 0.0:
                why = f'last command {emulator.last_command_volts} V after SIGTERM'
        # every start-up fault recovered, with its cause, last on the line (JSON)
        summary += f'; start-up faults recovered: {len(start_up_faults)}; ' \
                   f'recovered={json.dumps(start_up_faults)}'
        if why is None:
            print(f'RESULT ok {summary}', flush=True)
        else:
            print(f'RESULT fail: {why} ({summary})', flush=True)
            driver.kill()
            print(f'--- driver output tail ---\n{driver.tail()}', flush=True)
        return 0 if why is None else 1
    finally:
        driver.kill()
        watching.set()
        spinning = False
        spinner.join(timeout=2)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        emulator.close()


def main() -> int:
    scenario = sys.argv[1] if len(sys.argv) > 1 else ''
    if scenario == 'garbage':
        return garbage()
    if scenario == 'stall' and len(sys.argv) > 2 and sys.argv[2] in ('cia402', 'vesc'):
        return stall(sys.argv[2])
    print('usage: netns_drive_scenarios.py garbage | stall cia402|vesc', file=sys.stderr)
    return 2


if __name__ == '__main__':
    sys.exit(main())
