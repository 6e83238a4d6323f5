"""Helpers for tests that start ROS nodes as separate processes.

Every process gets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and the test's own ROS_DOMAIN_ID,
so parallel runs never see each other and nothing leaves loopback.
"""
from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import threading
import time

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
_counter = itertools.count()


def new_domain_id() -> int:
    """A domain id for one test: distinct within this run, spread across concurrent runs. With
    pytest-xdist each worker draws from its own share of 1..100 (two tests that run side by
    side never share a domain); a worker's tests run one after another."""
    worker = os.environ.get('PYTEST_XDIST_WORKER', 'gw0')
    workers = int(os.environ.get('PYTEST_XDIST_WORKER_COUNT', '1') or 1)
    index = int(worker[2:]) if worker[2:].isdigit() else 0
    width = 100 // max(1, workers)
    return 1 + (index % workers) * width + (os.getpid() * 7 + next(_counter)) % width


def ros_env(domain_id: int) -> dict:
    env = dict(os.environ)
    env.update(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_DOMAIN_ID=str(domain_id),
               PYTHONPATH=ROOT + (os.pathsep + env['PYTHONPATH'] if env.get('PYTHONPATH') else ''),
               PYTHONUNBUFFERED='1')
    env.pop('ROS_LOCALHOST_ONLY', None)
    return env


class NodeProcess:
    """One node in its own process, output captured for assertions and failure messages."""

    def __init__(self, module: str, domain_id: int, params: dict | None = None,
                 params_file: str | None = None, extra_args: list | None = None,
                 argv: list | None = None):
        # argv: the program's own arguments, before --ros-args
        args = [sys.executable, '-m', module, *(argv or []), '--ros-args']
        if params_file:
            args += ['--params-file', params_file]
        for name, value in (params or {}).items():
            if isinstance(value, bool):
                value = 'true' if value else 'false'
            args += ['-p', f'{name}:={value}']
        args += extra_args or []
        self.args = args
        self.process = subprocess.Popen(args, env=ros_env(domain_id), cwd=ROOT,
                                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.output = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.process.stdout:
            self.output.append(line)

    @property
    def text(self) -> str:
        return ''.join(self.output)

    def wait(self, timeout: float) -> int:
        code = self.process.wait(timeout=timeout)
        self._reader.join(timeout=2)
        return code

    def stop(self, sig=signal.SIGINT, timeout: float = 10.0) -> int:
        if self.process.poll() is None:
            self.process.send_signal(sig)
            try:
                return self.wait(timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.wait(5)
                raise AssertionError(f'{self.args[2]} did not exit on {sig!r}:\n{self.text}') from None
        return self.process.returncode


class Probe:
    """An rclpy node in the test process, spun in a background thread."""

    def __init__(self, domain_id: int, name: str = 'probe'):
        self.context = rclpy.context.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.messages: dict[str, list] = {}
        self.lock = threading.Lock()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._running = True
        self._thread.start()

    def _spin(self):
        while self._running and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - shutting down
                if not self._running:
                    return
                raise

    def record(self, msg_type, topic: str, depth: int = 100000, reliable: bool = True):
        qos = QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST,
                         reliability=ReliabilityPolicy.RELIABLE if reliable
                         else ReliabilityPolicy.BEST_EFFORT)
        store = self.messages.setdefault(topic, [])

        def callback(message):
            with self.lock:
                store.append((time.monotonic(), message))
        self.node.create_subscription(msg_type, topic, callback, qos)
        return store

    def publisher(self, msg_type, topic: str, reliable: bool = True, timeout: float = 20.0):
        """One publisher per (topic, QoS), returned once a subscriber has matched it: what is
        published before discovery completes would be lost."""
        key = (topic, reliable)
        cache = self.__dict__.setdefault('_publishers', {})
        if key not in cache:
            qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE if reliable
                             else ReliabilityPolicy.BEST_EFFORT)
            cache[key] = self.node.create_publisher(msg_type, topic, qos)
        publisher = cache[key]
        deadline = time.monotonic() + timeout
        while publisher.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert publisher.get_subscription_count() > 0, f'nobody subscribes {topic}'
        return publisher

    def call(self, srv_type, name: str, request, timeout: float = 10.0):
        client = self.node.create_client(srv_type, name)
        assert client.wait_for_service(timeout_sec=timeout), f'service {name} not available'
        future = client.call_async(request)
        deadline = time.monotonic() + timeout
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert future.done(), f'service {name} did not answer'
        return future.result()

    def latest(self, topic: str):
        with self.lock:
            store = self.messages.get(topic) or []
            return store[-1][1] if store else None

    def count(self, topic: str) -> int:
        with self.lock:
            return len(self.messages.get(topic) or [])

    def clear(self, topic: str) -> None:
        with self.lock:
            self.messages.get(topic, []).clear()

    def wait_for(self, predicate, timeout: float, what: str, process: NodeProcess | None = None):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return
            if process is not None and process.process.poll() is not None:
                raise AssertionError(f'node exited while waiting for {what}:\n{process.text}')
            time.sleep(0.02)
        raise AssertionError(f'timed out after {timeout} s waiting for {what}'
                             + (f':\n{process.text}' if process else ''))

    def close(self):
        self._running = False
        self._thread.join(timeout=2)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def diagnostic_values(array) -> dict:
    status = array.status[0]
    values = {kv.key: kv.value for kv in status.values}
    values['_level'] = status.level[0] if isinstance(status.level, bytes) else status.level
    values['_message'] = status.message
    return values
