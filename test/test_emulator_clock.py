"""The emulated drive's plant keeps to the wall clock, as hardware does: a stall of the thread
that steps it (a loaded machine, or the driver sharing its process and GIL) costs no plant
time. The driver stamps each state with the wall clock, so a plant that dropped the time of a
stall would stand still under a held voltage in the record, which no model can fit."""
import time

import pytest
from drive_rigs import unique_channel, wait_until

from conveyor_ros.drive.bus import BusConfig
from conveyor_ros.drive.emulation import make_emulator, make_plant

pytestmark = pytest.mark.timeout(60)
RATE = 500.0  # Hz: the emulator's steps


@pytest.fixture(scope='module')
def plant():
    return make_plant()


@pytest.mark.parametrize('protocol', ['cia402', 'vesc'])
def test_a_stall_of_the_emulator_costs_its_plant_no_time(plant, protocol, request):
    plant.reset()
    bus = BusConfig(interface='virtual', channel=unique_channel(request.node.name))
    emulator = make_emulator(protocol, plant, bus)
    emulator.open()
    emulator.start(RATE)
    try:
        wait_until(lambda: emulator.steps > 20, 10.0)
        with emulator._lock:  # each step takes it: the stepping thread stalls 0.6 s here
            first_due = emulator._step_due - (emulator.steps - 1) / RATE
            time.sleep(0.6)
        steps = emulator.steps
        wait_until(lambda: emulator.steps > steps + 20, 10.0)
        with emulator._lock:
            # the plant's time against the emulator's own schedule (the due time of its step,
            # set before the step takes the lock: the plant is at most one step behind it),
            # so the test's own lateness does not enter
            lag = (emulator._step_due - first_due) - plant.time
    finally:
        emulator.close()
    assert -0.5 / RATE - 1e-3 <= lag <= 1.5 / RATE + 1e-3, \
        f'the plant is {lag * 1e3:.1f} ms behind the emulator\'s clock after a 0.6 s stall'
