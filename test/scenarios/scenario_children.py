"""Child processes of the standalone test scenarios (netns_driver_scenario.py,
socketcan_guest_scenario.py), which run where pytest cannot: inside a network namespace or
a QEMU guest. Each child's merged output is collected so a failure can show it.

Two ways to start one, with the same interface (``lines``, ``alive``, ``poll``, ``wait``,
``send_signal``, ``stop``, ``kill``, ``tail``, ``close``):

* ``Child``: ``subprocess.Popen`` of a command line;
* ``ForkServer.start``: a fork of a server process that has imported the children's modules
  once. In the QEMU guest (TCG) every Python start is 15-20x slower than on the host and the
  imports (rclpy, python-can, canopen, numba and the plant) cost about 20 s of CPU per child;
  paid once per server instead, the whole guest run fits its time budget. Each child is still
  its own process, running its module's ``main()`` as its console script (``ros2 run``) would.
"""
from __future__ import annotations

import atexit
import ctypes
import faulthandler
import importlib
import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
import traceback

from _paths import ROOT  # noqa: E402  (sys.path: the repository, test/helpers)


def _die_with_parent() -> None:
    """In a child: SIGKILL it if its parent dies (Linux)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class Child:
    """A subprocess with its merged output collected by a reader thread."""

    def __init__(self, name: str, args: list[str], env: dict):
        self.name = name
        self.args = args
        self.lines: list[str] = []
        self.process = subprocess.Popen(args, env=env, cwd=ROOT, stdout=subprocess.PIPE,
                                        stderr=subprocess.STDOUT, text=True,
                                        preexec_fn=_die_with_parent)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.process.stdout:
            self.lines.append(line)

    def alive(self) -> bool:
        return self.process.poll() is None

    def poll(self) -> int | None:
        return self.process.poll()

    def wait(self, timeout: float) -> int | None:
        """The exit status, None if still running after ``timeout`` s."""
        try:
            return self.process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def send_signal(self, sig) -> None:
        if self.process.poll() is None:
            self.process.send_signal(sig)

    def stop(self, sig=signal.SIGTERM, timeout: float = 20.0) -> int | None:
        """Signal, wait; kill if it hangs. Returns the exit status, None if it had to be killed."""
        if self.alive():
            self.send_signal(sig)
            if self.wait(timeout) is None:
                self.kill()
                self.close()
                return None
        self.close()
        return self.poll()

    def kill(self):
        if self.alive():
            self.process.kill()
            self.wait(5)

    def close(self):
        """After the process ended: its output read to the end."""
        self._reader.join(timeout=2)

    def tail(self, lines: int = 80) -> str:
        return ''.join(self.lines[-lines:])


class ForkServer:
    """A process that imports ``preload`` (and runs ``warm``, a ``module:function`` called
    without arguments) once, then forks one child per ``start`` call.

    Create it before this process has threads (rclpy, readers): it is a fork of this process.
    """

    _parent_fds: list[int] = []  # this process's ends of every server's pipes

    def __init__(self, preload: list[str], warm: str | None = None, name: str = 'server'):
        self.name = name
        if threading.active_count() > 1:
            raise RuntimeError('ForkServer must be created before any thread is started')
        request_r, request_w = os.pipe()
        reply_r, reply_w = os.pipe()
        pid = os.fork()
        if pid == 0:  # the server
            code = 1
            try:
                for fd in [request_w, reply_r, *ForkServer._parent_fds]:
                    os.close(fd)  # else another server never sees its requests end
                _die_with_parent()
                _serve(request_r, reply_w, preload, warm)
                code = 0
            except BaseException:  # noqa: BLE001 - report, never return into the caller's code
                traceback.print_exc()
            finally:
                os._exit(code)
        os.close(request_r)
        os.close(reply_w)
        ForkServer._parent_fds += [request_w, reply_r]
        self.pid = pid
        self.started = time.monotonic()
        self.ready_after: float | None = None
        self.import_times: dict[str, float] = {}  # s per preload module (and warm), as it took
        self._requests = os.fdopen(request_w, 'w', buffering=1)
        self._replies = os.fdopen(reply_r, 'r')
        self._cond = threading.Condition()
        self._pids: dict[int, int] = {}  # request number -> child pid
        self._status: dict[int, int] = {}  # child pid -> exit status (-signal if killed)
        self._failed: str | None = None
        self._count = 0
        self._reader: threading.Thread | None = None  # started with the first child: until
        # then this process may still fork another server

    def _ensure_reader(self):
        if self._reader is None:
            self._reader = threading.Thread(target=self._read, daemon=True)
            self._reader.start()

    def _read(self):
        for line in self._replies:
            kind, *rest = line.split()
            with self._cond:
                if kind == 'ready':
                    self.ready_after = time.monotonic() - self.started
                    self.import_times = json.loads(rest[0]) if rest else {}
                elif kind == 'started':
                    self._pids[int(rest[0])] = int(rest[1])
                elif kind == 'exited':
                    self._status[int(rest[0])] = int(rest[1])
                self._cond.notify_all()
        with self._cond:
            self._failed = f'fork server {self.name} ended'
            self._cond.notify_all()

    def start(self, name: str, module: str, args: list[str], env: dict, log: str,
              timeout: float = 300.0) -> 'ForkedChild':
        """Fork a child that runs ``module.main()`` with ``sys.argv[1:] = args`` and the
        environment ``env``, its output to the file ``log``."""
        self._ensure_reader()
        with self._cond:
            self._count += 1
            number = self._count
        self._requests.write(json.dumps({'number': number, 'module': module, 'args': args,
                                         'env': env, 'log': log}) + '\n')
        with self._cond:
            if not self._cond.wait_for(lambda: number in self._pids or self._failed, timeout):
                raise RuntimeError(f'fork server {self.name}: no child {name} after {timeout} s')
            if number not in self._pids:
                raise RuntimeError(self._failed)
            return ForkedChild(name, self, self._pids[number], log)

    def status(self, pid: int) -> int | None:
        with self._cond:
            return self._status.get(pid)

    def wait_status(self, pid: int, timeout: float) -> int | None:
        with self._cond:
            self._cond.wait_for(lambda: pid in self._status or self._failed, timeout)
            return self._status.get(pid)

    def close(self):
        """The server ends (its children get SIGKILL)."""
        self._ensure_reader()
        try:
            self._requests.close()
        except OSError:
            pass
        try:
            os.waitpid(self.pid, 0)
        except ChildProcessError:
            pass
        self._reader.join(timeout=2)


def _serve(request_fd: int, reply_fd: int, preload: list[str], warm: str | None) -> None:
    times = {}  # where the server's start goes: s per module imported, and the warm call
    for module in preload:
        began = time.monotonic()
        importlib.import_module(module)
        times[module] = round(time.monotonic() - began, 2)
    if warm:
        began = time.monotonic()
        module, _, function = warm.partition(':')
        getattr(importlib.import_module(module), function)()
        times[warm] = round(time.monotonic() - began, 2)
    reply = os.fdopen(reply_fd, 'w', buffering=1)
    reply.write(f'ready {json.dumps(times, separators=(",", ":"))}\n')
    requests = os.fdopen(request_fd, 'r')
    open_requests = True
    running: set[int] = set()
    while open_requests or running:
        readable, _, _ = select.select([requests] if open_requests else [], [], [], 0.05)
        if readable:
            line = requests.readline()
            if not line:
                open_requests = False  # the scenario closed us (or died): end with the children
                for pid in running:
                    try:
                        os.kill(pid, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
            else:
                request = json.loads(line)
                pid = os.fork()
                if pid == 0:
                    _run_child(request, (request_fd, reply_fd))
                running.add(pid)
                reply.write(f'started {request["number"]} {pid}\n')
        while running:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                break
            if pid == 0:
                break
            running.discard(pid)
            code = -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)
            reply.write(f'exited {pid} {code}\n')


def _run_child(request: dict, server_fds: tuple[int, int]) -> None:
    """In the forked child: run the module's main() as its console script would; never
    returns."""
    code = 1
    try:
        for fd in server_fds:
            os.close(fd)
        _die_with_parent()
        log = os.open(request['log'], os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        os.dup2(log, 1)
        os.dup2(log, 2)
        os.close(log)
        sys.stdout.reconfigure(line_buffering=True)
        sys.stderr.reconfigure(line_buffering=True)
        os.environ.clear()
        os.environ.update(request['env'])
        faulthandler.enable()  # as PYTHONFAULTHANDLER would: SIGABRT shows the stacks
        sys.argv = [request['module'], *request['args']]
        try:
            # as the console script (`ros2 run`) does: sys.exit(main())
            code = importlib.import_module(request['module']).main() or 0
        except SystemExit as exit_:
            if exit_.code is None or isinstance(exit_.code, int):
                code = exit_.code or 0
            else:
                print(exit_.code, file=sys.stderr)
        atexit._run_exitfuncs()
    except BaseException:  # noqa: BLE001
        traceback.print_exc()
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


class ForkedChild:
    """A child of a ForkServer: the same interface as Child."""

    def __init__(self, name: str, server: ForkServer, pid: int, log: str):
        self.name = name
        self.server = server
        self.pid = pid
        self.log = log

    @property
    def lines(self) -> list[str]:
        try:
            with open(self.log, errors='replace') as stream:
                return stream.readlines()
        except OSError:
            return []

    def poll(self) -> int | None:
        return self.server.status(self.pid)

    def alive(self) -> bool:
        return self.poll() is None

    def wait(self, timeout: float) -> int | None:
        return self.server.wait_status(self.pid, timeout)

    def send_signal(self, sig) -> None:
        if self.alive():
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def stop(self, sig=signal.SIGTERM, timeout: float = 20.0) -> int | None:
        if self.alive():
            self.send_signal(sig)
            if self.wait(timeout) is None:
                self.kill()
                return None
        return self.poll()

    def kill(self):
        if self.alive():
            self.send_signal(signal.SIGKILL)
            self.wait(5)

    def close(self):
        pass

    def tail(self, lines: int = 80) -> str:
        return ''.join(self.lines[-lines:])


def child_ros_env(domain_id: str) -> dict:
    env = dict(os.environ)
    env.update(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_DOMAIN_ID=domain_id,
               PYTHONUNBUFFERED='1', PYTHONFAULTHANDLER='1',
               PYTHONPATH=ROOT + (os.pathsep + env['PYTHONPATH'] if env.get('PYTHONPATH') else ''))
    env.pop('ROS_LOCALHOST_ONLY', None)
    return env


def scenario_ros_env() -> dict | None:
    """A scenario's start: the children's environment for this process's ROS_DOMAIN_ID, and
    this process kept to loopback too (call it before rclpy is imported); None, with a
    ``RESULT fail`` line printed, when ROS_DOMAIN_ID is not set."""
    domain_id = os.environ.get('ROS_DOMAIN_ID')
    if not domain_id:
        print('RESULT fail: ROS_DOMAIN_ID not set', flush=True)
        return None
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    os.environ.pop('ROS_LOCALHOST_ONLY', None)
    return child_ros_env(domain_id)


def ros_node(module: str, params: dict, namespace: str | None = None) -> list[str]:
    args = [sys.executable, '-m', module, '--ros-args']
    if namespace:
        args += ['-r', f'__ns:={namespace}']
    for name, value in params.items():
        args += ['-p', f'{name}:={value}']
    return args
