"""The CiA 402 master in cyclic synchronous torque (`drive.command_mode: torque`) against the
emulated drive on a private virtual bus, with the real plant: configure selects CST and maps
the torque objects, the target torque turns the motor its way and the drive's torque actual
follows, in both feedback modes; every bad input is one line naming the object and its value
and leaves the drive disabled; a drive leaving CST while enabled is a fault with the zero
torque command. The voltage path's own tests (test_drive_cia402.py, test_drive_sync.py,
test_drive_startup.py) run it unchanged.

Every check is judged by the emulated drive's own records (what it received, applied and
reports) with generous bounded waits: nothing here times the machine."""
import pathlib

import pytest
import yaml
from drive_rigs import PERIOD, TICK, cia402_test_config, make_rig, unique_channel, wait_until

from conveyor_ros import config as settings
from conveyor_ros.backend import BackendError, Health
from conveyor_ros.drive.backend import load_drive_config, make_backend
from conveyor_ros.drive.bus import BusConfig
from conveyor_ros.drive.cia402 import Cia402Config
from conveyor_ros.drive.cia402.state import MODE_CST, MODE_VOLTAGE
from conveyor_ros.drive.emulation import make_emulator, make_plant

pytestmark = pytest.mark.timeout(180)
ROOT = pathlib.Path(__file__).resolve().parents[1]
CST_FILE = ROOT / 'config' / 'drive_cia402_cst.yaml'
RATED = 2.0  # N m, the emulated drive's 0x6076 (2000 mN m)
#: supervision no test here is about, wide: a stalled test thread must not trip it
SLACK = dict(drive_heartbeat_timeout=2.0, master_heartbeat_timeout=2.0, command_timeout=2.0,
             sync_timeout=2.0)


def torque_config(**changes) -> Cia402Config:
    return cia402_test_config(**{'command_mode': 'torque', **SLACK, **changes})


@pytest.fixture(params=['sync', 'event'])
def rig(request):
    rig = make_rig('cia402', torque_config(feedback_mode=request.param), name=request.node.name)
    yield rig
    rig.close()


def torque_actual(emulator) -> float:
    """N m, the drive's own 0x6077 read as any master would, by SDO."""
    return emulator.node.sdo[0x6077].raw * RATED / 1000.0


def hold(rig, torque, until, timeout=30.0):
    """Command ``torque`` every tick, as a control loop would, until ``until()``; returns what
    the last frame commanded."""
    sent = {}

    def tick():
        sent['value'] = rig.backend.protocol.command_torque(torque)
    wait_until(until, timeout, interval=TICK, on_tick=tick)
    return sent['value']


def assert_disabled_and_untouched(emulator, mode=MODE_VOLTAGE):
    """After a refused configure: the drive got no command frame, is not enabled, applies
    nothing, and (unless told otherwise) still runs its power-up mode."""
    assert emulator.state == 'SWITCH ON DISABLED'
    assert emulator.commands_received == 0
    assert emulator.applied_voltage == 0.0 and emulator.stopped_applying == []
    assert emulator.node.sdo[0x6061].raw == mode
    # and it will not fault on the master's silence: its heartbeat consumer is off again
    assert emulator.node.sdo[0x1016][1].raw == 0


def refused(request, **emulator_options):
    """configure against an emulated drive with ``emulator_options``: the BackendError's
    message and the drive, for the caller's checks."""
    config = emulator_options.pop('config', None) or torque_config()
    rig = make_rig('cia402', config, name=request.node.name, configure=False,
                   **emulator_options)
    request.addfinalizer(rig.close)
    with pytest.raises(BackendError) as info:
        rig.backend.configure()
    message = str(info.value)
    assert '\n' not in message, message
    assert rig.backend.bus is None  # configure left nothing open
    return message, rig.emulator


# configure and command ------------------------------------------------------------------------
def test_configure_selects_cst_and_maps_the_torque_objects(rig):
    protocol, node = rig.backend.protocol, rig.emulator.node
    assert protocol.command_interface == 'torque'
    assert node.sdo[0x6060].raw == node.sdo[0x6061].raw == MODE_CST
    rpdo, tpdo1, tpdo2 = node.rpdo.map[1], node.tpdo.map[1], node.tpdo.map[2]
    assert [(v.index, v.subindex) for v in rpdo] == [(0x6040, 0), (0x6071, 0)]
    if protocol.config.feedback_mode == 'sync':
        assert (rpdo.trans_type, tpdo1.trans_type, tpdo2.trans_type) == (1, 1, 2)
        assert [v.index for v in tpdo1] == [0x6064, 0x606C]
        assert [v.index for v in tpdo2] == [0x6041, 0x6078, 0x6077, 0x6061]
    else:
        assert (rpdo.trans_type, tpdo1.trans_type, tpdo2.trans_type) == (255, 255, 255)
        assert [v.index for v in tpdo1] == [0x6041, 0x6064, 0x6061]
        assert [v.index for v in tpdo2] == [0x606C, 0x6078, 0x6077]
    assert rig.emulator.state == 'SWITCH ON DISABLED'
    values = rig.backend.status().values
    assert values['drive.command_mode'] == 'torque' and values['drive.mode_display'] == MODE_CST
    assert values['drive.rated_torque'] == RATED  # read from 0x6076
    assert values['drive.max_torque'] == pytest.approx(48.0)  # 0x6072 = 24000 per mille
    assert protocol.torque_limit() == pytest.approx(48.0)
    assert '0x6075' in values['drive.current_scaling']  # per mille of the rated current


def test_the_target_torque_turns_the_motor_its_way_and_the_torque_actual_follows(rig):
    backend, emulator, protocol = rig.backend, rig.emulator, rig.backend.protocol
    backend.activate()
    assert emulator.state == 'OPERATION ENABLED'
    for torque, sign in ((0.5, 1), (-0.5, -1)):
        def turning(torque=torque, sign=sign):
            feedback = protocol.feedback()
            return (abs(torque_actual(emulator) - torque) <= 0.05
                    and feedback.motor_torque is not None
                    and abs(feedback.motor_torque - torque) <= 0.05
                    and sign * feedback.motor_velocity > 1.0)
        assert hold(rig, torque, turning) == pytest.approx(torque)
        start = protocol.feedback().motor_angle
        hold(rig, torque, lambda sign=sign, start=start:
             sign * (protocol.feedback().motor_angle - start) > 0.5)
        assert sign * rig.plant.motor_velocity > 0
        assert emulator.last_command_torque == pytest.approx(torque)
        assert emulator.state == 'OPERATION ENABLED' and emulator.fault_log == []
        # the driver's motor torque is the drive's reading, not K_m times the current
        assert backend.read().motor_torque == pytest.approx(protocol.feedback().motor_torque)
        if protocol.config.feedback_mode == 'sync':  # applied at a SYNC: a synchronous RPDO
            with emulator._lock:
                applied = {entry['target_torque'] for entry in emulator.sync_log}
            assert round(torque / RATED * 1000) in applied
    backend.deactivate()  # every way out: 0 torque, disabled
    wait_until(lambda: emulator.state == 'SWITCH ON DISABLED')
    assert emulator.last_command_torque == 0.0
    assert emulator.applied_voltage == 0.0


def test_the_zero_command_and_the_voltage_path_in_torque_mode(request):
    rig = make_rig('cia402', torque_config(feedback_mode='event'), name=request.node.name)
    try:
        protocol, emulator = rig.backend.protocol, rig.emulator
        assert protocol.command_torque(0.5) == 0.0  # disabled: the frame commands 0
        wait_until(lambda: emulator.last_command_torque == 0.0)
        rig.backend.activate()
        hold(rig, 0.5, lambda: emulator.last_command_torque == pytest.approx(0.5))
        received = emulator.commands_received
        assert protocol.command_voltage(0.0) == 0.0  # old paths stop with 0 V: 0 torque
        wait_until(lambda: emulator.commands_received > received
                   and emulator.last_command_torque == 0.0)
        with pytest.raises(BackendError, match='takes a torque, not 3 V'):
            protocol.command_voltage(3.0)
        assert protocol.command_zero() == 0.0
        assert emulator.last_command_volts is None  # no voltage object ever written
    finally:
        rig.close()


def test_the_voltage_mode_takes_no_torque(request):
    rig = make_rig('cia402', cia402_test_config(feedback_mode='event'), name=request.node.name)
    try:
        protocol = rig.backend.protocol
        assert protocol.command_interface == 'voltage'
        with pytest.raises(BackendError, match='takes voltage, not torque'):
            protocol.command_torque(0.5)
        assert 'drive.rated_torque' not in rig.backend.status().values
        assert rig.emulator.node.sdo[0x6061].raw == MODE_VOLTAGE  # never touched
    finally:
        rig.close()


def test_max_torque_parameter_is_written_to_the_drive_and_limits_the_command(request):
    rig = make_rig('cia402', torque_config(feedback_mode='event', max_torque=250),
                   name=request.node.name)
    try:
        emulator, protocol = rig.emulator, rig.backend.protocol
        assert emulator.node.sdo[0x6072].raw == 250  # 0.5 N m, the drive's own limit now
        assert protocol.torque_limit() == pytest.approx(0.5)
        rig.backend.activate()
        assert hold(rig, 5.0, lambda: emulator.last_command_torque is not None
                    and emulator.last_command_torque > 0) == pytest.approx(0.5)
        assert emulator.last_command_torque == pytest.approx(0.5)
        hold(rig, 5.0, lambda: abs(torque_actual(emulator) - 0.5) <= 0.05)
    finally:
        rig.close()


def test_the_rated_torque_parameter_replaces_a_drive_without_one(request):
    """0x6076 = 0 on the drive, drive.rated_torque = 2 N m: configured, scaled by it."""
    rig = make_rig('cia402', torque_config(feedback_mode='event', rated_torque=RATED),
                   name=request.node.name, rated_torque=0.0)
    try:
        assert rig.emulator.node.sdo[0x6076].raw == 0
        assert rig.backend.status().values['drive.rated_torque'] == RATED
        rig.backend.activate()
        # 0.4 N m is 200 per mille of the parameter's 2 N m
        hold(rig, 0.4, lambda: rig.emulator.node.sdo[0x6071].raw == 200)
    finally:
        rig.close()


def test_a_drive_without_supported_drive_modes_is_not_checked(request, tmp_path):
    """0x6502 is optional in CiA 402: its SDO abort 'object does not exist' is no error."""
    eds = (ROOT / 'config' / 'cia402_drive.eds').read_text()
    start = eds.index('[6502]')
    end = eds.find('\n[', start)
    (tmp_path / 'no_6502.eds').write_text(eds[:start] + (eds[end + 1:] if end >= 0 else ''))
    bus = BusConfig(interface='virtual', channel=unique_channel(request.node.name))
    emulator = make_emulator('cia402', make_plant(), bus, torque_config(
        feedback_mode='event', eds_file=str(tmp_path / 'no_6502.eds')))
    emulator.open()
    emulator.start(200.0)
    backend = make_backend('cia402', bus, torque_config(feedback_mode='event'))
    try:
        assert 0x6502 not in emulator.node.object_dictionary
        backend.configure()
        assert emulator.node.sdo[0x6061].raw == MODE_CST
    finally:
        backend.cleanup()
        emulator.close()


# bad input: one line naming the object and its value, the drive left disabled ----------------
def test_a_drive_without_cst_in_its_supported_drive_modes_is_refused(request):
    message, emulator = refused(request, supported_modes=0x00010000)
    assert 'does not support cyclic synchronous torque' in message, message
    assert '0x6502 supported drive modes = 0x00010000 lacks bit 9' in message, message
    assert 'drive.command_mode: voltage' in message, message
    assert_disabled_and_untouched(emulator)


def test_a_mode_the_drive_never_confirms_is_refused(request):
    message, emulator = refused(request, config=torque_config(state_timeout=1.0),
                                mode_confirms=False)
    assert 'did not confirm cyclic synchronous torque within 1 s' in message, message
    assert '0x6061 modes of operation display = -1' in message, message
    assert '0x6060 modes of operation = 10' in message, message
    assert 'drive.state_timeout' in message, message
    assert emulator.node.sdo[0x6060].raw == MODE_CST  # written, never in effect
    assert_disabled_and_untouched(emulator)


def test_a_rated_torque_of_0_without_the_parameter_is_refused(request):
    message, emulator = refused(request, rated_torque=0.0)
    assert '0x6076 motor rated torque = 0' in message, message
    assert 'drive.rated_torque' in message, message
    assert_disabled_and_untouched(emulator)


def test_a_mapping_longer_than_a_frame_is_refused_naming_its_objects(request):
    # INTEGER32 current and torque beside the INTEGER32 velocity: 12 bytes in event TPDO2
    config = torque_config(feedback_mode='event', current_data_type='INTEGER32',
                           torque_data_type='INTEGER32', eds_file=str(wide_eds(request)))
    message, emulator = refused(request, config=config)
    assert 'TPDO2 would carry 12 bytes' in message, message
    assert '0x6077:00 (drive.torque_index / drive.torque_subindex, 4 bytes)' in message, message
    assert 'drive.torque_index: 0' in message, message
    assert_disabled_and_untouched(emulator)  # refused before the drive was touched


def wide_eds(request) -> pathlib.Path:
    """The shipped EDS with 0x6077 and 0x6078 as INTEGER32 (a drive of another make)."""
    eds = (ROOT / 'config' / 'cia402_drive.eds').read_text()
    for index in ('[6077]', '[6078]'):
        start = eds.index(index)
        end = eds.index('DataType=0x0003', start)
        eds = eds[:end] + 'DataType=0x0004' + eds[end + len('DataType=0x0003'):]
    path = pathlib.Path(request.getfixturevalue('tmp_path')) / 'wide.eds'
    path.write_text(eds)
    return path


@pytest.mark.parametrize('feedback_mode', ['sync', 'event'])
def test_the_drive_leaving_cst_while_enabled_is_a_fault_with_the_zero_torque(request,
                                                                             feedback_mode):
    rig = make_rig('cia402', torque_config(feedback_mode=feedback_mode), name=request.node.name)
    try:
        backend, emulator, protocol = rig.backend, rig.emulator, rig.backend.protocol
        backend.activate()
        hold(rig, 0.5, lambda: emulator.last_command_torque == pytest.approx(0.5)
             and protocol.feedback().motor_velocity > 0.5)
        emulator.change_mode(MODE_VOLTAGE)  # by itself: its panel, its own reaction
        # the next statusword's TPDO carries the mode display: no SDO polling
        hold(rig, 0.5, protocol.faults)
        reasons = protocol.faults()
        assert any('left cyclic synchronous torque' in r and '0x6061 modes of operation '
                   'display = -1, expected 10' in r for r in reasons), reasons
        received = emulator.commands_received
        backend.update(PERIOD)  # the backend's period: fault, then this frame's zero command
        status = backend.status()
        assert status.health == Health.ERROR
        assert '0x6061 modes of operation display = -1' in status.values['fault_reasons']
        wait_until(lambda: emulator.commands_received > received
                   and emulator.last_command_torque == 0.0
                   and emulator.last_controlword == 0x0000)  # 0 torque, disable voltage
        wait_until(lambda: emulator.state == 'SWITCH ON DISABLED')
        assert emulator.applied_voltage == 0.0 and backend.applied_torque() == 0.0
        # recover selects CST again and enables; the torque drives the motor again
        result = {}

        def recovered():
            result['value'] = backend.recover()
            return result['value'][0]
        rig.wait(recovered, timeout=20.0)
        assert emulator.node.sdo[0x6061].raw == MODE_CST
        assert emulator.state == 'OPERATION ENABLED'
        assert backend.status().health == Health.OK, backend.status().message
        hold(rig, 0.5, lambda: abs(torque_actual(emulator) - 0.5) <= 0.05)
    finally:
        rig.close()


def test_a_drive_that_reboots_comes_back_in_its_power_up_mode_and_recover_selects_cst(request):
    """A reset node brings the drive's power-up (voltage) mode back: a fault while enabled,
    and recover configures it again, CST included, before it enables."""
    rig = make_rig('cia402', torque_config(feedback_mode='event'), name=request.node.name)
    try:
        backend, emulator = rig.backend, rig.emulator
        backend.activate()
        hold(rig, 0.5, lambda: emulator.last_command_torque == pytest.approx(0.5))
        emulator.reboot()
        rig.wait(lambda: backend.status().health == Health.ERROR)
        wait_until(lambda: emulator.node.nmt.state == 'PRE-OPERATIONAL')
        assert emulator.node.sdo[0x6061].raw == MODE_VOLTAGE and emulator.applied_voltage == 0.0
        result = {}

        def recovered():
            result['value'] = backend.recover()
            return result['value'][0]
        rig.wait(recovered, timeout=20.0)
        assert emulator.node.sdo[0x6061].raw == MODE_CST
        assert emulator.state == 'OPERATION ENABLED'
        hold(rig, 0.5, lambda: abs(torque_actual(emulator) - 0.5) <= 0.05)
    finally:
        rig.close()


# the shipped file ---------------------------------------------------------------------------
def test_the_cst_file_lists_every_setting_and_differs_from_the_defaults_in_command_mode_only():
    with open(CST_FILE) as stream:
        values = yaml.safe_load(stream)['/**']['ros__parameters']
    with open(ROOT / 'config' / 'drive_cia402.yaml') as stream:
        voltage = yaml.safe_load(stream)['/**']['ros__parameters']
    assert values['protocol'] == 'cia402' and values['bus'] == voltage['bus']
    defaults = {spec.name: spec.default for spec in settings.specs(Cia402Config)}
    assert set(values['drive']) == set(defaults)
    changed = {name for name, value in values['drive'].items() if value != defaults[name]}
    assert changed == {'command_mode'} and values['drive']['command_mode'] == 'torque'
    # every line says what the setting is, as config/drive_cia402.yaml does
    lines = [line for line in CST_FILE.read_text().splitlines() if line.startswith('      ')]
    assert lines and all('  # ' in line for line in lines)


def test_the_cst_file_drives_the_emulated_drive_in_cst(request):
    _protocol, _bus, drive = load_drive_config(CST_FILE)
    rig = make_rig('cia402', drive.replace(**{**timing_of(cia402_test_config()), **SLACK}),
                   name=request.node.name)
    try:
        assert rig.emulator.node.sdo[0x6061].raw == MODE_CST
        rig.backend.activate()
        hold(rig, 0.5, lambda: rig.backend.protocol.feedback().motor_velocity > 1.0)
    finally:
        rig.close()


def timing_of(config: Cia402Config) -> dict:
    """The test rig's supervision timing (a loaded machine), not the shipped one."""
    names = ('drive_heartbeat_period', 'drive_heartbeat_timeout', 'master_heartbeat_period',
             'master_heartbeat_timeout', 'tpdo_period', 'command_timeout', 'state_timeout',
             'connect_timeout', 'stale_min_time', 'sync_timeout')
    return {name: getattr(config, name) for name in names}


def test_the_emulated_drive_options_are_off_by_default(request):
    rig = make_rig('cia402', cia402_test_config(), name=request.node.name, configure=False)
    try:
        node = rig.emulator.node
        assert node.sdo[0x6502].raw == 0x00010200 and node.sdo[0x6076].raw == 2000
        node.sdo[0x6060].raw = MODE_CST
        assert node.sdo[0x6061].raw == MODE_CST  # confirms at once
    finally:
        rig.close()


def test_parameters_are_checked_for_torque_mode():
    with pytest.raises(ValueError, match=r"'drive\.rated_torque' = 0\.0 is invalid: allowed "
                                         r"more than 0 where rated_torque_index is 0"):
        Cia402Config.from_mapping({'command_mode': 'torque', 'rated_torque_index': 0},
                                  prefix='drive.')
    with pytest.raises(ValueError, match=r"'drive\.target_torque_index' = 0 is invalid"):
        Cia402Config.from_mapping({'command_mode': 'torque', 'target_torque_index': 0},
                                  prefix='drive.')
    # voltage mode needs none of the torque objects, torque mode not the voltage object
    Cia402Config(target_torque_index=0, rated_torque_index=0, mode_index=0)
    Cia402Config(command_mode='torque', voltage_index=0)
    assert 'voltage' not in Cia402Config(command_mode='torque').objects()
    assert set(Cia402Config().objects()) == {'voltage', 'position', 'velocity', 'current'}
