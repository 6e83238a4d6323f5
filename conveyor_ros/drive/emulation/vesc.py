"""An emulated VESC on a CAN bus, driving a simulated plant. It uses the VESC config and frame
modules, never the master. No ROS imports.
"""
from __future__ import annotations

import logging
import math
import struct
import time

import can

from conveyor_ros.drive.bus import BusConfig
from conveyor_ros.drive.emulation.base import DriveEmulator
from conveyor_ros.drive.vesc.config import VescConfig
from conveyor_ros.drive.vesc.frames import (
    Packet,
    can_id,
    decode_int32_command,
    encode_scalar,
    encode_status,
    encode_status_4,
    encode_status_5,
)
from conveyor_ros.plant.armature import ArmatureModel, CurrentLoop

logger = logging.getLogger(__name__)


class VescEmulator(DriveEmulator):
    """A VESC: SET_DUTY / SET_CURRENT / SET_CURRENT_BRAKE in, STATUS / STATUS_4 / STATUS_5 out,
    each at its own period as the config sets them (the firmware's two CAN status rates), and
    its own command timeout (app config ``timeout_msec``) that releases the motor.

    SET_CURRENT as a VESC takes it: a non-zero current is held by a `CurrentLoop` in the power
    stage (tuned on the plant's R and L, bandwidth ``config.current_loop_bandwidth``, voltage
    limit the supply times the VESC's maximum duty 0.95), which turns it into the armature
    voltage; exactly 0 releases the motor (no voltage), as SET_CURRENT_BRAKE also applies none
    here. A released motor (and one the timeout released) coasts: its bridge is off, so its
    current falls through the switches' diodes against the supply and then stays at 0, the
    terminals at the back-emf (0 V at them would be a short, a brake). STATUS reports the
    plant's armature current and the duty the power stage applies.

    ``status_period``, if given, sends every status frame at that period instead."""

    #: the VESC's own l_max_duty: neither SET_DUTY nor the current loop gets more
    MAX_DUTY = 0.95

    def __init__(self, plant, bus_config: BusConfig, config: VescConfig | None = None,
                 bus_voltage: float = 24.0, command_timeout: float = 0.5,
                 status_period: float | None = None):
        self.config = config = config or VescConfig()
        super().__init__(plant, bus_config,
                         [{'can_id': config.controller_id, 'can_mask': 0xFF, 'extended': True}],
                         'vesc')
        self.bus_voltage = bus_voltage  # V, input voltage reported in STATUS_5
        self.command_timeout = command_timeout  # s
        #: status packet -> its period (s); a packet missing here is not sent
        self.status_periods: dict[int, float] = {
            packet: status_period or period for packet, period in config.status_periods().items()}
        #: status packets held back (fault injection: one frame falls silent, the others go on)
        self.muted: set[int] = set()
        self.mode = 'released'  # 'duty', 'current', 'released', 'brake', 'timeout'
        #: the duty the power stage applies (in current mode: the current loop's voltage over
        #: the supply), as STATUS reports it
        self.duty = 0.0
        #: A, the current SET_CURRENT asks for (current mode), and the last one received
        self.target_current = 0.0
        self.last_command_current: float | None = None
        params = plant.params  # the motor the VESC is tuned for (FOC detection): R, L, K_m
        # its voltage limit follows the supply at every step (tests change bus_voltage)
        self._loop = CurrentLoop(params.resistance, params.inductance,
                                 config.current_loop_bandwidth,
                                 self.MAX_DUTY * bus_voltage if bus_voltage > 0 else 1.0)
        self._torque_constant = params.torque_constant
        self._armature = ArmatureModel(params.resistance, params.inductance,
                                       params.back_emf_constant)
        self._last_command = None
        self._last_status: dict[int, float] = {}  # packet -> plant time it was last sent
        self.last_command_packet: Packet | None = None

    def _handle(self, msg: can.Message, stamp: float | None = None) -> bool:
        cid = self.config.controller_id
        if not msg.is_extended_id or msg.is_error_frame or (msg.arbitration_id & 0xFF) != cid:
            return False
        packet = msg.arbitration_id >> 8
        data = bytes(msg.data)
        if packet not in (Packet.SET_DUTY, Packet.SET_CURRENT, Packet.SET_CURRENT_BRAKE):
            return False
        if len(data) < 4:
            self._note_malformed('command length', f'packet {packet} with {len(data)} bytes')
            return False
        with self._lock:
            self._last_command = time.monotonic() if stamp is None else stamp
            self.last_command_packet = Packet(packet)
            if packet == Packet.SET_DUTY:
                duty = decode_int32_command(data, 1e5)
                self.duty = max(-self.MAX_DUTY, min(self.MAX_DUTY, duty))
                self.mode = 'duty'
                self._record_command(self.duty * self.bus_voltage)
            elif packet == Packet.SET_CURRENT:
                amps = decode_int32_command(data, 1e3)
                self.last_command_current = amps
                if amps == 0.0:  # releases the motor: no voltage, not a loop holding 0 A
                    self.duty, self.mode, self.target_current = 0.0, 'released', 0.0
                    self._record_command(0.0)
                else:
                    if self.mode != 'current':
                        self._loop.reset()  # the loop starts from a released motor
                    self.mode, self.target_current = 'current', amps
                    self._record_torque_command(self._torque_constant * amps)
            else:  # brake: no voltage here
                self.duty, self.mode, self.target_current = 0.0, 'brake', 0.0
                self._record_command(0.0)
        return True

    def state_name(self) -> str:
        return self.mode

    def _voltage(self) -> float:
        # current mode: duty is what the loop applied in the last step
        return self.duty * self.bus_voltage if self.mode in ('duty', 'current') else 0.0

    def _terminal_voltage(self, volts: float, duration: float) -> float:
        """Released: the voltage that takes the armature current to 0 over the step, within
        the supply (the diodes clamp the terminals there while the current flows), else the
        power stage's."""
        if self.mode not in ('released', 'timeout'):
            return volts
        plant, supply = self.plant, max(self.bus_voltage, 0.0)
        free = self._armature.voltage_between(plant.armature_current, 0.0, plant.motor_velocity,
                                               duration)
        return min(max(free, -supply), supply)

    def _power_stage(self, duration: float) -> float:
        """Current mode: the current loop's voltage over the next ``duration`` s for the
        target current, from the armature current the plant has now."""
        if self.mode != 'current':
            return self._voltage()
        supply = self.bus_voltage
        if not supply > 0.0:  # no supply, no voltage (CurrentLoop needs a positive limit)
            self.duty = 0.0
            return 0.0
        self._loop.voltage_limit = self.MAX_DUTY * supply
        volts = self._loop.update(self.target_current, self.plant.armature_current, duration)
        self.duty = volts / supply
        return volts

    def _supervise(self, now: float) -> None:
        if self.mode in ('duty', 'current') and self.command_timeout \
                and self._last_command is not None \
                and now - self._last_command > self.command_timeout:
            silent = now - self._last_command
            logger.warning('emulated VESC: no command for %.3f s (timeout %g s), releasing the '
                           'motor', silent, self.command_timeout)
            self._note_fault('command timeout', now, silent, self.command_timeout)
            self.mode, self.duty, self.target_current = 'timeout', 0.0, 0.0

    def _due(self, sim_time: float) -> list[int]:
        """The status packets whose period has passed since they were last sent (each on its
        own schedule, as the firmware's two status threads)."""
        due = []
        for packet, period in self.status_periods.items():
            last = self._last_status.get(packet)
            if last is None or sim_time - last >= period - 1e-9:
                due.append(packet)
        return due

    def _send_status(self, sim_time: float) -> None:
        due = self._due(sim_time)
        if not due:
            return
        cfg, plant = self.config, self.plant
        cid = cfg.controller_id
        for packet in due:
            self._last_status[packet] = sim_time
            if packet in self.muted:
                continue
            if packet == Packet.STATUS:
                payload = encode_status(cfg.motor_velocity_to_erpm(plant.motor_velocity),
                                        plant.armature_current,
                                        self._voltage() / self.bus_voltage)
            elif packet == Packet.STATUS_4:
                rotor_deg = math.degrees(plant.motor_angle * cfg.gear_ratio) % 360.0
                payload = encode_status_4(30.0, 30.0, plant.armature_current * abs(self.duty),
                                          rotor_deg)
            else:
                payload = encode_status_5(cfg.motor_angle_to_tacho(plant.motor_angle),
                                          self.bus_voltage)
            self._send(can.Message(arbitration_id=can_id(packet, cid), is_extended_id=True,
                                   data=payload))
        # the load sensor is another device; it sends with the fast status frames here
        if cfg.load_can_id and Packet.STATUS in due:
            payload = bytearray(8)
            value = encode_scalar(plant.load_position / cfg.load_metres_per_count,
                                  cfg.load_data_type, cfg.load_byte_order)
            payload[cfg.load_byte_offset:cfg.load_byte_offset + len(value)] = value
            self._send(can.Message(arbitration_id=cfg.load_can_id,
                                   is_extended_id=cfg.load_extended_id, data=bytes(payload)))

    def garbage_frame(self) -> can.Message:
        # STATUS claiming 3000 % duty
        return can.Message(arbitration_id=can_id(Packet.STATUS, self.config.controller_id),
                           is_extended_id=True, data=struct.pack('>ihh', 0, 0, 30000))

    def wrong_length_frame(self) -> can.Message:
        return can.Message(arbitration_id=can_id(Packet.STATUS, self.config.controller_id),
                           is_extended_id=True, data=bytes(3))

    def unknown_id_frame(self) -> can.Message:
        # STATUS_2 (amp hours): this master does not use it
        return can.Message(arbitration_id=can_id(14, self.config.controller_id),
                           is_extended_id=True, data=bytes(8))
