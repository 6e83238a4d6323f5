"""The CiA 402 device state machine (CiA 402-2 / IEC 61800-7-201 figure "state machine"), for
the master and the emulated drive alike.

The tables come from ``canopen.profiles.p402.State402`` where canopen has them: the statusword
mask / value of each state (``SW_MASK``), the controlword command codes (``CW_*``) and the
controlword of each transition (``TRANSITIONTABLE``, what a master sends). What canopen lacks
is the drive's side: which command a controlword decodes to (the don't-care bits of each
command), the transitions a drive takes on commands a master does not pick, and the
statusword a drive sends in each state. No ROS imports.
"""
from __future__ import annotations

from canopen.nmt import NMT_COMMANDS
from canopen.profiles.p402 import OperationMode, State402

#: bit 7: fault reset (transition 15; canopen names the code CW_SWITCH_ON_DISABLED)
CW_FAULT_RESET = State402.CW_SWITCH_ON_DISABLED
FAULT_STATES = ('FAULT', 'FAULT REACTION ACTIVE')
OFF_STATES = ('SWITCH ON DISABLED', 'NOT READY TO SWITCH ON', 'READY TO SWITCH ON') + FAULT_STATES
NMT_START, NMT_PRE_OPERATIONAL = NMT_COMMANDS['OPERATIONAL'], NMT_COMMANDS['PRE-OPERATIONAL']
EMCY_ERROR_RESET_MASK = 0xFF00


def statusword_state(statusword: int | None) -> str:
    """The CiA 402 state a statusword shows ('UNKNOWN' for patterns no state has)."""
    if statusword is None:
        return 'UNKNOWN'
    for state, (mask, bits) in State402.SW_MASK.items():
        if statusword & mask == bits:
            return state
    return 'UNKNOWN'


# the drive's side ------------------------------------------------------------------------------
SW_VOLTAGE_ENABLED = 0x0010  # statusword bit 4: the power stage has its supply
SW_REMOTE = 0x0200  # statusword bit 9: controlled over the bus

#: the statusword a drive sends in each state: canopen's state bits, plus "voltage enabled"
#: where the power stage is on
STATUSWORDS = {state: bits | (SW_VOLTAGE_ENABLED if state in (
    'READY TO SWITCH ON', 'SWITCHED ON', 'OPERATION ENABLED', 'QUICK STOP ACTIVE') else 0)
    for state, (_mask, bits) in State402.SW_MASK.items()}

#: device control commands: (mask of the bits that count, canopen's code, name); bits 0-3 of the
#: controlword, checked in this order (fault reset, bit 7, is handled apart)
_COMMANDS = (
    (0x02, State402.CW_DISABLE_VOLTAGE, 'disable voltage'),
    (0x06, State402.CW_QUICK_STOP, 'quick stop'),
    (0x07, State402.CW_SHUTDOWN, 'shutdown'),
    (0x0F, State402.CW_SWITCH_ON, 'switch on'),
    (0x0F, State402.CW_OPERATION_ENABLED, 'enable operation'),
)


def controlword_command(controlword: int) -> str:
    """The CiA 402 device control command in bits 0-3 ('' for none; fault reset handled apart)."""
    for mask, code, name in _COMMANDS:
        if controlword & mask == code:
            return name
    return ''


def _device_transitions() -> dict[tuple[str, str], str]:
    """(state, command) -> next state, as a drive follows them."""
    out = {}
    # the master's table, read backwards: every commanded transition (not the automatic ones
    # out of START, NOT READY TO SWITCH ON and FAULT REACTION ACTIVE, nor the fault reset)
    for (state, following), code in State402.TRANSITIONTABLE.items():
        if state in ('START', 'NOT READY TO SWITCH ON', 'FAULT REACTION ACTIVE', 'FAULT'):
            continue
        out[(state, controlword_command(code))] = following
    # commands a master does not pick for these transitions but a drive obeys
    out.update({
        ('READY TO SWITCH ON', 'enable operation'): 'SWITCHED ON',  # 3 (4 needs its own frame)
        ('READY TO SWITCH ON', 'quick stop'): 'SWITCH ON DISABLED',  # 7
        ('SWITCHED ON', 'quick stop'): 'SWITCH ON DISABLED',  # 10
    })
    return out


#: (state, command) -> next state: transitions 2-12 and 16 (1, 13, 14 happen by themselves,
#: 15 is the fault reset)
TRANSITIONS = _device_transitions()


# modes of operation (0x6060 / 0x6061) and supported drive modes (0x6502) ----------------------
#: cyclic synchronous torque (CiA 402 mode 10): target torque 0x6071 applied at each SYNC
MODE_CST = OperationMode.CYCLIC_SYNCHRONOUS_TORQUE
#: the emulated drive's voltage mode (manufacturer specific, a negative mode number): the
#: vendor voltage command (0x2000 in the shipped EDS) at the armature; its power-up mode
MODE_VOLTAGE = -1
#: 0x6502 bits: CST as CiA 402 (and canopen's ``BaseNode402.is_op_mode_supported``) has it,
#: bit 9; the voltage mode in the manufacturer specific bits 16-31, bit 16
SUPPORTED_CST = OperationMode.SUPPORTED['CYCLIC SYNCHRONOUS TORQUE']
SUPPORTED_VOLTAGE = 1 << 16
