"""`DriveBus`, one CAN bus for one drive: its receive thread, its send path, composed with its
link (`link.BusLink`: open, close, reopen) and its supervision (`supervision.BusSupervision`);
and `PeriodicSender`, a frame sent at a fixed period on it (heartbeats).
"""
from __future__ import annotations

import collections
import errno
import inspect
import logging
import threading
import time
import typing

import can

from conveyor_ros.drive.bus.config import ECHOING_INTERFACES, BusConfig, BusFactory
from conveyor_ros.drive.bus.frames import VANISHED_ERRNOS, error_errno, matches, receive_time
from conveyor_ros.drive.bus.link import BusLink
from conveyor_ros.drive.bus.supervision import BusSupervision, LogThrottle
from conveyor_ros.realtime import set_fifo

logger = logging.getLogger(__package__)  # one logger for the whole bus, as before the split


def _accepts_receive_time(handler: typing.Callable) -> bool:
    """Whether ``handler`` takes ``(msg, stamp)`` rather than ``(msg)`` only."""
    try:
        parameters = list(inspect.signature(handler).parameters.values())
    except (TypeError, ValueError):
        return False
    if any(p.kind == p.VAR_POSITIONAL for p in parameters):
        return True
    return len([p for p in parameters if p.kind in (p.POSITIONAL_ONLY,
                                                     p.POSITIONAL_OR_KEYWORD)]) >= 2


class DriveBus(BusLink, BusSupervision):
    """One CAN bus for one drive: a receive thread, robust send, counters, fault reasons.

    ``handler(msg, stamp) -> bool`` (or ``handler(msg)``) runs on the receive thread for each
    data frame that passes the filters, ``stamp`` its `receive_time`; False (or an exception)
    counts the frame as unexpected.
    """

    def __init__(self, config: BusConfig, filters: typing.Sequence[dict] = (),
                 handler: typing.Callable[[can.Message], bool] | None = None,
                 bus_factory: BusFactory | None = None, name: str = 'drive'):
        config.validate()
        self.config = config
        self.filters = [dict(f) for f in filters]
        self.handler = handler or (lambda msg: True)
        self._handler_takes_stamp = _accepts_receive_time(self.handler)
        self._factory = bus_factory or can.Bus
        self._name = name
        self._lock = threading.RLock()  # state and counters
        self._send_lock = threading.Lock()  # one frame on the wire at a time
        self._bus: can.BusABC | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._vanished = threading.Event()
        self._vanished_reason = ''
        self._bus_off = False
        self._bus_off_rejoined = False  # data frames seen since the bus-off
        self._error_passive = False
        self._send_fault = ''
        self._last_error_frame = ''
        self._echo = collections.Counter()  # frames sent, awaiting their echo (udp_multicast)
        self._lateness = 0.0  # s, the longest a frame waited between reception and decoding
        self._lateness_stamp: float | None = None  # receive time of that frame
        self._throttle = LogThrottle(logger)
        self.counters = {
            'frames_received': 0, 'frames_sent': 0, 'unexpected_frames': 0,
            'send_failures': 0, 'receive_errors': 0, 'error_frames': 0,
            'reopen_attempts': 0, 'reopens': 0, 'frames_filtered': 0, 'own_echoes': 0,
            'undecodable_inputs': 0,
        }
        self.receive_errors_by_kind: collections.Counter = collections.Counter()
        self.send_failures_by_kind: collections.Counter = collections.Counter()
        #: SCHED_FIFO priority of the threads that serve this bus (receive, periodic senders),
        #: 0 for normal scheduling; set before `open`. A drive's feedback is judged by its
        #: kernel receive time, so a receive thread starved by other processes makes fresh
        #: feedback look stale (the owner's control loop runs at SCHED_FIFO too).
        self.thread_priority = 0
        #: why thread_priority was not granted ('' when it was, or not asked for)
        self.priority_problem = ''

    # receive ---------------------------------------------------------------------------------
    def run_at_priority(self) -> None:
        """In one of this bus's threads, at its start: take `thread_priority`."""
        if self.thread_priority:
            problem = set_fifo(self.thread_priority)
            if problem and not self.priority_problem:
                self.priority_problem = problem
                logger.warning('%s: SCHED_FIFO %d not granted (%s): its threads run at normal '
                               'scheduling', self.where, self.thread_priority, problem)

    def _receive_loop(self) -> None:
        self.run_at_priority()
        while not self._stop.is_set():
            if self._vanished.is_set():
                self._reopen_with_backoff()
                continue
            bus = self._bus
            if bus is None:
                self._stop.wait(self.config.receive_timeout)
                continue
            try:
                msg = bus.recv(self.config.receive_timeout)
            except Exception as exc:  # every python-can failure: count, report, keep going
                self._on_receive_error(exc)
                continue
            if msg is not None:
                self._dispatch(msg)

    def _dispatch(self, msg: can.Message) -> None:
        with self._lock:
            self.counters['frames_received'] += 1
        if msg.is_error_frame:
            self._on_error_frame(msg)
            return
        if self.config.interface in ECHOING_INTERFACES and self._take_echo(msg):
            return
        self._on_data_frame()
        if not matches(self.filters, msg):
            with self._lock:
                self.counters['frames_filtered'] += 1
            return
        stamp = receive_time(msg, self.config.interface)
        self._note_lateness(stamp)
        try:
            expected = self.handler(msg, stamp) if self._handler_takes_stamp \
                else self.handler(msg)
        except Exception as exc:  # a decoding bug must cost one frame, not the thread
            # the first of a kind with its traceback, then counted and throttled: a stream of
            # bad frames must not flood the log
            self._throttle(f'handler:{type(exc).__name__}', logging.ERROR,
                           'handler failed on frame 0x%X on %s: %s: %s', msg.arbitration_id,
                           self.where, type(exc).__name__, exc, first_exc_info=exc)
            expected = False
        if not expected:
            with self._lock:
                self.counters['unexpected_frames'] += 1

    # echo suppression (udp_multicast delivers our own frames back to us) ---------------------
    @staticmethod
    def _key(msg: can.Message) -> tuple:
        return msg.arbitration_id, msg.is_extended_id, bytes(msg.data)

    def _forget_echo(self, msg: can.Message) -> bool:
        key = self._key(msg)
        with self._lock:
            if self._echo[key] > 0:
                self._echo[key] -= 1
                if self._echo[key] == 0:
                    del self._echo[key]
                return True
        return False

    def _take_echo(self, msg: can.Message) -> bool:
        if self._forget_echo(msg):
            with self._lock:
                self.counters['own_echoes'] += 1
            return True
        return False

    # send ------------------------------------------------------------------------------------
    def send(self, msg: can.Message) -> bool:
        """Send one frame; bounded retry on ENOBUFS. False (counted, reported) on failure."""
        attempts = self.config.send_retries + 1
        last = ''
        with self._send_lock:
            for attempt in range(attempts):
                bus = self._bus
                if bus is None or self._vanished.is_set():
                    last = self._vanished_reason or f'{self.where} is not open'
                    self._count_send_failure('not open', '')
                    return False
                if self.config.interface in ECHOING_INTERFACES:
                    with self._lock:
                        key = self._key(msg)
                        if len(self._echo) > 256 or self._echo[key] > 64:
                            self._echo.clear()  # echoes were lost: forget, never grow
                        self._echo[key] += 1
                try:
                    bus.send(msg, timeout=self.config.send_timeout)
                except Exception as exc:
                    if self.config.interface in ECHOING_INTERFACES:
                        self._forget_echo(msg)
                    code = error_errno(exc)
                    if self._vanished.is_set() or bus is not self._bus:
                        # the receive thread closed this bus for a reopen meanwhile (EBADF)
                        self._count_send_failure('not open', '')
                        return False
                    if code == errno.ENOBUFS and attempt + 1 < attempts:
                        time.sleep(self.config.send_retry_delay)
                        continue
                    if code in VANISHED_ERRNOS:
                        reason = f'{self.where} vanished ({VANISHED_ERRNOS[code]}: {exc})'
                        self._mark_vanished(reason)
                        self._count_send_failure(VANISHED_ERRNOS[code], '')
                        return False
                    if code == errno.ENOBUFS:
                        last = (f'send failed on {self.where}: transmit queue full (ENOBUFS) '
                                f'after {attempts} attempts')
                        self._count_send_failure('ENOBUFS', last)
                    else:
                        kind = errno.errorcode.get(code, type(exc).__name__) if code \
                            else type(exc).__name__
                        last = f'send failed on {self.where}: {exc}'
                        self._count_send_failure(kind, last)
                    logger.warning('%s', last)
                    return False
                with self._lock:
                    self.counters['frames_sent'] += 1
                    self._send_fault = ''
                return True
        return False

    def _count_send_failure(self, kind: str, fault: str) -> None:
        with self._lock:
            self.counters['send_failures'] += 1
            self.send_failures_by_kind[kind] += 1
            if fault:
                self._send_fault = fault


class PeriodicSender:
    """Send one frame at a fixed period on a `DriveBus` (heartbeats), failures counted there.

    Has the ``stop()`` / ``update(data)`` shape canopen expects from ``send_periodic``.
    """

    def __init__(self, bus: DriveBus, msg: can.Message, period: float, name: str = 'periodic'):
        self._bus = bus
        self._msg = msg
        self._period = period
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name=name)
        self._thread.start()

    def _run(self) -> None:
        self._bus.run_at_priority()
        next_time = time.monotonic()
        while True:
            # read and handed to the bus under the lock that `update` and `stop` take: once
            # either returns, no frame of the old data (or any frame) follows, even from a
            # thread stalled between the two (a heartbeat saying PRE-OPERATIONAL after one
            # saying OPERATIONAL reads as a drive that left OPERATIONAL)
            with self._lock:
                if self._stop.is_set():
                    break
                self._bus.send(self._msg)
            next_time += self._period
            delay = next_time - time.monotonic()
            if delay < 0:  # fell behind (overload): skip, never burst to catch up
                next_time = time.monotonic()
                delay = 0
            self._stop.wait(delay)

    def update(self, data) -> None:
        with self._lock:
            self._msg = can.Message(arbitration_id=self._msg.arbitration_id,
                                    is_extended_id=self._msg.is_extended_id, data=bytes(data))

    def stop(self) -> None:
        with self._lock:
            self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)

    @property
    def running(self) -> bool:
        return not self._stop.is_set()
