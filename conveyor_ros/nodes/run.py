"""The main() of every node here: init, build, start, spin until SIGINT/SIGTERM, stop safely.

Start-up errors (a missing or malformed params file, rclpy.init failing, a bad parameter, a
backend that cannot be built) are one line ``error: ...`` on stderr and exit status 2.

Signals. rclpy's own handlers are off: they would shut the context down before ``on_exit``
runs, and the PID's last "0 V" goes out over ROS. A Python signal handler runs only when the
main thread comes back to the interpreter, and an executor waiting in rcl_wait does not (an
inactive driver has no timer at all, so it would wait for ever). So the C half of Python's
handler also writes the signal number to a wake-up socket, and a watcher thread reading that
socket acts at once: ``on_signal(node)`` (0 V from the next control period on), then it wakes the
executor and re-sends the signal to the main thread (whatever it waits in returns), where the
handler raises KeyboardInterrupt, which ends the spin, a configure or a start-up alike.
Where it lands inside rclpy's C++ (a message being taken), pybind11 turns it into another
exception (RuntimeError "Unable to convert call argument"): after a signal, whatever ends the
spin is that signal's stop, not a crash.
"""
from __future__ import annotations

import os
import re
import signal
import socket
import sys
import tempfile
import threading
import typing

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from ..errors import ConveyorError
from .params import command_line_overrides

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
#: what a node's construction or start raises for bad configuration: one line, exit status 2
#: (any other exception is a bug and keeps its traceback)
STARTUP_ERRORS = (ConveyorError,)  # ParameterError, BackendError, StartupError, ...


class StartupError(ConveyorError):
    """rclpy could not start with these arguments (the message says why)."""


def reason(error: BaseException) -> str:
    """An exception's message for one line; its type name when the message is empty."""
    text = ' '.join(str(error).split())
    return text or type(error).__name__


class _SignalWatch:
    """SIGINT/SIGTERM handling that works whatever the main thread is blocked in."""

    def __init__(self):
        self.node = None
        self.executor = None
        self.on_signal = None
        self.node_lock = threading.Lock()
        self.received: int | None = None
        self._armed = True  # the handler raises KeyboardInterrupt once, while armed
        self.spinning = False  # in the spin loop: the handler flags instead of raising
        self._interrupted = False  # the handler ran (it may run before the watcher reads)
        self._main = threading.main_thread().ident
        self._reader, self._writer = socket.socketpair()
        self._writer.setblocking(False)
        self._previous_fd = signal.set_wakeup_fd(self._writer.fileno(), warn_on_full_buffer=False)
        for signum in STOP_SIGNALS:
            signal.signal(signum, self._handler)
        self._thread = threading.Thread(target=self._watch, name='signal-watch', daemon=True)
        self._thread.start()

    def _handler(self, signum, frame):
        # main thread; once only, so that a second Ctrl-C cannot cut on_exit short. While the
        # executor spins it only flags (the watcher has woken the executor, and the spin loop
        # ends on the flag): raised there, it lands inside rclpy's own code and leaves half-built
        # objects behind (seen: "Exception ignored in Future.__del__ ... 'Task' object has no
        # attribute '_exception'" at exit)
        if self._armed:
            self._armed = False
            self._interrupted = True
            if not self.spinning:
                raise KeyboardInterrupt

    def _watch(self) -> None:
        while True:
            try:
                data = self._reader.recv(64)
            except OSError:
                return
            if not data:
                return
            for signum in data:
                if signum in STOP_SIGNALS and self.received is None:
                    self.received = signum
                    self._act(signum)

    def _act(self, signum: int) -> None:
        with self.node_lock:  # never beside or after the node's destruction (`release`)
            node, on_signal, executor = self.node, self.on_signal, self.executor
            if node is not None and on_signal is not None:
                try:
                    on_signal(node)  # first: zero volts, before anything slow
                except Exception as error:  # noqa: BLE001 - the watcher must go on
                    print(f'on_signal failed: {error!r}', file=sys.stderr)
            # under the lock too: a wake-up of an executor whose context is being shut down
            # touches rcl objects being freed (native memory, no Python exception to catch)
            if executor is not None:
                try:
                    executor.wake()
                except Exception:  # noqa: BLE001 - already shut down
                    pass
        if self._armed:
            # the signal may have gone to another thread, leaving the main thread in a wait that
            # does not return for it (a lock, a sleep, an SDO reply): send it there too
            try:
                signal.pthread_kill(self._main, signum)
            except (OSError, ValueError):
                pass

    @property
    def signalled(self) -> bool:
        """A stop signal arrived (seen by the watcher or by the main thread's handler)."""
        return self.received is not None or self._interrupted

    def release(self) -> None:
        """Before the node is destroyed: a signal from now on finds no node to act on and no
        executor to wake (the main thread's on_exit has zeroed it; ``make run`` sends a second
        SIGINT on its way out, which the watcher could read after the main thread's handler had
        ended the spin, and then act on rcl objects being freed)."""
        with self.node_lock:
            self.node = self.executor = None

    def disarm(self) -> None:
        """From now on signals change nothing but on_signal: cleanup must run to its end."""
        self._armed = False
        for signum in STOP_SIGNALS:
            signal.signal(signum, signal.SIG_IGN)

    def close(self) -> None:
        self.disarm()
        signal.set_wakeup_fd(self._previous_fd)
        for end in (self._writer, self._reader):
            try:
                end.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            end.close()
        self._thread.join(timeout=1.0)


def _rcl_message(error: BaseException) -> str:
    """rcl's error text on one line, without its source locations (", at file.c:123")."""
    return re.sub(r',?\s*at \S+:\d+', '', reason(error)).strip()


def _check_params_files(argv: list[str]) -> None:
    for flag, path in zip(argv, argv[1:]):
        if flag == '--params-file' and not os.path.isfile(path):
            raise StartupError(f'params file {path!r} not found')
        if flag == '--params-file' and not os.access(path, os.R_OK):
            raise StartupError(f'params file {path!r} is not readable')


def _init(argv: list[str]) -> None:
    """rclpy.init; rcl's own log lines about bad arguments are dropped when it fails (the one
    ``error:`` line says it all) and passed on when it succeeds."""
    _check_params_files(argv)
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
        except Exception as error:  # noqa: BLE001 - whatever rcl refused: a start-up error
            raise StartupError(_rcl_message(error)) from None
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        text = captured.read()
    if text:
        os.write(2, text)


#: the executor a node spins in: ``single`` (rclpy's SingleThreadedExecutor) or ``events``
#: (its EventsExecutor, where this rclpy has one); set, it overrides each node's own default.
#: docs/benchmarks.md compares them
EXECUTOR_ENV = 'CONVEYOR_EXECUTOR'
EXECUTORS = ('single', 'events')


def make_executor(stop_on: tuple = (), default: str = 'single', context=None):
    """The node's executor: ``$CONVEYOR_EXECUTOR`` if set, else ``default``. ``events`` is
    rclpy's EventsExecutor where this rclpy has it (Jazzy's has it, as experimental), else the
    SingleThreadedExecutor. The events one waits and dispatches in C++: the executor thread
    holds the GIL only inside our callbacks, where the Python one rebuilds its wait set in
    Python for every message; at 1 kHz commands it took a sixth to a third off the
    simulator's CPU (docs/benchmarks.md, "CPU at 1 kHz"). A node that ends its spin by raising from a callback
    (``stop_on``) keeps the Python one: the events one logs such an exception as a fatal error
    first. ``context``: rclpy's (None: the default one)."""
    choice = os.environ.get(EXECUTOR_ENV) or default
    if choice not in EXECUTORS:
        raise StartupError(f'{EXECUTOR_ENV}={choice!r}: one of {", ".join(EXECUTORS)}')
    if not stop_on and choice == 'events':
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:  # an rclpy without it
            pass
        else:
            return EventsExecutor(context=context)
    return SingleThreadedExecutor(context=context)


#: a node started with this parameter true refuses an unknown parameter (exit status 2)
STRICT_PARAMETERS = 'strict_parameters'


def _check_unknown_parameters(node) -> None:
    """Every parameter given that the node does not know: a warning line each, naming the
    nearest known name; an error (exit status 2) with ``strict_parameters: true``."""
    from rcl_interfaces.msg import ParameterDescriptor

    from .params import unknown_parameters
    if not node.has_parameter(STRICT_PARAMETERS):
        node.declare_parameter(STRICT_PARAMETERS, False, ParameterDescriptor(
            description='an unknown parameter (misspelt, or another node\'s) stops the node '
                        'at start (exit status 2) instead of a warning', read_only=True))
    lines = unknown_parameters(node)
    if lines and node.get_parameter(STRICT_PARAMETERS).value is True:
        raise StartupError(f'{lines[0].replace(" (ignored)", "")} (strict_parameters: true)')
    for line in lines:
        node.get_logger().warning(line)


def run(make_node, args=None, on_exit=None, on_signal=None, start=None,
        stop_on: tuple = (), node_name: str | None = None, executor: str = 'single') -> int:
    """Init, ``node = make_node()``, ``start(node)``, spin until SIGINT or SIGTERM (or one of
    the exceptions ``stop_on`` out of a callback: a node that has finished), then
    ``on_exit(node)``, destroy, shutdown. Returns the exit status: 0, or 2 after a start-up error;
    with ``args`` None (the process is this node) the process ends with it (`end_process`).

    ``on_signal(node)`` runs on the watcher thread the moment a signal arrives (keep it short:
    command zero volts). A ``make_node`` with a ``NODE_NAME`` (the node classes here) gets the
    command line's ``-p`` values as ``parameter_overrides`` (see
    ``params.command_line_overrides``; NODE_NAME selects the node-prefixed ones), and so does
    any ``make_node`` when ``node_name`` is given. ``executor``: the node's default executor
    (`make_executor`).
    """
    argv = list(sys.argv if args is None else args)
    watch = _SignalWatch()
    node = None
    status = 0
    try:
        _init(argv)
        executor = make_executor(stop_on, default=executor)
        watch.executor = executor
        node_name = node_name or getattr(make_node, 'NODE_NAME', None)
        if node_name is None:
            node = make_node()
        else:
            node = make_node(parameter_overrides=command_line_overrides(argv, node_name))
        watch.node, watch.on_signal = node, on_signal
        _check_unknown_parameters(node)
        if watch.received is not None and on_signal is not None:
            on_signal(node)  # a signal while it was being built
        executor.add_node(node)
        if start is not None:
            start(node)
        watch.spinning = True
        while not watch.signalled:  # the watcher wakes the executor when a signal arrives
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException, *stop_on):
        pass
    except (StartupError, *STARTUP_ERRORS) as error:
        if not watch.signalled:
            print(f'error: {reason(error)}', file=sys.stderr)
            status = 2
    except Exception:
        if not watch.signalled:
            raise
    finally:
        watch.disarm()
        if node is not None and on_exit is not None:
            on_exit(node)
        watch.release()  # from here the watcher touches no rcl object
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        watch.close()
    if args is None:  # this process is the node (ros2 run, python -m): end it here
        end_process(status)
    return status


def end_process(status: int) -> typing.NoReturn:
    """End a node's process once its own shutdown is done (0 V sent, the drive disabled, the
    bus closed, the node destroyed, rclpy shut down), without the interpreter's teardown: at
    exit Fast DDS's native destructors race its own threads, and here a driver aborted there 1
    time in about 10 after a clean shutdown ('malloc_consolidate(): unaligned fastbin chunk
    detected', exit -6, with no Python frame left to blame). Nothing of ours is left for that
    teardown to do; output is flushed first."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(status)
