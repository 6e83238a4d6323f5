"""A python-can bus that keeps working: receive thread, error frames, bounded send retry, reopen.

`DriveBus` opens one python-can bus, receives on its own thread (``bus.recv(timeout)`` in a loop,
not ``can.Notifier``, whose thread stops at the first exception), hands every frame to a handler
and turns every failure into a counted, reported condition instead of an exception:

* SocketCAN error frames (linux/can/error.h): bus-off and error passive are faults until the
  controller reports it is back (restarted / error active, or frames arrive again after bus-off);
* ``send`` retries a bounded number of times on ENOBUFS (transmit queue full), then reports;
* ENODEV / ENXIO / ENETDOWN (the interface vanished, e.g. a USB adapter unplugged) on receive or
  send: the receive thread closes the bus and reopens it with exponential back-off;
* an input the interface could not decode (udp_multicast: a datagram that is no packed CAN
  frame) is counted and skipped at once: it was consumed, so waiting would only delay the
  frames queued behind it.

Every frame is handed on with its receive time (`receive_time`: the kernel's timestamp, on the
``time.monotonic`` clock), and `lateness` reports how long after reception frames were decoded,
so a stalled process cannot pass an old backlog off as fresh feedback.

Faults are reported by `faults()` and cleared here as soon as their cause is gone; latching them
for the fault reaction is the backend's job. No ROS imports.
"""
from __future__ import annotations

import collections
import dataclasses
import errno
import inspect
import logging
import math
import pathlib
import socket
import threading
import time
import typing

import can

from conveyor_ros.config import ParameterError
from conveyor_ros.drive.protocol import ConfigBase, param
from conveyor_ros.hardware import BackendError
from conveyor_ros.realtime import set_fifo

logger = logging.getLogger(__name__)

# linux/can/error.h: error class, in the CAN id of an error frame
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004  # controller problems, details in data[1]
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
# data[1] when CAN_ERR_CRTL
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40

#: errno values meaning the interface itself is gone or down
VANISHED_ERRNOS = {errno.ENODEV: 'ENODEV', errno.ENXIO: 'ENXIO', errno.ENETDOWN: 'ENETDOWN'}

#: interfaces that hand a sender its own frames back (udp_multicast loops multicast back)
_ECHOING_INTERFACES = {'udp_multicast'}
#: interfaces whose filters run in the kernel and still let error frames through
_KERNEL_FILTER_INTERFACES = {'socketcan'}
#: interfaces whose recv reads one input and then decodes it: an error without an OS error
#: behind it means that input was not a frame (and is gone), not that the bus is broken
_DECODING_INTERFACES = {'udp_multicast'}
#: interfaces whose ``msg.timestamp`` is the receive time in ``time.time()`` seconds: SocketCAN
#: and udp_multicast the kernel's (SO_TIMESTAMPNS / SIOCGSTAMP), virtual the sender's clock
EPOCH_TIMESTAMP_INTERFACES = frozenset({'socketcan', 'udp_multicast', 'virtual'})


def receive_time(msg: can.Message, interface: str) -> float:
    """When ``msg`` was received, on the ``time.monotonic()`` clock the supervision uses.

    The kernel stamps a frame as it arrives, so a frame that waited in the socket while this
    process was stopped keeps its age. Converted through its age on the wall clock (both
    clocks read now); an age below 0 (the wall clock stepped back) counts as just received, a
    wall clock stepped forward makes frames in flight look old (a stale fault: the safe side).
    Interfaces with other time bases, and frames without a timestamp: the decode time.
    """
    now = time.monotonic()
    stamp = msg.timestamp
    if interface not in EPOCH_TIMESTAMP_INTERFACES or not isinstance(stamp, (int, float)) \
            or not math.isfinite(stamp) or stamp <= 0.0:
        return now
    return now - max(0.0, time.time() - stamp)


def can_support_problem() -> str:
    """'' when this kernel offers SocketCAN (an AF_CAN raw socket opens), else why not."""
    family = getattr(socket, 'AF_CAN', None)
    if family is None:
        return 'this Python has no AF_CAN (SocketCAN exists on Linux only)'
    try:
        probe = socket.socket(family, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        if exc.errno in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
            return f'this kernel has no CAN support (AF_CAN: {exc.strerror})'
        return f'no AF_CAN socket can be opened ({exc.strerror or exc})'
    probe.close()
    return ''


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


def _behind_os_error(exc: BaseException) -> bool:
    """An OS error (with an errno) anywhere in the exception's chain."""
    seen = 0
    while exc is not None and seen < 8:
        if isinstance(exc, OSError) or error_errno(exc) is not None:
            return True
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return False


class LogThrottle:
    """One log line per kind of event, then at most one per ``interval`` with the count since:
    malformed input must be visible without flooding the log (or costing its CPU)."""

    def __init__(self, log: logging.Logger, interval: float = 10.0):
        self._log = log
        self.interval = interval
        self._lock = threading.Lock()
        self._last: dict[str, float] = {}
        self._pending: collections.Counter = collections.Counter()

    def __call__(self, kind: str, level: int, message: str, *args,
                 first_exc_info: BaseException | None = None) -> bool:
        """Count one event of ``kind``; log ``message % args`` when due (the first one of a
        kind with ``first_exc_info``'s traceback, if given). True if logged."""
        now = time.monotonic()
        with self._lock:
            self._pending[kind] += 1
            last = self._last.get(kind)
            if last is not None and now - last < self.interval:
                return False
            count, self._pending[kind] = self._pending[kind], 0
            self._last[kind] = now
        text = message % args if args else message
        if last is None:
            text += f' (further ones counted, reported at most every {self.interval:g} s)'
        else:
            text += f' ({count} of this kind in the last {now - last:.0f} s)'
        self._log.log(level, '%s', text, exc_info=first_exc_info if last is None else None)
        return True


def error_errno(exc: BaseException) -> int | None:
    """The OS errno behind a python-can exception, wherever python-can put it."""
    for candidate in (exc, exc.__cause__, exc.__context__):
        if candidate is None:
            continue
        code = getattr(candidate, 'error_code', None)
        if isinstance(code, int):
            return code
        code = getattr(candidate, 'errno', None)
        if isinstance(code, int):
            return code
    return None


@dataclasses.dataclass(frozen=True)
class ErrorFrame:
    """A decoded SocketCAN error frame."""

    bus_off: bool
    error_passive: bool
    error_warning: bool
    error_active: bool  # controller back to error active
    restarted: bool
    description: str


def decode_error_frame(msg: can.Message) -> ErrorFrame:
    """Decode per linux/can/error.h: error class in the id, controller status in data[1]."""
    cls = msg.arbitration_id & 0x1FFFFFFF
    data = bytes(msg.data) + bytes(8)
    ctrl = data[1] if cls & CAN_ERR_CRTL else 0
    passive = bool(ctrl & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE))
    warning = bool(ctrl & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING))
    names = [name for bit, name in (
        (CAN_ERR_TX_TIMEOUT, 'tx timeout'), (CAN_ERR_LOSTARB, 'lost arbitration'),
        (CAN_ERR_PROT, 'protocol violation'), (CAN_ERR_TRX, 'transceiver'),
        (CAN_ERR_ACK, 'no ack'), (CAN_ERR_BUSOFF, 'bus-off'), (CAN_ERR_BUSERROR, 'bus error'),
        (CAN_ERR_RESTARTED, 'controller restarted')) if cls & bit]
    if passive:
        names.append('error passive')
    elif warning:
        names.append('error warning')
    if ctrl & (CAN_ERR_CRTL_RX_OVERFLOW | CAN_ERR_CRTL_TX_OVERFLOW):
        names.append('controller buffer overflow')
    if ctrl & CAN_ERR_CRTL_ACTIVE:
        names.append('error active')
    return ErrorFrame(bus_off=bool(cls & CAN_ERR_BUSOFF), error_passive=passive,
                      error_warning=warning, error_active=bool(ctrl & CAN_ERR_CRTL_ACTIVE),
                      restarted=bool(cls & CAN_ERR_RESTARTED),
                      description=', '.join(names) or f'error class 0x{cls:X}')


def make_error_frame(*, bus_off: bool = False, error_passive: bool = False,
                     error_active: bool = False, restarted: bool = False) -> can.Message:
    """Build a SocketCAN-style error frame (what the kernel sends), for emulators and tests."""
    cls = (CAN_ERR_BUSOFF if bus_off else 0) | (CAN_ERR_RESTARTED if restarted else 0)
    data = bytearray(8)
    if error_passive or error_active:
        cls |= CAN_ERR_CRTL
        data[1] = ((CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE) if error_passive else 0) \
            | (CAN_ERR_CRTL_ACTIVE if error_active else 0)
    return can.Message(arbitration_id=cls, is_error_frame=True, is_extended_id=False,
                       data=bytes(data))


def matches(filters: typing.Sequence[dict], msg: can.Message) -> bool:
    """python-can filter semantics (can_id, can_mask, optional extended); no filters: all."""
    if not filters:
        return True
    for f in filters:
        if 'extended' in f and f['extended'] != msg.is_extended_id:
            continue
        if (f['can_id'] ^ msg.arbitration_id) & f['can_mask'] == 0:
            return True
    return False


@dataclasses.dataclass(frozen=True)
class BusConfig(ConfigBase):
    """Which CAN interface to open and how hard to try."""

    interface: str = param('socketcan', 'python-can interface name (socketcan for real drives; '
                           'virtual or udp_multicast for emulation)')
    channel: str = param('can0', 'python-can channel, e.g. the SocketCAN device name')
    bitrate: int = param(0, 'Bit rate to request when opening; 0 leaves the interface as '
                         'configured (SocketCAN: set with ip link)', unit='bit/s', min=0,
                         max=8_000_000)
    receive_timeout: float = param(0.05, 'Longest block in bus.recv before the receive thread '
                                   'checks for shutdown', unit='s', min=0.001, max=1.0)
    send_timeout: float = param(0.005, 'Timeout passed to bus.send', unit='s', min=0.0, max=1.0)
    send_retries: int = param(3, 'Retries of one frame when the transmit queue is full '
                              '(ENOBUFS) before a send failure is reported', min=0, max=100)
    send_retry_delay: float = param(0.0005, 'Pause between those retries', unit='s', min=0.0,
                                    max=0.1)
    reopen_delay_min: float = param(0.05, 'First back-off before reopening a vanished '
                                    'interface', unit='s', min=0.001, max=10.0)
    reopen_delay_max: float = param(2.0, 'Longest back-off between reopen attempts', unit='s',
                                    min=0.001, max=60.0)

    def check_fields(self) -> None:
        if not self.interface:
            raise ParameterError('interface', self.interface, 'the name of a python-can interface')
        if self.reopen_delay_max < self.reopen_delay_min:
            raise ParameterError('reopen_delay_max', self.reopen_delay_max,
                                 f'at least reopen_delay_min ({self.reopen_delay_min})')


BusFactory = typing.Callable[..., can.BusABC]


class DriveBus:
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

    # lifecycle -------------------------------------------------------------------------------
    def _open_raw(self) -> can.BusABC:
        kwargs = {'interface': self.config.interface, 'channel': self.config.channel}
        if self.config.bitrate:
            kwargs['bitrate'] = self.config.bitrate
        if self.config.interface in _KERNEL_FILTER_INTERFACES and self.filters:
            # SocketCAN filters in the kernel and delivers error frames separately. Elsewhere
            # python-can would filter in software and drop error frames, so we filter ourselves.
            kwargs['can_filters'] = self.filters
        return self._factory(**kwargs)

    def _link_problem(self) -> str:
        """SocketCAN: why the interface cannot carry frames ('' when it is there and up).

        A CAN socket binds to a downed interface without complaint, so opening alone does not
        prove the interface is back."""
        if self.config.interface != 'socketcan':
            return ''
        net = pathlib.Path('/sys/class/net')
        if not net.is_dir():
            return ''  # no sysfs here: let the socket tell
        try:
            flags = int((net / str(self.config.channel) / 'flags').read_text(), 16)
        except (OSError, ValueError):
            return 'does not exist'
        return '' if flags & 0x1 else 'is down'  # IFF_UP

    def open(self) -> None:
        """Open the bus and start the receive thread. Raises BackendError with a clear reason."""
        with self._lock:
            if self._thread is not None:
                return
            if self.config.interface == 'socketcan':
                # without AF_CAN no interface name can help: say so first
                missing = can_support_problem()
                if missing:
                    raise BackendError(
                        f'cannot open CAN {self.where}: {missing}: load the CAN modules '
                        f'(modprobe can can-raw vcan) or use the virtual or udp_multicast '
                        f'interface instead (driver: bus.interface, drive_emulator: '
                        f'--interface)')
            problem = self._link_problem()
            if problem:
                raise BackendError(f'cannot open CAN {self.where}: the interface {problem} '
                                   f'(AF_CAN is available): {self._setup_hint(problem)}')
            try:
                self._bus = self._open_raw()
            except Exception as exc:  # python-can raises many kinds here
                raise BackendError(
                    f'cannot open CAN {self.where}: {exc}. Check that the interface exists and '
                    f'is up ({self._setup_hint()})') from exc
            self._stop.clear()
            self._thread = threading.Thread(target=self._receive_loop, daemon=True,
                                            name=f'{self._name}-can-rx')
            self._thread.start()

    def _setup_hint(self, problem: str = '') -> str:
        channel = self.config.channel
        if str(channel).startswith('vcan'):  # a virtual SocketCAN device has no bit rate
            if problem == 'is down':
                return f'bring it up: ip link set {channel} up'
            return f'create it: ip link add dev {channel} type vcan; ip link set {channel} up'
        return (f'check the adapter and bring it up: ip link set {channel} up type can bitrate '
                f'1000000')

    def close(self) -> None:
        """Stop the receive thread and shut the bus down. Idempotent, never raises."""
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)
        with self._lock:
            self._thread = None
            self._shutdown_raw()

    def _shutdown_raw(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except Exception as exc:  # a vanished device may fail to close; it is gone anyway
                logger.debug('shutdown of %s failed: %s', self.where, exc)

    @property
    def where(self) -> str:
        return f'interface {self.config.interface!r} channel {self.config.channel!r}'

    @property
    def is_open(self) -> bool:
        return self._bus is not None and not self._vanished.is_set()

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

    def _on_receive_error(self, exc: Exception) -> None:
        code = error_errno(exc)
        if self.config.interface in _DECODING_INTERFACES and not _behind_os_error(exc):
            # the interface read an input it could not decode: that input is consumed, the
            # next recv waits for new data, so go on at once (a pause here would hold back
            # every frame queued behind garbage: 10 ms per bad datagram)
            with self._lock:
                self.counters['receive_errors'] += 1
                self.counters['undecodable_inputs'] += 1
                self.receive_errors_by_kind['undecodable'] += 1
            self._throttle('undecodable', logging.WARNING, 'undecodable input on %s skipped: %s',
                           self.where, exc)
            return
        kind = VANISHED_ERRNOS.get(code) or (errno.errorcode.get(code) if code else None) \
            or type(exc).__name__
        with self._lock:
            self.counters['receive_errors'] += 1
            self.receive_errors_by_kind[kind] += 1
        if code in VANISHED_ERRNOS:
            self._mark_vanished(f'{self.where} vanished ({kind}: {exc})')
        else:
            self._throttle(kind, logging.WARNING, 'receive error on %s: %s', self.where, exc)
            # a persistent error (nothing consumed) must not become a busy loop
            self._stop.wait(min(0.01, self.config.receive_timeout))

    def _dispatch(self, msg: can.Message) -> None:
        with self._lock:
            self.counters['frames_received'] += 1
        if msg.is_error_frame:
            self._on_error_frame(msg)
            return
        if self.config.interface in _ECHOING_INTERFACES and self._take_echo(msg):
            return
        with self._lock:
            if self._bus_off:
                # frames arrive again: the controller has rejoined the bus. Still reported
                # until acknowledged, so a short bus-off cannot slip between two updates.
                self._bus_off_rejoined = True
        if not matches(self.filters, msg):
            with self._lock:
                self.counters['frames_filtered'] += 1
            return
        stamp = receive_time(msg, self.config.interface)
        late = time.monotonic() - stamp
        if late > self._lateness:
            with self._lock:
                self._lateness, self._lateness_stamp = late, stamp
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

    def _on_error_frame(self, msg: can.Message) -> None:
        frame = decode_error_frame(msg)
        with self._lock:
            self.counters['error_frames'] += 1
            self._last_error_frame = frame.description
            if frame.bus_off:
                self._bus_off = True
                self._bus_off_rejoined = False
            if frame.error_passive:
                self._error_passive = True
            if frame.restarted:
                self._bus_off = False
                self._error_passive = False
            if frame.error_active or (frame.error_warning and not frame.error_passive):
                self._error_passive = False
        logger.warning('CAN error frame on %s: %s', self.where, frame.description)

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
                if self.config.interface in _ECHOING_INTERFACES:
                    with self._lock:
                        key = self._key(msg)
                        if len(self._echo) > 256 or self._echo[key] > 64:
                            self._echo.clear()  # echoes were lost: forget, never grow
                        self._echo[key] += 1
                try:
                    bus.send(msg, timeout=self.config.send_timeout)
                except Exception as exc:
                    if self.config.interface in _ECHOING_INTERFACES:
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

    # vanished interface: reopen with back-off ------------------------------------------------
    def _mark_vanished(self, reason: str) -> None:
        with self._lock:
            if not self._vanished.is_set():
                logger.error('%s; reopening in the background', reason)
            self._vanished_reason = reason
            self._vanished.set()

    def _reopen_with_backoff(self) -> None:
        with self._lock:
            self._shutdown_raw()
        delay = self.config.reopen_delay_min
        while not self._stop.is_set():
            if self._stop.wait(delay):
                return
            with self._lock:
                self.counters['reopen_attempts'] += 1
            problem = self._link_problem()
            if problem:
                delay = min(delay * 2, self.config.reopen_delay_max)
                continue
            try:
                bus = self._open_raw()
            except Exception as exc:
                logger.info('reopening %s failed: %s (next try in %.3g s)', self.where, exc,
                            min(delay * 2, self.config.reopen_delay_max))
                delay = min(delay * 2, self.config.reopen_delay_max)
                continue
            with self._lock:
                self._bus = bus
                self.counters['reopens'] += 1
                self._vanished_reason = ''
                self._bus_off = False
                self._error_passive = False
                self._echo.clear()
                self._vanished.clear()
            logger.info('%s reopened', self.where)
            return

    # reporting -------------------------------------------------------------------------------
    def faults(self) -> list[str]:
        """Current bus-level fault reasons; empty when the bus is healthy."""
        with self._lock:
            out = []
            if self._vanished.is_set():
                out.append(self._vanished_reason or f'{self.where} vanished')
            if self._bus_off:
                out.append(f'CAN bus-off on {self.where}' + (
                    ' (frames received again since)' if self._bus_off_rejoined else ''))
            if self._error_passive:
                out.append(f'CAN error passive on {self.where}')
            if self._send_fault:
                out.append(self._send_fault)
            return out

    def lateness(self) -> tuple[float, float | None]:
        """(s, receive time) of the frame decoded longest after its reception since
        `reset_lateness`: a process stall shows here even once its backlog is drained."""
        with self._lock:
            return self._lateness, self._lateness_stamp

    def reset_lateness(self) -> None:
        with self._lock:
            self._lateness, self._lateness_stamp = 0.0, None

    def acknowledge(self) -> list[str]:
        """Clear conditions whose cause is gone but that stay reported until seen (a bus-off
        after which frames arrived again); returns what remains, as `faults`."""
        with self._lock:
            if self._bus_off and self._bus_off_rejoined:
                self._bus_off = False
        return self.faults()

    def snapshot(self) -> dict:
        """Counters and per-kind details, for diagnostics."""
        with self._lock:
            out = dict(self.counters)
            for kind, n in self.receive_errors_by_kind.items():
                out[f'receive_errors.{kind}'] = n
            for kind, n in self.send_failures_by_kind.items():
                out[f'send_failures.{kind}'] = n
            if self._last_error_frame:
                out['last_error_frame'] = self._last_error_frame
            out['max_receive_lateness'] = self._lateness
            out['thread_scheduling'] = (
                'normal' if not self.thread_priority else
                f'normal (SCHED_FIFO {self.thread_priority} not granted: '
                f'{self.priority_problem})' if self.priority_problem else
                f'SCHED_FIFO {self.thread_priority}')
            return out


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
        while not self._stop.is_set():
            with self._lock:
                msg = self._msg
            self._bus.send(msg)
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
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)

    @property
    def running(self) -> bool:
        return not self._stop.is_set()
