"""A canopen ``Network`` on a `DriveBus`, for the master and the emulated drive. No ROS imports."""
from __future__ import annotations

import can
import canopen

from conveyor_ros.drive.bus import DriveBus, PeriodicSender


class BusNetwork(canopen.Network):
    """A canopen Network that sends through a `DriveBus` and is fed by its receive thread."""

    def __init__(self, drive_bus: DriveBus):
        super().__init__(bus=None)
        self.drive_bus = drive_bus

    def send_message(self, can_id: int, data, remote: bool = False) -> None:
        msg = can.Message(arbitration_id=can_id, is_extended_id=can_id > 0x7FF,
                          data=bytes(data or b''), is_remote_frame=remote)
        if not self.drive_bus.send(msg):
            raise can.CanOperationError(f'could not send 0x{can_id:X} on {self.drive_bus.where}')

    def send_periodic(self, can_id: int, data, period: float, remote: bool = False):
        msg = can.Message(arbitration_id=can_id, is_extended_id=can_id > 0x7FF,
                          data=bytes(data or b''), is_remote_frame=remote)
        return PeriodicSender(self.drive_bus, msg, period, name=f'canopen-0x{can_id:X}')

    def check(self) -> None:
        """No canopen notifier thread to check: DriveBus reports its own failures."""

    def disconnect(self) -> None:
        for node in self.nodes.values():
            if hasattr(node, 'tpdo') and isinstance(node, canopen.LocalNode):
                node.tpdo.stop()
