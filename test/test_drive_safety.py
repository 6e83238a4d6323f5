"""Drive layer safety: feedback times from the frames' receive stamps, a stalled driver
faults whatever its backlog says, a command a stall held back after the update judged the
drive goes out as the zero, the stale limit's floor in time, an implausible VESC bus
voltage never reaches a duty, the EDS found (or a one-line error naming drive.eds_file),
malformed frames at the CiA 402 emulator counted and logged throttled, and an open error that
says whether this kernel has CAN at all."""
import errno
import logging
import socket
import threading
import time

import can
import pytest
from drive_rigs import (
    cia402_test_config,
    make_rig,
    unique_channel,
    vesc_test_config,
    wait_until,
)

from conveyor_ros.backend import BackendError, Health
from conveyor_ros.drive.backend import make_backend
from conveyor_ros.drive.bus import BusConfig, DriveBus, receive_time
from conveyor_ros.drive.cia402 import config as cia402_config
from conveyor_ros.drive.emulator_cli import main as emulator_main
from conveyor_ros.drive.vesc import (
    Packet,
    VescConfig,
    VescProtocol,
    can_id,
    encode_status,
    encode_status_5,
)

pytestmark = pytest.mark.timeout(120)
PROTOCOLS = ['cia402', 'vesc']


def active_rig(protocol, request, **kwargs):
    rig = make_rig(protocol, name=request.node.name, **kwargs)
    rig.backend.activate()
    rig.run(0.2, 0.0)
    assert rig.backend.status().health == Health.OK, rig.backend.status().message
    return rig


def stall_rig(protocol, request):
    """An active rig for the stall tests. The emulated CiA 402 drive's own command deadline
    must not be what faults there, and it runs in event mode, where the drive keeps sending
    without SYNC (in sync mode nothing comes while the driver is stopped, and the drive's sync
    loss faults it: test_drive_sync.py)."""
    config = cia402_test_config(command_timeout=5.0, feedback_mode='event') \
        if protocol == 'cia402' else None
    return active_rig(protocol, request, drive_config=config)


def record_commands(emulator):
    """Every command the emulated drive receives: (receive time, volts it applies)."""
    seen = []
    emulator.command_listeners.append(lambda volts: seen.append((time.monotonic(), volts)))
    return seen


# 1. receive time ------------------------------------------------------------------------------
def test_receive_time_is_the_frames_stamp_on_the_monotonic_clock():
    old = can.Message(timestamp=time.time() - 0.5)
    assert receive_time(old, 'socketcan') == pytest.approx(time.monotonic() - 0.5, abs=0.05)
    assert receive_time(old, 'udp_multicast') == pytest.approx(time.monotonic() - 0.5, abs=0.05)
    # no stamp, a stamp from the future (wall clock stepped back), another time base: now
    for msg, interface in ((can.Message(timestamp=0.0), 'socketcan'),
                           (can.Message(timestamp=time.time() + 60), 'virtual'),
                           (can.Message(timestamp=123.0), 'pcan')):
        assert receive_time(msg, interface) == pytest.approx(time.monotonic(), abs=0.05)


def test_feedback_time_is_the_receive_time_not_the_decode_time():
    proto = VescProtocol(VescConfig())
    stamp = time.monotonic() - 0.4
    for packet, data in ((Packet.STATUS, encode_status(100, 1.0, 0.1)),
                         (Packet.STATUS_5, encode_status_5(6, 24.0))):
        assert proto.handle(can.Message(arbitration_id=can_id(packet, 1), is_extended_id=True,
                                        data=data), stamp)
    assert proto.feedback().time == stamp


@pytest.mark.parametrize('protocol', PROTOCOLS)
def test_a_stalled_driver_faults_whatever_its_backlog_says(request, protocol):
    """What SIGSTOP does to the driver: no update and no decoding for 1 s while the drive keeps
    sending. Once resumed, the backlog holds fresh-looking frames; the driver must still
    fault (0 V, disabled) and stay faulted until recover."""
    rig = stall_rig(protocol, request)
    try:
        rig.run(0.5, 6.0)
        assert rig.backend.applied_voltage() == pytest.approx(6.0, abs=1e-3)
        gate = threading.Event()
        handler = rig.backend.bus.handler

        def held(*args):
            gate.wait()
            return handler(*args)
        rig.backend.bus.handler = held
        time.sleep(1.0)  # neither update() nor decoding: the process is stopped
        received = rig.backend.bus.counters['frames_received']
        gate.set()
        # the receive thread drains the backlog before the control loop runs again
        wait_until(lambda: rig.backend.bus.counters['frames_received'] > received + 5)
        time.sleep(0.2)
        commands = record_commands(rig.emulator)
        rig.tick(6.0)
        status = rig.backend.status()
        assert status.health == Health.ERROR and 'stale' in status.fault, status.message
        assert rig.backend.applied_voltage() == 0.0
        wait_until(lambda: commands)
        assert commands[0][1] == 0.0, f'first command after the stall: {commands[0][1]} V'
        # fresh feedback flows again, and still: 0 V until recover
        rig.run(0.5, 6.0)
        assert all(volts == 0.0 for _, volts in commands), commands
        assert rig.backend.status().health == Health.ERROR
        rig.wait(lambda: rig.backend.recover()[0], timeout=10.0)
        rig.wait(lambda: rig.emulator.last_command_volts == pytest.approx(6.0, abs=1e-3),
                 voltage=6.0)
    finally:
        rig.close()


@pytest.mark.parametrize('protocol', PROTOCOLS)
def test_a_torque_drive_recovers_to_0_n_m_not_its_last_torque(request, protocol):
    """A torque drive (CiA 402 CST, a VESC in current mode) faulted while commanded 0.4 N m:
    after ``recover`` it holds 0 N m until a new torque is written, as a voltage drive holds
    0 V; an update with no write in between does not bring the old torque back."""
    config = cia402_test_config(command_timeout=5.0, feedback_mode='event',
                                command_mode='torque') if protocol == 'cia402' \
        else vesc_test_config(command_mode='current')
    rig = active_rig(protocol, request, drive_config=config)
    try:
        def torque(value):
            rig.backend.write_torque(value)
            rig.tick()  # update and read, no voltage
        rig.wait(lambda: rig.emulator.last_command_torque == pytest.approx(0.4, abs=0.01)
                 or torque(0.4))
        time.sleep(1.0)  # no update(): the loop stood still, its next update faults
        rig.tick()
        assert rig.backend.status().health == Health.ERROR, rig.backend.status().message
        rig.wait(lambda: rig.backend.recover()[0], timeout=10.0)
        rig.run(0.3)  # updates, no write
        emulator = rig.emulator
        # what the drive is told now: CiA 402's target torque, a VESC's current (a release,
        # SET_CURRENT 0, is no torque command to the emulated VESC: its target current says it)
        told = emulator.last_command_torque if protocol == 'cia402' else emulator.target_current
        assert told == 0.0, f'the drive is told {told} after recover'
        assert rig.backend.status().values['commanded_torque'] == 0.0
    finally:
        rig.close()


@pytest.mark.parametrize('protocol', PROTOCOLS)
def test_a_stalled_control_loop_faults_before_its_next_frame_even_with_fresh_feedback(
        request, protocol):
    """The other order: after SIGCONT the receive thread may drain the backlog
    (or only fresh frames may be waiting) before the control loop runs again, so no frame looks
    old or late. The loop's own gap still says the drive went unsupervised: 0 V first."""
    rig = stall_rig(protocol, request)
    try:
        rig.run(0.5, 6.0)
        assert rig.backend.applied_voltage() == pytest.approx(6.0, abs=1e-3)
        time.sleep(1.0)  # no update(); decoding goes on, feedback stays fresh
        assert rig.backend.status().health == Health.OK, rig.backend.status().message
        commands = record_commands(rig.emulator)
        rig.tick(6.0)
        status = rig.backend.status()
        assert status.health == Health.ERROR and 'stalled' in status.fault, status.message
        wait_until(lambda: commands)
        assert commands[0][1] == 0.0, f'first command after the stall: {commands[0][1]} V'
        rig.run(0.3, 6.0)
        assert all(volts == 0.0 for _, volts in commands), commands
        rig.wait(lambda: rig.backend.recover()[0], timeout=10.0)
        rig.wait(lambda: rig.emulator.last_command_volts == pytest.approx(6.0, abs=1e-3),
                 voltage=6.0)
    finally:
        rig.close()


@pytest.mark.parametrize('protocol', PROTOCOLS)
def test_a_stall_between_the_updates_judgement_and_its_command_sends_the_zero(request, protocol):
    """The update found the drive fit to command, then its thread stood still for 1 s before
    the protocol began the 6 V command (a stopped or starved driver process; stale_min_time
    0.5 s). That command went unsupervised for 1 s and would drive the motor (the VESC applies
    a frame at once, a CiA 402 drive in sync mode at the SYNC after its RPDO): the first
    command the drive takes after the stall is 0 V."""
    config = cia402_test_config(feedback_mode='sync', sync_timeout=3.0, command_timeout=3.0) \
        if protocol == 'cia402' else None
    rig = active_rig(protocol, request, drive_config=config)
    try:
        rig.wait(lambda: rig.emulator.applied_voltage == pytest.approx(6.0, abs=0.01),
                 voltage=6.0)
        commands = record_commands(rig.emulator)
        protocol_ = rig.backend.protocol
        command = protocol_.command_voltage
        stalls = [1.0]  # the next command's, before the protocol starts it
        protocol_.command_voltage = lambda volts: (
            time.sleep(stalls.pop()) if stalls else None, command(volts))[1]
        stalled = time.monotonic()
        rig.tick(6.0)
        after = wait_until(lambda: [volts for at, volts in commands if at > stalled + 0.5], 5.0)
        assert after[0] == 0.0, commands
    finally:
        rig.close()


@pytest.mark.parametrize('protocol', PROTOCOLS)
def test_stale_limit_has_a_floor_in_time(protocol):
    """The stale limit is max(stale_periods periods, stale_min_time)."""
    fast = {'cia402': {'tpdo_period': 0.005}, 'vesc': {'status_period': 0.01}}[protocol]
    backend = make_backend(protocol, BusConfig(interface='virtual', channel='floor'), fast)
    backend._period = 0.001
    assert backend.protocol.config.stale_min_time == 0.1
    assert backend._stale_limit() == pytest.approx(0.1)  # 3 periods would be 15 / 30 ms
    backend.protocol.config = backend.protocol.config.replace(stale_min_time=0.0)
    assert backend._stale_limit() == pytest.approx(3 * list(fast.values())[0])
    backend._period = 0.2  # a slow control loop still counts its own periods
    backend.protocol.config = backend.protocol.config.replace(stale_min_time=0.1)
    assert backend._stale_limit() == pytest.approx(0.6)


# 4. VESC bus voltage ---------------------------------------------------------------------------
def assert_released(rig, text):
    status = rig.backend.status()
    assert status.health == Health.ERROR and text in status.fault, status.message
    assert rig.backend.applied_voltage() == 0.0
    sent = rig.emulator.commands_received
    rig.run(0.3, 6.0)
    wait_until(lambda: rig.emulator.commands_received > sent)
    assert rig.emulator.last_command_packet == Packet.SET_CURRENT
    assert rig.emulator.applied_voltage == 0.0


@pytest.mark.parametrize('spoofed, reason', [(6.5, 'below min_bus_voltage'),
                                             (20.0, 'jumped from 24.0 V to 20.0 V')])
def test_a_spoofed_bus_voltage_never_makes_the_vesc_apply_more_than_commanded(
        request, spoofed, reason):
    rig = active_rig('vesc', request)  # the emulated bus really is 24 V
    spoofer = can.Bus(interface='virtual', channel=rig.emulator.bus.config.channel)
    try:
        commands = record_commands(rig.emulator)
        rig.run(0.3, 6.0)
        # another node sends STATUS_5 with the VESC's controller id, between the real ones

        def spoof():
            for _ in range(100):
                spoofer.send(can.Message(arbitration_id=can_id(Packet.STATUS_5, 1),
                                         is_extended_id=True, data=encode_status_5(0, spoofed)))
                time.sleep(0.005)
        spoofing = threading.Thread(target=spoof)
        spoofing.start()
        rig.wait(lambda: rig.backend.status().health == Health.ERROR
                 or max(v for _, v in commands) > 6.01, voltage=6.0)
        spoofing.join()
        rig.run(0.3, 6.0)
        assert commands and max(v for _, v in commands) == pytest.approx(6.0, abs=1e-3), \
            f'the drive applied up to {max(v for _, v in commands):.2f} V for 6 V'
        assert_released(rig, reason)
        # the real 24 V reads plausibly again: recover, and 6 V is 6 V
        rig.wait(lambda: rig.backend.recover()[0], timeout=10.0)
        rig.run(0.3, 6.0)
        rig.wait(lambda: rig.emulator.last_command_volts == pytest.approx(6.0, abs=1e-3),
                 voltage=6.0)
        assert rig.backend.applied_voltage() == pytest.approx(6.0, abs=1e-3)
        assert max(v for _, v in commands) == pytest.approx(6.0, abs=1e-3)
    finally:
        spoofer.shutdown()
        rig.close()


def test_bus_voltage_above_the_window_faults(request):
    rig = active_rig('vesc', request)
    try:
        rig.emulator.bus_voltage = 60.0
        rig.wait(lambda: rig.backend.status().health == Health.ERROR, voltage=6.0)
        assert_released(rig, 'input voltage 60.0 V above max_bus_voltage 48 V')
        assert not rig.backend.recover()[0]
        rig.emulator.bus_voltage = 24.0
        rig.wait(lambda: rig.backend.recover()[0], timeout=10.0)
        rig.wait(lambda: rig.emulator.last_command_volts == pytest.approx(6.0, abs=1e-3),
                 voltage=6.0)
    finally:
        rig.close()


def test_implausible_bus_voltage_from_the_start_refuses_to_enable(request):
    rig = make_rig('vesc', name=request.node.name, bus_voltage=6.5)
    try:
        with pytest.raises(BackendError, match='input voltage 6.5 V below min_bus_voltage 18 V'):
            rig.backend.activate()
        assert rig.emulator.mode != 'duty'
    finally:
        rig.close()


def test_applied_voltage_reports_what_the_duty_limit_leaves(request):
    rig = active_rig('vesc', request)
    try:
        rig.run(0.3, 30.0)
        rig.wait(lambda: rig.emulator.last_command_volts == pytest.approx(0.95 * 24.0),
                 voltage=30.0)
        assert rig.backend.applied_voltage() == pytest.approx(0.95 * 24.0)
    finally:
        rig.close()


def test_bus_voltage_window_and_rate_are_checked_parameters():
    with pytest.raises(ValueError, match="'max_bus_voltage' = 12.0 is invalid: allowed more "
                                         "than min_bus_voltage"):
        VescConfig(min_bus_voltage=18.0, max_bus_voltage=12.0).validate()
    with pytest.raises(ValueError, match="'max_bus_voltage_rate' = -1.0 is invalid: allowed"):
        VescConfig(max_bus_voltage_rate=-1.0).validate()
    proto = VescProtocol(VescConfig(status_period=0.01))
    frames = [(24.0, 0.0), (22.0, 0.01), (22.1, 0.0101), (12.0, 0.1)]  # 2 V / 10 ms is fine

    def status5(v_in, at):
        return proto.handle(can.Message(arbitration_id=can_id(Packet.STATUS_5, 1),
                                        is_extended_id=True, data=encode_status_5(0, v_in)),
                            100.0 + at)
    for v_in, at in frames[:3]:
        assert status5(v_in, at)
        assert proto.faults() == [], (v_in, proto.faults())
    assert status5(*frames[3])
    assert 'below min_bus_voltage' in proto.faults()[0] and proto.bus_voltage == 22.1


# 6. the EDS ------------------------------------------------------------------------------------
def test_an_installed_package_finds_its_eds_through_the_ament_index(tmp_path, monkeypatch):
    """A colcon install: the module lives under lib/python3.x/site-packages, the EDS under
    share/conveyor_ros/config, found through AMENT_PREFIX_PATH."""
    prefix = tmp_path / 'install' / 'conveyor_ros'
    (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages').mkdir(parents=True)
    (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'conveyor_ros').touch()
    eds = prefix / 'share' / 'conveyor_ros' / 'config' / 'cia402_drive.eds'
    eds.parent.mkdir(parents=True)
    eds.write_bytes(open(cia402_config.default_eds_path(), 'rb').read())
    module = prefix / 'lib' / 'python3.12' / 'site-packages' / 'conveyor_ros' / 'drive'
    module.mkdir(parents=True)
    monkeypatch.setattr(cia402_config, '__file__', str(module / 'cia402' / 'config.py'))
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(prefix))
    assert cia402_config.default_eds_path() == str(eds)
    assert cia402_config.Cia402Config().eds == str(eds)


def test_no_eds_anywhere_is_one_line_naming_drive_eds_file_and_the_paths(tmp_path, monkeypatch,
                                                                         capsys):
    module = tmp_path / 'site-packages' / 'conveyor_ros' / 'drive'
    module.mkdir(parents=True)
    monkeypatch.setattr(cia402_config, '__file__', str(module / 'cia402' / 'config.py'))
    monkeypatch.delenv('AMENT_PREFIX_PATH', raising=False)
    monkeypatch.setattr(cia402_config.sys, 'prefix', str(tmp_path / 'venv'))
    with pytest.raises(ValueError) as error:
        make_backend('cia402', BusConfig(interface='virtual', channel='noeds'), {})
    message = str(error.value)
    assert isinstance(error.value, BackendError) and '\n' not in message
    assert 'drive.eds_file' in message
    assert str(tmp_path / 'site-packages' / 'config' / 'cia402_drive.eds') in message
    assert str(tmp_path / 'venv' / 'share' / 'conveyor_ros' / 'config') in message
    # the emulator: the same line, exit status 2, no traceback
    assert emulator_main(['--protocol', 'cia402', '--interface', 'virtual', '--channel',
                          unique_channel('noeds')]) == 2
    err = capsys.readouterr().err
    assert 'drive.eds_file' in err and 'Traceback' not in err and len(err.splitlines()) == 1


def test_a_missing_eds_file_is_one_line_naming_drive_eds_file():
    with pytest.raises(ValueError, match=r"cannot use EDS '/nonexistent.eds' \(drive.eds_file\) "
                                         r"for node 1: No such file or directory"):
        make_backend('cia402', BusConfig(interface='virtual', channel='noeds'),
                     {'eds_file': '/nonexistent.eds'})


# 12. malformed frames at the CiA 402 emulator --------------------------------------------------
def test_malformed_frames_at_the_cia402_emulator_are_counted_and_logged_throttled(request,
                                                                                  caplog):
    # not a timing test: limits of seconds, so a stall of this loaded process faults nothing
    # (a fault's log lines would be counted against the throttle below)
    slack = dict(drive_heartbeat_timeout=5.0, master_heartbeat_timeout=5.0, stale_min_time=5.0,
                 command_timeout=5.0, sync_timeout=5.0)
    rig = active_rig('cia402', request, drive_config=cia402_test_config(**slack))
    peer = can.Bus(interface='virtual', channel=rig.emulator.bus.config.channel)
    nid = rig.emulator.config.node_id
    garbage = {
        'NMT length': can.Message(arbitration_id=0x000, is_extended_id=False, data=b'\x01'),
        'SDO length': can.Message(arbitration_id=0x600 + nid, is_extended_id=False,
                                  data=b'\x40'),
        # an upload segment and a download segment outside any transfer, a block download
        'upload segment': can.Message(arbitration_id=0x600 + nid, is_extended_id=False,
                                      data=bytes([0x60] + [0] * 7)),
        'download segment': can.Message(arbitration_id=0x600 + nid, is_extended_id=False,
                                        data=bytes([0x01] + [0] * 7)),
        'block download': can.Message(arbitration_id=0x600 + nid, is_extended_id=False,
                                      data=bytes([0xC0, 0x00, 0x20, 0] + [0] * 4)),
        'RPDO length': can.Message(arbitration_id=0x200 + nid, is_extended_id=False,
                                   data=b'\x0F'),
    }
    try:
        caplog.set_level(logging.WARNING)
        caplog.clear()
        rounds = 60
        for _ in range(rounds):
            for msg in garbage.values():
                peer.send(msg)
            rig.tick(3.0)
        # the drive answers each of the 3 malformed SDO requests of a round with an abort
        aborts, deadline = 0, time.monotonic() + 20.0
        while aborts < 3 * rounds and time.monotonic() < deadline:
            rig.tick(3.0)  # the control loop goes on meanwhile, as a node's does
            reply = peer.recv(0.01)
            if reply is not None and reply.arbitration_id == 0x580 + nid and reply.data[0] == 0x80:
                aborts += 1
        assert aborts == 3 * rounds
        rig.run(0.3, 3.0)  # the last round's RPDO after its aborts
        records = [r for r in caplog.records if r.name.startswith(('conveyor_ros', 'canopen'))]
        text = '\n'.join(f'{r.name}: {r.getMessage()}' for r in records[:20])
        assert len(records) <= len(garbage) + 2, f'{len(records)} log records:\n{text}'
        assert not any(r.exc_info for r in records), text  # one line per kind, no traceback
        counts = dict(rig.emulator.malformed)
        for kind in ('NMT length', 'SDO length', 'RPDO length'):
            assert counts[kind] == rounds, counts
        assert sum(n for kind, n in counts.items() if kind.startswith('SDO request')) \
            == 3 * rounds, counts
        assert len(counts) == len(garbage), counts
        # the drive kept working through it
        status = rig.backend.status()
        assert status.health == Health.OK, status.message
        rig.wait(lambda: rig.emulator.last_command_volts == pytest.approx(3.0), voltage=3.0)
    finally:
        peer.shutdown()
        rig.close()


# 16. no AF_CAN ---------------------------------------------------------------------------------
def kernel_has_af_can() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        return True
    except AttributeError:
        return False
    except OSError as exc:
        assert exc.errno in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT), exc
        return False


def test_socketcan_open_error_says_whether_the_kernel_has_can():
    bus = DriveBus(BusConfig(interface='socketcan', channel='vcan7'))
    with pytest.raises(BackendError) as error:
        bus.open()
    message = str(error.value)
    assert "interface 'socketcan' channel 'vcan7'" in message and '\n' not in message
    if kernel_has_af_can():  # e.g. the QEMU guest: then the device is what is missing
        assert 'AF_CAN is available' in message
        assert 'ip link add dev vcan7 type vcan; ip link set vcan7 up' in message
    else:  # this machine
        assert 'this kernel has no CAN support (AF_CAN' in message
        assert 'modprobe can can-raw vcan' in message and 'udp_multicast' in message
    assert 'bitrate' not in message  # a vcan has none
