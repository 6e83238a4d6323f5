"""The driver's start does its slow part before the drive is enabled. A full garbage collection
holds the GIL for tens of milliseconds (0.13 s in a loaded CI run), and from the enable on the
bus threads must feed the drive's command deadline (0.1 s as shipped): a collection after the
enable starved them, and the drive faulted with EMCY 0x8250 at start. Judged from the order of
the calls, not from timing: every collection the node's start makes comes while the drive's
command deadline is not yet running (CiA 402: its RPDO deadline, in OPERATION ENABLED only; the
VESC: its timeout, from its first command frame on)."""
import gc
import os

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
        def deadline_runs():
            return emulator.state == 'OPERATION ENABLED'
    else:
        def deadline_runs():
            return emulator.commands_received > 0
    seen = []  # at each collection: did the drive's command deadline run?
    collect = gc.collect
    monkeypatch.setattr(gc, 'collect', lambda *args: (seen.append(deadline_runs()),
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
            f'a collection while the drive\'s command deadline ran (at each collection: '
            f'{during})')
        assert deadline_runs()  # and it runs now
    finally:
        monkeypatch.undo()
        if node is not None:
            node.shutdown_drive()
            node.destroy_node()
        rclpy.try_shutdown(context=context)
        emulator.close()
