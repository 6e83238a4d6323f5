"""Each supervision at its shipped limit (config/drive_*.yaml, the emulated drive's defaults),
at 1 kHz: the fault comes within the limit plus one period, and the emulated drive stops
applying.

Judged from each side's own account, never from this busy process's sense of time:
- what the drive watches (RPDO deadline, SYNC loss, the master's heartbeat, the VESC's command
  timeout): the emulated drive's `fault_log` says how long its input had been silent when its
  watchdog acted and how late that plant step ran against its schedule; silent minus lateness
  must stay within limit + one period (a watchdog looked at every step acts at the first step
  past its limit);
- what the driver watches (stale feedback, the drive's heartbeat): the loop here records when
  each update ran; the driver's silence at the detecting update (its own feedback or heartbeat
  receive time) must stay within limit + that update's gap from the one before (one period on
  time), and the emulated drive must stop applying within two periods of that update's end (its
  0 V, disabled frame is out by then), plus the longest its receive thread waited on a frame
  (the bus's own lateness account);
- the node watchdog (``command_timeout``): the driver node's diagnostics say how old the last
  command was at the period the watchdog tripped, and how late that period ran.
"""
import pathlib
import re
import threading
import time
import warnings

import pytest
from drive_rigs import make_rig, wait_until

from conveyor_ros.backend import Health
from conveyor_ros.drive.backend import load_drive_config

pytestmark = pytest.mark.timeout(120)
ROOT = pathlib.Path(__file__).resolve().parents[1]
RATE_HZ = 1000.0
PERIOD = 1.0 / RATE_HZ
EPS = 2e-4  # s: clock reads between the measured instants


#: every supervision of each protocol's config: what it watches is silent this long (s)
LIMITS = {'cia402': ('stale_min_time', 'drive_heartbeat_timeout', 'master_heartbeat_timeout',
                     'command_timeout', 'sync_timeout'),
          'vesc': ('stale_min_time',)}
#: the supervisions not under test, out of the way: in this one process a stall of the
#: machine must not trip a watchdog the test is not about (a rig runs each in its own process)
RELAXED = 2.0


def shipped(protocol, testing, **changes):
    """The shipped drive file's config (bus aside): the limit ``testing`` as shipped, the other
    supervisions relaxed, then ``changes``."""
    _, _, config = load_drive_config(ROOT / 'config' / f'drive_{protocol}.yaml')
    relaxed = {name: RELAXED for name in LIMITS[protocol] if name not in testing}
    return config.replace(**relaxed, **changes)


def attempts(test, tries=3):
    """Run ``test()`` up to ``tries`` times while the supervision under test acted before the
    test silenced what it watches: that is the machine stalling this process past the limit,
    which the supervision rightly answered, not a defect. Every such attempt is reported (a
    warning in the passing run's summary); any other failure fails at once."""
    for attempt in range(1, tries + 1):
        try:
            return test()
        except Premature as early:
            if attempt == tries:
                raise AssertionError(f'{tries} attempts, each faulted before the test: '
                                     f'{early}') from None
            warnings.warn(f'attempt {attempt}: the supervision acted before the test silenced '
                          f'its input (this process stalled): {early}', stacklevel=2)


#: what a stall of this process can trip: any other early fault is a defect, never retried
TIMING_FAULTS = re.compile(r'stale|heartbeat lost|deadline|sync loss|stalled|no command for|'
                           r'0x8250|0x8130|0x8100')


class Premature(Exception):
    """The rig faulted on a timing supervision before the cause the test injects."""


def _early(rig):
    """A fault before the test's cause: Premature if timing explains it, else a failure."""
    early = rig.backend.status().fault or '; '.join(e['reason'] for e in rig.emulator.fault_log)
    if early:
        if not TIMING_FAULTS.search(early):
            raise AssertionError(f'fault before the test did anything: {early}')
        raise Premature(early)


class Loop:
    """The node's control loop, stand-in: update() every period on a thread, each update's
    start time recorded, stoppable (a stalled loop)."""

    def __init__(self, rig, voltage):
        self.rig, self.voltage = rig, voltage
        self.times: list[float] = []
        #: (update time, gap, silence at its start, fault, update end, silence at its end)
        self.fault_at: tuple | None = None
        self.silence = None  # () -> seconds the watched input has been silent, per protocol
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self):
        self._thread.start()
        return self

    def _run(self):
        next_time = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            self.times.append(now)
            silence = self.silence() if self.silence is not None else None
            self.rig.tick(self.voltage, PERIOD)  # its one command frame is out on return
            if self.fault_at is None and self.rig.backend.status().fault:
                end = time.monotonic()
                gap = now - self.times[-2] if len(self.times) > 1 else PERIOD
                after = self.silence() if self.silence is not None else None
                self.fault_at = (now, gap, silence, self.rig.backend.status().fault, end,
                                 after)
            next_time += PERIOD
            delay = next_time - time.monotonic()
            if delay < -0.05:
                next_time = time.monotonic()
            if delay > 0:
                time.sleep(delay)

    def stop(self):
        self._stop.set()
        self._thread.join(timeout=5)


def _running_rig(protocol, config, request, voltage=2.0, **emulator_kwargs):
    rig = make_rig(protocol, config, name=request.node.name, rate_hz=RATE_HZ, period=PERIOD,
                   **emulator_kwargs)
    loop = None
    try:
        rig.backend.activate()
        loop = Loop(rig, voltage).start()
        wait_until(lambda: abs(rig.emulator.applied_voltage - voltage) < 0.01
                   or rig.backend.status().fault or rig.emulator.fault_log, timeout=10.0)
        _early(rig)
        assert rig.backend.status().health == Health.OK, rig.backend.status().message
    except BaseException:
        if loop is not None:
            loop.stop()
        rig.close()
        raise
    return rig, loop


def _inject(rig, cause):
    """The test's cause, after checking that nothing acted before it."""
    _early(rig)
    cause()


def _drive_watchdog_acted_in_time(rig, reason, limit):
    entry = wait_until(lambda: next((e for e in rig.emulator.fault_log
                                     if e['reason'] == reason), None), timeout=limit + 10.0)
    assert entry['limit'] == pytest.approx(limit), entry
    # the step that acted ran `lateness` after its schedule: that much is the machine's
    assert entry['silent'] - entry['lateness'] <= limit + PERIOD + EPS, entry
    assert entry['silent'] > limit, entry
    stops = [t for t in rig.emulator.stopped_applying if t >= entry['time'] - EPS]
    assert stops and stops[0] - entry['time'] <= PERIOD + EPS, (entry, stops)
    wait_until(lambda: rig.emulator.applied_voltage == 0.0, timeout=1.0)
    assert [e['reason'] for e in rig.emulator.fault_log] == [reason], rig.emulator.fault_log
    return entry


def _drive_acts(request, protocol, config, reason, limit, cause, **emulator_kwargs):
    def test():
        rig, loop = _running_rig(protocol, config, request, **emulator_kwargs)
        try:
            _inject(rig, lambda: cause(rig, loop))
            return _drive_watchdog_acted_in_time(rig, reason, limit(rig))
        finally:
            loop.stop()
            rig.close()
    return attempts(test)


@pytest.mark.parametrize('feedback_mode', ['sync', 'event'])
def test_rpdo_deadline_at_its_shipped_limit(request, feedback_mode):
    """The loop stalls after commanding 2 V: the drive's own command deadline stops it."""
    config = shipped('cia402', 'command_timeout', feedback_mode=feedback_mode)
    _drive_acts(request, 'cia402', config, 'RPDO deadline', lambda rig: config.command_timeout,
                lambda rig, loop: loop.stop())


def test_sync_loss_at_its_shipped_limit(request):
    config = shipped('cia402', 'sync_timeout')
    assert config.feedback_mode == 'sync'
    _drive_acts(request, 'cia402', config, 'sync loss', lambda rig: config.sync_timeout,
                lambda rig, loop: loop.stop())


def test_master_heartbeat_lost_at_its_shipped_limit(request):
    """The master falls silent (its heartbeat stops) while the loop goes on: the drive's
    heartbeat consumer stops the motor."""
    config = shipped('cia402', 'master_heartbeat_timeout')
    _drive_acts(request, 'cia402', config, 'master heartbeat lost',
                lambda rig: config.master_heartbeat_timeout,
                lambda rig, loop: rig.backend.protocol.stop_master_heartbeat())


def test_vesc_command_timeout_at_its_shipped_limit(request):
    """The emulated VESC's own command timeout (its app's timeout, 0.5 s as shipped)."""
    config = shipped('vesc', ())
    entry = _drive_acts(request, 'vesc', config, 'command timeout',
                        lambda rig: rig.emulator.command_timeout, lambda rig, loop: loop.stop())
    assert entry['limit'] == pytest.approx(0.5), entry


def _driver_detected_in_time(rig, loop, limit, words):
    wait_until(lambda: loop.fault_at is not None, timeout=limit + 10.0)
    detected, gap, silence, fault, sent_by, silence_after = loop.fault_at
    assert re.search(words, fault), fault
    # checked at every update: the first update past the limit faults, somewhere within that
    # update (which a stall of this process can stretch: 62 ms seen). Not early: by the
    # update's end the input was silent past the limit; not late: at its start it was silent
    # at most the limit plus the time since the update before (the loop's own account)
    assert silence_after is not None and silence_after > limit - PERIOD, loop.fault_at
    assert silence is not None and silence <= limit + max(PERIOD, gap) + EPS, loop.fault_at
    # the 0 V, disabled frame is on its way: give the drive (its receive thread) time to act
    stops = wait_until(lambda: [t for t in rig.emulator.stopped_applying
                                if t >= detected - limit], timeout=2.0)
    # the update that detected it sent the 0 V, disabled frame before it returned (sent_by);
    # the drive acts on it at once (at the SYNC right after it, in sync mode)
    waited, _ = rig.emulator.bus.lateness()
    assert stops[0] - sent_by <= 2 * PERIOD + waited + EPS, (stops[0] - sent_by, waited)
    wait_until(lambda: rig.emulator.applied_voltage == 0.0, timeout=1.0)
    assert rig.emulator.fault_log == [], rig.emulator.fault_log  # the driver acted first


def _driver_acts(request, protocol, config, limit, words, silence, cause):
    def test():
        rig, loop = _running_rig(protocol, config, request)
        try:
            loop.silence = lambda: silence(rig)
            _inject(rig, lambda: cause(rig))
            _driver_detected_in_time(rig, loop, limit(rig), words)
        finally:
            loop.stop()
            rig.close()
    attempts(test)


@pytest.mark.parametrize('protocol', ['cia402', 'vesc'])
def test_stale_feedback_at_its_shipped_limit(request, protocol):
    """The drive's feedback stops (the drive goes on): the driver faults and disables it."""
    config = shipped(protocol, 'stale_min_time')

    def limit(rig):
        stale = rig.backend._stale_limit()
        assert stale == pytest.approx(0.1)  # max(3 periods, stale_min_time) at 1 kHz, shipped
        return stale
    # what the driver itself last received, read before each update as the update reads it
    _driver_acts(request, protocol, config, limit, r'feedback stale',
                 lambda rig: time.monotonic() - rig.backend.protocol.feedback().time,
                 lambda rig: rig.emulator.stop_status())


def test_drive_heartbeat_lost_at_its_shipped_limit(request):
    config = shipped('cia402', 'drive_heartbeat_timeout')
    _driver_acts(request, 'cia402', config, lambda rig: config.drive_heartbeat_timeout,
                 r'drive heartbeat lost',
                 lambda rig: time.monotonic() - rig.backend.protocol.node.nmt.timestamp,
                 lambda rig: rig.emulator.stop_heartbeat())


def test_node_watchdog_at_its_shipped_limit(request, domain_id):
    """The controller falls silent (no 0 V, as a crashed one): the driver node's watchdog
    (``command_timeout``, 0.2 s shipped) applies 0 V, and the drive stops applying."""
    import rclpy
    from drive_rigs import unique_channel
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from std_msgs.msg import Float64

    from conveyor_ros.drive.bus import BusConfig
    from conveyor_ros.drive.emulation import make_emulator, make_plant
    from conveyor_ros.nodes.driver import DriverNode

    config = shipped('cia402', ())  # the drive's watchdogs relaxed: the node's under test
    bus = BusConfig(interface='virtual', channel=unique_channel(request.node.name))
    emulator = make_emulator('cia402', make_plant(), bus, config)
    emulator.open()
    emulator.start(RATE_HZ)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    executor = SingleThreadedExecutor(context=context)
    node = publisher = None
    stop = threading.Event()
    try:
        # normal scheduling: in this one process a SCHED_FIFO loop would starve the emulated
        # drive beside it (in a rig each is its own process); the judgement below is the
        # node's own account of its lateness, whatever its scheduling
        node = DriverNode(context=context, parameter_overrides=[
            Parameter('protocol', value='cia402'), Parameter('rate_hz', value=RATE_HZ),
            Parameter('realtime_priority', value=0),
            Parameter('bus.interface', value='virtual'),
            Parameter('bus.channel', value=bus.channel),
            *[Parameter(f'drive.{name}', value=RELAXED) for name in LIMITS['cia402']]])
        timeout = node.core.settings.command_timeout
        assert timeout == pytest.approx(0.2)  # as shipped
        executor.add_node(node)

        def spin():
            while not stop.is_set():
                executor.spin_once(0.01)
        starter = threading.Thread(target=node.start)  # configure and activate, as main() does
        starter.start()
        starter.join(30)
        spinner = threading.Thread(target=spin, daemon=True)
        spinner.start()
        publisher = node.create_publisher(Float64, 'voltage_cmd', 10)
        last_publish = [0.0]

        def command():
            while not stop.is_set():
                publisher.publish(Float64(data=2.0))
                last_publish[0] = time.monotonic()
                time.sleep(0.01)
        commander = threading.Thread(target=command, daemon=True)
        commander.start()
        wait_until(lambda: emulator.applied_voltage == 2.0, timeout=20.0)
        stop.set()  # the controller dies: no 0 V
        commander.join()
        silent_from = last_publish[0]
        spinner.join()
        stop.clear()
        spinner = threading.Thread(target=spin, daemon=True)
        spinner.start()
        trip = wait_until(lambda: (t := node.core.watchdog_trip) and t['time'] > silent_from
                          and t, timeout=10.0)
        # the first check past the limit acted: the one before still found the command fresh
        # (however long the machine held the loop between the two: skipped periods, a stall)
        assert trip['age'] > timeout >= trip['previous_age'], trip
        wait_until(lambda: emulator.applied_voltage == 0.0, timeout=2.0)
        stops = [t for t in emulator.stopped_applying if t >= trip['time'] - EPS]
        waited, _ = emulator.bus.lateness()
        # from when that period's 0 V frame was out (its own account: the period's log line
        # and the rest of it before the send are the node's, and a preemption there too)
        assert stops and stops[0] - trip['sent'] <= 2 * PERIOD + waited + EPS, (trip, stops)
        assert emulator.fault_log == []  # 0 V from the node, the drive still enabled
        assert emulator.state == 'OPERATION ENABLED'
    finally:
        stop.set()
        if node is not None:
            node.shutdown_drive()
            node.destroy_node()
        executor.shutdown()
        rclpy.try_shutdown(context=context)
        emulator.close()
