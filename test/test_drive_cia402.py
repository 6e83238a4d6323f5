"""CanDriveBackend + emulated CiA 402 drive on a private virtual bus, with the real plant."""
import logging
import math
import threading
import time

import can
import pytest
from drive_rigs import PERIOD, cia402_test_config, make_rig, unique_channel, wait_until

from conveyor_ros.backend import BackendError, Health
from conveyor_ros.drive.backend import make_backend
from conveyor_ros.drive.bus import BusConfig
from conveyor_ros.drive.emulation import EMCY_CURRENT, EMCY_HEARTBEAT, ERR_COMMUNICATION

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(params=['sync', 'event'])
def rig(request):
    rig = make_rig('cia402', cia402_test_config(feedback_mode=request.param),
                   name=request.node.name)
    yield rig
    rig.close()


@pytest.fixture
def active(rig):
    rig.backend.activate()
    rig.run(0.2, 0.0)
    assert rig.backend.status().health == Health.OK, rig.backend.status().message
    return rig


def is_faulted(rig, text):
    status = rig.backend.status()
    return status.health == Health.ERROR and text in status.fault


def assert_fault_reaction(rig, text):
    """0 V, drive disabled, ERROR with the reason, backend still running."""
    rig.wait(lambda: is_faulted(rig, text), voltage=5.0)
    status = rig.backend.status()
    assert status.fault and text in status.message
    assert rig.backend.applied_voltage() == 0.0
    # frames keep coming, one per update, all commanding 0 V with the power stage disabled
    sent = rig.emulator.commands_received
    rig.run(0.3, 5.0)
    rig.wait(lambda: rig.emulator.commands_received > sent and
             rig.emulator.last_command_volts == 0.0)
    assert rig.emulator.last_controlword == 0x0000  # disable voltage
    assert rig.emulator.applied_voltage == 0.0
    assert rig.backend.applied_voltage() == 0.0


def recover(rig):
    result = {}

    def attempt():
        result['value'] = rig.backend.recover()
        return result['value'][0]
    rig.wait(attempt, timeout=10.0)
    return result['value']


def assert_drives_again(rig):
    assert rig.backend.status().health == Health.OK, rig.backend.status().message
    assert rig.emulator.state == 'OPERATION ENABLED'
    start = rig.backend.read().motor_angle
    rig.run(0.6, 8.0)
    rig.wait(lambda: rig.backend.read().motor_angle > start + 0.2, voltage=8.0)
    assert rig.backend.applied_voltage() == pytest.approx(8.0)


# connect and configure ------------------------------------------------------------------------
def test_no_drive_gives_a_clear_error_naming_interface_channel_and_node():
    channel = unique_channel('nobody')
    backend = make_backend('cia402', BusConfig(interface='virtual', channel=channel),
                           cia402_test_config(node_id=42, connect_timeout=0.3))
    with pytest.raises(BackendError) as error:
        backend.configure()
    message = str(error.value)
    assert "interface 'virtual'" in message and repr(channel) in message
    assert 'node id 42' in message and '0x72A' in message
    assert backend.bus is None


def test_configure_sets_up_the_drive_over_sdo(rig):
    emulator, node = rig.emulator, rig.emulator.node
    assert node.nmt.state == 'OPERATIONAL'
    # heartbeat producer and the drive's consumer of the master heartbeat (127, 600 ms)
    assert node.sdo[0x1017].raw == 50
    assert node.sdo[0x1016][1].raw == (127 << 16) | 600
    rpdo, tpdo1, tpdo2 = node.rpdo.map[1], node.tpdo.map[1], node.tpdo.map[2]
    assert rpdo.enabled and rpdo.cob_id == 0x201 and rpdo.com_record[5].raw == 800
    assert [(v.index, v.subindex) for v in rpdo] == [(0x6040, 0), (0x2000, 0)]
    if rig.backend.protocol.config.feedback_mode == 'sync':
        # synchronous: RPDO applied at the next SYNC, TPDO1 after every SYNC, TPDO2 every 2nd
        assert node.sdo[0x1005].raw == 0x080
        assert (rpdo.trans_type, tpdo1.trans_type, tpdo2.trans_type) == (1, 1, 2)
        assert [(v.index, v.subindex) for v in tpdo1] == [(0x6064, 0), (0x606C, 0)]
        assert [(v.index, v.subindex) for v in tpdo2] == [(0x6041, 0), (0x6078, 0)]
    else:
        assert (rpdo.trans_type, tpdo1.trans_type, tpdo2.trans_type) == (255, 255, 255)
        assert [(v.index, v.subindex) for v in tpdo1] == [(0x6041, 0), (0x6064, 0)]
        assert [(v.index, v.subindex) for v in tpdo2] == [(0x606C, 0), (0x6078, 0)]
        assert tpdo1.event_timer == 10
    assert tpdo1.cob_id == 0x181
    assert not node.tpdo.map[3].enabled and not node.tpdo.map[4].enabled
    assert emulator.state == 'SWITCH ON DISABLED'
    assert rig.backend.protocol.consumer_heartbeat_supported is True
    status = rig.backend.status()
    assert status.health == Health.OK and status.values['drive.nmt_state'] == 'OPERATIONAL'


def test_enable_command_and_the_plant_moves_the_right_way(rig):
    backend, emulator = rig.backend, rig.emulator
    backend.activate()
    assert emulator.state == 'OPERATION ENABLED'
    assert emulator.last_command_volts == 0.0  # enabled at 0 V
    rig.run(0.8, 10.0)
    feedback = backend.read()
    assert rig.plant.motor_velocity > 1.0 and feedback.motor_velocity > 1.0
    assert feedback.motor_angle > 0.1 and feedback.load_is_estimate
    assert feedback.load_position == pytest.approx(0.1 * feedback.motor_angle)
    assert emulator.last_command_volts == pytest.approx(10.0)
    assert backend.applied_voltage() == pytest.approx(10.0)
    assert feedback.motor_torque == pytest.approx(2.0 * feedback.motor_current)
    # and backwards
    rig.run(2.5, -10.0)
    rig.wait(lambda: backend.read().motor_velocity < -1.0, voltage=-10.0)
    assert rig.plant.motor_velocity < 0
    assert emulator.last_command_volts == pytest.approx(-10.0)


def test_feedback_scaling_is_exact_in_manual_stepping(request):
    # event mode: the drive sends feedback with no update (no SYNC) at all; sync mode's
    # sampling at SYNC is in test_drive_sync.py
    config = cia402_test_config(feedback_mode='event', position_counts_per_rev=4000.0,
                                velocity_counts_per_rev=400.0,
                                velocity_time_unit=60.0, current_amps_per_count=0.001,
                                voltage_counts_per_volt=100.0, load_index=0x2001,
                                load_metres_per_count=1e-5)
    rig = make_rig('cia402', config, name=request.node.name)
    try:
        rig.backend.activate()
        rig.emulator.stop()  # from here the test steps the plant itself
        rig.backend.write(7.777)
        rig.backend.update(PERIOD)
        wait_until(lambda: rig.emulator.last_command_volts == pytest.approx(7.78))
        before = rig.emulator.commands_received
        for _ in range(50):
            rig.emulator.step(0.01)
        plant = rig.plant
        expected = (plant.motor_angle, plant.motor_velocity, plant.armature_current,
                    plant.load_position)
        wait_until(lambda: abs(rig.backend.read().motor_angle - expected[0]) < 1e-2)
        feedback = rig.backend.read()
        assert feedback.motor_angle == pytest.approx(expected[0], abs=2 * math.pi / 4000)
        assert feedback.motor_velocity == pytest.approx(expected[1],
                                                        abs=2 * math.pi / 400 / 60)
        assert feedback.motor_current == pytest.approx(expected[2], abs=0.001)
        assert not feedback.load_is_estimate
        assert feedback.load_position == pytest.approx(expected[3], abs=1e-5)
        assert rig.emulator.applied_voltage == pytest.approx(7.78)  # 100 counts per volt
        assert rig.emulator.commands_received == before  # no frames while nobody updates
        assert expected[1] > 0
    finally:
        rig.close()


def test_deactivate_and_cleanup_leave_0_V_as_the_last_command(active):
    rig = active
    rig.run(0.3, 6.0)
    rig.wait(lambda: rig.emulator.last_command_volts == pytest.approx(6.0), voltage=6.0)
    rig.backend.deactivate()
    wait_until(lambda: rig.emulator.state == 'SWITCH ON DISABLED')
    assert rig.emulator.last_command_volts == 0.0
    assert rig.backend.applied_voltage() == 0.0
    rig.backend.activate()
    rig.run(0.3, 6.0)
    rig.wait(lambda: rig.emulator.last_command_volts == pytest.approx(6.0), voltage=6.0)
    rig.backend.cleanup()
    wait_until(lambda: rig.emulator.last_command_volts == 0.0)
    assert rig.emulator.state == 'SWITCH ON DISABLED'
    # cleanup switched the drive's heartbeat consumer off: it does not fault when we go
    time.sleep(1.0)
    rig.emulator.step(0.005)
    assert rig.emulator.state == 'SWITCH ON DISABLED'


# fault reactions ------------------------------------------------------------------------------
def test_drive_heartbeat_lost(active):
    rig = active
    rig.emulator.stop_heartbeat()
    assert_fault_reaction(rig, 'drive heartbeat lost')
    assert not rig.backend.recover()[0]  # still silent
    rig.emulator.resume_heartbeat()
    ok, message = recover(rig)
    assert 'heartbeat' in message
    assert_drives_again(rig)


def test_master_heartbeat_lost_makes_the_drive_stop_by_itself(active):
    rig = active
    rig.run(0.3, 6.0)
    rig.backend.protocol.stop_master_heartbeat()  # what a dead master looks like
    rig.wait(lambda: rig.emulator.state == 'FAULT', voltage=6.0)
    assert rig.emulator.applied_voltage == 0.0
    assert_fault_reaction(rig, f'EMCY 0x{EMCY_HEARTBEAT:04X}')
    rig.backend.protocol.start_master_heartbeat()
    recover(rig)
    assert_drives_again(rig)


def test_emcy_without_state_change(active):
    rig = active
    rig.emulator.send_emcy(0x4310)  # excess temperature
    assert_fault_reaction(rig, 'EMCY 0x4310')
    ok, message = rig.backend.recover()
    assert not ok and 'error register' in message  # the drive still reports the error
    rig.emulator.clear_emcy()
    recover(rig)
    assert_drives_again(rig)


def test_fault_state_needs_a_fault_reset_once_the_cause_is_gone(active):
    rig = active
    rig.run(0.3, 6.0)
    rig.emulator.inject_fault(EMCY_CURRENT, persistent=True)
    assert_fault_reaction(rig, 'EMCY 0x2310')
    # the drive's FAULT state shows in the driver's status once its statusword comes; the
    # fault's reasons were latched at the first (the EMCY), which on a loaded machine can be
    # an update before the TPDO that carries the state
    rig.wait(lambda: rig.backend.status().values['drive.cia402_state'] == 'FAULT')
    ok, message = rig.backend.recover()
    assert not ok and 'fault reset refused' in message
    assert rig.emulator.state == 'FAULT'
    rig.emulator.clear_fault_cause()
    ok, message = recover(rig)
    assert 'recovered' in message
    assert_drives_again(rig)


def test_drive_command_deadline(active):
    """The node stops calling update: the drive stops the motor by itself, in event mode by its
    RPDO deadline (0.8 s here), in sync mode sooner by sync loss (SYNC silent 0.6 s)."""
    rig = active
    rig.run(0.3, 6.0)
    wait_until(lambda: rig.emulator.state == 'FAULT', timeout=10.0)  # no update() meanwhile
    assert rig.emulator.applied_voltage == 0.0
    sync = rig.backend.protocol.config.feedback_mode == 'sync'
    assert_fault_reaction(rig, 'EMCY 0x8100' if sync else 'EMCY 0x8250')
    recover(rig)
    assert_drives_again(rig)


def test_status_frames_stop(active):
    rig = active
    rig.emulator.stop_status()
    assert_fault_reaction(rig, 'feedback stale')
    assert not rig.backend.recover()[0]
    rig.emulator.resume_status()
    recover(rig)
    assert_drives_again(rig)


def test_garbage_wrong_length_and_unknown_frames_are_counted_and_ignored(active):
    rig = active
    before = rig.backend.status().values['unexpected_frames']
    angle = rig.backend.read().motor_angle
    for _ in range(3):
        rig.emulator.send_garbage()
        rig.emulator.send_wrong_length()
        rig.emulator.send_unknown_id()
    rig.wait(lambda: rig.backend.status().values['unexpected_frames'] == before + 9, voltage=6.0)
    rig.run(0.5, 6.0)
    status = rig.backend.status()
    assert status.health == Health.OK and not status.fault
    assert rig.backend.read().motor_angle > angle


def test_bus_off(active):
    rig = active
    rig.emulator.send_error_frame(bus_off=True)
    assert_fault_reaction(rig, 'bus-off')
    recover(rig)  # frames arrived again after the bus-off: the controller is back
    assert_drives_again(rig)


def test_a_drive_that_leaves_operational_by_itself_is_logged_faulted_and_reconfigured(
        active, caplog):
    """The drive's heartbeat says PRE-OPERATIONAL without this master commanding it (another
    master, the drive's own error behaviour): a WARNING naming the change and what this master
    last commanded, a fault, and recover configures it again and drives."""
    rig = active
    caplog.set_level(logging.INFO, logger='conveyor_ros.drive.cia402.master')
    other = can.Bus(interface='virtual', channel=rig.backend.bus_config.channel)
    try:  # another master's NMT "enter pre-operational" for node 1
        other.send(can.Message(arbitration_id=0x000, is_extended_id=False, data=bytes([0x80, 1])))
    finally:
        other.shutdown()
    rig.wait(lambda: is_faulted(rig, 'NMT state PRE-OPERATIONAL'), voltage=5.0)
    assert rig.backend.applied_voltage() == 0.0
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING
              and 'heartbeat: NMT PRE-OPERATIONAL, was OPERATIONAL' in r.getMessage()]
    assert warned and 'this master last commanded OPERATIONAL' in warned[0], warned
    caplog.clear()
    recover(rig)
    assert_drives_again(rig)
    # recover's own PRE-OPERATIONAL and start: commanded, so not warned of
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING
                and 'heartbeat: NMT' in r.getMessage()]


def test_a_command_whose_sync_a_stall_delayed_never_takes_effect():
    """Sync mode: the loop built its 6 V RPDO, then stood still for 1 s before it went out (a
    stopped or starved driver process). The drive applies a held RPDO at the SYNC that
    follows, so that SYNC would apply the 1 s old 6 V; the master sends 0 V before it
    instead. (A stop after that check, right before the SYNC's own send, is not covered: the
    loop's next update faults on the stall and sends 0 V.)"""
    config = cia402_test_config(feedback_mode='sync', sync_timeout=3.0, command_timeout=3.0)
    rig = make_rig('cia402', config, name='stalled-sync')
    try:
        rig.backend.activate()
        rig.wait(lambda: rig.emulator.applied_voltage == pytest.approx(6.0), voltage=6.0)
        applied = []
        rig.emulator.command_listeners.append(lambda v: applied.append((time.monotonic(), v)))
        rig.injector.stall_next_send(1.0, thread_name=threading.current_thread().name,
                                     arbitration_id=0x200 + config.node_id)
        stalled = time.monotonic()
        rig.tick(6.0)  # its RPDO 1 s late, then its SYNC
        wait_until(lambda: any(t > stalled + 0.5 for t, _ in applied), 5.0)
        at_the_sync = next(v for t, v in applied if t > stalled + 0.5)
        assert at_the_sync == 0.0, applied
    finally:
        rig.close()


def test_error_passive(active):
    rig = active
    rig.emulator.send_error_frame(error_passive=True)
    assert_fault_reaction(rig, 'error passive')
    ok, message = rig.backend.recover()
    assert not ok and 'error passive' in message
    rig.emulator.send_error_frame(error_active=True)
    recover(rig)
    assert_drives_again(rig)


def test_send_buffer_full(active):
    rig = active
    rig.injector.tx_full = True
    assert_fault_reaction_without_frames(rig, 'ENOBUFS')
    assert rig.backend.status().values['send_failures'] >= 1
    rig.injector.tx_full = False
    recover(rig)  # the drive faulted meanwhile (no master heartbeat): recover resets it too
    assert_drives_again(rig)


def assert_fault_reaction_without_frames(rig, text):
    """As assert_fault_reaction, where the fault itself keeps frames from being sent."""
    rig.wait(lambda: is_faulted(rig, text), voltage=5.0)
    assert rig.backend.applied_voltage() == 0.0
    rig.run(0.2, 5.0)
    assert rig.backend.status().health == Health.ERROR


def test_interface_vanishes_and_comes_back(active):
    rig = active
    rig.run(0.3, 5.0)
    assert rig.emulator.applied_voltage == pytest.approx(5.0, abs=0.01)
    rig.injector.vanish()
    assert_fault_reaction_without_frames(rig, 'vanished')
    # while we are gone no frame reaches the drive: its own supervision of the master (heartbeat
    # consumer, RPDO deadline, SYNC watchdog, as configure set them) stops the motor: FAULT with
    # a communication error, 0 V, and not one command frame since
    received = rig.emulator.commands_received
    wait_until(lambda: rig.emulator.state == 'FAULT')
    assert rig.emulator.error_register & ERR_COMMUNICATION, hex(rig.emulator.error_register)
    assert rig.emulator.applied_voltage == 0.0
    wait_until(lambda: rig.backend.status().values['reopen_attempts'] >= 3)
    assert not rig.backend.recover()[0]
    assert rig.emulator.commands_received == received
    assert rig.emulator.state == 'FAULT' and rig.emulator.applied_voltage == 0.0
    rig.injector.restore()
    rig.wait(lambda: rig.backend.status().values['reopens'] == 1)
    recover(rig)  # resets the drive's fault too
    assert rig.emulator.error_register & ERR_COMMUNICATION == 0
    assert_drives_again(rig)


def test_recover_without_fault_and_activate_refused_while_faulted(rig):
    assert rig.backend.recover() == (True, 'nothing to recover')
    rig.emulator.stop_status()
    rig.wait(lambda: rig.backend.status().health == Health.ERROR)
    with pytest.raises(BackendError, match='faulted'):
        rig.backend.activate()
    rig.emulator.resume_status()
    recover(rig)
    rig.backend.activate()
    assert rig.emulator.state == 'OPERATION ENABLED'


def test_one_command_frame_per_update_never_a_burst(active):
    rig = active
    rig.wait(lambda: rig.emulator.last_command_time is not None)
    time.sleep(0.2)
    before = rig.emulator.commands_received
    for _ in range(7):
        rig.tick(3.0)
    wait_until(lambda: rig.emulator.commands_received >= before + 7)
    time.sleep(0.3)  # heartbeats go on meanwhile; they are not command frames
    assert rig.emulator.commands_received == before + 7


def test_quick_stop(active):
    rig = active
    rig.run(0.3, 6.0)
    rig.backend.protocol.quick_stop()
    # quick stop option code 2 (EDS default): stop, then switch on disabled
    wait_until(lambda: rig.emulator.state == 'SWITCH ON DISABLED')
    assert rig.emulator.applied_voltage == 0.0 and rig.emulator.last_controlword == 0x0002
    assert not rig.backend.protocol.enabled
    rig.tick(6.0)
    assert rig.backend.applied_voltage() == 0.0  # the backend sees the drive is not enabled


def test_configure_again_after_cleanup(rig):
    rig.backend.activate()
    rig.run(0.3, 5.0)
    rig.backend.cleanup()
    assert rig.backend.status().message == 'not configured'
    rig.backend.configure()
    rig.backend.activate()
    rig.run(0.3, 5.0)
    rig.wait(lambda: rig.emulator.last_command_volts == pytest.approx(5.0), voltage=5.0)
    assert rig.backend.status().health == Health.OK


def test_two_heartbeat_starts_at_once_leave_one_heartbeat_carrying_the_current_state():
    """The emulated drive's heartbeat can be started from two threads at once: its own boot
    (PRE-OPERATIONAL) and a master's SDO write of 0x1017 on the receive thread. Once the drive
    is OPERATIONAL, every heartbeat says so: no second producer left sending the state it
    began with (a guest run's master saw PRE-OPERATIONAL between the OPERATIONAL heartbeats
    and faulted the drive)."""
    from conveyor_ros.drive.emulation import make_emulator, make_plant

    config = cia402_test_config()
    channel = unique_channel('heartbeat-race')
    emulator = make_emulator('cia402', make_plant(), BusConfig(interface='virtual',
                                                               channel=channel), config)
    emulator.open()
    listener = can.Bus(interface='virtual', channel=channel)
    try:
        send_periodic = emulator.network.send_periodic

        def slow_send_periodic(*args, **kwargs):  # the window between stop and assignment
            time.sleep(0.1)
            return send_periodic(*args, **kwargs)
        emulator.network.send_periodic = slow_send_periodic
        starts = [threading.Thread(target=emulator.node.nmt.start_heartbeat, args=(20,))
                  for _ in range(2)]
        for thread in starts:
            thread.start()
        for thread in starts:
            thread.join(5)
        emulator.node.nmt.send_command(0x01)  # OPERATIONAL
        time.sleep(0.1)
        while listener.recv(0) is not None:
            pass  # what was sent before the change
        states, end = [], time.monotonic() + 0.5
        while time.monotonic() < end:
            msg = listener.recv(0.05)
            if msg is not None and msg.arbitration_id == 0x700 + config.node_id:
                states.append(msg.data[0])
        assert states and set(states) == {0x05}, states
    finally:
        listener.shutdown()
        emulator.close()
