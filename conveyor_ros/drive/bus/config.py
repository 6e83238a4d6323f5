"""What a drive bus is set up from: `BusConfig` (one ROS parameter a field, ``bus.*``), the
factory that opens a python-can bus (`BusFactory`), and what the interfaces differ in.
"""
from __future__ import annotations

import dataclasses
import errno
import socket
import typing

import can

from conveyor_ros.config import ParameterError
from conveyor_ros.drive.protocol import ConfigBase, param

#: interfaces that hand a sender its own frames back (udp_multicast loops multicast back)
ECHOING_INTERFACES = {'udp_multicast'}
#: interfaces whose filters run in the kernel and still let error frames through
KERNEL_FILTER_INTERFACES = {'socketcan'}
#: interfaces whose recv reads one input and then decodes it: an error without an OS error
#: behind it means that input was not a frame (and is gone), not that the bus is broken
DECODING_INTERFACES = {'udp_multicast'}
#: interfaces whose ``msg.timestamp`` is the receive time in ``time.time()`` seconds: SocketCAN
#: and udp_multicast the kernel's (SO_TIMESTAMPNS / SIOCGSTAMP), virtual the sender's clock
EPOCH_TIMESTAMP_INTERFACES = frozenset({'socketcan', 'udp_multicast', 'virtual'})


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

