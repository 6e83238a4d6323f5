"""SIGINT/SIGTERM end every node promptly, whatever it is doing, zero volts first. Each
node is a separate process; the bound on the exit time is generous (a
noisy shared machine): what it catches is a node that does not react at all."""
import signal
import subprocess
import sys
import threading
import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from ros_helpers import ROOT, diagnostic_values, ros_env
from std_msgs.msg import Float64

DRIVER = 'conveyor_ros.nodes.driver'
SIM = 'conveyor_ros.nodes.simulator'
PID = 'conveyor_ros.nodes.pid_controller'
EXIT_BOUND = 3.0  # s from the signal to the exit of the process
ZERO_BOUND = 1.0  # s from the signal to the last command frame that was not 0 V
SIGNALS = ['SIGTERM', 'SIGINT']
# no timer of the node's own wakes its executor meanwhile (the longest diagnostics period)
QUIET = {'diagnostics_period': 60.0}


def lifecycle_state(probe, timeout=30.0) -> str:
    client = probe.node.create_client(GetState, '/conveyor_driver/get_state')
    assert client.wait_for_service(timeout_sec=timeout), 'the driver never came up'
    future = client.call_async(GetState.Request())
    deadline = time.monotonic() + 10.0
    while not future.done() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert future.done(), 'get_state did not answer'
    return future.result().current_state.label


def stops_promptly(process, sig):
    """Signal a NodeProcess; it must exit with status 0 within EXIT_BOUND."""
    sent = time.monotonic()
    code = process.stop(getattr(signal, sig), timeout=EXIT_BOUND)
    took = time.monotonic() - sent
    assert code == 0, process.text
    assert 'Traceback' not in process.text, process.text
    return took


@pytest.mark.parametrize('sig', SIGNALS)
def test_unconfigured_driver_stops_on_signal(launch, probe, sig):
    driver = launch(DRIVER, params={'autostart': False, **QUIET})
    assert lifecycle_state(probe) == 'unconfigured'
    stops_promptly(driver, sig)


@pytest.mark.parametrize('sig', SIGNALS)
def test_driver_whose_configure_failed_stops_on_signal(launch, probe, sig, domain_id):
    # no drive on this private virtual bus: configure fails after connect_timeout
    driver = launch(DRIVER, params={'bus.interface': 'virtual',
                                    'bus.channel': f'absent-{domain_id}-{time.monotonic_ns()}',
                                    'drive.connect_timeout': 0.2, **QUIET})
    probe.wait_for(lambda: 'configure failed' in driver.text, 30.0, 'the configure failure',
                   driver)
    assert lifecycle_state(probe) == 'unconfigured'
    stops_promptly(driver, sig)


@pytest.mark.parametrize('sig', SIGNALS)
def test_simulator_stops_on_signal(launch, probe, sig):
    applied = probe.record(Float64, '/voltage_applied', depth=10, reliable=False)
    sim = launch(SIM, params=QUIET)
    probe.wait_for(lambda: len(applied) > 0, 30.0, 'voltage_applied', sim)
    stops_promptly(sim, sig)


@pytest.mark.parametrize('sig', SIGNALS)
def test_pid_controller_stops_on_signal_with_a_last_zero(launch, probe, sig):
    probe.record(Float64, '/voltage_cmd')
    loads = probe.node.create_publisher(Float64, '/load_position', 10)
    controller = launch(PID, params={'setpoint': 1.0})

    def feed_until(predicate, what):
        deadline = time.monotonic() + 30.0
        while not predicate():
            assert time.monotonic() < deadline, f'timed out waiting for {what}:\n{controller.text}'
            loads.publish(Float64(data=0.0))
            time.sleep(0.02)
    feed_until(lambda: probe.count('/voltage_cmd') > 5, 'PID output')
    stops_promptly(controller, sig)
    probe.wait_for(lambda: probe.latest('/voltage_cmd').data == 0.0, 5.0, 'a last 0 V command')


def diagnostics(probe):
    message = probe.latest('/diagnostics')
    return {} if message is None else diagnostic_values(message)


class HoldRig:
    """test/scenarios/signal_rig.py hold: driver + emulated drive in one process (see drive_rig.py)."""

    def __init__(self, protocol, domain_id, *ros_args):
        channel = f'signal-{protocol}-{domain_id}-{time.monotonic_ns()}'
        self.process = subprocess.Popen(
            [sys.executable, 'test/scenarios/signal_rig.py', 'hold', protocol, channel, *ros_args],
            cwd=ROOT, env=ros_env(domain_id), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True)
        self.output = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.process.stdout:
            self.output.append(line)

    @property
    def text(self):
        return ''.join(self.output)

    def value(self, key):
        lines = [line for line in self.output if line.startswith(key + '=')]
        return lines[-1].strip().split('=', 1)[1] if lines else None

    def kill(self):
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait(5)


@pytest.mark.parametrize('sig', SIGNALS)
@pytest.mark.parametrize('protocol', ['cia402', 'vesc'])
def test_active_driver_holding_a_voltage_stops_at_once_at_zero_volts(probe, domain_id,
                                                                     protocol, sig):
    """command_timeout 0: the driver holds the last command for ever, so only the signal
    handling can bring the drive to 0 V."""
    applied = probe.record(Float64, '/voltage_applied', depth=10, reliable=False)
    probe.record(DiagnosticArray, '/diagnostics')
    rig = HoldRig(protocol, domain_id, '-p', 'command_timeout:=0.0',
                  '-p', 'diagnostics_period:=60.0')
    try:
        probe.wait_for(lambda: len(applied) > 0 or rig.process.poll() is not None, 60.0,
                       'the driver to publish')
        assert rig.process.poll() is None, rig.text
        publisher = probe.publisher(Float64, '/voltage_cmd')
        deadline = time.monotonic() + 10.0
        while not (probe.latest('/voltage_applied') and
                   abs(probe.latest('/voltage_applied').data - 6.0) < 0.01):
            assert time.monotonic() < deadline, f'6 V never applied:\n{rig.text}'
            publisher.publish(Float64(data=6.0))
            time.sleep(0.01)
        time.sleep(0.3)  # no more commands: the driver holds 6 V on its own
        held = probe.latest('/voltage_applied').data
        assert abs(held - 6.0) < 0.01, (f'{held} V held, not 6 V; diagnostics: '
                                        f'{diagnostics(probe)}\n{rig.text}')
        sent = time.monotonic()
        rig.process.send_signal(getattr(signal, sig))
        try:
            code = rig.process.wait(EXIT_BOUND)
        except subprocess.TimeoutExpired:
            raise AssertionError(f'still running {EXIT_BOUND} s after {sig}:\n{rig.text}') from None
        rig._reader.join(5)
        assert code == 0, rig.text
        assert float(rig.value('LAST_COMMAND_VOLTS')) == 0.0, rig.text
        last_nonzero = float(rig.value('LAST_NONZERO_AT'))
        assert last_nonzero - sent < ZERO_BOUND, \
            f'the drive got non-zero commands {last_nonzero - sent:.3f} s after {sig}'
    finally:
        rig.kill()


@pytest.mark.parametrize('sig', SIGNALS)
def test_deactivated_driver_stops_on_signal(probe, domain_id, sig):
    """Configured, drive disabled (inactive): no control loop, no diagnostics timer."""
    applied = probe.record(Float64, '/voltage_applied', depth=10, reliable=False)
    rig = HoldRig('cia402', domain_id, '-p', 'diagnostics_period:=60.0')
    try:
        probe.wait_for(lambda: len(applied) > 0 or rig.process.poll() is not None, 60.0,
                       'the driver to publish')
        assert rig.process.poll() is None, rig.text
        request = ChangeState.Request(transition=Transition(id=Transition.TRANSITION_DEACTIVATE))
        assert probe.call(ChangeState, '/conveyor_driver/change_state', request).success
        assert lifecycle_state(probe) == 'inactive'
        rig.process.send_signal(getattr(signal, sig))
        try:
            code = rig.process.wait(EXIT_BOUND)
        except subprocess.TimeoutExpired:
            raise AssertionError(f'still running {EXIT_BOUND} s after {sig}:\n{rig.text}') from None
        rig._reader.join(5)
        assert code == 0, rig.text
        assert float(rig.value('LAST_COMMAND_VOLTS')) == 0.0, rig.text
    finally:
        rig.kill()


def test_signal_during_configure_ends_the_driver(domain_id):
    """SIGTERM at the first SDO request of configure: not a configure failure, the end."""
    channel = f'configure-{domain_id}-{time.monotonic_ns()}'
    process = subprocess.Popen([sys.executable, 'test/scenarios/signal_rig.py', 'configure', channel],
                               cwd=ROOT, env=ros_env(domain_id), stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    output = []
    reader = threading.Thread(target=lambda: output.extend(process.stdout), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 60.0
        while not any(line.startswith('SIGNALLED_AT=') for line in output):
            assert process.poll() is None and time.monotonic() < deadline, ''.join(output)
            time.sleep(0.02)
        try:
            process.wait(EXIT_BOUND)
        except subprocess.TimeoutExpired:
            raise AssertionError(f'still running {EXIT_BOUND} s after a SIGTERM during '
                                 f'configure:\n{"".join(output)}') from None
        reader.join(5)
        text = ''.join(output)
        assert process.returncode == 0, text
        assert 'DRIVER_EXIT=0' in text, text
        assert 'configure failed' not in text, text
        assert 'Traceback' not in text, text
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(5)


def test_a_signal_that_lands_inside_rclpy_is_still_a_clean_stop(domain_id):
    """Seen in CI: SIGINT while the executor took a message; pybind11 turned the handler's
    KeyboardInterrupt into RuntimeError and the driver died with a traceback, status 1."""
    result = subprocess.run([sys.executable, 'test/scenarios/signal_rig.py', 'inside-rclpy'], cwd=ROOT,
                            env=ros_env(domain_id), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, timeout=60)
    assert result.returncode == 0, result.stdout
    assert 'ON_EXIT' in result.stdout and 'RUN_EXIT=0' in result.stdout, result.stdout
    assert 'Traceback' not in result.stdout, result.stdout


LATE_WATCHER = r'''
import os, signal, sys, threading, time
import rclpy
from std_msgs.msg import Float64
from conveyor_ros.nodes import run as runmod

destroyed = threading.Event()
calls = []
original_watch = runmod._SignalWatch._watch


def late_watch(self):
    destroyed.wait(10)  # the watcher reads the signal only once the node is gone
    original_watch(self)


runmod._SignalWatch._watch = late_watch
late_wakes = []
original_wake = runmod.SingleThreadedExecutor.wake


def wake(self):
    if destroyed.is_set() and threading.current_thread().name == 'signal-watch':
        late_wakes.append(1)  # the watcher wakes an executor whose context is shutting down
    original_wake(self)


runmod.SingleThreadedExecutor.wake = wake


def make_node(**kwargs):
    node = rclpy.create_node('late_watcher')
    publisher = node.create_publisher(Float64, 'voltage_cmd', 10)
    node.zero = lambda: publisher.publish(Float64(data=0.0))
    original = node.destroy_node
    node.destroy_node = lambda: (original(), destroyed.set())
    threading.Timer(1.0, lambda: os.kill(os.getpid(), signal.SIGINT)).start()
    return node


def on_signal(node):
    calls.append(1)
    node.zero()  # on a destroyed node: InvalidHandle


status = runmod.run(make_node, args=['late_watcher'], on_signal=on_signal,
                    on_exit=lambda node: node.zero())
time.sleep(0.5)  # the watcher has read the signal by now
print(f'ON_SIGNAL_CALLS={len(calls)} LATE_WAKES={len(late_wakes)} STATUS={status}',
      flush=True)
'''


def test_a_signal_read_after_the_node_is_destroyed_changes_nothing(domain_id):
    """`make run` sends the PID a second SIGINT on its way out; the watcher thread could read
    the first one only after the main thread's handler had ended the spin and the node was
    being destroyed, and then zeroed a destroyed node: "on_signal failed: InvalidHandle(...)".
    A signal read after on_exit (which zeroed the output) finds no node to act on and no
    executor to wake: waking one whose context rclpy.try_shutdown is freeing touches native
    memory (a heap corruption at a driver's SIGTERM was seen once, "malloc_consolidate():
    unaligned fastbin chunk detected", exit -6)."""
    done = subprocess.run([sys.executable, '-c', LATE_WATCHER], env=ros_env(domain_id),
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    text = done.stdout + done.stderr
    assert 'on_signal failed' not in text, text
    assert 'ON_SIGNAL_CALLS=0 LATE_WAKES=0 STATUS=0' in text, text
    assert done.returncode == 0, text
