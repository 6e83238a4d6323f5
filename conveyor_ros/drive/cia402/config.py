"""CiA 402 drive settings: node ids, heartbeat timing, PDO objects and their scaling, and where
this package's EDS is. Shared by the master and the emulated drive. No ROS imports."""
from __future__ import annotations

import dataclasses
import pathlib
import sys

from canopen import objectdictionary as od

from conveyor_ros.backend import BackendError
from conveyor_ros.config import ParameterError
from conveyor_ros.drive.protocol import DriveConfig, param

#: configurable object data types -> canopen data type codes
DATA_TYPES = {
    'INTEGER8': od.INTEGER8, 'INTEGER16': od.INTEGER16, 'INTEGER32': od.INTEGER32,
    'UNSIGNED8': od.UNSIGNED8, 'UNSIGNED16': od.UNSIGNED16, 'UNSIGNED32': od.UNSIGNED32,
    'REAL32': od.REAL32,
}


EDS_NAME = 'cia402_drive.eds'
#: what the command RPDO carries (drive.command_mode)
COMMAND_MODES = ('voltage', 'torque')
PACKAGE = 'conveyor_ros'


class EdsError(BackendError, ValueError):
    """The EDS cannot be found or used: a configuration error (one line, names drive.eds_file)."""


def eds_candidates() -> list[pathlib.Path]:
    """Where this package's EDS may be, in order: the source tree this module runs from, the
    package's share folder in the ament index (a colcon install), and ``sys.prefix/share``
    (a pip install with data files)."""
    here = pathlib.Path(__file__).resolve()
    out = [here.parents[3] / 'config' / EDS_NAME]  # <root>/conveyor_ros/drive/cia402/config.py
    try:  # imported here: the drive layer must work without ROS
        from ament_index_python.packages import get_package_share_directory
        out.append(pathlib.Path(get_package_share_directory(PACKAGE)) / 'config' / EDS_NAME)
    except Exception:  # noqa: BLE001 - no ament, no AMENT_PREFIX_PATH, package not indexed
        pass
    out.append(pathlib.Path(sys.prefix) / 'share' / PACKAGE / 'config' / EDS_NAME)
    return list(dict.fromkeys(out))


def default_eds_path() -> str:
    """This package's config/cia402_drive.eds (see `eds_candidates`). Raises EdsError naming
    every path tried when none has it."""
    candidates = eds_candidates()
    for candidate in candidates:
        if candidate.is_file():
            return str(candidate)
    raise EdsError(f"parameter drive.eds_file is empty and this package's {EDS_NAME} is not "
                   f"where it should be (tried {', '.join(map(str, candidates))}): set "
                   f"drive.eds_file to the drive's EDS")


def _index(description: str, default: int):
    return param(default, description, min=0, max=0xFFFF)


def _subindex(description: str):
    return param(0, description, min=0, max=0xFF)


def _type(description: str, default: str):
    return param(default, description, choices=list(DATA_TYPES))


@dataclasses.dataclass(frozen=True)
class Cia402Config(DriveConfig):
    """A CiA 402 drive: node ids, heartbeat timing, PDO objects and their scaling."""

    node_id: int = param(1, 'CANopen node id of the drive', min=1, max=127)
    master_node_id: int = param(127, 'Node id this master produces its heartbeat with '
                                '(COB-ID 0x700 + id); the drive consumes it', min=1, max=127)
    eds_file: str = param('', 'EDS of the drive; empty: config/cia402_drive.eds of this package '
                          '(the source tree, else the share folder of the colcon install)')
    master_heartbeat_period: float = param(0.05, 'Period of the master heartbeat', unit='s',
                                           min=0.005, max=10.0)
    drive_heartbeat_period: float = param(0.05, 'Heartbeat period set in the drive (0x1017)',
                                          unit='s', min=0.005, max=10.0)
    drive_heartbeat_timeout: float = param(0.25, 'The drive is lost when its heartbeat is '
                                           'silent this long', unit='s', min=0.01, max=60.0)
    master_heartbeat_timeout: float = param(0.25, 'Set in the drive (0x1016:01): it faults and '
                                            'stops when the master heartbeat is silent this long',
                                            unit='s', min=0.01, max=60.0)
    sdo_timeout: float = param(0.3, 'Wait for each SDO reply (up to 3 attempts) while configuring',
                               unit='s', min=0.01, max=10.0)
    feedback_mode: str = param('sync', 'How the drive sends feedback: sync = the command RPDO '
                               'and the feedback TPDOs are synchronous, the master sends SYNC '
                               'once per control period right after the command; event = the '
                               'TPDOs go on the event timer tpdo_period (drives without SYNC)',
                               choices=['sync', 'event'])
    sync_cob_id: int = param(0x080, 'COB-ID of the SYNC frame (set in the drive, 0x1005)',
                             min=1, max=0x7FF)
    tpdo1_sync_every: int = param(1, 'Sync mode: TPDO1 (position + velocity) is sent after '
                                  'every N-th SYNC (transmission type N)', min=1, max=240)
    tpdo2_sync_every: int = param(2, 'Sync mode: TPDO2 (statusword + current) is sent after '
                                  'every N-th SYNC (transmission type N)', min=1, max=240)
    sync_timeout: float = param(0.1, 'Sync mode: the emulated drive faults (sync loss, 0 V, '
                                'EMCY) when SYNC is silent this long while enabled; a real '
                                "drive's own setting is in its manual; 0 = off", unit='s',
                                min=0.0, max=60.0)
    current_loop_bandwidth: float = param(100.0, 'Torque mode (CST): bandwidth of the '
                                          "emulated drive's current loop, which turns "
                                          'the target torque into the armature voltage; '
                                          "a real drive's is in its tuning", unit='Hz',
                                          min=1.0, max=1000.0)
    tpdo_period: float = param(0.005, 'Event mode: event timer of the feedback TPDOs', unit='s',
                               min=0.001, max=1.0)
    command_timeout: float = param(0.1, 'RPDO deadline set in the drive (0x1400:05): it faults '
                                   'when no command arrives this long while enabled; 0 = off',
                                   unit='s', min=0.0, max=60.0)
    voltage_index: int = _index('Object the voltage command is written to (vendor specific '
                                'for brushed DC drives)', 0x2000)
    voltage_subindex: int = _subindex('Subindex of the voltage command object')
    voltage_data_type: str = _type('Data type of the voltage command object', 'INTEGER16')
    voltage_counts_per_volt: float = param(1000.0, 'Voltage command counts per volt (e.g. '
                                           '32767 / bus voltage for a fraction-of-bus command)',
                                           unit='1/V', min=1e-9, max=1e9)
    position_index: int = _index('Position feedback object', 0x6064)
    position_subindex: int = _subindex('Subindex of the position object')
    position_data_type: str = _type('Data type of the position object', 'INTEGER32')
    position_counts_per_rev: float = param(16384.0, 'Position counts per motor revolution',
                                           unit='1/rev', min=1e-9, max=1e12)
    velocity_index: int = _index('Velocity feedback object', 0x606C)
    velocity_subindex: int = _subindex('Subindex of the velocity object')
    velocity_data_type: str = _type('Data type of the velocity object', 'INTEGER32')
    velocity_counts_per_rev: float = param(16384.0, 'Velocity counts per motor revolution per '
                                           'velocity_time_unit', unit='1/rev', min=1e-9, max=1e12)
    velocity_time_unit: float = param(1.0, 'Time unit of the velocity object (1 for counts/s, '
                                      '60 for counts/min)', unit='s', min=1e-6, max=3600.0)
    current_index: int = _index('Armature current feedback object', 0x6078)
    current_subindex: int = _subindex('Subindex of the current object')
    current_data_type: str = _type('Data type of the current object', 'INTEGER16')
    current_amps_per_count: float = param(0.01, 'Current per count (0x6078 is per mille of the '
                                          'rated current: rated current / 1000)', unit='A',
                                          min=1e-12, max=1e6)
    load_index: int = _index('Load position sensor object mapped in TPDO3; 0 = no sensor, '
                             'load position is estimated as motor_radius * motor_angle', 0)
    load_subindex: int = _subindex('Subindex of the load position object')
    load_data_type: str = _type('Data type of the load position object', 'INTEGER32')
    load_metres_per_count: float = param(1e-6, 'Load position per count', unit='m', min=1e-15,
                                         max=1e6)
    # torque mode (cyclic synchronous torque, CiA 402 mode 10): the objects and their scaling
    command_mode: str = param('voltage', 'What the command RPDO carries: voltage = the voltage '
                              'command object (voltage_index) in the drive\'s power-up mode; '
                              'torque = cyclic synchronous torque (CiA 402 mode 10): the master '
                              'sets mode_index to 10 and maps target_torque_index, in per mille '
                              'of the rated torque, and the mode display and torque actual '
                              'into the statusword\'s TPDOs', choices=list(COMMAND_MODES))
    target_torque_index: int = _index('Torque mode: target torque object (CiA 402 0x6071, per '
                                      'mille of the rated torque), mapped in the command RPDO',
                                      0x6071)
    target_torque_subindex: int = _subindex('Subindex of the target torque object')
    target_torque_data_type: str = _type('Data type of the target torque object', 'INTEGER16')
    torque_index: int = _index('Torque mode: torque actual object (CiA 402 0x6077, per mille of '
                               'the rated torque), mapped beside the current; 0 = not mapped, '
                               'motor_torque is torque_constant * current', 0x6077)
    torque_subindex: int = _subindex('Subindex of the torque actual object')
    torque_data_type: str = _type('Data type of the torque actual object', 'INTEGER16')
    mode_index: int = _index('Torque mode: modes of operation object (CiA 402 0x6060), written '
                             'with 10 (CST) at configure', 0x6060)
    mode_subindex: int = _subindex('Subindex of the modes of operation object')
    mode_data_type: str = _type('Data type of the modes of operation object', 'INTEGER8')
    mode_display_index: int = _index('Torque mode: modes of operation display object (CiA 402 '
                                     '0x6061), mapped beside the statusword: enabling waits for '
                                     '10, any other value while enabled is a fault', 0x6061)
    mode_display_subindex: int = _subindex('Subindex of the modes of operation display object')
    mode_display_data_type: str = _type('Data type of the modes of operation display object',
                                        'INTEGER8')
    supported_modes_index: int = _index('Torque mode: supported drive modes object (CiA 402 '
                                        '0x6502), read at configure: bit 9 must be set (CST); '
                                        '0 or a drive without it = not checked', 0x6502)
    supported_modes_subindex: int = _subindex('Subindex of the supported drive modes object')
    supported_modes_data_type: str = _type('Data type of the supported drive modes object',
                                           'UNSIGNED32')
    rated_torque_index: int = _index('Torque mode: motor rated torque object (CiA 402 0x6076, '
                                     'mN m), read at configure when rated_torque is 0', 0x6076)
    rated_torque_subindex: int = _subindex('Subindex of the motor rated torque object')
    rated_torque_data_type: str = _type('Data type of the motor rated torque object',
                                        'UNSIGNED32')
    rated_torque: float = param(0.0, 'Torque mode: the rated torque the target torque and torque '
                                'actual are per mille of (torque per count = rated_torque / '
                                '1000); 0 = read rated_torque_index from the drive', unit='N m',
                                min=0.0, max=1e6)
    max_torque_index: int = _index('Torque mode: max torque object (CiA 402 0x6072, per mille '
                                   'of the rated torque): read at configure, or written with '
                                   'max_torque; 0 = the drive has none', 0x6072)
    max_torque_subindex: int = _subindex('Subindex of the max torque object')
    max_torque_data_type: str = _type('Data type of the max torque object', 'UNSIGNED16')
    max_torque: int = param(0, 'Torque mode: the largest target torque, in per mille of the '
                            'rated torque, written to max_torque_index at configure (the master '
                            'limits its commands to it too); 0 = the drive\'s own, read from '
                            'max_torque_index (none without the object)', min=0, max=65535)
    rated_current_index: int = _index('Torque mode: motor rated current object (CiA 402 0x6075, '
                                      'mA) the current actual is per mille of, read at configure '
                                      'when rated_current is 0; 0 or a drive without it = '
                                      'current_amps_per_count scales the current', 0x6075)
    rated_current_subindex: int = _subindex('Subindex of the motor rated current object')
    rated_current_data_type: str = _type('Data type of the motor rated current object',
                                         'UNSIGNED32')
    rated_current: float = param(0.0, 'Torque mode: the rated current the current actual is per '
                                 'mille of (current per count = rated_current / 1000, in place '
                                 'of current_amps_per_count); 0 = read rated_current_index from '
                                 'the drive', unit='A', min=0.0, max=1e6)

    def check_fields(self) -> None:
        if self.master_node_id == self.node_id:
            raise ParameterError('master_node_id', self.master_node_id,
                                 f'a node id other than node_id ({self.node_id})')
        if self.drive_heartbeat_timeout <= self.drive_heartbeat_period:
            raise ParameterError('drive_heartbeat_timeout', self.drive_heartbeat_timeout,
                                 f'more than drive_heartbeat_period '
                                 f'({self.drive_heartbeat_period})')
        if self.master_heartbeat_timeout <= self.master_heartbeat_period:
            raise ParameterError('master_heartbeat_timeout', self.master_heartbeat_timeout,
                                 f'more than master_heartbeat_period '
                                 f'({self.master_heartbeat_period})')
        required = ('voltage',) if self.command_mode == 'voltage' else (
            'target_torque', 'mode', 'mode_display')
        for name in required + ('position', 'velocity', 'current'):
            if getattr(self, f'{name}_index') == 0:
                raise ParameterError(f'{name}_index', 0, 'an object index in [1, 0xFFFF]')
        if self.command_mode == 'torque' and not self.rated_torque and not self.rated_torque_index:
            # the torque scaling is per mille of the rated torque: it must come from somewhere
            raise ParameterError('rated_torque', self.rated_torque,
                                 'more than 0 where rated_torque_index is 0 (no object to read '
                                 'it from)')

    @property
    def eds(self) -> str:
        return self.eds_file or default_eds_path()

    def objects(self) -> dict[str, tuple[int, int, str]]:
        """name -> (index, subindex, data type) of every configurable object in use (in the
        command mode's PDOs, or read or written over SDO at configure)."""
        if self.command_mode == 'voltage':
            names = ['voltage', 'position', 'velocity', 'current']
        else:
            names = ['target_torque', 'position', 'velocity', 'current', 'mode', 'mode_display']
            # the optional ones only where they are in use: an object the drive lacks must not
            # make the EDS check fail
            names += [name for name, used in (
                ('torque', True), ('supported_modes', True), ('max_torque', True),
                ('rated_torque', not self.rated_torque),
                ('rated_current', not self.rated_current)) if used and getattr(self, f'{name}_index')]
        out = {name: (getattr(self, f'{name}_index'), getattr(self, f'{name}_subindex'),
                      getattr(self, f'{name}_data_type'))
               for name in names}
        if self.load_index:
            out['load'] = (self.load_index, self.load_subindex, self.load_data_type)
        return out
