"""VESC CAN protocol: settings (`config`), frames (`frames`) and the master (`master`). The
emulated VESC (`conveyor_ros.drive.emulation.vesc`) shares all but the master. No ROS imports."""
from conveyor_ros.drive.vesc.config import VescConfig
from conveyor_ros.drive.vesc.frames import (
    COMMANDS,
    SCALAR_TYPES,
    Packet,
    can_id,
    decode_int32_command,
    decode_scalar,
    decode_status,
    decode_status_4,
    decode_status_5,
    encode_current,
    encode_duty,
    encode_scalar,
    encode_status,
    encode_status_4,
    encode_status_5,
    scalar_size,
)
from conveyor_ros.drive.vesc.master import VescProtocol

__all__ = [
    'COMMANDS', 'SCALAR_TYPES', 'Packet', 'VescConfig', 'VescProtocol', 'can_id',
    'decode_int32_command', 'decode_scalar', 'decode_status', 'decode_status_4',
    'decode_status_5', 'encode_current', 'encode_duty', 'encode_scalar', 'encode_status',
    'encode_status_4', 'encode_status_5', 'scalar_size',
]
