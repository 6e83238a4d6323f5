"""The link of a `DriveBus` to its python-can bus: open it (with a clear reason when it cannot
be opened), close it, and reopen one that vanished (ENODEV, ENXIO, ENETDOWN: e.g. a USB adapter
unplugged) with exponential back-off, on the receive thread.
"""
from __future__ import annotations

import logging
import pathlib
import threading

import can

from conveyor_ros.backend import BackendError
from conveyor_ros.drive.bus.config import KERNEL_FILTER_INTERFACES, can_support_problem

logger = logging.getLogger(__package__)  # one logger for the whole bus, as before the split


class BusLink:
    """`DriveBus`'s open, close and reopen (a mixin: the state is the bus's, set in its
    ``__init__``: ``config``, ``filters``, ``_factory``, ``_lock``, ``_bus``, ``_thread``,
    ``_stop``, ``_vanished``, ``_vanished_reason``, ``_bus_off``, ``_error_passive``, ``_echo``,
    ``counters``)."""

    # lifecycle -------------------------------------------------------------------------------
    def _open_raw(self) -> can.BusABC:
        kwargs = {'interface': self.config.interface, 'channel': self.config.channel}
        if self.config.bitrate:
            kwargs['bitrate'] = self.config.bitrate
        if self.config.interface in KERNEL_FILTER_INTERFACES and self.filters:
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
