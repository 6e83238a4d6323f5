"""The emulated CiA 402 drive's power stage: the mode of operation in effect (0x6060 written,
0x6061 shown) and the voltage it applies to the armature, the voltage command in the voltage
mode, in cyclic synchronous torque what a `CurrentLoop` needs for the target torque; nothing
unless the drive is enabled and NMT OPERATIONAL.
"""
from __future__ import annotations

from canopen.sdo.exceptions import SdoAbortedError

from conveyor_ros.drive.cia402.state import MODE_CST
from conveyor_ros.drive.emulation.cia402_dictionary import ABORT_VALUE_RANGE, MODES

SUPPLY_VOLTAGE = 24.0  # V, the power stage's supply: the current loop's voltage limit


class Cia402PowerStage:
    """`Cia402DriveEmulator`'s modes and power stage (a mixin: the state is the drive's, set
    in its ``__init__``)."""

    # modes of operation ----------------------------------------------------------------------
    def _set_mode(self, mode: int, confirm: bool | None = None) -> None:
        """0x6060 written: a mode this drive has takes effect at once, in any state, with
        both commands at 0 (enabled, the power stage applies 0 V, or holds 0 torque, until
        the master commands in the new mode); any other is refused. Without ``confirm``
        (``mode_confirms``) it is only stored."""
        if mode not in MODES:
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        self._requested_mode = mode
        if not (self._mode_confirms if confirm is None else confirm):
            return
        if mode != self._mode:
            self._mode = mode
            self._zero_commands()
            self.applied_voltage = self._voltage()

    def change_mode(self, mode: int) -> None:
        """The drive changes its mode of operation by itself (a local panel, its own reaction
        to an event): 0x6060 and 0x6061 show ``mode``, both commands at 0, as `_set_mode`."""
        with self._lock:
            self._set_mode(mode, confirm=True)

    def _zero_commands(self) -> None:
        """Both modes' commands to 0 and the current loop reset (an exit from OPERATION
        ENABLED, a fault, a mode change)."""
        self._command_volts = 0.0
        self._target_torque = 0
        self._loop.reset()
        self._loop_volts = 0.0

    # the voltage applied ---------------------------------------------------------------------
    def _enabled(self) -> bool:
        return self.state == 'OPERATION ENABLED' and self.node.nmt.state == 'OPERATIONAL'

    def _voltage(self) -> float:
        if not self._enabled():
            return 0.0
        return self._loop_volts if self._mode == MODE_CST else self._command_volts

    def _power_stage(self, duration: float) -> float:
        """CST: the current loop's voltage for the next ``duration`` s, for the target torque
        (limited by 0x6072) over K_m, from the armature current the plant has now."""
        if self._mode != MODE_CST:
            return self._voltage()
        if not self._enabled():
            self._loop.reset()
            self._loop_volts = 0.0
            return 0.0
        limit = self._max_torque
        torque = min(max(self._target_torque, -limit), limit) / 1e3 * self._rated_torque
        self._loop_volts = self._loop.update(torque / self._torque_constant,
                                             self.plant.armature_current, duration)
        return self._loop_volts
