"""The emulated CiA 402 drive's object dictionary, its SDO server side: the live objects read
through the LocalNode's read callback (SDO uploads and the TPDOs alike), every write, by SDO or
by RPDO, through its write callback (where a drive refuses one, an SDO abort), the parameters
an NMT reset node restores, and the SDO server's errors counted as malformed frames.
"""
from __future__ import annotations

import logging
import math
import struct
import threading

import canopen
from canopen.sdo.exceptions import SdoAbortedError

from conveyor_ros.drive.cia402.dictionary import encode_count
from conveyor_ros.drive.cia402.state import MODE_CST, MODE_VOLTAGE, STATUSWORDS, SW_REMOTE


class _SdoServerErrors(logging.Filter):
    """canopen's SDO server catches every exception a malformed request raises (a segment
    outside a transfer, ...), answers with an abort, as a drive should, and logs a traceback or an
    error line, which a drive would not. While an emulator hands a frame to canopen, such a
    record becomes one count in that emulator's `malformed` (logged throttled, one line per
    kind) instead."""

    _local = threading.local()
    _installed = False
    _install_lock = threading.Lock()

    def filter(self, record: logging.LogRecord) -> bool:
        emulator = getattr(self._local, 'emulator', None)
        if emulator is None or record.levelno < logging.WARNING:
            return True
        if record.exc_info:
            exc = record.exc_info[1]
            kind, detail = type(exc).__name__, f'{type(exc).__name__}: {exc}'
        else:  # e.g. 'Block download is not supported'
            kind = detail = record.getMessage()
        emulator._note_malformed(f'SDO request ({kind})', f'{detail}; answered with an abort')
        return False

    @classmethod
    def catching(cls, emulator):
        with cls._install_lock:
            if not cls._installed:
                logging.getLogger('canopen.sdo.server').addFilter(cls())
                cls._installed = True
        return _Catching(cls._local, emulator)


class _Catching:
    """Context manager: records of canopen's SDO server on this thread go to ``emulator``."""

    def __init__(self, local, emulator):
        self._local, self._emulator = local, emulator

    def __enter__(self):
        self._previous = getattr(self._local, 'emulator', None)
        self._local.emulator = self._emulator

    def __exit__(self, *exc):
        self._local.emulator = self._previous
        return False


#: SDO abort: "data cannot be transferred or stored to the application because of the present
#: device state" (CiA 301)
ABORT_DEVICE_STATE = 0x08000022
ABORT_NO_OBJECT = 0x06020000  # object does not exist in the object dictionary
ABORT_NOT_MAPPABLE = 0x06040041  # object cannot be mapped to the PDO
ABORT_VALUE_RANGE = 0x06090030  # value range of parameter exceeded (an unsupported mode)
#: the modes of operation this drive has (0x6502 advertises them: bit 16 and bit 9)
MODES = (MODE_VOLTAGE, MODE_CST)
#: objects of the torque mode (CiA 402): target torque, max torque, rated torque, torque actual
TARGET_TORQUE, MAX_TORQUE, RATED_TORQUE, TORQUE_ACTUAL = 0x6071, 0x6072, 0x6076, 0x6077
MODES_OF_OPERATION, MODES_DISPLAY = 0x6060, 0x6061
SUPPORTED_MODES = 0x6502
#: the configured objects this drive computes from the plant (`_counts`); the torque mode's
#: objects are its own fixed ones above
_COUNTED = ('voltage', 'position', 'velocity', 'current', 'load')


class Cia402Dictionary:
    """`Cia402DriveEmulator`'s object dictionary (a mixin: the state is the drive's, set in
    its ``__init__``): the read and write callbacks behind SDO and PDO access."""

    def _stored(self, index: int, fallback):
        """An object's value in the data store, else in the EDS; ``fallback`` where the EDS
        lacks it (not the live value `_on_read` gives)."""
        try:
            obj = self.node.object_dictionary[index]
        except KeyError:
            return fallback
        raw = self.node.data_store.get(index, {}).get(0)
        if raw is not None:
            return obj.decode_raw(raw)
        value = obj.value if obj.value is not None else obj.default
        return fallback if value is None else value

    def _load_parameters(self) -> None:
        """The mode and the torque scaling from the object dictionary: at power-up and after
        a reset node (every object back to its EDS value)."""
        mode = self._stored(MODES_OF_OPERATION, MODE_VOLTAGE)
        self._mode = self._requested_mode = mode if mode in MODES else MODE_VOLTAGE
        self._max_torque = self._stored(MAX_TORQUE, 0)
        self._rated_torque = (self._stored(RATED_TORQUE, 0) / 1000.0  # mN m -> N m
                              if self._rated_torque_override is None
                              else self._rated_torque_override)
        self._zero_commands()

    # live objects ----------------------------------------------------------------------------
    def _statusword(self) -> int:
        return STATUSWORDS[self.state] | SW_REMOTE

    def _counts(self, name: str) -> float:
        """The value of a configured object, in its counts: the command or an actual value."""
        cfg, plant = self.config, self.plant
        if name == 'voltage':
            return self._command_volts * cfg.voltage_counts_per_volt
        if name == 'position':
            return plant.motor_angle / (2 * math.pi) * cfg.position_counts_per_rev
        if name == 'velocity':
            return (plant.motor_velocity / (2 * math.pi) * cfg.velocity_counts_per_rev
                    * cfg.velocity_time_unit)
        if name == 'current':
            return plant.armature_current / cfg.current_amps_per_count
        return plant.load_position / cfg.load_metres_per_count  # 'load'

    def _torque_actual(self) -> int:
        """0x6077: K_m i_a in per mille of the rated torque (INTEGER16)."""
        if not self._rated_torque:
            return 0
        value = self._torque_constant * self.plant.armature_current / self._rated_torque * 1e3
        return int(min(max(round(value), -0x8000), 0x7FFF))

    def _on_read(self, index, subindex, od):
        """SDO read callback (SDO uploads and the TPDOs): the live objects, None for the rest
        (canopen then answers from its data store or the EDS default)."""
        with self._lock:
            reader = self._live.get(index) if subindex == 0 else None
            if reader is not None:
                return reader()
            name = self._keys.get((index, subindex))
            if name is None:
                return None
            return encode_count(od, self._counts(name))

    # writes ----------------------------------------------------------------------------------
    def _on_write(self, index, subindex, od, data) -> None:
        """SDO write callback, for SDO downloads and RPDOs alike. An SdoAbortedError refuses
        the write (canopen answers an SDO with the abort; nothing is stored)."""
        with self._lock:
            name = self._keys.get((index, subindex))
            if index == 0x6040 and subindex == 0:
                self._on_controlword(od.decode_raw(data))
            elif name == 'voltage':
                volts = od.decode_raw(data) / self.config.voltage_counts_per_volt
                self._command_volts = volts
                self._record_command(volts)
            elif index == MODES_OF_OPERATION and subindex == 0:
                self._set_mode(od.decode_raw(data))
            elif index == TARGET_TORQUE and subindex == 0:
                self._target_torque = od.decode_raw(data)
                self._record_torque_command(self._target_torque / 1e3 * self._rated_torque)
            elif index == MAX_TORQUE and subindex == 0:
                self._max_torque = od.decode_raw(data)
            elif index == 0x1016 and subindex == 1:
                value = struct.unpack('<I', bytes(data).ljust(4, b'\0'))[0]
                node, ms = (value >> 16) & 0x7F, value & 0xFFFF
                self._consumer = (node, ms / 1000.0) if ms and node else None
                self._master_seen = None  # armed by the next heartbeat (CiA 301)
            elif index == 0x1017:
                self._heartbeat_time_ms = struct.unpack('<H', bytes(data)[:2])[0]
            elif 0x1400 <= index <= 0x1BFF:
                if (0x1600 <= index <= 0x17FF or 0x1A00 <= index <= 0x1BFF) and subindex:
                    self._check_mapping(od.decode_raw(data))
                self._pdo_dirty = True

    def _check_mapping(self, entry: int) -> None:
        """A PDO mapping entry (index << 16 | subindex << 8 | bits) for an object this drive
        lacks, or cannot map, is refused as a drive refuses it (CiA 301 abort codes)."""
        index, subindex = entry >> 16, (entry >> 8) & 0xFF
        if not entry or index < 0x1000:  # 0: unused entry; below 0x1000: dummy mapping
            return
        dictionary = self.node.object_dictionary
        try:
            var = dictionary[index]
            if not isinstance(var, canopen.objectdictionary.ODVariable):
                var = var[subindex]
        except KeyError:
            raise SdoAbortedError(ABORT_NO_OBJECT) from None
        if not var.pdo_mappable:
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)

    def _write_objects(self, writes) -> None:
        for index, subindex, data in writes:
            try:
                self.node.set_data(index, subindex, data)
            except SdoAbortedError:
                pass  # refused (no answer to a PDO); the other objects still count
