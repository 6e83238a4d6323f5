"""VESC CAN frames (vedderb/bldc ``comm/comm_can.c``), shared by the master and the emulated VESC.

Frames use 29-bit ids ``command << 8 | controller_id``; payloads are big-endian:

* SET_DUTY (0): int32 duty * 1e5. The voltage command is sent as duty = V / V_bus, clamped to
  +-max_duty (0.95: the VESC cannot reach 100 % duty), V_bus from STATUS_5.
* SET_CURRENT (1): int32 A * 1e3; 0 releases the motor (our "disabled").
* SET_CURRENT_BRAKE (2): int32 A * 1e3 (quick stop).
* STATUS (9): int32 ERPM, int16 motor current * 10, int16 duty * 1000.
* STATUS_4 (16): int16 FET temp * 10, int16 motor temp * 10, int16 input current * 10,
  int16 PID position (deg) * 50.
* STATUS_5 (27): int32 tachometer, int16 input voltage * 10, int16 reserved.

No ROS imports.
"""
from __future__ import annotations

import enum
import struct


class Packet(enum.IntEnum):
    """CAN_PACKET_ID values from vedderb/bldc datatypes.h used here."""

    SET_DUTY = 0
    SET_CURRENT = 1
    SET_CURRENT_BRAKE = 2
    SET_RPM = 3
    SET_POS = 4
    STATUS = 9
    STATUS_4 = 16
    STATUS_5 = 27


#: packets a VESC receives (commands); a master sees them only as echoes or from other masters
COMMANDS = {Packet.SET_DUTY, Packet.SET_CURRENT, Packet.SET_CURRENT_BRAKE, Packet.SET_RPM,
            Packet.SET_POS}

_STATUS = struct.Struct('>ihh')
_STATUS_4 = struct.Struct('>hhhh')
_STATUS_5 = struct.Struct('>ihh')
_INT32 = struct.Struct('>i')

#: load sensor payload types: struct code and size
SCALAR_TYPES = {'int8': 'b', 'uint8': 'B', 'int16': 'h', 'uint16': 'H', 'int32': 'i',
                'uint32': 'I', 'float32': 'f'}


def can_id(packet: int, controller_id: int) -> int:
    return (int(packet) << 8) | controller_id


def _i32(value: float) -> int:
    return int(max(-2**31, min(2**31 - 1, value)))


def _i16(value: float) -> int:
    return int(max(-2**15, min(2**15 - 1, value)))


def encode_duty(duty: float) -> bytes:
    return _INT32.pack(_i32(round(duty * 1e5)))


def encode_current(amps: float) -> bytes:
    return _INT32.pack(_i32(round(amps * 1e3)))


def decode_int32_command(data: bytes, scale: float) -> float:
    return _INT32.unpack_from(data)[0] / scale


def encode_status(erpm: float, current: float, duty: float) -> bytes:
    return _STATUS.pack(_i32(round(erpm)), _i16(round(current * 10)), _i16(round(duty * 1000)))


def decode_status(data: bytes) -> tuple[int, float, float]:
    """-> (ERPM, motor current A, duty)"""
    erpm, current, duty = _STATUS.unpack(data)
    return erpm, current / 10.0, duty / 1000.0


def encode_status_4(temp_fet: float, temp_motor: float, current_in: float,
                    pid_pos_deg: float) -> bytes:
    return _STATUS_4.pack(_i16(round(temp_fet * 10)), _i16(round(temp_motor * 10)),
                          _i16(round(current_in * 10)), _i16(round(pid_pos_deg * 50)))


def decode_status_4(data: bytes) -> tuple[float, float, float, float]:
    """-> (FET temperature degC, motor temperature degC, input current A, PID position deg)"""
    fet, motor, current_in, pid_pos = _STATUS_4.unpack(data)
    return fet / 10.0, motor / 10.0, current_in / 10.0, pid_pos / 50.0


def encode_status_5(tachometer: int, v_in: float) -> bytes:
    return _STATUS_5.pack(_i32(tachometer), _i16(round(v_in * 10)), 0)


def decode_status_5(data: bytes) -> tuple[int, float]:
    """-> (tachometer counts, input voltage V)"""
    tacho, v_in, _reserved = _STATUS_5.unpack(data)
    return tacho, v_in / 10.0


def scalar_size(data_type: str) -> int:
    return struct.calcsize(SCALAR_TYPES[data_type])


def encode_scalar(value: float, data_type: str, byte_order: str) -> bytes:
    code = SCALAR_TYPES[data_type]
    if code != 'f':
        bits = 8 * struct.calcsize(code)
        lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if code.islower() else (0, (1 << bits) - 1)
        value = int(max(lo, min(hi, round(value))))
    return struct.pack(('>' if byte_order == 'big' else '<') + code, value)


def decode_scalar(data: bytes, offset: int, data_type: str, byte_order: str) -> float:
    code = ('>' if byte_order == 'big' else '<') + SCALAR_TYPES[data_type]
    return struct.unpack_from(code, data, offset)[0]
