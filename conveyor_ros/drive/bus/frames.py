"""What a frame or a failure on the CAN bus says; no state of its own.

* SocketCAN error frames (linux/can/error.h): `decode_error_frame`, and `make_error_frame` to
  send one (emulators, tests);
* `matches`: python-can's filter semantics, for the interfaces that do not filter in the kernel;
* `receive_time`: when a frame was received, on the ``time.monotonic`` clock;
* `error_errno` and `VANISHED_ERRNOS`: the OS error behind a python-can exception, and which of
  them mean the interface itself is gone.
"""
from __future__ import annotations

import dataclasses
import errno
import math
import time
import typing

import can

from conveyor_ros.drive.bus.config import EPOCH_TIMESTAMP_INTERFACES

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


def behind_os_error(exc: BaseException) -> bool:
    """An OS error (with an errno) anywhere in the exception's chain."""
    seen = 0
    while exc is not None and seen < 8:
        if isinstance(exc, OSError) or error_errno(exc) is not None:
            return True
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return False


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
