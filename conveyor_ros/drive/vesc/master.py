"""The VESC CAN protocol (vedderb/bldc ``comm/comm_can.c``), master side, on a `DriveBus`; the
frames are in `conveyor_ros.drive.vesc.frames`.

The VESC stops the motor by itself when no command arrives within its app timeout, so the node
must send a command every period (the backend's `update` does): the resent command is the
watchdog.

Two command modes (`VescConfig.command_mode`): ``duty`` takes a voltage (`command_voltage`,
SET_DUTY, duty = V / V_bus); ``current`` takes a torque (`command_torque`, SET_CURRENT with
i = torque / torque_constant within +-max_current: the VESC's current controller holds i, so the
motor gives K_m i). SET_CURRENT 0 releases the motor (no voltage at all): it is both the
disabled command and the zero command of current mode.

The bus voltage decides the duty, so a wrong STATUS_5 (a faulty reading, or another node sending
with this controller id) would change the voltage the motor gets: 6.5 V reported on a 24 V bus
would turn a 6 V command into 22 V. A reading is used only while it is plausible: inside
[min_bus_voltage, max_bus_voltage] and within max_bus_voltage_rate of the previous one. Anything
else is a fault (0 V, motor released, before the reading can reach a duty frame) that stays
until `recover` sees plausible readings again. The voltage reported as applied is duty times the
plausible bus voltage. In current mode the bus voltage scales nothing, but the same supervision
stays a fault: a VESC on a sagging or implausible supply cannot deliver the current asked for.

Status frames come each at its own period (`VescConfig.status_periods`; the VESC has two
status rates): `feedback` is as old as the older of STATUS and the angle frame, which the backend
supervises; any other frame the VESC is set to send (STATUS_5 with the bus voltage when the angle
comes from STATUS_4, STATUS_4 otherwise) is overdue after max(stale_periods of its own periods,
stale_min_time), a fault in `faults`.

Scaling to the paper's motor_angle / motor_velocity: ERPM = rotor RPM * pole pairs;
rotor turns = motor turns * gear_ratio; the tachometer counts ``tacho_counts_per_erev`` steps per
electrical revolution (6 on a stock VESC). No ROS imports.
"""
from __future__ import annotations

import logging
import math
import threading
import time

import can

from conveyor_ros.backend import BackendError, DriveNotFound
from conveyor_ros.drive.protocol import DriveFeedback, DriveProtocol
from conveyor_ros.drive.vesc.config import VescConfig
from conveyor_ros.drive.vesc.frames import (
    Packet,
    can_id,
    decode_scalar,
    decode_status,
    decode_status_4,
    decode_status_5,
    encode_current,
    encode_duty,
    scalar_size,
)

logger = logging.getLogger(__name__)

#: status packet -> the VescConfig field with its period
_PERIOD_SETTING = {Packet.STATUS: 'status_period', Packet.STATUS_4: 'status4_period',
                   Packet.STATUS_5: 'status5_period'}


class VescProtocol(DriveProtocol):
    """Master side of a VESC."""

    name = 'vesc'
    config: VescConfig

    def __init__(self, config: VescConfig):
        super().__init__(config)
        self._lock = threading.Lock()
        self._got = threading.Condition(self._lock)
        self._erpm = None
        self._current = 0.0
        self._duty = 0.0
        self._status_time = None
        self._tacho = None
        self._v_in = None  # V, the last plausible input voltage: what the duty is computed with
        self._v_in_reported = None  # V, the last one reported, plausible or not
        self._v_in_reported_time = None
        self._v_in_latest_ok = False  # the last reading was plausible
        self._v_in_problem = ''  # the first implausible reading since connect/recover: a fault
        self._status5_time = None
        self._status4 = None
        self._status4_time = None
        self._pid_angle = None  # unwrapped PID position, rotor rad
        self._load = None
        self._load_time = None
        # 'duty' or 'current' (enabled: the command mode), 'released' (disabled), 'brake'
        self._mode = 'released'
        self._commanded_current = 0.0  # A, what the last SET_CURRENT frame carried
        if config.command_mode == 'current':
            self.command_interface = 'torque'

    def filters(self) -> list[dict]:
        cfg = self.config
        out = [{'can_id': cfg.controller_id, 'can_mask': 0xFF, 'extended': True}]
        if cfg.load_can_id:
            out.append({'can_id': cfg.load_can_id, 'extended': cfg.load_extended_id,
                        'can_mask': 0x1FFFFFFF if cfg.load_extended_id else 0x7FF})
        return out

    def handle(self, msg: can.Message, stamp: float | None = None) -> bool:
        cfg = self.config
        if msg.is_remote_frame:
            return False
        data = bytes(msg.data)
        now = time.monotonic() if stamp is None else stamp  # when the frame was received
        if cfg.load_frame_matches(msg):
            if len(data) < cfg.load_byte_offset + scalar_size(cfg.load_data_type):
                return False
            value = decode_scalar(data, cfg.load_byte_offset, cfg.load_data_type,
                                  cfg.load_byte_order)
            if not math.isfinite(value):
                return False
            with self._lock:
                self._load, self._load_time = value * cfg.load_metres_per_count, now
            return True
        if not msg.is_extended_id or (msg.arbitration_id & 0xFF) != cfg.controller_id \
                or msg.arbitration_id >> 16:
            return False
        packet = msg.arbitration_id >> 8
        if len(data) != 8:
            return False
        if packet == Packet.STATUS:
            erpm, current, duty = decode_status(data)
            if abs(duty) > 1.0:
                return False  # no VESC reports more than 100 % duty: garbage
            with self._got:
                self._erpm, self._current, self._duty, self._status_time = erpm, current, duty, now
                self._got.notify_all()
            return True
        if packet == Packet.STATUS_5:
            tacho, v_in = decode_status_5(data)
            if v_in < 0.0:
                return False
            with self._got:
                problem = self._implausible(v_in, now)
                if problem:
                    self._v_in_problem = self._v_in_problem or problem
                else:
                    self._v_in = v_in
                self._v_in_latest_ok = not problem
                self._v_in_reported, self._v_in_reported_time = v_in, now
                self._tacho, self._status5_time = tacho, now
                self._got.notify_all()
            return True
        if packet == Packet.STATUS_4:
            status4 = decode_status_4(data)
            if not -360.0 <= status4[3] <= 360.0:
                return False
            with self._got:
                rotor = math.radians(status4[3])
                if self._pid_angle is None:
                    self._pid_angle = rotor
                else:
                    # unwrap: the PID position is an angle within one turn
                    step = (rotor - self._pid_angle + math.pi) % (2.0 * math.pi) - math.pi
                    self._pid_angle += step
                self._status4, self._status4_time = status4, now
                self._got.notify_all()
            return True
        return False

    def _outside_window(self, v_in: float) -> str:
        cfg = self.config
        if v_in < cfg.min_bus_voltage:
            return (f'VESC {cfg.controller_id} input voltage {v_in:.1f} V below min_bus_voltage '
                    f'{cfg.min_bus_voltage:g} V')
        if v_in > cfg.max_bus_voltage:
            return (f'VESC {cfg.controller_id} input voltage {v_in:.1f} V above max_bus_voltage '
                    f'{cfg.max_bus_voltage:g} V')
        return ''

    def _implausible(self, v_in: float, stamp: float) -> str:
        """Why the reading ``v_in`` received at ``stamp`` must not be used ('' if it may)."""
        cfg = self.config
        outside = self._outside_window(v_in)
        if outside:
            return outside
        previous, previous_time = self._v_in_reported, self._v_in_reported_time
        if previous is None:
            return ''
        # frames bunched up in a queue do not make a normal change look fast
        spacing = max(stamp - previous_time, cfg.status5_period)
        allowed = cfg.max_bus_voltage_rate * spacing + 0.1 + 1e-9  # + one count of STATUS_5
        if abs(v_in - previous) > allowed:
            return (f'VESC {cfg.controller_id} input voltage jumped from {previous:.1f} V to '
                    f'{v_in:.1f} V within {spacing * 1e3:.0f} ms (max_bus_voltage_rate '
                    f'{cfg.max_bus_voltage_rate:g} V/s): implausible, another node may be '
                    f'sending STATUS_5 with this controller id')
        return ''

    def _bus_voltage_problems(self) -> list[str]:
        """The current reading outside the window, and the first implausible one since
        connect or recover (still a fault until `recover`)."""
        with self._lock:
            reported, latched = self._v_in_reported, self._v_in_problem
        out = []
        if reported is not None:
            outside = self._outside_window(reported)
            if outside:
                out.append(outside)
        if latched and latched not in out:
            out.append(latched)
        return out

    def connect(self, bus, timeout: float) -> None:
        self.bus = bus
        cfg = self.config
        deadline = time.monotonic() + timeout
        with self._got:
            # nothing from an earlier connection counts
            self._status_time = self._status5_time = self._status4_time = None
            self._pid_angle = self._load = self._load_time = None
            self._v_in = self._v_in_reported = self._v_in_reported_time = None
            self._v_in_problem, self._v_in_latest_ok = '', False
            self._mode = 'released'
            # every frame the VESC is set to send (the slow ones too: one of them may carry
            # the bus voltage, and all are supervised from now on)
            while True:
                times = self._receive_times()
                missing = [packet for packet in cfg.status_periods() if times[packet] is None]
                if not missing:
                    break
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    names = ' / '.join(Packet(packet).name for packet in missing)
                    # none at all: nothing there (yet); some: a VESC set up to send too little
                    silent = len(missing) == len(cfg.status_periods())
                    raise (DriveNotFound if silent else BackendError)(
                        f'no VESC found: controller id {cfg.controller_id} sent no {names} '
                        f'frame on {self._where()} within {timeout:g} s; check power, wiring, '
                        f'bit rate, the controller id and that the VESC sends {names} '
                        f'(VESC Tool: App Settings > General > CAN Messages Rate 1 / 2 and '
                        f'CAN Status Rate 1 / 2)')
                self._got.wait(remaining)

    def _send(self, packet: Packet, payload: bytes) -> bool:
        return self.bus.send(can.Message(arbitration_id=can_id(packet, self.config.controller_id),
                                         is_extended_id=True, data=payload))

    @property
    def bus_voltage(self) -> float | None:
        with self._lock:
            return self._v_in

    @property
    def enabled(self) -> bool:
        return self._mode == self.config.command_mode

    def enable(self) -> None:
        v_in = self.bus_voltage
        problems = self._bus_voltage_problems()
        if v_in is None or problems:
            reason = problems[0] if problems else 'no plausible input voltage reported yet'
            raise BackendError(f'VESC {self.config.controller_id} on {self._where()}: {reason}; '
                               f'cannot enable')
        self._mode = self.config.command_mode
        if self.command_zero() is None:
            self._mode = 'released'
            raise BackendError(f'VESC {self.config.controller_id}: could not send on '
                               f'{self._where()}')

    def disable(self, wait: bool = True) -> bool:
        self._mode = 'released'
        if wait and self.bus is not None:
            return self.command_zero() is not None
        return True

    def quick_stop(self) -> None:
        self._mode = 'brake'
        if self.bus is not None:
            self.command_zero()

    def recover(self) -> tuple[bool, str]:
        with self._lock:
            if self._v_in_latest_ok:  # the bus voltage reads plausibly again
                self._v_in_problem = ''
        faults = self.faults()
        if faults:
            return False, faults[0]
        return True, f'VESC {self.config.controller_id} ok'

    def command_voltage(self, volts: float) -> float | None:
        if self.command_interface == 'torque':
            # current mode: the old 0 V paths (the backend's disabled and fault frames) send
            # the mode's zero; a voltage would need a model of the motor this layer has not
            if volts == 0.0:
                return self.command_zero()
            raise BackendError(f'VESC {self.config.controller_id}: command_mode current takes '
                               f'a torque (command_torque), not {volts!r} V')
        if self.bus is None:
            return None
        started = time.monotonic()
        mode = self._mode
        if not math.isfinite(volts):
            # clamping a NaN gives the duty limit (every comparison with it is false): release
            # in this very frame instead, then say so
            self._send_stop(mode)
            raise BackendError(f'VESC {self.config.controller_id}: voltage {volts!r} is not '
                               f'finite: released')
        v_in = self.bus_voltage
        # no duty from a bus voltage in doubt: this very frame releases the motor instead
        if mode == 'duty' and v_in and not self._bus_voltage_problems():
            limit = self.config.max_duty
            duty = max(-limit, min(limit, volts / v_in))
            duty = round(duty * 1e5) / 1e5  # what the frame can carry
            payload = encode_duty(duty)
            if self.stood_still(started):  # the VESC applies a frame at once: never an old one
                return self._send_stop(mode)
            return duty * v_in if self._send(Packet.SET_DUTY, payload) else None
        return self._send_stop(mode)

    def _send_stop(self, mode: str) -> float | None:
        """The frame of a drive not driven: the brake after a quick stop, else release."""
        if mode == 'brake':
            ok = self._send(Packet.SET_CURRENT_BRAKE,
                            encode_current(self.config.quick_stop_brake_current))
        else:
            ok = self._send(Packet.SET_CURRENT, encode_current(0.0))  # release the motor
        if ok:
            self._commanded_current = 0.0
        return 0.0 if ok else None

    def command_torque(self, newton_metres: float) -> float | None:
        """Current mode: one SET_CURRENT frame of ``newton_metres`` / torque_constant within
        +-max_current (enabled, supply plausible), else the disabled frame (release, or the
        brake after a quick stop). Returns the torque the frame commands (its current times
        torque_constant), 0 when disabled, None when it could not be sent.

        A non-finite torque raises BackendError after sending the release frame, so a
        caller's bug stops the motor in this very period instead of leaving the last current
        on until the VESC's app timeout."""
        cfg = self.config
        if self.command_interface != 'torque':
            raise BackendError(f'VESC {cfg.controller_id}: command_mode {cfg.command_mode} '
                               f'takes a voltage (command_voltage), not a torque')
        if self.bus is None:
            return None
        started = time.monotonic()
        mode = self._mode
        if not math.isfinite(newton_metres):
            self._send_stop(mode)  # release (or brake on), never a current
            raise BackendError(f'VESC {cfg.controller_id}: torque {newton_metres!r} N m is not '
                               f'finite; motor released')
        # no current while the supply is in doubt: it could not be delivered as asked
        if mode == 'current' and self.bus_voltage is not None \
                and not self._bus_voltage_problems():
            amps = newton_metres / cfg.torque_constant
            amps = max(-cfg.max_current, min(cfg.max_current, amps))
            amps = round(amps * 1e3) / 1e3  # what the frame can carry (mA)
            payload = encode_current(amps)
            if self.stood_still(started):
                return self._send_stop(mode)
            if not self._send(Packet.SET_CURRENT, payload):
                return None
            self._commanded_current = amps
            return amps * cfg.torque_constant
        return self._send_stop(mode)

    def torque_limit(self) -> float:
        """Current mode: max_current * torque_constant, the most torque a frame commands."""
        if self.command_interface != 'torque':
            return math.inf
        return self.config.max_current * self.config.torque_constant

    def faults(self) -> list[str]:
        return self._bus_voltage_problems() + self._stale_frames()

    def _receive_times(self) -> dict[int, float | None]:
        """Status packet -> receive time of its last frame (None: none since connect)."""
        return {Packet.STATUS: self._status_time, Packet.STATUS_4: self._status4_time,
                Packet.STATUS_5: self._status5_time}

    def _stale_frames(self) -> list[str]:
        """The status frames outside `feedback` (the backend supervises those) that are
        overdue, each by its own period: max(stale_periods periods, stale_min_time). STATUS_5
        carries the bus voltage the duty is computed with; STATUS_4 temperatures."""
        cfg = self.config
        now = time.monotonic()
        with self._lock:
            times = self._receive_times()
        out = []
        for packet, period in cfg.status_periods().items():
            if packet in (Packet.STATUS, cfg.angle_packet):
                continue
            name, setting = Packet(packet).name, _PERIOD_SETTING[packet]
            limit = max(cfg.stale_periods * period, cfg.stale_min_time)
            # None: not since connect, which waited for it (a protocol never connected)
            if times[packet] is not None and now - times[packet] > limit:
                out.append(f'feedback stale: no {name} from VESC {cfg.controller_id} for '
                           f'{(now - times[packet]) * 1e3:.0f} ms (limit {limit * 1e3:.0f} ms, '
                           f'{cfg.stale_periods:g} x {setting} {period * 1e3:g} ms, at least '
                           f'stale_min_time)')
        return out

    def feedback(self) -> DriveFeedback | None:
        cfg = self.config
        with self._lock:
            if self._status_time is None or self._status5_time is None:
                return None
            if cfg.angle_source == 'pid_pos':
                if self._pid_angle is None:
                    return None
                angle = self._pid_angle / cfg.gear_ratio
                angle_time = self._status4_time
            else:
                angle = cfg.tacho_to_motor_angle(self._tacho)
                angle_time = self._status5_time
            return DriveFeedback(
                # the older of the frames used: staleness of either one shows
                time=min(self._status_time, angle_time),
                motor_angle=angle,
                motor_velocity=cfg.erpm_to_motor_velocity(self._erpm),
                motor_current=self._current,
                load_position=self._load, load_time=self._load_time)

    def supply_voltage(self) -> float:
        """The input voltage of the last STATUS_5 times the largest duty (inf before one)."""
        v_in = self.bus_voltage
        return self.config.max_duty * v_in if v_in else math.inf

    def current_interval(self, period: float) -> float:
        """The current comes in STATUS (with the ERPM and the duty)."""
        return self.config.status_period

    @property
    def feedback_period(self) -> float:
        # feedback is as old as the older of its two frames: STATUS and the angle frame
        cfg = self.config
        return max(cfg.status_period, cfg.status_periods()[cfg.angle_packet])

    def diagnostics(self) -> dict:
        with self._lock:
            out = {'controller_id': self.config.controller_id, 'mode': self._mode,
                   'bus_voltage': self._v_in if self._v_in is not None else -1.0,
                   'bus_voltage_reported': (self._v_in_reported
                                            if self._v_in_reported is not None else -1.0),
                   'duty': self._duty, 'command_mode': self.config.command_mode,
                   'commanded_current': self._commanded_current}
            if self._status4 is not None:
                out['temp_fet'], out['temp_motor'], out['current_in'] = self._status4[:3]
            return out
