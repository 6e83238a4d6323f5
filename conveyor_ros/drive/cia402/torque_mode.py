"""The CiA 402 master's configure, its cyclic synchronous torque part (CST, CiA 402 mode 10),
for ``drive.command_mode: torque``: before the PDOs, over SDO, the supported drive modes 0x6502
must have bit 9 (where the drive has the object); the rated torque 0x6076, the max torque
0x6072 and the rated current 0x6075 for the scaling (unless ``drive.rated_torque`` /
``max_torque`` / ``rated_current`` give them; max_torque is then written to the drive);
0x6060 = 10, and 0x6061 must show 10 within ``state_timeout``.

RPDO1 then carries the target torque 0x6071 in place of the voltage (per mille of the rated
torque), TPDO2 the torque actual 0x6077 beside the current, and the statusword's TPDO the mode
display 0x6061: a drive that leaves CST is a fault (`faults`) at the control rate. Every index,
subindex and data type is a ``drive.*`` parameter. The zero command (the keeper's, every way
out's) is then 0 torque.
"""
from __future__ import annotations

import logging
import struct
import time

import can
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from conveyor_ros.backend import BackendError
from conveyor_ros.drive.cia402.dictionary import struct_format
from conveyor_ros.drive.cia402.state import MODE_CST, SUPPORTED_CST

# the master's one logger, as before the split into modules
logger = logging.getLogger('conveyor_ros.drive.cia402.master')

#: SDO aborts that mean the drive has no such object (CiA 301): object, sub-index
ABORT_NO_OBJECT = (0x06020000, 0x06090011)
#: the CiA 402 names of the torque mode's objects, for operator messages
OBJECT_NAMES = {'supported_modes': 'supported drive modes', 'mode': 'modes of operation',
                'mode_display': 'modes of operation display', 'rated_torque': 'motor rated torque',
                'max_torque': 'max torque', 'rated_current': 'motor rated current',
                'target_torque': 'target torque', 'torque': 'torque actual'}


class _TorqueSetupError(BackendError):
    """A torque-mode setup step failed; the message already names the object, the value and the
    parameter (not wrapped in 'configuring ... failed at')."""


class Cia402TorqueMode:
    """`Cia402Protocol`'s torque mode setup (a mixin: the state is the protocol's, set in its
    ``__init__``): the configured objects read and written over SDO, each failure one line."""

    def _object_name(self, name: str) -> str:
        """'0x6502 supported drive modes' for a configured object (its index as configured)."""
        index = getattr(self.config, f'{name}_index')
        subindex = getattr(self.config, f'{name}_subindex')
        where = f'0x{index:04X}' + (f':{subindex:02X}' if subindex else '')
        return f'{where} {OBJECT_NAMES.get(name, name)}'

    def _read_object(self, name: str) -> int | float | None:
        """A configured object's value over SDO, in its data type; None where the drive has no
        such object (its SDO abort says so). Raises _TorqueSetupError naming it otherwise."""
        cfg = self.config
        fmt = struct_format(getattr(cfg, f'{name}_data_type'))
        size = struct.calcsize(fmt)
        try:
            data = self.node.sdo.upload(getattr(cfg, f'{name}_index'),
                                        getattr(cfg, f'{name}_subindex'))
        except SdoAbortedError as exc:
            if exc.code in ABORT_NO_OBJECT:
                return None
            raise _TorqueSetupError(f'{self._drive_name()} refused reading {self._object_name(name)} '
                                    f'(drive.{name}_index): SDO abort {exc}') from exc
        except (SdoCommunicationError, can.CanError) as exc:
            raise _TorqueSetupError(f'{self._drive_name()} did not answer reading '
                                    f'{self._object_name(name)} (drive.{name}_index): '
                                    f'{exc}') from exc
        return struct.unpack(fmt, bytes(data[:size]).ljust(size, b'\0'))[0]

    def _write_object(self, name: str, value: int) -> bool:
        """Write a configured object over SDO; False where the drive has no such object.
        Raises _TorqueSetupError naming it, the value and the parameter otherwise."""
        cfg = self.config
        data_type = getattr(cfg, f'{name}_data_type')
        try:
            data = struct.pack(struct_format(data_type), value)
        except struct.error:  # e.g. drive.max_torque beyond an INTEGER16 object's range
            raise _TorqueSetupError(f'{value} does not fit {self._object_name(name)} '
                                    f'({data_type}, drive.{name}_data_type)') from None
        try:
            self.node.sdo.download(getattr(cfg, f'{name}_index'),
                                   getattr(cfg, f'{name}_subindex'), data)
        except SdoAbortedError as exc:
            if exc.code in ABORT_NO_OBJECT:
                return False
            raise _TorqueSetupError(f'{self._drive_name()} refused {self._object_name(name)} = '
                                    f'{value} (drive.{name}_index): SDO abort {exc}') from exc
        except (SdoCommunicationError, can.CanError) as exc:
            raise _TorqueSetupError(f'{self._drive_name()} did not answer writing '
                                    f'{self._object_name(name)} = {value} '
                                    f'(drive.{name}_index): {exc}') from exc
        return True

    def _setup_torque_mode(self) -> None:
        """Torque mode at configure, over SDO, before the PDOs: CST advertised (where the drive
        has the supported drive modes object), the scaling (rated torque, max torque, rated
        current: parameters, else the drive's objects), then the mode 10 written and its
        display awaited (drive.state_timeout). Each failure is one line naming the object,
        its value and the parameter to set."""
        cfg, nid = self.config, self.config.node_id
        if cfg.supported_modes_index:
            modes = self._read_object('supported_modes')
            if modes is None:  # an optional object in CiA 402: nothing to check against
                logger.info('node %d has no %s: cyclic synchronous torque is not checked', nid,
                            self._object_name('supported_modes'))
            elif not int(modes) & SUPPORTED_CST:
                raise _TorqueSetupError(
                    f'{self._drive_name()} does not support cyclic synchronous torque: '
                    f"{self._object_name('supported_modes')} = 0x{int(modes):08X} lacks bit 9 "
                    f'(CST); set drive.command_mode: voltage')
        rated = cfg.rated_torque
        if not rated:
            raw = self._read_object('rated_torque')  # an index is there (check_fields)
            if not raw:
                name = self._object_name('rated_torque')
                what = f'has no {name}' if raw is None else f'reports {name} = {raw}'
                raise _TorqueSetupError(
                    f'{self._drive_name()} {what}: the target torque is per mille of it; set '
                    f"drive.rated_torque (N m, from the motor's data sheet)")
            rated = raw / 1000.0  # mN m
        limit = None  # per mille
        if cfg.max_torque:
            limit = cfg.max_torque
            # the drive enforces it too, so what a frame commands is what it applies
            if cfg.max_torque_index and not self._write_object('max_torque', limit):
                logger.info('node %d has no %s: drive.max_torque limits the commands only',
                            nid, self._object_name('max_torque'))
        elif cfg.max_torque_index:
            limit = self._read_object('max_torque')  # None: no limit of the drive's own
            if limit == 0:
                raise _TorqueSetupError(
                    f"{self._drive_name()} reports {self._object_name('max_torque')} = 0: it would "
                    f'apply no torque; set drive.max_torque (per mille of the rated torque)')
        amps, scaling = cfg.current_amps_per_count, 'drive.current_amps_per_count'
        if cfg.rated_current:
            amps, scaling = cfg.rated_current / 1000.0, 'drive.rated_current'
        elif cfg.rated_current_index:
            raw = self._read_object('rated_current')
            if raw == 0:
                raise _TorqueSetupError(
                    f"{self._drive_name()} reports {self._object_name('rated_current')} = 0: the "
                    f'current actual is per mille of it; set drive.rated_current (A), or '
                    f'drive.rated_current_index: 0 to scale by drive.current_amps_per_count')
            if raw is not None:
                amps, scaling = raw / 1e6, self._object_name('rated_current')  # mA, per mille
        if not self._write_object('mode', MODE_CST):
            raise _TorqueSetupError(f"{self._drive_name()} has no {self._object_name('mode')}: "
                                    f'set drive.mode_index, or drive.command_mode: voltage')
        # a drive takes the new mode in its own time: 0x6061 says when it is in effect
        deadline = time.monotonic() + cfg.state_timeout
        while True:
            shown = self._read_object('mode_display')
            if shown == MODE_CST:
                break
            if shown is None or time.monotonic() >= deadline:
                display = self._object_name('mode_display')
                raise _TorqueSetupError(
                    f'{self._drive_name()} has no {display}: set drive.mode_display_index'
                    if shown is None else
                    f'{self._drive_name()} did not confirm cyclic synchronous torque within '
                    f'{cfg.state_timeout:g} s (drive.state_timeout): {display} = {shown} '
                    f"after {self._object_name('mode')} = {MODE_CST}")
            time.sleep(0.01)
        with self._lock:
            self._rated_torque = rated
            self._command_scale = 1000.0 / rated
            self._max_torque_permille = limit
            self._max_torque = None if limit is None else limit * rated / 1000.0
            self._amps_per_count, self._current_scaling = amps, scaling
