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

One module a concern, all of it importable from here:

* `config` - `BusConfig`, `BusFactory`, what the interfaces differ in;
* `frames` - error frames, filters, receive times, the errno behind a failure (no state);
* `link` - open, close, and reopen with back-off;
* `supervision` - receive errors, error frames, lateness, fault reasons, counters, `LogThrottle`;
* `drive_bus` - `DriveBus` (receive thread and send, with the two above) and `PeriodicSender`.
"""
from conveyor_ros.drive.bus.config import (
    EPOCH_TIMESTAMP_INTERFACES,
    BusConfig,
    BusFactory,
    can_support_problem,
)
from conveyor_ros.drive.bus.drive_bus import DriveBus, PeriodicSender
from conveyor_ros.drive.bus.frames import (
    CAN_ERR_ACK,
    CAN_ERR_BUSERROR,
    CAN_ERR_BUSOFF,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_ACTIVE,
    CAN_ERR_CRTL_RX_OVERFLOW,
    CAN_ERR_CRTL_RX_PASSIVE,
    CAN_ERR_CRTL_RX_WARNING,
    CAN_ERR_CRTL_TX_OVERFLOW,
    CAN_ERR_CRTL_TX_PASSIVE,
    CAN_ERR_CRTL_TX_WARNING,
    CAN_ERR_LOSTARB,
    CAN_ERR_PROT,
    CAN_ERR_RESTARTED,
    CAN_ERR_TRX,
    CAN_ERR_TX_TIMEOUT,
    VANISHED_ERRNOS,
    ErrorFrame,
    decode_error_frame,
    error_errno,
    make_error_frame,
    matches,
    receive_time,
)
from conveyor_ros.drive.bus.supervision import LogThrottle, logger

__all__ = [
    'BusConfig', 'BusFactory', 'DriveBus', 'PeriodicSender', 'LogThrottle', 'ErrorFrame',
    'decode_error_frame', 'make_error_frame', 'matches', 'receive_time', 'error_errno',
    'can_support_problem', 'EPOCH_TIMESTAMP_INTERFACES', 'VANISHED_ERRNOS', 'logger',
    'CAN_ERR_TX_TIMEOUT', 'CAN_ERR_LOSTARB', 'CAN_ERR_CRTL', 'CAN_ERR_PROT', 'CAN_ERR_TRX',
    'CAN_ERR_ACK', 'CAN_ERR_BUSOFF', 'CAN_ERR_BUSERROR', 'CAN_ERR_RESTARTED',
    'CAN_ERR_CRTL_RX_OVERFLOW', 'CAN_ERR_CRTL_TX_OVERFLOW', 'CAN_ERR_CRTL_RX_WARNING',
    'CAN_ERR_CRTL_TX_WARNING', 'CAN_ERR_CRTL_RX_PASSIVE', 'CAN_ERR_CRTL_TX_PASSIVE',
    'CAN_ERR_CRTL_ACTIVE',
]
