"""VESC settings: controller id, motor scaling, command mode (duty or current) and its limits,
status timing per frame, optional load sensor. Shared by the master and the emulated VESC. No
ROS imports."""
from __future__ import annotations

import dataclasses
import math

import can

from conveyor_ros.config import ParameterError
from conveyor_ros.drive.protocol import DriveConfig, param
from conveyor_ros.drive.vesc.frames import SCALAR_TYPES, Packet, scalar_size


@dataclasses.dataclass(frozen=True)
class VescConfig(DriveConfig):
    """A VESC: controller id, motor scaling, command mode and limits, status timing, optional
    load sensor."""

    controller_id: int = param(1, 'VESC controller id (App settings > General)', min=0, max=254)
    pole_pairs: int = param(1, 'Motor pole pairs (ERPM = RPM * pole pairs; 1 for a brushed DC '
                            'motor)', min=1, max=100)
    gear_ratio: float = param(1.0, 'VESC rotor revolutions per motor_angle revolution',
                              min=1e-6, max=1e6)
    tacho_counts_per_erev: int = param(6, 'Tachometer counts per electrical revolution (6 on a '
                                       'stock VESC)', min=1, max=1_000_000)
    angle_source: str = param('tachometer', 'motor_angle from the STATUS_5 tachometer, or '
                              'unwrapped from the STATUS_4 PID position (needs an encoder, '
                              'finer)', choices=['tachometer', 'pid_pos'])
    command_mode: str = param('duty', 'What the command frame carries: duty (SET_DUTY, a '
                              'voltage: duty = voltage / bus voltage) or current (SET_CURRENT, '
                              'a torque: current = torque / torque_constant, held by the '
                              "VESC's current controller)", choices=['duty', 'current'])
    max_current: float = param(10.0, 'Current mode: largest current commanded, either sign: '
                               "the VESC's motor current limit (VESC Tool, Motor Settings > "
                               'General > Current: the smaller of Motor Current Max and the '
                               'magnitude of Motor Current Max Brake); the torque is clamped '
                               'to max_current * torque_constant', unit='A', min=0.001,
                               max=500.0)
    current_loop_bandwidth: float = param(100.0, "Current mode: bandwidth of the emulated VESC's "
                                          'current loop, which turns the commanded current '
                                          "into the armature voltage; a real VESC's is set by "
                                          'its FOC current controller tuning', unit='Hz',
                                          min=1.0, max=1000.0)
    max_duty: float = param(0.95, 'Largest duty cycle commanded; duty = voltage / bus voltage',
                            min=0.0, max=0.95)
    min_bus_voltage: float = param(18.0, 'Fault below this VESC input voltage: the lower end '
                                   'of the plausible supply (24 V supply: 18 V); a reading '
                                   'outside [min_bus_voltage, max_bus_voltage] is a fault and is '
                                   'never used for the duty', unit='V', min=0.0, max=200.0)
    max_bus_voltage: float = param(30.0, 'Fault above this VESC input voltage: the upper end of '
                                   'the plausible supply (24 V supply: 30 V)', unit='V',
                                   min=0.0, max=200.0)
    max_bus_voltage_rate: float = param(200.0, 'Largest plausible change of the input voltage '
                                        'between two STATUS_5 frames, per second of their '
                                        'spacing (at least status5_period; plus 0.1 V, one '
                                        'count): a faster jump is a fault. 200 V/s allows 2 V '
                                        'per 10 ms frame; raise it for a supply that sags harder '
                                        'under load', unit='V/s', min=0.0, max=1e6)
    # The VESC sends each status message at one of two rates (VESC Tool: CAN Status Rate 1 and
    # 2, each with its ticked messages; vedderb/bldc comm_can.c, can_status_rate_1/_2 and
    # can_status_msgs_r1/_r2): one period per frame, at most two different ones.
    status_period: float = param(0.01, 'Period of the VESC STATUS frame (ERPM, motor current, '
                                 'duty: velocity and current feedback), the fast status rate '
                                 '(VESC: CAN Status Rate 1)', unit='s', min=0.001, max=1.0)
    status4_period: float = param(0.01, 'Period of the VESC STATUS_4 frame (temperatures, input '
                                  'current, PID position: motor_angle with angle_source '
                                  'pid_pos); equal to status_period or the second VESC status '
                                  'rate; 0: the VESC does not send it (tachometer only)',
                                  unit='s', min=0.0, max=1.0)
    status5_period: float = param(0.01, 'Period of the VESC STATUS_5 frame (tachometer: '
                                  'motor_angle with angle_source tachometer; input voltage: '
                                  'the duty); equal to status_period or the second VESC status '
                                  'rate', unit='s', min=0.001, max=1.0)
    quick_stop_brake_current: float = param(5.0, 'Brake current of a quick stop', unit='A',
                                            min=0.0, max=500.0)
    load_can_id: int = param(0, 'CAN id of a load position sensor frame; 0 = no sensor, load '
                             'position is estimated as motor_radius * motor_angle',
                             min=0, max=0x1FFFFFFF)
    load_extended_id: bool = param(False, 'The load sensor frame uses a 29-bit id')
    load_byte_offset: int = param(0, 'Byte offset of the load position in its frame', min=0,
                                  max=7)
    load_data_type: str = param('int32', 'Type of the load position value',
                                choices=list(SCALAR_TYPES))
    load_byte_order: str = param('big', 'Byte order of the load position value',
                                 choices=['big', 'little'])
    load_metres_per_count: float = param(1e-6, 'Load position per count', unit='m', min=1e-15,
                                         max=1e6)

    def check_fields(self) -> None:
        if 0.0 < self.status4_period < 0.001:
            raise ParameterError('status4_period', self.status4_period,
                                 '0 (not sent) or in [0.001, 1] s')
        if not self.status4_period and self.angle_source == 'pid_pos':
            raise ParameterError('status4_period', self.status4_period,
                                 'more than 0: angle_source pid_pos reads STATUS_4')
        rates = {self.status_period}
        for name in ('status4_period', 'status5_period'):
            period = getattr(self, name)
            if period and period not in rates:
                if len(rates) == 2:
                    raise ParameterError(name, period, 'one of the two VESC status rates ('
                                         + ', '.join(f'{p:g} s' for p in sorted(rates))
                                         + '): the VESC has CAN Status Rate 1 and 2 only')
                rates.add(period)
        if self.command_mode == 'current' and not self.torque_constant > 0.0:
            raise ParameterError('torque_constant', self.torque_constant,
                                 'more than 0 with command_mode current (current = torque / '
                                 'torque_constant)')
        if self.max_bus_voltage <= self.min_bus_voltage:
            raise ParameterError('max_bus_voltage', self.max_bus_voltage,
                                 f'more than min_bus_voltage ({self.min_bus_voltage})')
        if self.load_can_id:
            if not self.load_extended_id and self.load_can_id > 0x7FF:
                raise ParameterError('load_can_id', self.load_can_id,
                                     'at most 0x7FF, or load_extended_id true')
            if self.load_byte_offset + scalar_size(self.load_data_type) > 8:
                raise ParameterError('load_byte_offset', self.load_byte_offset,
                                     f'room for a {self.load_data_type} in 8 bytes')

    # scaling shared by the protocol and the emulator
    def erpm_to_motor_velocity(self, erpm: float) -> float:
        return erpm / self.pole_pairs * 2.0 * math.pi / 60.0 / self.gear_ratio

    def motor_velocity_to_erpm(self, motor_velocity: float) -> float:
        return motor_velocity * self.gear_ratio * 60.0 / (2.0 * math.pi) * self.pole_pairs

    def tacho_to_motor_angle(self, tacho: float) -> float:
        return tacho / (self.tacho_counts_per_erev * self.pole_pairs) * 2.0 * math.pi \
            / self.gear_ratio

    def motor_angle_to_tacho(self, motor_angle: float) -> int:
        return round(motor_angle * self.gear_ratio / (2.0 * math.pi) * self.pole_pairs
                     * self.tacho_counts_per_erev)

    def status_periods(self) -> dict[int, float]:
        """STATUS packet -> its period (s), for the frames the VESC is set to send."""
        periods = {Packet.STATUS: self.status_period, Packet.STATUS_4: self.status4_period,
                   Packet.STATUS_5: self.status5_period}
        return {packet: period for packet, period in periods.items() if period}

    @property
    def angle_packet(self) -> int:
        """The status frame carrying motor_angle."""
        return Packet.STATUS_4 if self.angle_source == 'pid_pos' else Packet.STATUS_5

    def load_frame_matches(self, msg: can.Message) -> bool:
        return bool(self.load_can_id) and msg.arbitration_id == self.load_can_id \
            and msg.is_extended_id == self.load_extended_id
