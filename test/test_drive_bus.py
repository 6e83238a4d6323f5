"""DriveBus on python-can's virtual interface: receive thread, counters, error frames, ENOBUFS
retry, vanished interface and reopen with back-off."""
import struct
import threading

import can
import pytest
from drive_rigs import FaultInjector, unique_channel, wait_until

from conveyor_ros.backend import BackendError
from conveyor_ros.drive.bus import BusConfig, DriveBus, PeriodicSender, make_error_frame

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def channel(request):
    return unique_channel(request.node.name)


def make(channel, handler=None, filters=(), **changes):
    values = dict(interface='virtual', channel=channel, reopen_delay_min=0.01,
                  reopen_delay_max=0.05)
    values.update(changes)
    injector = FaultInjector()
    bus = DriveBus(BusConfig(**values), filters, handler, bus_factory=injector)
    return bus, injector


def frame(can_id, data=b'\x01', extended=False):
    return can.Message(arbitration_id=can_id, is_extended_id=extended, data=data)


def test_receives_filters_and_counts(channel):
    got = []

    def handler(msg):
        got.append(msg.arbitration_id)
        return msg.arbitration_id != 0x181  # "unknown" to this handler

    bus, _ = make(channel, handler, filters=[{'can_id': 0x180, 'can_mask': 0x7F0}])
    peer = can.Bus(interface='virtual', channel=channel)
    bus.open()
    try:
        for can_id in (0x180, 0x181, 0x200, 0x18F):
            peer.send(frame(can_id))
        wait_until(lambda: bus.counters['frames_received'] == 4)
        assert got == [0x180, 0x181, 0x18F]
        assert bus.counters['unexpected_frames'] == 1
        assert bus.counters['frames_filtered'] == 1
        assert bus.send(frame(0x77F, b'\x05'))
        assert peer.recv(1.0).arbitration_id == 0x77F
        assert bus.counters['frames_sent'] == 1 and bus.faults() == []
    finally:
        bus.close()
        peer.shutdown()


def test_handler_exceptions_count_as_unexpected_and_thread_survives(channel):
    def handler(msg):
        if msg.data[0] == 0xFF:
            raise struct.error('garbage')  # what a decoder bug looks like
        return True

    bus, _ = make(channel, handler)
    peer = can.Bus(interface='virtual', channel=channel)
    bus.open()
    try:
        peer.send(frame(0x10, b'\xFF'))
        peer.send(frame(0x10, b'\x00'))
        wait_until(lambda: bus.counters['frames_received'] == 2)
        assert bus.counters['unexpected_frames'] == 1
    finally:
        bus.close()
        peer.shutdown()


class FlakyBus:
    """recv raises a different python-can exception a few times, then works."""

    def __init__(self, inner):
        self.inner = inner
        self.failures = [can.CanOperationError('Error receiving: bad', 5),
                         can.CanError('generic'), RuntimeError('driver bug')]

    def recv(self, timeout=None):
        if self.failures:
            raise self.failures.pop(0)
        return self.inner.recv(timeout)

    def send(self, msg, timeout=None):
        self.inner.send(msg, timeout)

    def shutdown(self):
        self.inner.shutdown()


def test_receive_thread_survives_every_exception_and_counts_by_kind(channel):
    bus = DriveBus(BusConfig(interface='virtual', channel=channel),
                   bus_factory=lambda **kw: FlakyBus(can.Bus(**kw)))
    peer = can.Bus(interface='virtual', channel=channel)
    bus.open()
    try:
        wait_until(lambda: bus.counters['receive_errors'] == 3)
        peer.send(frame(0x1))
        wait_until(lambda: bus.counters['frames_received'] == 1)
        snapshot = bus.snapshot()
        assert snapshot['receive_errors.EIO'] == 1
        assert snapshot['receive_errors.CanError'] == 1
        assert snapshot['receive_errors.RuntimeError'] == 1
        assert bus.faults() == []  # none of these means the interface is gone
    finally:
        bus.close()
        peer.shutdown()


def test_error_frames_are_faults_until_the_controller_recovers(channel):
    bus, _ = make(channel)
    peer = can.Bus(interface='virtual', channel=channel)
    bus.open()
    try:
        peer.send(make_error_frame(error_passive=True))
        wait_until(lambda: bus.faults())
        assert 'error passive' in bus.faults()[0]
        peer.send(frame(0x1))  # error passive nodes still receive: not a recovery
        peer.send(make_error_frame(error_active=True))
        wait_until(lambda: not bus.faults())

        peer.send(make_error_frame(bus_off=True))
        wait_until(lambda: bus.faults())
        assert bus.acknowledge() == [f'CAN bus-off on {bus.where}']  # nothing received since
        peer.send(frame(0x1))
        wait_until(lambda: 'received again' in bus.faults()[0])
        assert bus.acknowledge() == []
        peer.send(make_error_frame(bus_off=True))
        peer.send(make_error_frame(restarted=True))
        wait_until(lambda: bus.counters['error_frames'] == 5)
        assert bus.faults() == []
        assert 'controller restarted' in bus.snapshot()['last_error_frame']
    finally:
        bus.close()
        peer.shutdown()


def test_enobufs_is_retried_a_bounded_number_of_times(channel):
    bus, injector = make(channel, send_retries=3, send_retry_delay=0.0)
    peer = can.Bus(interface='virtual', channel=channel)
    bus.open()
    try:
        injector.fail_sends = 3  # three full queues, the fourth attempt goes through
        assert bus.send(frame(0x201))
        assert peer.recv(1.0) is not None
        assert bus.counters['send_failures'] == 0 and bus.faults() == []

        injector.fail_sends = 4  # one more than the retries allow
        assert not bus.send(frame(0x201))
        assert bus.counters['send_failures'] == 1
        assert 'ENOBUFS' in bus.faults()[0] and 'after 4 attempts' in bus.faults()[0]
        assert injector.fail_sends == 0  # exactly 4 attempts were made
        assert bus.send(frame(0x201))  # the cause is gone: the fault clears
        assert bus.faults() == []
        assert bus.snapshot()['send_failures.ENOBUFS'] == 1
    finally:
        bus.close()
        peer.shutdown()


def test_vanished_interface_is_reopened_with_backoff(channel):
    bus, injector = make(channel, reopen_delay_min=0.01, reopen_delay_max=0.04)
    peer = can.Bus(interface='virtual', channel=channel)
    bus.open()
    try:
        injector.vanish()
        wait_until(lambda: bus.faults())
        assert 'vanished (ENODEV' in bus.faults()[0]
        assert not bus.send(frame(0x1))  # fails fast while gone
        wait_until(lambda: bus.counters['reopen_attempts'] >= 4)
        assert bus.counters['reopens'] == 0
        injector.restore()
        wait_until(lambda: bus.counters['reopens'] == 1)
        assert bus.faults() == [] and bus.is_open
        peer.send(frame(0x42))
        wait_until(lambda: bus.counters['frames_received'] >= 1)
        assert bus.send(frame(0x43))
        assert peer.recv(1.0).arbitration_id == 0x43
        assert bus.snapshot()['receive_errors.ENODEV'] >= 1
    finally:
        bus.close()
        peer.shutdown()


def test_send_vanishing_triggers_reopen_too(channel):
    bus, injector = make(channel)
    bus.open()
    try:
        injector.vanished = True
        assert not bus.send(frame(0x1))
        assert 'vanished' in bus.faults()[0]
        injector.vanished = False
        wait_until(lambda: bus.counters['reopens'] == 1)
        assert bus.send(frame(0x1))
    finally:
        bus.close()


def test_open_failure_names_interface_and_channel():
    bus = DriveBus(BusConfig(interface='no_such_interface', channel='can7'))
    with pytest.raises(BackendError, match="interface 'no_such_interface' channel 'can7'"):
        bus.open()


def test_periodic_sender_sends_updates_and_stops(channel):
    bus, _ = make(channel)
    peer = can.Bus(interface='virtual', channel=channel)
    bus.open()
    try:
        sender = PeriodicSender(bus, frame(0x77F, b'\x05'), 0.01)
        first = peer.recv(2.0)
        sender.update(b'\x7F')
        wait_until(lambda: (peer.recv(1.0) or frame(0, b'\x00')).data == b'\x7F')
        sender.stop()
        assert first.data == b'\x05' and not sender.running
        sent = bus.counters['frames_sent']
        threading.Event().wait(0.05)
        assert bus.counters['frames_sent'] == sent
    finally:
        bus.close()
        peer.shutdown()



class _StallingBus:
    """A DriveBus stand-in whose sender thread stalls when it looks up ``send``, once armed:
    after the frame's data is read, before the frame is handed over (the thread preempted
    there for as long as a loaded machine likes)."""

    def __init__(self):
        self.sent = []  # (data, whether the test's update had returned by then)
        self.updated = threading.Event()
        self.armed, self.stalled, self.release = (threading.Event() for _ in range(3))

    def run_at_priority(self):
        pass

    @property
    def send(self):
        if self.armed.is_set():
            self.armed.clear()
            self.stalled.set()
            self.release.wait(5.0)
        return lambda msg: self.sent.append((bytes(msg.data), self.updated.is_set()))


def test_periodic_sender_sends_no_old_frame_once_update_returned():
    """A heartbeat updated PRE-OPERATIONAL -> OPERATIONAL: once `update` returned, no frame of
    the old state may go out. The master has by then seen the new state (it waits for it),
    and a late old one reads as a drive that fell back to PRE-OPERATIONAL (a CI guest run
    faulted so, right after the enable)."""
    bus = _StallingBus()
    sender = PeriodicSender(bus, frame(0x701, b'\x7f'), 0.01)
    try:
        wait_until(lambda: bus.sent)
        bus.armed.set()
        assert bus.stalled.wait(5.0), 'the sender never sent again'

        def update():
            sender.update(b'\x05')
            bus.updated.set()
        updater = threading.Thread(target=update)
        updater.start()
        updater.join(0.2)  # the old code returned at once, the stalled frame still to go
        bus.release.set()
        updater.join(5.0)
        wait_until(lambda: any(data == b'\x05' for data, _ in bus.sent))
    finally:
        bus.release.set()
        sender.stop()
    late = [data for data, after in bus.sent if after and data == b'\x7f']
    assert not late, f'{len(late)} frame(s) of the old data sent after update() returned'
    sent = len(bus.sent)
    threading.Event().wait(0.05)
    assert len(bus.sent) == sent, 'frames sent after stop() returned'


def test_close_is_idempotent(channel):
    bus, _ = make(channel)
    bus.open()
    bus.close()
    bus.close()
    assert not bus.is_open and not bus.send(frame(0x1))
