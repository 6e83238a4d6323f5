"""CiA 402 sync mode (`drive.feedback_mode: sync`): one SYNC per control period right after the
command RPDO, the drive applies the command at that SYNC and samples its feedback right after
it. The
emulated drive is on a private virtual bus; a second python-can bus on the same channel records
the frames as any bus analyser would. Sync loss (the driver stops calling update) is
test_drive_cia402.py::test_drive_command_deadline[sync]; the SDO configuration of sync mode is
test_drive_cia402.py::test_configure_sets_up_the_drive_over_sdo[sync]."""
import math
import struct
import threading
import time

import can
import pytest
from drive_rigs import PERIOD, cia402_test_config, make_rig, wait_until

from conveyor_ros.backend import Health
from conveyor_ros.drive.bus.frames import receive_time

pytestmark = pytest.mark.timeout(120)
SYNC, RPDO1 = 0x080, 0x201
COUNT = 2 * math.pi / 16384  # rad, one position count


class Recorder(can.Listener):
    """Every frame on the channel: (monotonic send time, COB-ID, data). The virtual bus stamps
    a frame as it is sent: the sender's own pacing, whatever this process's notifier thread
    is doing when it reads it (a late read made a regular SYNC look like two close ones)."""

    def __init__(self):
        self.frames: list[tuple[float, int, bytes]] = []
        self._lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:
            self.frames.append((receive_time(msg, 'virtual'), msg.arbitration_id,
                                bytes(msg.data)))

    def take(self, *cob_ids):
        with self._lock:
            return [f for f in self.frames if f[1] in cob_ids]


@pytest.fixture
def rig(request):
    rig = make_rig('cia402', cia402_test_config(feedback_mode='sync'), name=request.node.name)
    bus = can.Bus(interface='virtual', channel=rig.backend.bus_config.channel)
    recorder = Recorder()
    notifier = can.Notifier(bus, [recorder], timeout=0.01)
    rig.recorder = recorder
    rig.backend.activate()
    rig.run(0.2, 0.0)
    assert rig.backend.status().health == Health.OK, rig.backend.status().message
    yield rig
    notifier.stop()
    bus.shutdown()
    rig.close()


def test_the_current_is_new_at_every_tpdo2_sync(rig):
    """The current comes in TPDO2, after every tpdo2_sync_every-th SYNC (one SYNC a control
    period): a loop closed on it sees it that many periods old."""
    every = rig.backend.protocol.config.tpdo2_sync_every
    assert every > 1
    assert rig.backend.measurement_interval(0.001) == pytest.approx(every * 0.001)
    assert rig.backend.measurement_interval(0.005) == pytest.approx(every * 0.005)


def test_one_sync_per_control_period_right_after_the_command(rig):
    start = len(rig.recorder.take(SYNC, RPDO1))
    for _ in range(40):
        rig.tick(2.0)
        time.sleep(0.01)
    wait_until(lambda: len(rig.recorder.take(SYNC, RPDO1)) >= start + 80)
    time.sleep(0.05)
    frames = rig.recorder.take(SYNC, RPDO1)[start:]
    assert [cob for _, cob, _ in frames] == [RPDO1, SYNC] * 40  # never a burst, never two SYNCs
    assert all(len(data) == 0 for _, cob, data in frames if cob == SYNC)


def test_a_command_is_applied_at_the_sync_after_it_not_on_arrival(rig):
    # the command RPDO alone, as a master would send it before its SYNC: the drive holds it
    # (enable operation, 3 V = 3000 counts at 1000 counts per volt)
    applied = []
    rig.emulator.command_listeners.append(lambda volts: applied.append((time.monotonic(), volts)))
    sender = can.Bus(interface='virtual', channel=rig.backend.bus_config.channel)
    try:
        sender.send(can.Message(arbitration_id=RPDO1, is_extended_id=False,
                                data=struct.pack('<Hh', 0x000F, 3000)))
        time.sleep(0.2)  # well below the sync loss timeout (0.6 s)
        assert applied == [] and rig.emulator.applied_voltage == 0.0
        sync_sent_at = time.monotonic()
        sender.send(can.Message(arbitration_id=SYNC, is_extended_id=False, data=b''))
        wait_until(lambda: applied)
        assert applied[0][1] == pytest.approx(3.0)
        assert applied[0][0] >= sync_sent_at  # applied at that SYNC, not before
        assert rig.recorder.take(SYNC)
        wait_until(lambda: rig.emulator.applied_voltage == pytest.approx(3.0))
    finally:
        sender.shutdown()
    # and through the driver: each command is applied at the SYNC right after it
    rig.recorder.frames.clear()
    applied.clear()
    volts = [1.0 + 0.5 * k for k in range(10)]
    for value in volts:
        rig.tick(value)
        time.sleep(0.03)
    wait_until(lambda: len(applied) >= len(volts)
               and len(rig.recorder.take(SYNC)) >= len(volts))  # both receivers have them
    syncs = [t for t, _, _ in rig.recorder.take(SYNC)]
    assert len(syncs) == len(volts)
    assert [v for _, v in applied] == pytest.approx(volts)
    # (no wall-clock comparison with the recorder's thread: on a loaded machine any of the
    # receive threads may read its clock late) the emulator's own record of those SYNCs: the
    # command of each period applied at that period's SYNC
    log = [entry for entry in rig.emulator.sync_log if entry['applied_volts'] is not None]
    assert [entry['applied_volts'] for entry in log[-len(volts):]] == pytest.approx(volts)


def test_the_power_stage_takes_the_command_at_the_sync_and_the_tpdos_follow(rig):
    """As a drive in a cyclic synchronous mode: the command is applied at the SYNC's reception,
    not at the emulator's next plant step, and the TPDOs of that SYNC are sent after it."""
    rig.emulator.stop()  # no plant steps from here: only a SYNC can change the power stage
    sent = []  # (applied volts when the drive sent it, COB-ID) for each TPDO the drive sends
    raw_send = rig.emulator.bus.send

    def send(msg):
        sent.append((rig.emulator.applied_voltage, msg.arbitration_id))
        return raw_send(msg)
    rig.emulator.bus.send = send
    for volts in (4.0, 5.0, 6.0):
        count = len(rig.emulator.sync_log)
        sent.clear()
        rig.tick(volts)  # RPDO, then SYNC
        wait_until(lambda count=count: len(rig.emulator.sync_log) > count and
                   any(cob == 0x181 for _, cob in sent))
        assert rig.emulator.sync_log[-1]['applied_volts'] == pytest.approx(volts)
        assert rig.emulator.applied_voltage == pytest.approx(volts)  # without a plant step
        assert [v for v, cob in sent if cob == 0x181] == pytest.approx([volts])


def step_then_sync(rig):
    """Step the plant with no SYNC (the feedback must not change), then one period: the
    feedback is what the drive sampled at that SYNC."""
    # the feedback of the last SYNC has arrived
    wait_until(lambda: abs(rig.backend.read().motor_angle
                           - rig.emulator.sync_log[-1]['motor_angle']) <= COUNT)
    for _ in range(20):
        rig.emulator.step(0.01)
    before = rig.backend.read().motor_angle
    time.sleep(0.05)
    assert rig.backend.read().motor_angle == before
    assert rig.plant.motor_angle > before + 1e-3
    count = len(rig.emulator.sync_log)
    rig.tick(10.0)  # RPDO + SYNC: the drive samples now
    wait_until(lambda: len(rig.emulator.sync_log) > count)
    sample = rig.emulator.sync_log[-1]
    assert sample['motor_angle'] == rig.plant.motor_angle  # the plant did not move since
    wait_until(lambda: abs(rig.backend.read().motor_angle - sample['motor_angle']) <= COUNT)
    feedback = rig.backend.read()
    assert feedback.motor_velocity == pytest.approx(sample['motor_velocity'], abs=2 * COUNT)
    assert sample['motor_velocity'] > 0.1


def test_feedback_is_the_state_sampled_at_the_sync(rig):
    rig.emulator.stop()  # from here the test steps the plant itself, at 10 V
    rig.tick(10.0)
    wait_until(lambda: rig.emulator.last_command_volts == 10.0)
    for _ in range(3):
        step_then_sync(rig)


def test_a_configured_drive_not_yet_active_keeps_its_feedback_fresh(request):
    """Between configure and activate (or while disabled) no control loop sends SYNC: the
    master does, slowly, so the feedback stays fresh and activate finds the drive ready."""
    rig = make_rig('cia402', cia402_test_config(feedback_mode='sync'), name=request.node.name)
    try:
        time.sleep(1.5)  # three stale limits (0.5 s) without a single update
        assert 'stale' not in rig.backend.status().message, rig.backend.status().message
        rig.backend.activate()  # raised "feedback stale" before
        rig.run(0.3, 2.0)
        assert rig.backend.status().health == Health.OK, rig.backend.status().message
        quiet_from = time.monotonic()
        time.sleep(0.3)  # enabled: only the control loop sends SYNC (none without update)
        # by the SYNCs' own receive stamps: the drive may still be taking in the loop's last
        late = [entry['time'] - quiet_from for entry in rig.emulator.sync_log
                if entry['time'] > quiet_from]
        assert not late, f'SYNCs {late} s after the last update'
        rig.backend.deactivate()
        count = len(rig.emulator.sync_log)
        time.sleep(1.0)
        assert len(rig.emulator.sync_log) > count  # disabled: the master's idle SYNC again
        assert 'stale' not in rig.backend.status().message, rig.backend.status().message
    finally:
        rig.close()


def test_an_enabled_drive_keeps_its_sync_until_the_control_loop_commands(request):
    """Enabled (activate, recover) but no command from the loop yet, e.g. a recover that goes on
    with SDO for seconds on a slow machine: the master's idle SYNC goes on, so the drive does
    not fault on sync loss (seen in the QEMU guest after a link-down recovery). Once the loop
    commands, a stall of the loop starves the drive of SYNC again: sync loss stops the motor."""
    rig = make_rig('cia402', cia402_test_config(feedback_mode='sync', command_timeout=0.0,
                                                sync_timeout=0.4), name=request.node.name)
    try:
        rig.backend.activate()
        time.sleep(1.2)  # three sync timeouts without a single update
        assert rig.emulator.state == 'OPERATION ENABLED', rig.emulator.state
        rig.run(0.3, 2.0)
        assert rig.emulator.state == 'OPERATION ENABLED'
        time.sleep(1.2)  # the loop stalls after commanding: no SYNC from anyone
        assert rig.emulator.state == 'FAULT', rig.emulator.state
        assert rig.emulator.applied_voltage == 0.0
    finally:
        rig.close()


def test_stale_supervision_counts_sync_periods(request):
    """Position every 6th SYNC at 10 Hz: feedback every 0.6 s, longer than the 0.5 s floor, is
    still fresh (limit 3 x 6 periods = 1.8 s); it goes stale when the drive stops sending."""
    rig = make_rig('cia402', cia402_test_config(feedback_mode='sync', tpdo1_sync_every=6),
                   name=request.node.name)
    try:
        rig.backend.activate()
        end = time.monotonic() + 2.5
        while time.monotonic() < end:
            rig.tick(2.0, PERIOD)
            time.sleep(PERIOD)
            assert rig.backend.status().health == Health.OK, rig.backend.status().message
        rig.emulator.stop_status()
        wait_until(lambda: 'stale' in rig.backend.status().fault, timeout=5.0,
                   interval=PERIOD, on_tick=lambda: rig.tick(2.0, PERIOD))
        assert rig.backend.applied_voltage() == 0.0
    finally:
        rig.close()


def test_outside_the_loop_the_master_sends_sync_at_the_control_period_not_faster(request):
    """Enable and recover wait for the drive with the master's own SYNC: at the control period,
    as the drive is set up for, whatever the drive answers. Before, it sent a SYNC at every
    TPDO received and every 2 ms without one: in the QEMU guest (20 Hz loop) the emulated
    drive fell seconds behind that flood and faulted on sync loss after each recovery."""
    period = 0.05
    rig = make_rig('cia402', cia402_test_config(feedback_mode='sync'), name=request.node.name,
                   period=period)
    bus = can.Bus(interface='virtual', channel=rig.backend.bus_config.channel)
    recorder = Recorder()
    notifier = can.Notifier(bus, [recorder], timeout=0.01)
    try:
        start = len(recorder.take(SYNC))
        rig.backend.activate()  # several state changes, each waited for after SYNC
        time.sleep(period)  # the control loop's first period
        rig.emulator.inject_fault()
        wait_until(lambda: rig.backend.status().health == Health.ERROR, timeout=5.0,
                   interval=period, on_tick=lambda: rig.tick(0.0, period))
        ok, message = rig.backend.recover()  # fault reset, then enable again
        assert ok, message
        times = [t for t, _, _ in recorder.take(SYNC)[start:]]
        assert len(times) > 5, times
        gaps = [b - a for a, b in zip(times, times[1:])]
        # the loop's ticks above send theirs at the same period, and so does the master from
        # the enable to the loop's first command: where the loop takes over (after activate and
        # after recover) one gap may be short, its phase being the loop's. Receive jitter
        # shortens a gap a little; a SYNC per TPDO would make many a fraction of a millisecond
        short = [gap for gap in gaps if gap <= 0.5 * period]
        assert len(short) <= 2, sorted(gaps)[:5]
    finally:
        notifier.stop()
        bus.shutdown()
        rig.close()


@pytest.mark.parametrize('feedback_mode', ['sync', 'event'])
def test_from_the_enable_to_the_loops_first_command_the_master_feeds_the_drive(
        request, feedback_mode):
    """On a loaded machine the control loop's first period can come long after the enable (the
    lifecycle starts the loop after activate). Until it does, the master sends the 0 V command
    (with its SYNC in sync mode) at the control period, so the drive's RPDO deadline never
    trips; before, the drive faulted with EMCY 0x8250 (in sync mode it got SYNC only). Once
    the loop has commanded, a stalled loop still starves the drive."""
    period = 0.05
    rig = make_rig('cia402', cia402_test_config(feedback_mode=feedback_mode),
                   name=request.node.name, period=period)
    bus = can.Bus(interface='virtual', channel=rig.backend.bus_config.channel)
    recorder = Recorder()
    notifier = can.Notifier(bus, [recorder], timeout=0.01)
    deadline = rig.backend.protocol.config.command_timeout
    try:
        rig.backend.activate()
        start = time.monotonic()
        time.sleep(4 * deadline)  # no update(): the loop has not started
        assert rig.emulator.state == 'OPERATION ENABLED', rig.emulator.state
        assert rig.emulator.error_register == 0
        commands = [t for t, _, data in recorder.take(RPDO1) if t > start]
        gaps = [b - a for a, b in zip([start] + commands, commands)]
        assert len(commands) > 0.5 * 4 * deadline / period, len(commands)
        assert max(gaps) < deadline, max(gaps)
        assert all(struct.unpack_from('<h', data, 2)[0] == 0
                   for t, _, data in recorder.take(RPDO1) if t > start)
        assert rig.backend.status().health == Health.OK, rig.backend.status().message
        # the loop takes over; then stalls: the drive's own deadline stops the motor
        rig.tick(2.0, period)
        wait_until(lambda: rig.emulator.state == 'FAULT', timeout=4 * deadline + 5.0)
        assert rig.emulator.applied_voltage == 0.0
    finally:
        notifier.stop()
        bus.shutdown()
        rig.close()
