"""Driver node + drive emulator + PID controller, three processes over udp_multicast.

Run INSIDE a private network namespace only (``test/test_driver_netns.py`` does)::

    unshare -n sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && \\
        exec python test/scenarios/netns_driver_scenario.py cia402'

The environment must carry ROS_DOMAIN_ID. Prints one ``RESULT ok ...`` or ``RESULT fail: ...``
line and exits 0 only on success. Every child is killed on any failure.
"""
from __future__ import annotations

import os
import signal
import sys
import tempfile
import threading
import time

import _paths  # noqa: E402, F401  (sys.path: the repository, test/helpers)
from scenario_children import Child, ros_node, scenario_ros_env  # noqa: E402

GROUP = '239.74.163.3'  # multicast group on the namespace's loopback only
SETPOINT = 0.3
TOLERANCE = 0.01
SETTLED_FOR = 2.0
SETTLE_TIMEOUT = 60.0
CONNECT_TIMEOUT = 20.0

# Timing margins for a shared, loaded CI machine (three Python processes plus DDS on few CPUs).
# With the defaults (1 kHz loop, 5 ms TPDOs / 10 ms VESC status, so feedback is "stale" after
# max(15 / 30 ms, stale_min_time 0.1 s) and latches a fault, 0.25 s heartbeat timeouts, 0.2 s
# command watchdog) one long scheduling stall faults the drive for good, and this test is about
# the processes talking, not about real-time.
# NETNS_DEFAULT_TIMING=1 runs with the driver's defaults instead.
EMULATOR_RATE_HZ = '500'  # plant steps of 2 ms in real time: half the CPU of 1 kHz
RELAXED_DRIVER = {'rate_hz': 200.0, 'command_timeout': 0.5}
RELAXED_DRIVE = {
    # stale after 1.5 s: in CI, beside the other worker's SCHED_FIFO loops, the emulator's
    # feedback once paused 603 ms, past the 600 ms this had, and the drive faulted for good
    'cia402': {'drive.tpdo_period': 0.1, 'drive.stale_min_time': 1.5,
               'drive.master_heartbeat_timeout': 2.0,
               'drive.drive_heartbeat_timeout': 2.0, 'drive.command_timeout': 2.0},
    # only what the driver expects (the emulator still sends every 10 ms): stale after 1.5 s
    'vesc': {'drive.status_period': 0.2, 'drive.status4_period': 0.2,
             'drive.status5_period': 0.2, 'drive.stale_min_time': 1.5},
}
#: the emulated CiA 402 drive's own SYNC watchdog (sync mode, the default), as relaxed as its
#: command deadline above: a driver stall of 0.1 s (its default) is no rarity here
RELAXED_EMULATOR_FILE = {'cia402': 'protocol: cia402\ndrive: {sync_timeout: 2.0}\n'}


def main() -> int:
    protocol = sys.argv[1] if len(sys.argv) > 1 else 'cia402'
    env = scenario_ros_env()  # before rclpy is imported: this process keeps to loopback too
    if env is None:
        return 2

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Float64

    children: dict[str, Child] = {}
    samples: list[tuple[float, float]] = []
    lock = threading.Lock()
    context = rclpy.context.Context()
    rclpy.init(context=context, domain_id=int(env['ROS_DOMAIN_ID']))
    node = rclpy.create_node('netns_probe', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spinning = True

    def on_load(message):
        with lock:
            samples.append((time.monotonic(), message.data))

    node.create_subscription(Float64, 'load_position', on_load, 10)

    def spin():
        while spinning and context.ok():
            try:
                executor.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - shutting down
                return
    spinner = threading.Thread(target=spin, daemon=True)
    spinner.start()

    def report(ok: bool, why: str) -> None:
        with lock:
            last = [round(v, 4) for _, v in samples[-10:]]
            count = len(samples)
        if ok:
            print(f'RESULT ok final={last[-1]:.4f} samples={count}', flush=True)
            return
        print(f'RESULT fail: {why} (samples={count}, last={last})', flush=True)
        for child in children.values():  # PYTHONFAULTHANDLER: every thread's stack in the tail
            if child.alive():
                child.send_signal(signal.SIGABRT)
        for child in children.values():
            child.wait(5)
            child.close()
        for name, child in children.items():
            print(f'--- {name} (rc={child.poll()}) output tail ---\n{child.tail()}',
                  flush=True)

    ok = False
    start = time.monotonic()
    tmpdir = tempfile.TemporaryDirectory()
    try:
        emulator = [sys.executable, '-m', 'conveyor_ros.drive.emulator_cli', '--protocol',
                    protocol, '--interface', 'udp_multicast', '--channel', GROUP, '--rate-hz',
                    EMULATOR_RATE_HZ]
        if os.environ.get('NETNS_DEFAULT_TIMING') != '1' and protocol in RELAXED_EMULATOR_FILE:
            emulator_file = os.path.join(tmpdir.name, f'{protocol}_emulator.yaml')
            with open(emulator_file, 'w') as stream:
                stream.write(RELAXED_EMULATOR_FILE[protocol])
            emulator += ['--drive-file', emulator_file]
        children['emulator'] = Child('emulator', emulator, env)
        driver_params = {'protocol': protocol, 'bus.interface': 'udp_multicast',
                         'bus.channel': GROUP, 'drive.connect_timeout': CONNECT_TIMEOUT}
        if protocol == 'vesc':
            # a stock VESC tachometer counts 6 steps per electrical turn (0.1 m of load per
            # step here): position control needs the encoder position of STATUS_4
            driver_params['drive.angle_source'] = 'pid_pos'
        if os.environ.get('NETNS_DEFAULT_TIMING') != '1':
            driver_params.update(RELAXED_DRIVER, **RELAXED_DRIVE[protocol])
        children['driver'] = Child('driver', ros_node('conveyor_ros.nodes.driver',
                                                      driver_params), env)
        children['pid'] = Child('pid', ros_node('conveyor_ros.nodes.pid_controller', {
            'setpoint': SETPOINT}), env)

        deadline = time.monotonic() + SETTLE_TIMEOUT + CONNECT_TIMEOUT
        settled_since = None
        why = None
        while True:
            dead = [n for n, c in children.items() if not c.alive()]
            if dead:
                why = f'{", ".join(dead)} exited early'
                break
            with lock:
                t, value = samples[-1] if samples else (None, None)
            now = time.monotonic()
            if value is not None and abs(value - SETPOINT) <= TOLERANCE and now - t < 0.5:
                settled_since = settled_since or now
                if now - settled_since >= SETTLED_FOR:
                    break
            else:
                settled_since = None
            if now > deadline:
                why = (f'load_position did not stay within {TOLERANCE} m of {SETPOINT} for '
                       f'{SETTLED_FOR} s within {deadline - start:.0f} s')
                break
            time.sleep(0.02)
        # every sample of the settled window must be in the band, not just the ones we polled
        if why is None:
            with lock:
                window = [v for t, v in samples if t >= settled_since]
            outside = [v for v in window if abs(v - SETPOINT) > TOLERANCE]
            if outside:
                why = f'{len(outside)} samples left the band while settled: {outside[:5]}'
        if why is None:
            pid_rc = children['pid'].stop(signal.SIGINT)
            driver_rc = children['driver'].stop(signal.SIGTERM)
            emulator_rc = children['emulator'].stop(signal.SIGTERM)
            if driver_rc != 0:
                why = f'driver exit status {driver_rc} on SIGTERM (0 expected)'
            elif emulator_rc != 0:
                why = f'emulator exit status {emulator_rc} on SIGTERM (0 expected)'
            elif pid_rc not in (0, -signal.SIGINT):
                why = f'pid_controller exit status {pid_rc} on SIGINT'
        ok = why is None
        report(ok, why)
    except Exception as error:  # noqa: BLE001 - any failure is a RESULT fail line
        report(False, f'{type(error).__name__}: {error}')
        ok = False
    finally:
        for child in children.values():
            child.kill()
        tmpdir.cleanup()
        spinning = False
        spinner.join(timeout=2)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        print(f'scenario took {time.monotonic() - start:.1f} s', flush=True)
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
