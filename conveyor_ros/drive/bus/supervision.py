"""What a `DriveBus` watches and reports: receive errors counted by kind (an undecodable input
skipped at once, a vanished interface handed to the reopen), SocketCAN error frames (bus-off and
error passive are faults until the controller is back), how late frames were decoded, the fault
reasons, the counters for diagnostics; and `LogThrottle`, so that none of it floods the log.
"""
from __future__ import annotations

import collections
import errno
import logging
import threading
import time

import can

from conveyor_ros.drive.bus.config import DECODING_INTERFACES
from conveyor_ros.drive.bus.frames import VANISHED_ERRNOS, behind_os_error, decode_error_frame, error_errno

logger = logging.getLogger(__package__)  # one logger for the whole bus, as before the split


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


class BusSupervision:
    """`DriveBus`'s supervision (a mixin: the state is the bus's, set in its ``__init__``:
    ``config``, ``_lock``, ``_stop``, ``_throttle``, ``_vanished``, ``_vanished_reason``,
    ``_bus_off``, ``_bus_off_rejoined``, ``_error_passive``, ``_send_fault``,
    ``_last_error_frame``, ``_lateness``, ``_lateness_stamp``, ``counters``, the ``*_by_kind``
    counters, ``thread_priority``, ``priority_problem``)."""

    # what arrives ----------------------------------------------------------------------------
    def _on_receive_error(self, exc: Exception) -> None:
        code = error_errno(exc)
        if self.config.interface in DECODING_INTERFACES and not behind_os_error(exc):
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

    def _on_data_frame(self) -> None:
        with self._lock:
            if self._bus_off:
                # frames arrive again: the controller has rejoined the bus. Still reported
                # until acknowledged, so a short bus-off cannot slip between two updates.
                self._bus_off_rejoined = True

    def _note_lateness(self, stamp: float) -> None:
        """A frame received at ``stamp`` is decoded now: kept if no frame waited longer (`lateness`)."""
        late = time.monotonic() - stamp
        if late > self._lateness:
            with self._lock:
                self._lateness, self._lateness_stamp = late, stamp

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
