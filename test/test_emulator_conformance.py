"""The emulated CiA 402 drive as a master we did not write sees it: canopen's own CiA 402 master
(`canopen.profiles.p402.BaseNode402`) on python-can's `virtual` bus, in this process. Our master
(conveyor_ros.drive.cia402.master) is not used.

That master maps the PDOs over SDO itself, runs `setup_402_state_machine`, and changes state
through its `state` setter, with the controlword and statusword by SDO (nothing mapped) or by
PDO (RPDO1 = controlword + voltage command, TPDO1 = statusword + position, TPDO2 = velocity +
current): one object dictionary must be behind both, with the statusword true at every moment,
NMT transitions included (docs/drive-setup.md, "The emulated drive's object dictionary").
In cyclic synchronous torque (CST) it sets the mode through its `op_mode` and commands the
target torque by a synchronous RPDO under its own SYNC producer.
"""
import math

import canopen
import pytest
from canopen.profiles.p402 import BaseNode402, State402
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError
from drive_rigs import unique_channel, wait_until

from conveyor_ros.drive.bus import BusConfig
from conveyor_ros.drive.cia402.config import Cia402Config
from conveyor_ros.drive.cia402.state import MODE_CST, MODE_VOLTAGE
from conveyor_ros.drive.emulation import EMCY_CURRENT, Cia402DriveEmulator, make_plant

pytestmark = pytest.mark.timeout(60)

CONFIG = Cia402Config()  # the emulated drive's defaults: node 1, 1000 counts per volt
#: for the tests under canopen's SYNC producer: a thread of this loaded machine's, which may
#: fall silent for longer than the default 0.1 s sync loss limit; nothing here tests that limit
SYNC_CONFIG = Cia402Config(sync_timeout=5.0)
NODE = CONFIG.node_id
ACCESS = ['sdo', 'pdo']  # how the controlword, statusword, command and feedback travel
#: statusword of each state as the drive sends it: canopen's state bits, bit 9 (remote), and
#: bit 4 (voltage enabled) where the power stage is on
STATUSWORD = {'SWITCH ON DISABLED': 0x0240, 'READY TO SWITCH ON': 0x0231,
              'SWITCHED ON': 0x0233, 'OPERATION ENABLED': 0x0237,
              'QUICK STOP ACTIVE': 0x0217, 'FAULT': 0x0208}


@pytest.fixture(scope='module')
def plant():
    return make_plant()  # compiled once for the module, reset for each test


@pytest.fixture
def drive(plant, request):
    """The emulated drive (config: CONFIG, or the test's indirect parameter)."""
    plant.reset()
    channel = unique_channel(request.node.name)
    config = getattr(request, 'param', CONFIG)
    emulator = Cia402DriveEmulator(plant, BusConfig(interface='virtual', channel=channel), config)
    emulator.open()
    emulator.start(500.0)
    emulator.channel = channel
    yield emulator
    emulator.close()


@pytest.fixture
def network(drive):
    network = canopen.Network()
    network.connect(interface='virtual', channel=drive.channel)
    yield network
    network.disconnect()


@pytest.fixture
def master(network):
    node = BaseNode402(NODE, CONFIG.eds)
    network.add_node(node)
    # generous: this machine is shared and loaded; nothing here asserts speed
    node.sdo.RESPONSE_TIMEOUT = 1.0
    node.TIMEOUT_SWITCH_STATE_SINGLE = 2.0
    node.TIMEOUT_SWITCH_STATE_FINAL = 4.0
    node.TIMEOUT_CHECK_TPDO = 1.0
    node.TIMEOUT_SWITCH_OP_MODE = 2.0
    return node


def map_pdos(node: BaseNode402, access: str) -> None:
    """What a user of canopen's master does: pre-operational, the PDOs mapped over SDO, the
    state machine set up from the PDO configuration read back, operational."""
    node.nmt.state = 'PRE-OPERATIONAL'
    node.tpdo.read()
    node.rpdo.read()
    wanted = {'pdo': [(node.tpdo, {1: [0x6041, 0x6064], 2: [0x606C, 0x6078]}),
                      (node.rpdo, {1: [0x6040, 0x2000]})],
              'sdo': [(node.tpdo, {}), (node.rpdo, {})]}[access]
    save_pdos(node, wanted, 255)
    node.setup_402_state_machine()  # reads the PDO configuration back over SDO
    if access == 'pdo':
        assert 0x6040 in node.rpdo_pointers and 0x6041 in node.tpdo_values
    else:
        assert not node.rpdo_pointers and not node.tpdo_values
    node.nmt.state = 'OPERATIONAL'
    wait_for_state(node, access, 'SWITCH ON DISABLED')


def save_pdos(node: BaseNode402, wanted, trans_type: int) -> None:
    """Map ``wanted`` ([(maps, {number: [index, ...]})]) over SDO, every other PDO disabled:
    transmission type ``trans_type``, TPDO event timer 10 ms where not synchronous."""
    for maps, numbers in wanted:
        for number, pdo_map in maps.map.items():
            pdo_map.clear()
            pdo_map.enabled = number in numbers
            pdo_map.trans_type = trans_type
            pdo_map.event_timer = 10 if maps is node.tpdo and trans_type > 240 else 0
            for index in numbers.get(number, []):
                pdo_map.add_variable(index)
        maps.save()


def master_state(node: BaseNode402, access: str) -> str:
    """The state the master sees: by SDO, or from the last TPDO."""
    if access == 'pdo':
        return node.state
    return state_of(node.sdo[0x6041].raw)


def state_of(statusword: int) -> str:
    for state, (mask, bits) in State402.SW_MASK.items():
        if statusword & mask == bits:
            return state
    return 'UNKNOWN'


def wait_for_state(node, access, state, timeout=5.0):
    wait_until(lambda: master_state(node, access) == state, timeout)


def assert_true_statusword(node, drive, state, tpdo=True):
    """The drive is in ``state``, and says so by SDO and (where mapped, and ``tpdo``: TPDOs
    flow only in OPERATIONAL) by TPDO."""
    assert drive.state == state
    assert node.sdo[0x6041].raw == STATUSWORD[state]
    if tpdo and 0x6041 in node.tpdo_values:
        wait_until(lambda: node.tpdo_values[0x6041] == STATUSWORD[state], 2.0)


def command(node, access, volts):
    """The voltage command object 0x2000 (1000 counts per volt) by SDO or by RPDO1."""
    counts = round(volts * CONFIG.voltage_counts_per_volt)
    if access == 'pdo':
        node.rpdo_pointers[0x2000].raw = counts
        node.rpdo_pointers[0x2000].pdo_parent.transmit()
    else:
        node.sdo[0x2000].raw = counts


def wait_for_volts(drive, volts, timeout=5.0):
    """Wait until the emulated power stage applies ``volts``; fail saying what it applies."""
    try:
        wait_until(lambda: drive.applied_voltage == pytest.approx(volts), timeout)
    except AssertionError:
        raise AssertionError(f'the drive applies {drive.applied_voltage} V, not {volts} V '
                             f'(after {timeout} s)') from None


def enable(node, drive, access):
    node.state = 'OPERATION ENABLED'
    assert_true_statusword(node, drive, 'OPERATION ENABLED')


# the state machine ----------------------------------------------------------------------------
@pytest.mark.parametrize('access', ACCESS)
def test_every_state_change_through_the_masters_state_setter(drive, master, access):
    node = master
    map_pdos(node, access)
    assert_true_statusword(node, drive, 'SWITCH ON DISABLED')
    # transitions 2, 3, 4, 5, 6, 7, then 2-3-4, 8, 3-4, 9, 2-3-4, 5, 10
    for state in ('READY TO SWITCH ON', 'SWITCHED ON', 'OPERATION ENABLED', 'SWITCHED ON',
                  'READY TO SWITCH ON', 'SWITCH ON DISABLED', 'OPERATION ENABLED',
                  'READY TO SWITCH ON', 'OPERATION ENABLED', 'SWITCH ON DISABLED',
                  'OPERATION ENABLED', 'SWITCHED ON', 'SWITCH ON DISABLED'):
        node.state = state
        assert_true_statusword(node, drive, state)
    # quick stop, option code 2 (the EDS default): stop, then SWITCH ON DISABLED by itself
    enable(node, drive, access)
    node.controlword = State402.CW_QUICK_STOP
    wait_for_state(node, access, 'SWITCH ON DISABLED')
    assert_true_statusword(node, drive, 'SWITCH ON DISABLED')
    # option code 6: stay in QUICK STOP ACTIVE (transitions 11, 16, 11, 12)
    node.sdo[0x605A].raw = 6
    enable(node, drive, access)
    for state in ('QUICK STOP ACTIVE', 'OPERATION ENABLED', 'QUICK STOP ACTIVE',
                  'SWITCH ON DISABLED'):
        node.state = state
        assert_true_statusword(node, drive, state)
    assert drive.applied_voltage == 0.0


# the command object and the actual values ------------------------------------------------------
@pytest.mark.parametrize('access', ACCESS)
def test_the_command_object_drives_the_plant(drive, master, access):
    node = master
    map_pdos(node, access)
    enable(node, drive, access)
    # by SDO (with the RPDO mapped too: one object, the last writer wins)
    node.sdo[0x2000].raw = 6000
    wait_for_volts(drive, 6.0)
    wait_until(lambda: drive.plant.motor_velocity > 1.0, 10.0)
    assert node.sdo[0x2000].raw == 6000
    if access == 'pdo':  # by RPDO, and SDO reads what the RPDO wrote
        command(node, access, -4.0)
        wait_for_volts(drive, -4.0)
        assert node.sdo[0x2000].raw == -4000
    else:
        node.sdo[0x2000].raw = -4000
        wait_for_volts(drive, -4.0)
    wait_until(lambda: drive.plant.motor_velocity < -0.5, 10.0)
    # disabling the power stage clears the command: enabling again starts from 0 V
    node.state = 'SWITCHED ON'
    assert_true_statusword(node, drive, 'SWITCHED ON')
    wait_for_volts(drive, 0.0)
    assert node.sdo[0x2000].raw == 0


@pytest.mark.parametrize('access', ACCESS)
def test_actual_values_by_sdo_and_tpdo_while_the_plant_turns(drive, master, access):
    node = master
    map_pdos(node, access)
    enable(node, drive, access)
    command(node, access, 8.0)
    wait_until(lambda: drive.plant.motor_velocity > 2.0, 10.0)
    drive.stop()  # freeze the plant: from here the test steps it, so values can be compared
    plant = drive.plant

    def expected():
        return {0x6064: plant.motor_angle / (2 * math.pi) * CONFIG.position_counts_per_rev,
                0x606C: plant.motor_velocity / (2 * math.pi) * CONFIG.velocity_counts_per_rev
                * CONFIG.velocity_time_unit,
                0x6078: plant.armature_current / CONFIG.current_amps_per_count}

    positions = []
    for _ in range(2):
        drive.step(0.05)  # the plant turns on; the TPDOs due go out
        want = expected()
        by_sdo = {index: node.sdo[index].raw for index in want}
        assert all(value > 10 for value in by_sdo.values()), by_sdo  # 8 V forwards
        assert by_sdo == {index: pytest.approx(value, abs=1) for index, value in want.items()}
        if access == 'pdo':  # the TPDOs carry the same object values
            wait_until(lambda by_sdo=by_sdo: all(node.tpdo_values[index] == value
                                                 for index, value in by_sdo.items()), 5.0)
        positions.append(by_sdo[0x6064])
    assert positions[1] > positions[0]


# NMT ------------------------------------------------------------------------------------------
@pytest.mark.parametrize('access', ACCESS)
def test_leaving_operational_disables_the_drive_and_the_statusword_says_so(drive, master, access):
    node = master
    map_pdos(node, access)
    enable(node, drive, access)
    command(node, access, 6.0)
    wait_for_volts(drive, 6.0)
    for nmt in ('PRE-OPERATIONAL', 'STOPPED'):
        node.nmt.state = nmt
        wait_until(lambda nmt=nmt: drive.node.nmt.state == nmt, 5.0)
        wait_for_volts(drive, 0.0)
        assert drive.state == 'SWITCH ON DISABLED'
        if nmt == 'STOPPED':  # CiA 301: a stopped node answers no SDO
            node.sdo.RESPONSE_TIMEOUT, node.sdo.MAX_RETRIES = 0.2, 1
            with pytest.raises(SdoCommunicationError):
                node.sdo.upload(0x6041, 0)
            node.sdo.RESPONSE_TIMEOUT, node.sdo.MAX_RETRIES = 1.0, 1
        else:
            assert_true_statusword(node, drive, 'SWITCH ON DISABLED', tpdo=False)
            assert node.sdo[0x2000].raw == 0
            # no switching on outside OPERATIONAL: refused, and nothing changes
            with pytest.raises(SdoAbortedError) as refused:
                node.sdo[0x6040].raw = State402.CW_SHUTDOWN
            assert refused.value.code == 0x08000022  # not in the present device state
            assert_true_statusword(node, drive, 'SWITCH ON DISABLED', tpdo=False)
        node.nmt.state = 'OPERATIONAL'
        wait_for_state(node, access, 'SWITCH ON DISABLED')
        assert_true_statusword(node, drive, 'SWITCH ON DISABLED')
        assert drive.applied_voltage == 0.0
        # and the master brings it back, as from any SWITCH ON DISABLED
        enable(node, drive, access)
        command(node, access, 6.0)
        wait_for_volts(drive, 6.0)


@pytest.mark.parametrize('nmt', ['RESET COMMUNICATION', 'RESET'])
def test_reset_communication_and_reset_node(drive, network, master, nmt):
    node = master
    boot_ups = []
    network.subscribe(0x700 + NODE, lambda can_id, data, stamp: boot_ups.append(bytes(data))
                      if bytes(data) == b'\x00' else None)
    map_pdos(node, 'pdo')
    enable(node, drive, 'pdo')
    command(node, 'pdo', 6.0)
    wait_for_volts(drive, 6.0)
    node.nmt.state = nmt
    wait_until(lambda: boot_ups and drive.node.nmt.state == 'PRE-OPERATIONAL', 5.0)
    assert drive.applied_voltage == 0.0
    assert_true_statusword(node, drive, 'SWITCH ON DISABLED', tpdo=False)
    # the communication objects are back at their EDS values: TPDO2 unmapped and disabled
    assert node.sdo[0x1801][1].raw & 0x80000000 and node.sdo[0x1A01][0].raw == 0
    map_pdos(node, 'pdo')
    enable(node, drive, 'pdo')
    command(node, 'pdo', 6.0)
    wait_for_volts(drive, 6.0)


# faults ---------------------------------------------------------------------------------------
@pytest.mark.parametrize('access', ACCESS)
def test_fault_and_fault_reset(drive, master, access):
    node = master
    map_pdos(node, access)
    enable(node, drive, access)
    command(node, access, 6.0)
    wait_for_volts(drive, 6.0)
    drive.inject_fault(EMCY_CURRENT, persistent=True)
    assert node.emcy.wait(EMCY_CURRENT, 5.0) is not None
    wait_for_state(node, access, 'FAULT')
    assert_true_statusword(node, drive, 'FAULT')
    assert drive.applied_voltage == 0.0
    assert node.sdo[0x603F].raw == EMCY_CURRENT and node.sdo[0x1001].raw & 0x03 == 0x03
    # the cause persists: the reset is refused, and the statusword keeps saying FAULT
    node.TIMEOUT_SWITCH_STATE_SINGLE, node.TIMEOUT_SWITCH_STATE_FINAL = 0.5, 0.5
    with pytest.raises(RuntimeError):
        node.reset_from_fault()
    assert_true_statusword(node, drive, 'FAULT')
    if access == 'pdo':
        node.rpdo_pointers[0x2000].raw = 0  # the RPDO carries the command: 0 V with the reset
    # the cause gone: canopen's fault reset (rising edge of bit 7) and on to OPERATION ENABLED
    node.TIMEOUT_SWITCH_STATE_SINGLE, node.TIMEOUT_SWITCH_STATE_FINAL = 2.0, 4.0
    drive.clear_fault_cause()
    node.reset_from_fault()
    assert_true_statusword(node, drive, 'OPERATION ENABLED')
    assert node.sdo[0x603F].raw == 0 and node.sdo[0x1001].raw == 0
    assert node.sdo[0x2000].raw == 0 and drive.applied_voltage == 0.0  # the fault cleared it
    command(node, access, 6.0)
    wait_for_volts(drive, 6.0)


# modes of operation: cyclic synchronous torque -------------------------------------------------
SYNC_PERIOD = 0.01  # s, canopen's SYNC producer and the periodic RPDO


def applied_torques(drive) -> set:
    """The target torques (per mille) the drive applied at a SYNC so far."""
    with drive._lock:  # a snapshot: the drive's receive thread appends under it
        return {entry['target_torque'] for entry in drive.sync_log}


@pytest.mark.parametrize('drive', [SYNC_CONFIG], indirect=True, ids=['sync'])
def test_cst_by_op_mode_and_a_synchronous_rpdo_under_canopens_sync(drive, network, master):
    """CST through canopen's own op_mode; the target torque by a synchronous RPDO (type 1)
    applied at canopen's SYNC: the torque actual follows it and the motor turns its way."""
    node = master
    node.nmt.state = 'PRE-OPERATIONAL'
    node.tpdo.read()
    node.rpdo.read()
    save_pdos(node, [(node.tpdo, {1: [0x6041, 0x6077], 2: [0x606C, 0x6078]}),
                     (node.rpdo, {1: [0x6040, 0x6071]})], 1)
    node.setup_402_state_machine()
    rpdo = node.rpdo_pointers[0x6071].pdo_parent
    assert rpdo.is_periodic  # synchronous: canopen leaves its transmission to us
    network.sync.start(SYNC_PERIOD)
    rpdo.start(SYNC_PERIOD)
    try:
        node.nmt.state = 'OPERATIONAL'
        wait_for_state(node, 'pdo', 'SWITCH ON DISABLED')
        assert node.sdo[0x6061].raw == MODE_VOLTAGE  # the power-up mode
        assert node.is_op_mode_supported('CYCLIC SYNCHRONOUS TORQUE')
        node.op_mode = 'CYCLIC SYNCHRONOUS TORQUE'  # 0x6060 by SDO, 0x6061 read back
        assert node.op_mode == 'CYCLIC SYNCHRONOUS TORQUE'
        assert node.sdo[0x6060].raw == node.sdo[0x6061].raw == MODE_CST
        node.state = 'OPERATION ENABLED'
        assert_true_statusword(node, drive, 'OPERATION ENABLED')
        rated = node.sdo[0x6076].raw / 1000.0  # N m
        assert rated > 0 and node.sdo[0x6072].raw >= 200
        for target, sign in ((200, 1), (-200, -1)):  # per mille of the rated torque
            node.rpdo_pointers[0x6071].raw = target  # the periodic RPDO carries it from now
            wait_until(lambda target=target: abs(node.tpdo_values[0x6077] - target) <= 10, 10.0)
            wait_until(lambda sign=sign: sign * node.tpdo_values[0x606C] > 1000, 10.0)
            assert sign * drive.plant.motor_velocity > 0
            # applied at a SYNC (the RPDO is synchronous), and the drive's torque is K_m i_a
            assert target in applied_torques(drive)
            assert drive.last_command_torque == pytest.approx(target / 1000.0 * rated)
            torque = drive.plant.motor_torque / rated * 1000.0
            assert abs(torque - target) <= 10, torque
        node.state = 'SWITCHED ON'  # leaving OPERATION ENABLED clears the target torque
        assert_true_statusword(node, drive, 'SWITCHED ON')
        wait_for_volts(drive, 0.0)
        assert node.sdo[0x6071].raw == 0
    finally:
        rpdo.stop()
        network.sync.stop()


def test_mode_changes_by_sdo(drive, master):
    """0x6502 advertises the two modes and canopen refuses the others itself; the drive
    refuses an unsupported 0x6060 and changes mode at once, in any state, commands at 0."""
    node = master
    map_pdos(node, 'sdo')
    assert node.sdo[0x6502].raw == 0x00010200  # bit 9 CST, bit 16 the voltage mode
    with pytest.raises(TypeError):
        node.op_mode = 'PROFILED POSITION'
    with pytest.raises(SdoAbortedError) as refused:
        node.sdo[0x6060].raw = 1  # profile position: not this drive's
    assert refused.value.code == 0x06090030
    assert node.sdo[0x6060].raw == node.sdo[0x6061].raw == MODE_VOLTAGE
    enable(node, drive, 'sdo')
    node.sdo[0x2000].raw = 6000
    wait_for_volts(drive, 6.0)
    node.sdo[0x6060].raw = MODE_CST  # enabled: at once, with 0 torque
    assert node.sdo[0x6061].raw == MODE_CST and node.sdo[0x2000].raw == 0
    assert node.sdo[0x6071].raw == 0
    node.sdo[0x2000].raw = 6000  # not this mode's command: stored, not applied
    wait_until(lambda: abs(drive.plant.armature_current) < 0.01, 10.0)
    assert abs(node.sdo[0x6077].raw) <= 10
    node.sdo[0x6071].raw = 500
    wait_until(lambda: abs(node.sdo[0x6077].raw - 500) <= 10, 10.0)
    node.sdo[0x6060].raw = MODE_VOLTAGE  # and back: 0 V until a new voltage command
    wait_for_volts(drive, 0.0)
    assert node.sdo[0x6071].raw == 0 and drive.state == 'OPERATION ENABLED'
    node.sdo[0x6060].raw = MODE_CST
    node.nmt.state = 'RESET'  # every object back to its EDS value: the power-up mode
    wait_until(lambda: drive.node.nmt.state == 'PRE-OPERATIONAL', 5.0)
    assert node.sdo[0x6061].raw == MODE_VOLTAGE


def test_the_options_for_other_drives_as_canopens_master_sees_them(plant, request):
    """The emulated drive's options for the master's bad-input tests (off by default, as
    test_mode_changes_by_sdo sees it), through canopen's BaseNode402: 0x6502 without the CST
    bit (canopen's own check refuses the mode), a 0x6060 that is stored but never takes
    effect (0x6061 keeps the mode in effect), a rated torque 0x6076 of 0."""
    plant.reset()
    channel = unique_channel(request.node.name)
    drive = Cia402DriveEmulator(plant, BusConfig(interface='virtual', channel=channel), CONFIG,
                                supported_modes=0x00010000, mode_confirms=False,
                                rated_torque=0.0)
    drive.open()
    drive.start(500.0)
    network = canopen.Network()
    network.connect(interface='virtual', channel=channel)
    try:
        node = BaseNode402(NODE, CONFIG.eds)
        network.add_node(node)
        node.sdo.RESPONSE_TIMEOUT = 1.0
        assert node.sdo[0x6502].raw == 0x00010000
        assert not node.is_op_mode_supported('CYCLIC SYNCHRONOUS TORQUE')
        with pytest.raises(TypeError):
            node.op_mode = 'CYCLIC SYNCHRONOUS TORQUE'
        node.sdo[0x6060].raw = MODE_CST  # accepted (the drive has the mode), never in effect
        assert node.sdo[0x6060].raw == MODE_CST and node.sdo[0x6061].raw == MODE_VOLTAGE
        assert node.sdo[0x6076].raw == 0
        drive.change_mode(MODE_CST)  # the drive's own change: in effect, and shown
        assert node.sdo[0x6061].raw == MODE_CST
    finally:
        network.disconnect()
        drive.close()
