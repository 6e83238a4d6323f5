"""CanDriveBackend + emulated VESC on a private virtual bus, with the real plant."""
import math
import time

import can
import pytest
from drive_rigs import PERIOD, make_rig, unique_channel, vesc_test_config, wait_until

from conveyor_ros.backend import BackendError, Health
from conveyor_ros.drive.backend import make_backend
from conveyor_ros.drive.bus import BusConfig
from conveyor_ros.drive.vesc import (
    Packet,
    VescConfig,
    VescProtocol,
    can_id,
    encode_status,
    encode_status_4,
    encode_status_5,
)

pytestmark = pytest.mark.timeout(120)


# the rig's status periods (s), each frame at its own as the VESC's two CAN status rates set
# them: all at 100 Hz; STATUS at 1 kHz with STATUS_4 / STATUS_5 at their 100 Hz
# defaults; STATUS at 1 kHz with STATUS_4 and STATUS_5 at 250 Hz. The emulator then steps at
# 1 kHz so it can send STATUS every millisecond.
STATUS_RATES = {
    'status-10ms': {'status_period': 0.01},
    'status-1ms': {'status_period': 0.001},
    'status-1ms-4ms': {'status_period': 0.001, 'status4_period': 0.004,
                       'status5_period': 0.004},
}
STATUS_PERIODS = pytest.mark.parametrize('rig', list(STATUS_RATES.values()), indirect=True,
                                         ids=list(STATUS_RATES))


@pytest.fixture
def rig(request):
    periods = getattr(request, 'param', STATUS_RATES['status-10ms'])
    config = vesc_test_config(**periods)
    rig = make_rig('vesc', config, name=request.node.name,
                   rate_hz=max(200.0, 1.0 / min(config.status_periods().values())))
    yield rig
    rig.close()


@pytest.fixture
def active(rig):
    rig.backend.activate()
    rig.run(0.2, 0.0)
    assert rig.backend.status().health == Health.OK, rig.backend.status().message
    return rig


def assert_fault_reaction(rig, text):
    rig.wait(lambda: text in rig.backend.status().fault, voltage=5.0)
    assert rig.backend.status().health == Health.ERROR
    assert rig.backend.applied_voltage() == 0.0
    sent = rig.emulator.commands_received
    rig.run(0.3, 5.0)
    rig.wait(lambda: rig.emulator.commands_received > sent)
    # every frame since: release the motor (SET_CURRENT 0), never a duty
    assert rig.emulator.last_command_packet == Packet.SET_CURRENT
    assert rig.emulator.last_command_volts == 0.0 and rig.emulator.applied_voltage == 0.0


def recover(rig):
    rig.wait(lambda: rig.backend.recover()[0], timeout=10.0)


def assert_drives_again(rig):
    assert rig.backend.status().health == Health.OK, rig.backend.status().message
    start = rig.backend.read().motor_angle
    rig.wait(lambda: rig.backend.read().motor_angle > start + 3.0, voltage=8.0)
    assert rig.emulator.mode == 'duty'


@STATUS_PERIODS
def test_the_current_is_new_at_the_status_period(rig):
    """The current comes in STATUS: a loop closed on it (the node's, for a torque command on
    the duty) sees it as old as STATUS's period, whatever the control rate."""
    status = rig.backend.protocol.config.status_period
    assert rig.backend.measurement_interval(0.001) == pytest.approx(status)
    assert rig.backend.measurement_interval(0.02) == pytest.approx(0.02)


def test_no_vesc_gives_a_clear_error():
    channel = unique_channel('novesc')
    backend = make_backend('vesc', BusConfig(interface='virtual', channel=channel),
                           vesc_test_config(controller_id=77, connect_timeout=0.3))
    with pytest.raises(BackendError) as error:
        backend.configure()
    message = str(error.value)
    assert 'controller id 77' in message and repr(channel) in message
    assert "interface 'virtual'" in message and 'STATUS / STATUS_4 / STATUS_5' in message


def test_no_status_4_expected_when_its_period_is_0(request):
    """status4_period 0: the VESC is set not to send STATUS_4 (tachometer angle): configure
    neither waits for it nor names it, the emulated VESC does not send it, and the drive runs
    healthy without it."""
    backend = make_backend('vesc', BusConfig(interface='virtual', channel=unique_channel('no4')),
                           vesc_test_config(connect_timeout=0.3, status4_period=0.0))
    with pytest.raises(BackendError, match='sent no STATUS / STATUS_5 frame'):
        backend.configure()
    rig = make_rig('vesc', vesc_test_config(status4_period=0.0), name=request.node.name)
    try:
        assert Packet.STATUS_4 not in rig.emulator.status_periods
        rig.backend.activate()
        rig.run(0.8, 6.0)
        status = rig.backend.status()
        assert status.health == Health.OK, status.message
        assert rig.backend.read().motor_velocity > 1.0 and 'drive.temp_fet' not in status.values
    finally:
        rig.close()


@pytest.mark.parametrize('periods, sent', [
    ({'status_period': 0.001}, {'STATUS': 1000, 'STATUS_4': 100, 'STATUS_5': 100}),
    ({'status_period': 0.001, 'status4_period': 0.0, 'status5_period': 0.002},
     {'STATUS': 1000, 'STATUS_5': 500}),
    ({'status_period': 0.002, 'status4_period': 0.1, 'status5_period': 0.002},
     {'STATUS': 500, 'STATUS_4': 10, 'STATUS_5': 500}),
], ids=['status-1ms-defaults', 'status4-off-status5-2ms', 'status4-100ms'])
def test_emulator_sends_each_status_frame_at_its_own_period(request, periods, sent):
    """One simulated second stepped by hand at 1 kHz: each frame as often as its period says
    (the VESC's two status rates), and only the frames it is set to send."""
    rig = make_rig('vesc', vesc_test_config(**periods), real_time=False, configure=False,
                   name=request.node.name)
    listener = can.Bus(interface='virtual', channel=rig.emulator.bus.config.channel)
    try:
        for _ in range(1000):
            rig.emulator.step(0.001)
        counts = {}
        while (msg := listener.recv(0.2)) is not None:
            name = Packet(msg.arbitration_id >> 8).name
            counts[name] = counts.get(name, 0) + 1
        assert counts == sent
    finally:
        listener.shutdown()
        rig.close()


@pytest.mark.parametrize('angle_source, silent, period_setting', [
    ('pid_pos', Packet.STATUS_5, 'status5_period'),  # the bus voltage the duty is made with
    ('tachometer', Packet.STATUS_4, 'status4_period'),  # temperatures, input current
])
def test_a_slow_status_frame_is_stale_after_its_own_period(angle_source, silent,
                                                            period_setting):
    """STATUS and the angle frame every 1 ms, the other frame every 0.2 s (the VESC's second
    status rate): it is stale after 3 of its own periods (0.6 s), not after 3 of STATUS's or
    the 0.1 s floor (frames stamped by hand: no timing noise)."""
    config = VescConfig(status_period=0.001, angle_source=angle_source,
                        **{'status4_period': 0.001, 'status5_period': 0.001,
                           period_setting: 0.2})
    protocol = VescProtocol(config)
    angle_packet = config.angle_packet

    def receive(packet, age):
        data = {Packet.STATUS: encode_status(0, 0.0, 0.0),
                Packet.STATUS_4: encode_status_4(30.0, 30.0, 0.0, 0.0),
                Packet.STATUS_5: encode_status_5(0, 24.0)}[packet]
        assert protocol.handle(can.Message(arbitration_id=can_id(packet, 1), is_extended_id=True,
                                           data=data), stamp=time.monotonic() - age)

    def fast_frames_now():
        receive(Packet.STATUS, 0.0)
        receive(angle_packet, 0.0)

    receive(silent, 0.5)  # 2.5 of its periods ago: due soon, not stale
    fast_frames_now()
    assert protocol.faults() == []
    receive(silent, 0.65)  # older than 3 x 0.2 s: stale, the fast frames notwithstanding
    fast_frames_now()
    faults = protocol.faults()
    assert len(faults) == 1, faults
    assert f'feedback stale: no {silent.name}' in faults[0] and 'limit 600 ms' in faults[0], faults[0]
    assert period_setting in faults[0]
    receive(silent, 0.0)
    assert protocol.faults() == []


def test_bus_voltage_stopped_faults_the_drive_and_recovers(request):
    """The emulated VESC stops only STATUS_5 (angle from STATUS_4, so the feedback the backend
    sees stays fresh): the drive faults with 0 V on STATUS_5's own stale limit, recover fails
    until it comes back, then the motor follows again."""
    config = vesc_test_config(status_period=0.01, status4_period=0.01, status5_period=0.1,
                              angle_source='pid_pos')
    rig = make_rig('vesc', config, name=request.node.name)
    try:
        rig.backend.activate()
        rig.run(0.2, 0.0)
        assert rig.backend.status().health == Health.OK, rig.backend.status().message
        rig.emulator.muted.add(Packet.STATUS_5)
        # stale_min_time 0.5 s (vesc_test_config) outweighs 3 x 0.1 s
        assert_fault_reaction(rig, 'feedback stale: no STATUS_5')
        assert 'limit 500 ms' in rig.backend.status().fault
        assert not rig.backend.recover()[0]
        rig.emulator.muted.clear()
        recover(rig)
        assert_drives_again(rig)
    finally:
        rig.close()


@STATUS_PERIODS
def test_enable_command_and_the_plant_moves_the_right_way(rig):
    backend, emulator = rig.backend, rig.emulator
    backend.activate()
    wait_until(lambda: emulator.mode == 'duty')
    assert emulator.last_command_volts == 0.0
    rig.run(0.8, 6.0)
    assert emulator.duty == pytest.approx(6.0 / 24.0, abs=1e-5)
    assert backend.applied_voltage() == pytest.approx(6.0, abs=1e-3)
    feedback = backend.read()
    assert rig.plant.motor_velocity > 1.0 and feedback.motor_velocity > 1.0
    assert feedback.motor_angle > 0.0 and feedback.load_is_estimate
    rig.run(2.5, -6.0)
    rig.wait(lambda: backend.read().motor_velocity < -1.0, voltage=-6.0)
    assert emulator.duty == pytest.approx(-0.25, abs=1e-5)


def test_duty_is_clamped_to_the_vesc_limit(active):
    rig = active
    rig.run(0.2, 100.0)
    rig.wait(lambda: rig.emulator.duty == pytest.approx(0.95), voltage=100.0)
    assert rig.backend.applied_voltage() == pytest.approx(0.95 * 24.0)
    rig.backend.write(-1000.0)
    rig.backend.update(PERIOD)
    wait_until(lambda: rig.emulator.duty == pytest.approx(-0.95))


def test_feedback_scaling_in_manual_stepping(request):
    config = vesc_test_config(pole_pairs=7, gear_ratio=2.0, tacho_counts_per_erev=6)
    rig = make_rig('vesc', config, name=request.node.name, bus_voltage=36.0)
    try:
        rig.backend.activate()
        rig.emulator.stop()
        rig.backend.write(9.0)
        rig.backend.update(PERIOD)
        wait_until(lambda: rig.emulator.duty == pytest.approx(0.25))
        for _ in range(80):
            rig.emulator.step(0.01)
        plant = rig.plant
        angle, velocity, current = plant.motor_angle, plant.motor_velocity, \
            plant.armature_current
        wait_until(lambda: abs(rig.backend.read().motor_angle - angle) < 0.1)
        feedback = rig.backend.read()
        # the tachometer resolves 1 / (6 * 7 * 2) motor turns; ERPM 1 ERPM; current 0.1 A
        assert feedback.motor_angle == pytest.approx(angle, abs=2 * math.pi / 84)
        assert feedback.motor_velocity == pytest.approx(velocity, abs=2 * math.pi / 60 / 14)
        assert feedback.motor_current == pytest.approx(current, abs=0.05)
        assert rig.backend.protocol.bus_voltage == 36.0
        assert rig.emulator.applied_voltage == pytest.approx(9.0)
        assert velocity > 0
    finally:
        rig.close()


def test_load_sensor_frame_replaces_the_estimate(request):
    config = vesc_test_config(load_can_id=0x321, load_byte_offset=1, load_data_type='int32',
                              load_metres_per_count=1e-6)
    rig = make_rig('vesc', config, name=request.node.name)
    try:
        rig.backend.activate()
        rig.run(1.0, 8.0)
        feedback = rig.backend.read()
        assert not feedback.load_is_estimate
        # the plant keeps moving in real time: allow 100 ms of sensor-frame age at its speed
        allowed = 0.02 + 0.1 * abs(rig.plant.load_velocity)
        assert feedback.load_position == pytest.approx(rig.plant.load_position, abs=allowed)
        assert feedback.load_position > 0.0
    finally:
        rig.close()


def test_vesc_timeout_stops_the_motor_when_commands_stop(active):
    rig = active
    rig.run(0.3, 6.0)
    assert rig.emulator.mode == 'duty'
    wait_until(lambda: rig.emulator.mode == 'timeout', timeout=5.0)  # no update() meanwhile
    assert rig.emulator.applied_voltage == 0.0
    # a control loop that stopped this long (beyond the 0.5 s stale limit) is a fault of the
    # driver too: commands again find it at 0 V until recover
    time.sleep(0.2)
    rig.run(0.3, 6.0)
    status = rig.backend.status()
    assert status.health == Health.ERROR and 'stalled' in status.fault, status.message
    assert rig.emulator.applied_voltage == 0.0
    rig.wait(lambda: rig.backend.recover()[0])
    rig.run(0.3, 6.0)  # the VESC follows again
    assert rig.emulator.mode == 'duty'


def test_deactivate_and_cleanup_leave_0_V_as_the_last_command(active):
    rig = active
    rig.run(0.3, 6.0)
    rig.backend.deactivate()
    wait_until(lambda: rig.emulator.last_command_packet == Packet.SET_CURRENT)
    assert rig.emulator.last_command_volts == 0.0 and rig.emulator.mode == 'released'
    rig.backend.activate()
    rig.run(0.3, 6.0)
    rig.wait(lambda: rig.emulator.last_command_volts == pytest.approx(6.0), voltage=6.0)
    rig.backend.cleanup()
    wait_until(lambda: rig.emulator.last_command_volts == 0.0)
    assert rig.emulator.mode == 'released'


@STATUS_PERIODS
def test_status_frames_stop(active):
    rig = active
    rig.emulator.stop_status()
    assert_fault_reaction(rig, 'feedback stale')
    assert not rig.backend.recover()[0]
    rig.emulator.resume_status()
    recover(rig)
    assert_drives_again(rig)


def test_low_bus_voltage(active):
    rig = active
    rig.emulator.bus_voltage = 3.0
    assert_fault_reaction(rig, 'input voltage 3.0 V below min_bus_voltage')
    assert not rig.backend.recover()[0]
    rig.emulator.bus_voltage = 24.0
    recover(rig)
    assert_drives_again(rig)


def test_garbage_wrong_length_and_unknown_frames_are_counted_and_ignored(active):
    rig = active
    before = rig.backend.status().values['unexpected_frames']
    for _ in range(3):
        rig.emulator.send_garbage()
        rig.emulator.send_wrong_length()
        rig.emulator.send_unknown_id()
    rig.wait(lambda: rig.backend.status().values['unexpected_frames'] == before + 9, voltage=6.0)
    status = rig.backend.status()
    assert status.health == Health.OK and not status.fault
    assert abs(rig.backend.read().motor_velocity) < 1e3  # the 3000 % duty frame was not used
    assert_drives_again(rig)


def test_bus_off_and_error_passive(active):
    rig = active
    rig.emulator.send_error_frame(bus_off=True)
    assert_fault_reaction(rig, 'bus-off')
    recover(rig)
    assert_drives_again(rig)
    rig.emulator.send_error_frame(error_passive=True)
    assert_fault_reaction(rig, 'error passive')
    assert not rig.backend.recover()[0]
    rig.emulator.send_error_frame(restarted=True)
    recover(rig)
    assert_drives_again(rig)


def test_send_buffer_full(active):
    rig = active
    rig.injector.fail_sends = 1000
    rig.wait(lambda: 'ENOBUFS' in rig.backend.status().fault, voltage=5.0)
    assert rig.backend.applied_voltage() == 0.0
    assert not rig.backend.recover()[0]
    rig.injector.fail_sends = 0
    recover(rig)
    assert_drives_again(rig)


def test_interface_vanishes_and_comes_back(active):
    rig = active
    rig.injector.vanish()
    rig.wait(lambda: 'vanished' in rig.backend.status().fault, voltage=5.0)
    assert rig.backend.applied_voltage() == 0.0
    rig.injector.restore()
    rig.wait(lambda: rig.backend.status().values['reopens'] == 1)
    recover(rig)
    assert_drives_again(rig)


def test_one_command_frame_per_update_never_a_burst(active):
    rig = active
    import time
    time.sleep(0.2)
    before = rig.emulator.commands_received
    for _ in range(7):
        rig.tick(3.0)
    wait_until(lambda: rig.emulator.commands_received >= before + 7)
    time.sleep(0.3)
    assert rig.emulator.commands_received == before + 7


def test_quick_stop_brakes(active):
    rig = active
    rig.run(0.3, 6.0)
    rig.backend.protocol.quick_stop()
    wait_until(lambda: rig.emulator.last_command_packet == Packet.SET_CURRENT_BRAKE)
    assert rig.emulator.mode == 'brake' and rig.emulator.last_command_volts == 0.0
    # stays braking until enabled again: every command the VESC gets after the brake, however
    # much the loop asks for, is the brake (0 V), and its power stage applies 0 V
    received = []
    rig.emulator.command_listeners.append(  # in the VESC's receive thread, under its lock
        lambda volts: received.append((rig.emulator.last_command_packet, volts)))
    steps = rig.emulator.steps
    for _ in range(5):
        rig.tick(6.0)
    wait_until(lambda: len(received) >= 5 and rig.emulator.steps > steps + 5)
    assert received == [(Packet.SET_CURRENT_BRAKE, 0.0)] * len(received), received
    assert rig.emulator.mode == 'brake' and rig.emulator.applied_voltage == 0.0
    assert rig.backend.applied_voltage() == 0.0


def test_emulator_cli_rejects_bad_arguments(capsys):
    from conveyor_ros.drive.emulator_cli import main
    assert main(['--protocol', 'vesc', '--interface', 'virtual', '--channel',
                 unique_channel('cli'), '--rate-hz', '0']) == 2
    assert '--rate-hz must be positive' in capsys.readouterr().err
    assert main(['--protocol', 'vesc', '--interface', 'virtual', '--channel', 'x',
                 '--node-id', '999']) == 2
    assert "parameter 'drive.controller_id' = 999 is invalid" in capsys.readouterr().err


@pytest.mark.parametrize('status_period, jump', [(0.01, 3.0), (0.001, 0.5)])
def test_bus_voltage_rate_check_at_the_status5_period(status_period, jump):
    """A supply sagging at 150 V/s (under max_bus_voltage_rate 200 V/s), read in 0.1 V counts
    that dither by one count, stays plausible with STATUS_5 at 100 Hz and at 1 kHz; a 1 V jump
    between two frames (3 V in 10 ms, 0.5 V in 1 ms) does not (frames stamped by hand: no
    timing noise). STATUS comes at 1 kHz either way: the spacing allowed is STATUS_5's."""
    protocol = VescProtocol(VescConfig(status_period=0.001, status4_period=status_period,
                                       status5_period=status_period))

    def status_5(v_in, stamp):
        assert protocol.handle(can.Message(arbitration_id=can_id(Packet.STATUS_5, 1),
                                           is_extended_id=True, data=encode_status_5(0, v_in)),
                               stamp=stamp)

    stamp, v_in = 100.0, 29.0
    for k in range(round(0.05 / status_period)):
        reading = round(v_in * 10.0) / 10.0 + (0.1 if k % 2 else 0.0)  # one count of dither
        status_5(reading, stamp)
        stamp += status_period
        v_in -= 150.0 * status_period
    assert protocol.faults() == [] and protocol.bus_voltage == pytest.approx(reading)
    status_5(reading - jump, stamp)
    assert any('jumped' in fault for fault in protocol.faults())
    assert protocol.bus_voltage == pytest.approx(reading)  # the implausible reading is not used


def test_bunched_status_5_frames_are_spaced_by_their_own_period():
    """STATUS every 1 ms, STATUS_5 every 10 ms: two STATUS_5 frames decoded 0.1 ms apart (a
    queue let them bunch up) were sent 10 ms apart, so a 1.5 V change between them is within
    200 V/s x 10 ms + 0.1 V; the spacing floor is status5_period, not status_period."""
    protocol = VescProtocol(VescConfig(status_period=0.001, status4_period=0.01,
                                       status5_period=0.01))
    for v_in, stamp in ((24.0, 100.0), (22.5, 100.0001)):
        assert protocol.handle(can.Message(arbitration_id=can_id(Packet.STATUS_5, 1),
                                           is_extended_id=True, data=encode_status_5(0, v_in)),
                               stamp=stamp)
    assert protocol.faults() == [] and protocol.bus_voltage == pytest.approx(22.5)


def test_a_command_a_stall_held_back_goes_out_as_the_release(active, monkeypatch):
    """The loop began its 6 V command, then stood still for 1 s before the frame went out
    (a stopped or starved driver process; stale_min_time 0.5 s here). The VESC applies a
    frame at once, so the 1 s old 6 V would drive the motor until the next update faulted on
    the stall: the release frame goes out instead."""
    from conveyor_ros.drive.vesc import master

    rig = active
    rig.wait(lambda: rig.emulator.applied_voltage == pytest.approx(6.0, abs=0.01), voltage=6.0)
    received = []  # (monotonic s, volts, packet) of each command the drive takes in
    rig.emulator.command_listeners.append(lambda v: received.append(
        (time.monotonic(), v, rig.emulator.last_command_packet)))
    encode = master.encode_duty
    stalls = [1.0]  # the next command's, between its start and its send
    monkeypatch.setattr(master, 'encode_duty', lambda duty: (
        time.sleep(stalls.pop()) if stalls else None, encode(duty))[1])
    stalled = time.monotonic()
    rig.tick(6.0)
    # the frames of the ticks before are in by then
    after = wait_until(lambda: [(v, p) for t, v, p in received if t > stalled + 0.5], 5.0)
    assert after[0] == (0.0, Packet.SET_CURRENT), received
