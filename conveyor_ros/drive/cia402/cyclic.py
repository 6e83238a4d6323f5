"""The cyclic exchange of the CiA 402 master: the command RPDO (controlword and the voltage or
target torque), in sync mode each followed by one SYNC (`command_voltage` or `command_torque`:
RPDO, then SYNC), so the SYNC rate is the control rate and the feedback of each period is
sampled at its SYNC; the keeper thread's frames while the control loop does not command; the
received frames checked and the TPDOs decoded into `DriveFeedback`.
"""
from __future__ import annotations

import dataclasses
import math
import threading
import time
import typing

import can
from canopen.nmt import NMT_STATES

from conveyor_ros.backend import BackendError
from conveyor_ros.drive.protocol import DriveFeedback


@dataclasses.dataclass(frozen=True)
class _Expected:
    """What a frame with one COB-ID must look like to be accepted."""

    length: int
    check: typing.Callable[[bytes], bool] | None = None


def _heartbeat_ok(data: bytes) -> bool:
    return (data[0] & 0x7F) in NMT_STATES


class Cia402Cyclic:
    """`Cia402Protocol`'s cyclic exchange (a mixin: the state is the protocol's, set in its
    ``__init__``): frames received, commands and SYNC sent, feedback decoded."""

    # frames received -------------------------------------------------------------------------
    def filters(self) -> list[dict]:
        nid = self.config.node_id
        return [{'can_id': base + nid, 'can_mask': 0x7FF, 'extended': False}
                for base in (0x080, 0x180, 0x280, 0x380, 0x480, 0x580, 0x700)]

    def handle(self, msg: can.Message, stamp: float | None = None) -> bool:
        if msg.is_extended_id or msg.is_remote_frame or self.network is None:
            return False
        expected = self._expected.get(msg.arbitration_id)
        data = bytes(msg.data)
        if expected is None or len(data) != expected.length:
            return False
        if expected.check is not None and not expected.check(data):
            return False
        if stamp is None:
            stamp = time.monotonic()
        decoder = self._tpdo_decoders.get(msg.arbitration_id)
        if decoder is not None:  # feedback at the control rate: straight into _raw
            self._take_tpdo(decoder[1], decoder[0].unpack(data), stamp)
            return True
        # the receive time, on the monotonic clock: canopen keeps it as the heartbeat's and the
        # TPDO's timestamp, which the supervision compares with time.monotonic()
        self.network.notify(msg.arbitration_id, bytearray(data), stamp)
        return True

    def _take_tpdo(self, names: tuple[str, ...], values: tuple, stamp: float) -> None:
        with self._lock:
            raw, raw_time = self._raw, self._raw_time
            for name, value in zip(names, values):
                if name == 'statusword':
                    self._statusword = value
                    self._status_seq += 1
                else:
                    raw[name] = value
                    raw_time[name] = stamp
            self._feedback = None
            self._status_update.notify_all()

    def _on_tpdo(self, pdo_map) -> None:
        """A TPDO whose mapping `pdo_struct` cannot decode, through canopen."""
        now = pdo_map.timestamp if pdo_map.timestamp is not None else time.monotonic()
        with self._lock:
            for var in pdo_map:
                name = self._keys.get((var.index, var.subindex))
                if var.index == 0x6041 and var.subindex == 0:
                    self._statusword = int(var.raw)
                    self._status_seq += 1
                elif name is not None:
                    self._raw[name] = var.raw
                    self._raw_time[name] = now
            self._feedback = None
            self._status_update.notify_all()

    # commands and SYNC -----------------------------------------------------------------------
    def _send_command(self, value: float) -> float | None:
        """One command RPDO (the controlword and ``value``: V, or N m in torque mode, 0 while
        disabled), in sync mode with its SYNC; returns what it commands (after the max torque
        and the object's range), None if not sent."""
        if not self._command_scale:
            return None  # torque mode before the rated torque is known: nothing to scale by
        counts = self._send_rpdo(value)
        if self._sync and counts is not None:
            if counts and self.stood_still(self._last_feed):
                # the drive would apply that old command at the SYNC: 0 goes before it
                counts = self._send_rpdo(0.0)
            # right after the command: the drive applies it and samples its feedback now
            if counts is not None and not self._send_sync():
                counts = None
        return counts / self._command_scale if counts is not None else None

    def _send_rpdo(self, value: float) -> int | None:
        """The command RPDO with the current controlword and ``value`` (0 while disabled;
        after the max torque); its counts, None if not sent. `_last_feed` is when it was
        built."""
        with self._lock:
            cw = self._controlword
            value = value if self._enabled else 0.0
            if self._max_torque is not None:  # the drive's own limit: say what it applies
                value = min(max(value, -self._max_torque), self._max_torque)
            counts = self._command_codec.encode(value * self._command_scale)
            if self._rpdo_packer is not None:
                data = self._rpdo_packer.pack(cw, counts)
            else:
                self._rpdo[0].raw = cw
                self._rpdo[1].raw = counts
                data = bytes(self._rpdo.data)
        self._last_feed = time.monotonic()
        ok = self.bus.send(can.Message(arbitration_id=self._rpdo_cob_id, is_extended_id=False,
                                       data=data))
        return counts if ok else None

    def command_voltage(self, volts: float) -> float | None:
        if self._torque:
            # old paths stop the drive with 0 V: in torque mode that is 0 torque
            if volts == 0.0:
                return self.command_torque(0.0)
            raise BackendError(f'cia402 drive node {self.config.node_id} runs cyclic synchronous '
                               f'torque (drive.command_mode: torque): it takes a torque, not '
                               f'{volts:g} V')
        if self.network is None or self.bus is None:
            return None
        if not self._commanding:  # the loop takes over from the keeper: never both at once
            with self._feed_lock:
                self._commanding = True
        return self._send_command(volts)

    def command_torque(self, newton_metres: float) -> float | None:
        if not self._torque:
            return super().command_torque(newton_metres)
        if self.network is None or self.bus is None:
            return None
        if not math.isfinite(newton_metres):  # never a garbage command: stop instead
            newton_metres = 0.0
        if not self._commanding:  # the loop takes over from the keeper: never both at once
            with self._feed_lock:
                self._commanding = True
        return self._send_command(newton_metres)

    def torque_limit(self) -> float:
        """Torque mode: the most torque a command frame asks for (N m): the max torque, else
        what the target torque's data type holds; inf in voltage mode or before configure."""
        if not self._torque or not self._command_scale:
            return math.inf
        if self._max_torque is not None:
            return self._max_torque
        codec = self._command_codec
        return math.inf if codec.real else min(-codec.lo, codec.hi) / self._command_scale

    @property
    def state_sync_period(self) -> float:
        """Sync mode, outside the control loop (configure, enable, recover): the master's own
        SYNC period, the control period (`cycle_period`) or `STATE_SYNC_PERIOD` if shorter
        or unknown. Never faster than the cycle the drive is set up for: paced by the clock,
        not by the drive's answers (a SYNC per TPDO received, or per 2 ms without one, once
        flooded a drive slower than that: its backlog grew until it saw sync loss)."""
        return max(self.STATE_SYNC_PERIOD, self.cycle_period)

    def _sync_due_in(self, period: float, now: float | None = None) -> float:
        """Outside the control loop, the one rule for the master's own SYNC: seconds until
        one may go, ``period`` after the last SYNC anyone sent (0: now)."""
        return self._due_in(self._last_sync, period, now)

    @staticmethod
    def _due_in(last: float, period: float, now: float | None = None) -> float:
        now = time.monotonic() if now is None else now
        return max(0.0, last + period - now)

    def _send_sync(self) -> bool:
        self._last_sync = time.monotonic()
        return self.bus.send(self._sync_msg)

    @property
    def idle_sync_period(self) -> float:
        """Sync mode, while the drive is not enabled: the longest SYNC gap (s) before the
        master sends one by itself, a quarter of the shortest stale limit (stale_min_time)
        per position TPDO (every tpdo1_sync_every-th SYNC)."""
        return max(self.state_sync_period,
                   self.config.stale_min_time / (4 * self.config.tpdo1_sync_every))

    def _start_keeper(self) -> None:
        """The master's own frames while the control loop does not command the drive, on a
        thread (as real-time as the bus's):

        * drive enabled, the loop not commanding yet (from the enable to the loop's first
          command, also after a recover): the zero command (0 V, or 0 torque in torque mode), in
          sync mode with its SYNC, once per control period. On a loaded machine the loop's
          first period can come hundreds of milliseconds after the enable; until then the
          drive must see what the loop will send, or its RPDO deadline (and sync watchdog)
          trips.
        * sync mode, drive not enabled: feedback comes only after SYNC, and the loop sends SYNC
          only while it runs; configured but not active (a lifecycle node's inactive state,
          after a fault) the drive would fall silent, its feedback go stale and activate and
          recover refuse. So a SYNC whenever none went out for `idle_sync_period`.
        * the loop commands an enabled drive: nothing. A stalled loop must starve the drive
          (its RPDO deadline and sync loss stop the motor)."""
        if self._idle_sync is not None and self._idle_sync.is_alive():
            return
        self._idle_stop.clear()
        idle = self.idle_sync_period
        feed = self.cycle_period or self.STATE_SYNC_PERIOD
        bus = self.bus

        def run():
            bus.run_at_priority()
            while not self._idle_stop.wait(feed if self._enabled and not self._commanding
                                           else idle / 2):
                if self.bus is None:
                    continue
                with self._feed_lock:
                    if self._enabled and not self._commanding:
                        if not self._due_in(self._last_feed, feed):
                            self._send_command(0.0)
                    elif self._sync and not self._enabled and not self._sync_due_in(idle):
                        self._send_sync()
        self._idle_sync = threading.Thread(target=run, daemon=True, name='cia402-keeper')
        self._idle_sync.start()

    # feedback --------------------------------------------------------------------------------
    def feedback(self) -> DriveFeedback | None:
        with self._lock:
            feedback = self._feedback
            if feedback is None and 'position' in self._raw:
                feedback = self._feedback = self._decode_feedback(self._raw, self._raw_time)
            return feedback

    def _decode_feedback(self, raw: dict, stamp: dict) -> DriveFeedback:
        cfg = self.config
        two_pi = 2.0 * math.pi
        load = raw.get('load')
        return DriveFeedback(
            time=stamp['position'],
            motor_angle=raw['position'] * two_pi / cfg.position_counts_per_rev,
            motor_velocity=raw.get('velocity', 0.0) * two_pi / (cfg.velocity_counts_per_rev
                                                                * cfg.velocity_time_unit),
            motor_current=raw.get('current', 0.0) * self._amps_per_count,
            load_position=None if load is None else load * cfg.load_metres_per_count,
            load_time=stamp.get('load'),
            motor_torque=(raw['torque'] * self._rated_torque / 1000.0 if 'torque' in raw
                          else None))

    @property
    def feedback_period(self) -> float:
        """Event mode: the TPDO event timer. Sync mode: the backend multiplies its control
        period by `sync_periods`; this is only the shortest it can be (one SYNC per 1 ms)."""
        if self.sync_periods:
            return 0.001 * self.sync_periods
        return self.config.tpdo_period

    def current_interval(self, period: float) -> float:
        """The current comes in TPDO2: after every ``tpdo2_sync_every``-th SYNC (one SYNC a
        control period) in sync mode, on the event timer otherwise."""
        if self.sync_periods:
            return self.config.tpdo2_sync_every * period
        return self.config.tpdo_period
