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



#: each protocol's drive-side command watchdog at 0.2 s, the module that logs its act
WATCHDOGS = {'vesc': ('command timeout', 'vesc', {'command_timeout': 0.2}),
             'cia402': ('RPDO deadline', 'cia402_pdo', {})}


@pytest.mark.parametrize('protocol', ['cia402', 'vesc'])
def test_a_watchdogs_stop_is_stamped_at_the_step_that_acted(request, monkeypatch, protocol):
    """The emulated drive's account of when it stopped applying is the step whose watchdog
    acted (that step's voltage holds from its start), not when its thread came back from a
    preemption inside that step: the supervision tests judge the drive by that account, and a
    loaded CI run put 5.6 ms between the two. The preemption here: the watchdog's log line."""
    import importlib

    from drive_rigs import cia402_test_config, make_rig

    reason, module, emulator_kwargs = WATCHDOGS[protocol]
    config = cia402_test_config(command_timeout=0.2) if protocol == 'cia402' else None
    rig = make_rig(protocol, config, name=request.node.name, rate_hz=RATE, **emulator_kwargs)
    try:
        rig.backend.activate()
        deadline = time.monotonic() + 10.0
        while abs(rig.emulator.applied_voltage - 2.0) > 0.01 and time.monotonic() < deadline:
            rig.tick(2.0, 1.0 / RATE)
            time.sleep(1.0 / RATE)
        assert abs(rig.emulator.applied_voltage - 2.0) < 0.01, 'the drive never applied 2 V'
        logger = importlib.import_module(f'conveyor_ros.drive.emulation.{module}').logger
        warn = logger.warning
        monkeypatch.setattr(logger, 'warning', lambda *args: (time.sleep(0.03), warn(*args)))
        # the commands stop: the drive's own watchdog stops the motor
        entry = wait_until(lambda: next((e for e in rig.emulator.fault_log
                                         if e['reason'] == reason), None), 10.0)
        wait_until(lambda: rig.emulator.applied_voltage == 0.0, 1.0)
        stops = [t for t in rig.emulator.stopped_applying if t >= entry['time']]
        assert stops and stops[0] - entry['time'] <= 1.0 / RATE, (entry, stops)
    finally:
        rig.close()
