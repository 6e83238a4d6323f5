"""Drive layer, no bus: configs, frame encodings, error frames, filters, factory."""
import dataclasses
import math
import pathlib
import struct

import can
import canopen
import pytest
from canopen.profiles.p402 import State402

from conveyor_ros.drive import vesc
from conveyor_ros.drive.backend import PROTOCOLS, load_drive_config, make_backend
from conveyor_ros.drive.bus import BusConfig, decode_error_frame, make_error_frame, matches
from conveyor_ros.drive.cia402 import (
    Cia402Config,
    Cia402Protocol,
    default_eds_path,
    encode_count,
    ensure_object,
    statusword_state,
)
from conveyor_ros.drive.cia402.state import (
    STATUSWORDS,
    SW_REMOTE,
    TRANSITIONS,
    controlword_command,
)
from conveyor_ros.drive.protocol import config_from_dict, parameters
from conveyor_ros.drive.vesc import Packet, VescConfig

pytestmark = pytest.mark.timeout(60)
ROOT = pathlib.Path(__file__).resolve().parents[1]


# configs --------------------------------------------------------------------------------------
@pytest.mark.parametrize('cls', [BusConfig, Cia402Config, VescConfig])
def test_every_field_describes_itself(cls):
    for entry in parameters(cls):
        assert entry['description'], entry['name']
        assert entry['type'] in (int, float, str, bool), entry['name']
        if entry['type'] in (int, float):
            assert 'min' in entry and 'max' in entry, entry['name']
            assert entry['min'] <= entry['default'] <= entry['max'], entry['name']
        if 'choices' in entry:
            assert entry['default'] in entry['choices']
    cls().validate()


def test_out_of_range_names_parameter_and_range():
    with pytest.raises(ValueError, match=r"parameter 'drive\.node_id' = 200 is invalid: "
                                         r"allowed integer in \[1, 127\]"):
        config_from_dict(Cia402Config, {'node_id': 200}, prefix='drive.')
    with pytest.raises(ValueError, match=r"'angle_source' = 'hall' is invalid: allowed one of "
                                         r".*tachometer.*pid_pos"):
        VescConfig(angle_source='hall').validate()
    with pytest.raises(ValueError, match=r"'max_duty' = 0.99 is invalid: allowed \["):
        VescConfig(max_duty=0.99).validate()
    with pytest.raises(ValueError, match=r"'bus\.speed' = 1 is invalid: allowed a known setting"):
        config_from_dict(BusConfig, {'speed': 1}, prefix='bus.')
    with pytest.raises(ValueError, match="'master_node_id' = 1 is invalid: allowed a node id "
                                         "other than node_id"):
        Cia402Config(node_id=1, master_node_id=1).validate()
    with pytest.raises(ValueError, match="'tpdo_period' = 'fast' is invalid: allowed"):
        Cia402Config(tpdo_period='fast').validate()


def test_ints_become_floats_where_a_float_is_expected():
    config = config_from_dict(Cia402Config, {'tpdo_period': 1, 'node_id': 5})
    assert isinstance(config.tpdo_period, float) and config.node_id == 5


@pytest.mark.parametrize('name', ['cia402', 'vesc'])
def test_default_yaml_files_load_and_match_the_dataclass_defaults(name):
    protocol, bus, drive = load_drive_config(ROOT / 'config' / f'drive_{name}.yaml')
    assert protocol == name
    assert bus == BusConfig(interface='socketcan', channel='can0')
    assert drive == PROTOCOLS[name][1]()


def test_factory_chooses_by_name_and_rejects_others():
    backend = make_backend('vesc', {'interface': 'virtual', 'channel': 'factory'},
                           {'controller_id': 9})
    assert backend.name == 'vesc' and backend.protocol.config.controller_id == 9
    assert make_backend('cia402', BusConfig(interface='virtual'), {}).name == 'cia402'
    with pytest.raises(ValueError, match="'protocol' = 'canopen' is invalid: allowed one of "
                                         "cia402, vesc"):
        make_backend('canopen', {}, {})
    with pytest.raises(ValueError, match=r"'drive\.controller_id' = 300 is invalid"):
        make_backend('vesc', {}, {'controller_id': 300})


# VESC frames ----------------------------------------------------------------------------------
def test_vesc_ids_and_duty_round_trip():
    assert vesc.can_id(Packet.STATUS_5, 0x2A) == 0x1B2A
    for duty in (0.0, 0.5, -0.95, 0.123456):
        data = vesc.encode_duty(duty)
        assert len(data) == 4
        assert vesc.decode_int32_command(data, 1e5) == pytest.approx(duty, abs=1e-5)
    assert vesc.encode_duty(0.5) == struct.pack('>i', 50000)  # big-endian, duty * 1e5
    assert vesc.encode_current(-2.5) == struct.pack('>i', -2500)


def test_vesc_status_round_trips():
    assert vesc.decode_status(vesc.encode_status(-12345, 3.4, -0.25)) == (-12345, 3.4, -0.25)
    assert vesc.encode_status(1, 1.0, 0.5) == struct.pack('>ihh', 1, 10, 500)
    fet, motor, current_in, pid = vesc.decode_status_4(vesc.encode_status_4(41.2, 55.0, -1.5,
                                                                            359.5))
    assert (fet, motor, current_in) == (41.2, 55.0, -1.5) and pid == pytest.approx(359.5, abs=0.02)
    assert vesc.decode_status_5(vesc.encode_status_5(-777, 24.3)) == (-777, 24.3)
    assert vesc.encode_status_5(5, 12.0)[6:] == b'\0\0'  # reserved
    # saturates instead of wrapping
    assert vesc.decode_status(vesc.encode_status(1e12, 1e6, 99.0))[0] == 2**31 - 1


@pytest.mark.parametrize('data_type', list(vesc.SCALAR_TYPES))
@pytest.mark.parametrize('order', ['big', 'little'])
def test_scalar_round_trip(data_type, order):
    value = 100.0 if data_type.startswith('u') else -100.0
    packed = vesc.encode_scalar(value, data_type, order)
    assert len(packed) == vesc.scalar_size(data_type)
    frame = b'\xAA' + packed + bytes(7 - len(packed))
    assert vesc.decode_scalar(frame, 1, data_type, order) == pytest.approx(value)


def test_vesc_scaling_round_trips():
    config = VescConfig(pole_pairs=7, gear_ratio=3.0, tacho_counts_per_erev=6)
    # 1 motor rad/s = 3 rotor rad/s; ERPM = rotor RPM * 7
    assert config.motor_velocity_to_erpm(1.0) == pytest.approx(3 * 60 / (2 * math.pi) * 7)
    assert config.erpm_to_motor_velocity(config.motor_velocity_to_erpm(12.5)) == \
        pytest.approx(12.5)
    # one motor turn = 3 rotor turns = 21 electrical turns = 126 tachometer counts
    assert config.motor_angle_to_tacho(2 * math.pi) == 126
    assert config.tacho_to_motor_angle(126) == pytest.approx(2 * math.pi)


def test_vesc_handle_decodes_and_rejects():
    proto = vesc.VescProtocol(VescConfig(controller_id=3))

    def frame(packet, data, cid=3, extended=True):
        return can.Message(arbitration_id=vesc.can_id(packet, cid), is_extended_id=extended,
                           data=data)

    assert proto.handle(frame(Packet.STATUS, vesc.encode_status(700, 2.0, 0.1)))
    assert proto.handle(frame(Packet.STATUS_5, vesc.encode_status_5(60, 24.0)))
    fb = proto.feedback()
    assert fb.motor_velocity == pytest.approx(700 * 2 * math.pi / 60)
    assert fb.motor_angle == pytest.approx(2 * math.pi * 10)
    assert fb.motor_current == 2.0 and fb.load_position is None
    assert proto.bus_voltage == 24.0
    assert not proto.handle(frame(Packet.STATUS, bytes(7)))  # wrong length
    assert not proto.handle(frame(Packet.STATUS, struct.pack('>ihh', 0, 0, 5000)))  # 500 % duty
    assert not proto.handle(frame(14, bytes(8)))  # STATUS_2: not used
    assert not proto.handle(frame(Packet.STATUS, vesc.encode_status(1, 1, 0), cid=4))
    assert not proto.handle(frame(Packet.STATUS, vesc.encode_status(1, 1, 0), extended=False))
    assert proto.feedback().motor_velocity == pytest.approx(700 * 2 * math.pi / 60)


def test_vesc_pid_position_unwraps():
    proto = vesc.VescProtocol(VescConfig(angle_source='pid_pos', gear_ratio=2.0))

    def status4(deg):
        return can.Message(arbitration_id=vesc.can_id(Packet.STATUS_4, 1), is_extended_id=True,
                           data=vesc.encode_status_4(20, 20, 0, deg))
    for message in (can.Message(arbitration_id=vesc.can_id(Packet.STATUS, 1),
                                is_extended_id=True, data=vesc.encode_status(0, 0, 0)),
                    can.Message(arbitration_id=vesc.can_id(Packet.STATUS_5, 1),
                                is_extended_id=True, data=vesc.encode_status_5(0, 24))):
        assert proto.handle(message)
    for deg in (350.0, 10.0, 100.0, 200.0, 300.0, 20.0):  # forward through 0 twice
        assert proto.handle(status4(deg))
    # 350 -> 370 -> 460 -> 560 -> 660 -> 740 degrees of rotor; gear 2: half for the motor
    assert proto.feedback().motor_angle == pytest.approx(math.radians(740) / 2.0, abs=1e-3)


def test_vesc_load_sensor_frame():
    config = VescConfig(load_can_id=0x123, load_byte_offset=2, load_data_type='int16',
                        load_byte_order='little', load_metres_per_count=1e-3)
    proto = vesc.VescProtocol(config)
    assert {'can_id': 0x123, 'extended': False, 'can_mask': 0x7FF} in proto.filters()
    data = b'\0\0' + struct.pack('<h', -250) + bytes(4)
    assert proto.handle(can.Message(arbitration_id=0x123, is_extended_id=False, data=data))
    assert proto._load == pytest.approx(-0.25)
    assert not proto.handle(can.Message(arbitration_id=0x123, is_extended_id=False,
                                        data=b'\0\0\0'))
    with pytest.raises(ValueError, match='load_extended_id'):
        VescConfig(load_can_id=0x800).validate()
    with pytest.raises(ValueError, match="'load_byte_offset' = 6 is invalid"):
        VescConfig(load_can_id=0x10, load_byte_offset=6, load_data_type='int32').validate()


# CiA 402 --------------------------------------------------------------------------------------
@pytest.mark.parametrize('statusword, state', [
    (0x0000, 'NOT READY TO SWITCH ON'), (0x0250, 'SWITCH ON DISABLED'),
    (0x0231, 'READY TO SWITCH ON'), (0x0233, 'SWITCHED ON'), (0x0237, 'OPERATION ENABLED'),
    (0x0217, 'QUICK STOP ACTIVE'), (0x020F, 'FAULT REACTION ACTIVE'), (0x0208, 'FAULT'),
    (0x0001, 'UNKNOWN')])
def test_statusword_states(statusword, state):
    assert statusword_state(statusword) == state


def test_the_emulated_drive_sends_the_statusword_of_each_state():
    """What the emulated drive sends, read back by the master, is the state it is in (the
    tables come from canopen: a canopen upgrade that changed them shows here)."""
    for state, word in STATUSWORDS.items():
        assert statusword_state(word | SW_REMOTE) == state, (state, hex(word))
    assert STATUSWORDS['OPERATION ENABLED'] == 0x0037 and STATUSWORDS['FAULT'] == 0x0008


@pytest.mark.parametrize('controlword, command', [
    (0x0000, 'disable voltage'), (0x0004, 'disable voltage'), (0x0002, 'quick stop'),
    (0x000A, 'quick stop'), (0x0006, 'shutdown'), (0x000E, 'shutdown'), (0x0007, 'switch on'),
    (0x000F, 'enable operation'), (0x008F, 'enable operation'), (0x0003, 'quick stop')])
def test_controlword_commands(controlword, command):
    assert controlword_command(controlword) == command


def test_drive_transitions_are_cia402s():
    """Transitions 2-12 and 16 of the CiA 402 state machine, as the emulated drive follows
    them (1, 13, 14 happen by themselves, 15 is the fault reset)."""
    rtso, so, oe, sod, qsa = ('READY TO SWITCH ON', 'SWITCHED ON', 'OPERATION ENABLED',
                              'SWITCH ON DISABLED', 'QUICK STOP ACTIVE')
    assert TRANSITIONS == {
        (sod, 'shutdown'): rtso, (rtso, 'switch on'): so, (rtso, 'enable operation'): so,
        (rtso, 'disable voltage'): sod, (rtso, 'quick stop'): sod, (so, 'enable operation'): oe,
        (so, 'shutdown'): rtso, (so, 'disable voltage'): sod, (so, 'quick stop'): sod,
        (oe, 'switch on'): so, (oe, 'shutdown'): rtso, (oe, 'disable voltage'): sod,
        (oe, 'quick stop'): qsa, (qsa, 'disable voltage'): sod, (qsa, 'enable operation'): oe}
    # every transition the master commands, with canopen's controlword, lands where it aims
    for (state, following), controlword in State402.TRANSITIONTABLE.items():
        if (state, controlword_command(controlword)) in TRANSITIONS:
            assert TRANSITIONS[(state, controlword_command(controlword))] == following


def test_eds_is_a_402_drive_with_the_default_objects():
    dictionary = canopen.import_od(default_eds_path(), 5)
    assert dictionary[0x1000].default & 0xFFFF == 402
    assert dictionary[0x1800][1].default == 0x185  # $NODEID+0x180
    for name, (index, sub, data_type) in Cia402Config(load_index=0x2001).objects().items():
        var = ensure_object(dictionary, index, sub, data_type, name, 'ro')
        assert var.pdo_mappable, name
    assert 5 in dictionary[0x1400]  # RPDO event timer: the drive's command deadline


def test_ensure_object_adds_missing_and_refuses_type_mismatch():
    dictionary = canopen.import_od(default_eds_path(), 1)
    with pytest.raises(ValueError, match='0x2000:00 is INTEGER16 in the EDS, not the configured '
                                         'INTEGER32'):
        ensure_object(dictionary, 0x2000, 0, 'INTEGER32', 'voltage', 'rw')
    added = ensure_object(dictionary, 0x3000, 2, 'REAL32', 'vendor', 'rw')
    assert dictionary[0x3000][2] is added and added.data_type == canopen.objectdictionary.REAL32
    assert encode_count(dictionary[0x2000], 1e9) == 32767
    assert encode_count(dictionary[0x2000], -12.6) == -13
    assert encode_count(added, 1.25) == 1.25


def test_cia402_filters_and_bad_eds():
    proto = Cia402Protocol(Cia402Config(node_id=9))
    ids = {f['can_id'] for f in proto.filters()}
    assert ids == {0x89, 0x189, 0x289, 0x389, 0x489, 0x589, 0x709}
    from conveyor_ros.backend import BackendError
    with pytest.raises(BackendError, match='cannot use EDS'):
        Cia402Protocol(Cia402Config(eds_file='/nonexistent.eds'))
    with pytest.raises(BackendError, match='not the configured'):
        Cia402Protocol(Cia402Config(voltage_data_type='UNSIGNED8'))


# error frames and filters ---------------------------------------------------------------------
def test_error_frames_decode_per_linux_can_error_h():
    off = decode_error_frame(make_error_frame(bus_off=True))
    assert off.bus_off and not off.error_passive and 'bus-off' in off.description
    passive = decode_error_frame(make_error_frame(error_passive=True))
    assert passive.error_passive and not passive.bus_off
    # as the kernel sends it: CAN_ERR_CRTL with data[1] = CAN_ERR_CRTL_TX_PASSIVE
    raw = can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes([0, 0x20, 0, 0, 0, 0,
                                                                             0, 0]))
    assert decode_error_frame(raw).error_passive
    warning = can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes([0, 0x08] + [0] * 6))
    assert decode_error_frame(warning).error_warning and not decode_error_frame(warning).error_passive
    assert decode_error_frame(make_error_frame(error_active=True)).error_active
    assert decode_error_frame(make_error_frame(restarted=True)).restarted


def test_filter_matching_like_python_can():
    filters = [{'can_id': 0x181, 'can_mask': 0x7FF, 'extended': False},
               {'can_id': 0x01, 'can_mask': 0xFF, 'extended': True}]
    assert matches(filters, can.Message(arbitration_id=0x181, is_extended_id=False))
    assert not matches(filters, can.Message(arbitration_id=0x182, is_extended_id=False))
    assert not matches(filters, can.Message(arbitration_id=0x181, is_extended_id=True))
    assert matches(filters, can.Message(arbitration_id=0x1B01, is_extended_id=True))
    assert matches([], can.Message(arbitration_id=0x5))


def test_configs_are_dataclasses_with_flat_fields():
    for cls in (BusConfig, Cia402Config, VescConfig):
        for f in dataclasses.fields(cls):
            assert '.' not in f.name and f.metadata.get('description')
