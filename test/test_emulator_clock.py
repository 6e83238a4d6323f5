"""The emulated drive's plant keeps to the wall clock, as hardware does: a stall of the thread
that steps it (a loaded machine, or the driver sharing its process and GIL) costs no plant
time. The driver stamps each state with the wall clock, so a plant that dropped the time of a
stall would stand still under a held voltage in the record, which no model can fit."""
import time

import pytest
from drive_rigs import unique_channel, wait_until

from conveyor_ros.drive.bus import BusConfig
from conveyor_ros.drive.emulation import make_emulator, make_plant
from conveyor_ros.drive.vesc.frames import Packet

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
            # the due time of the last step and the steps so far, read together (both are set
            # under the lock): the schedule's first due time
            first_due = emulator._step_due - (emulator.steps - 1) / RATE
            time.sleep(0.6)
        steps = emulator.steps
        wait_until(lambda: emulator.steps > steps + 20, 10.0)
        with emulator._lock:
            # the plant's time against the emulator's own schedule (the last step, due at
            # _step_due, took the plant to one period past it), so the test's own lateness
            # does not enter
            lag = (emulator._step_due + 1.0 / RATE - first_due) - plant.time
    finally:
        emulator.close()
    # the one step over the stall is whole plant steps: up to half of one off
    assert abs(lag) <= 0.5 * plant.step + 1e-6, \
        f'the plant is {lag * 1e3:.2f} ms behind the emulator\'s clock after a 0.6 s stall'


#: each protocol's frame that a command takes effect with: CiA 402's SYNC, VESC's SET_DUTY
COMMAND_TAKES_EFFECT = {'cia402': lambda msg: not msg.is_extended_id and msg.arbitration_id == 0x80,
                        'vesc': lambda msg: msg.is_extended_id
                        and msg.arbitration_id >> 8 == Packet.SET_DUTY}


@pytest.mark.parametrize('preempted', [False, True], ids=['', 'preempted_in_handling'])
@pytest.mark.parametrize('protocol', ['cia402', 'vesc'])
def test_a_command_after_a_stall_takes_effect_from_its_receive_time_on(plant, protocol,
                                                                        preempted, request):
    """The rig's process stalled (the emulated drive's threads held by its lock), the driver
    sends its next command first when it resumes: the plant steps due in the stall ran at the
    voltage in force in it, the new one from the first step due after the command, as
    hardware's power stage had them. Before, a receive thread that took the command before the
    stepping thread caught up applied it to the stall's steps too: a record showed the voltage
    step up to the stall's length before the driver sent it (a loaded CI run's fit failed on
    one with a 40 ms stall). ``preempted``: the receive thread loses the CPU for 6 ms after
    its catch-up, before the frame takes effect (a loaded CI run: the steps due then ran at
    the old voltage, the command took effect 2.7 ms after it was sent)."""
    from drive_rigs import make_rig

    rig = make_rig(protocol, name=request.node.name, rate_hz=RATE, plant=plant)
    period = 1.0 / RATE
    steps = []  # (due, volts) of each plant step
    advance = plant.advance
    try:
        rig.backend.activate()
        rig.wait(lambda: rig.emulator.applied_voltage > 1.9, 10.0, voltage=2.0)
        plant.advance = lambda volts, duration: (
            steps.append((rig.emulator._step_due, volts)), advance(volts, duration))
        # the frames the command takes effect with: each one's receive time and the due time
        # of the last step run when the emulated drive handles it (a step due after the
        # receive time that ran before is the receive thread's lateness, the machine's share)
        handled, handle = [], rig.emulator._handle
        takes_effect = COMMAND_TAKES_EFFECT[protocol]

        def watched(msg, stamp):
            if takes_effect(msg):
                handled.append((stamp, rig.emulator._step_due))
                if preempted:
                    time.sleep(0.006)
            return handle(msg, stamp)
        rig.emulator._handle = watched
        with rig.emulator._lock:
            stalled = time.monotonic()
            time.sleep(0.04)
            sent_from = time.monotonic()
            rig.tick(-2.0, period)  # RPDO + SYNC / SET_DUTY, out on return
        wait_until(lambda: any(v < -1.9 for _, v in steps), 10.0)
    finally:
        plant.advance = advance
        rig.close()
    in_stall = [(due, volts) for due, volts in steps if stalled <= due < sent_from - 1e-4]
    assert len(in_stall) >= 15 and all(volts > 1.9 for _, volts in in_stall), \
        f'the stall\'s steps (ms after it began, V): ' \
        f'{[(round((d - stalled) * 1e3, 1), v) for d, v in in_stall]}'
    first_new = next(due for due, volts in steps if volts < -1.9)
    received, last_step = next((stamp, due) for stamp, due in handled if stamp >= sent_from)
    late = max(0.0, last_step - received)
    assert first_new <= received + period + late + 1e-4, \
        f'-2 V applied from {(first_new - received) * 1e3:+.1f} ms after the command was ' \
        f'received, {late * 1e3:.1f} ms of it the receive thread\'s lateness'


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
        rig.wait(lambda: abs(rig.emulator.applied_voltage - 2.0) < 0.01, 10.0, voltage=2.0)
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
