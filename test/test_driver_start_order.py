"""The driver's start does its slow part before it meets the drive. A full garbage collection
holds the GIL for tens of milliseconds (0.13 s in a loaded CI run). From the configure on, the
bus threads must take the drive's status in (the enable judges its staleness against 0.1 s as
shipped), and from the enable on feed its command deadline (0.1 s): a collection after the
enable starved them (EMCY 0x8250 at start), and one between configure and enable made the
enable fail on stale feedback. Judged from the order of the calls, not from timing: every
collection the node's start makes comes before the drive is configured (CiA 402: still not
OPERATIONAL; the VESC: no command frame yet)."""
import gc
import os
import time

import pytest
import rclpy
from rclpy.parameter import Parameter

from conveyor_ros.drive.bus import BusConfig
from conveyor_ros.drive.emulation import make_emulator, make_plant
from conveyor_ros.nodes.driver import DriverNode

pytestmark = pytest.mark.timeout(120)


@pytest.mark.parametrize('protocol', ['cia402', 'vesc'])
def test_the_collection_at_start_comes_before_the_drive_is_enabled(
        protocol, domain_id, monkeypatch):
    bus = BusConfig(interface='virtual', channel=f'start-order-{protocol}-{os.getpid()}')
    emulator = make_emulator(protocol, make_plant(), bus)
    emulator.open()
    emulator.start(500.0)
    if protocol == 'cia402':
        def configured():  # configured: OPERATIONAL, its TPDOs watched from then on
            return emulator.node.nmt.state == 'OPERATIONAL'
    else:
        def configured():
            return emulator.commands_received > 0
    seen = []  # at each collection: was the drive configured (its supervision running)?
    collect = gc.collect
    monkeypatch.setattr(gc, 'collect', lambda *args: (seen.append(configured()),
                                                      collect(*args))[1])
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    node = None
    try:
        node = DriverNode(context=context, parameter_overrides=[
            Parameter('protocol', value=protocol), Parameter('rate_hz', value=200.0),
            Parameter('realtime_priority', value=0),
            Parameter('bus.interface', value='virtual'), Parameter('bus.channel', value=bus.channel),
            Parameter('drive.stale_min_time', value=1.0)])
        before = len(seen)
        node.start()  # configure and activate, as main() does
        assert node.core._thread is not None, node._last_error  # the loop runs: enabled
        during = seen[before:]
        assert during, 'the start made no full collection'
        assert not any(during), (
            f'a collection once the drive was configured (at each collection: {during})')
        # and it runs now: the VESC's first command frame may still be on its way to the
        # emulated drive's receive thread when the start returns (a loaded CI run)
        deadline = time.monotonic() + 10.0
        while not configured() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert configured(), 'the drive was not configured 10 s after the start'
    finally:
        monkeypatch.undo()
        if node is not None:
            node.shutdown_drive()
            node.destroy_node()
        rclpy.try_shutdown(context=context)
        emulator.close()
