"""Volts or newton metres, whichever the plant takes (conveyor_ros.actuation), without ROS: a
torque makes a voltage-taking plant produce it, and a voltage on a torque drive moves the
conveyor as that voltage at the motor's terminals would."""
import math

import pytest

from conveyor_ros.actuation import TORQUE, VOLTAGE, Actuator
from conveyor_ros.backend import ConveyorBackend
from conveyor_ros.config import ParameterError
from conveyor_ros.nodes.driver import motor_constants_from
from conveyor_ros.plant.armature import CurrentLoop
from conveyor_ros.plant.backend import SimulatedConveyor
from conveyor_ros.plant.parameters import PlantParameters

PERIOD = 1e-3


class TorqueDrive(ConveyorBackend):
    """A torque drive on the simulated plant: its own current loop (as the emulated drives',
    250 Hz) turns the torque it is given into the voltage its plant gets."""

    name = 'torque drive'
    command_interface = 'torque'

    def __init__(self, params: PlantParameters, max_torque: float = math.inf):
        self.plant = SimulatedConveyor(params, period=PERIOD)
        self.plant.activate()
        self._loop = CurrentLoop(params.resistance, params.inductance, 250.0, 24.0)
        self._km = params.torque_constant
        self._max = max_torque
        self.torques: list[float] = []

    def configure(self): pass
    def activate(self): pass
    def deactivate(self): pass
    def cleanup(self): pass

    def write(self, voltage):
        assert voltage == 0.0, 'a torque drive is only given 0 V (its stop)'
        self.torques.append(0.0)

    def write_torque(self, torque):
        self.torques.append(max(-self._max, min(self._max, torque)))

    def update(self, period):
        volts = self._loop.update(self.torques[-1] / self._km, self.read().motor_current,
                                  period)
        self.plant.write(volts)
        self.plant.update(period)

    def read(self):
        return self.plant.read()

    def status(self):
        return self.plant.status()

    def torque_limit(self):
        return self._max

    def supply_voltage(self):
        return self._loop.voltage_limit

    def motor_constants(self):
        return self.plant.motor_constants()


def run(actuator, backend, kind, value, seconds=None, every=1):
    """Command ``value`` of ``kind`` for ``seconds`` at 1 kHz; the feedback of each period.
    ``value`` may be a list of (value, seconds) instead, one after the other. With ``every``
    > 1 the control loop writes only every ``every``-th period, telling the actuator the time
    since its last write (a driver that stalls: the periods between skipped, the plant
    holding the last command)."""
    steps = [(value, seconds)] if not isinstance(value, list) else value
    values = [v for v, s in steps for _ in range(int(round(s / PERIOD)))]
    out = []
    feedback = backend.read()
    for k, v in enumerate(values):
        if k % every == 0:
            actuator.write(kind, v, feedback, 24.0, elapsed=every * PERIOD if k else None)
        backend.update(PERIOD)
        feedback = backend.read()
        out.append(feedback)
    return out


def terminals_and_torque_drive(params):
    """(actuator, backend) of the plant taking the voltage at its terminals, and of a torque
    drive on the same plant."""
    direct = SimulatedConveyor(params, period=PERIOD)
    direct.activate()
    drive = TorqueDrive(params)
    return (Actuator(direct, PERIOD, 50.0), direct), (Actuator(drive, PERIOD, 50.0), drive)


@pytest.mark.parametrize('torque', [0.02, -0.3])
def test_a_torque_on_the_voltage_taking_plant_is_the_motor_torque(torque):
    plant = SimulatedConveyor(PlantParameters(), period=PERIOD)
    plant.activate()
    actuator = Actuator(plant, PERIOD, 50.0)
    states = run(actuator, plant, TORQUE, torque, 0.6)
    tail = [s.motor_torque for s in states[500:]]
    assert all(abs(t - torque) <= 0.25 * abs(torque) for t in tail), tail[::20]
    # the loop's voltage is what the plant got, within the node's limit
    assert abs(actuator.applied_voltage()) <= 24.0


def test_a_voltage_on_a_torque_drive_moves_the_conveyor_as_that_voltage_would():
    """6 V for 2 s, then 0 V: straight at the plant's terminals, and through the armature
    model to a torque drive. The load follows the same path (within 0.2 % of its 12 m; the
    drive's current loop lags by its own time constant, 0.6 ms)."""
    both = terminals_and_torque_drive(PlantParameters())
    drive_actuator, drive = both[1]
    paths = []
    for actuator, backend in both:
        paths.append(run(actuator, backend, VOLTAGE, 6.0, 2.0)
                     + run(actuator, backend, VOLTAGE, 0.0, 1.0))
    moved = max(abs(s.load_position) for s in paths[0])
    assert moved > 1.0, 'the step moves the load'
    gap = max(abs(a.load_position - b.load_position) for a, b in zip(*paths))
    assert gap < 0.002 * moved, (gap, moved)
    # what the driver publishes as voltage_applied: the voltage the torque stood for
    assert drive_actuator.applied_voltage() == 0.0
    assert drive.torques[1500] == pytest.approx(paths[1][1499].motor_torque, rel=0.2, abs=0.01)


def test_a_voltage_on_a_torque_drive_whose_loop_stalls_still_moves_as_that_voltage_would():
    """The driver's loop skips periods under load (3 of every 4 here) while the drive holds
    the last torque: the armature model's current still follows wall time, so the load takes
    the voltage's path (within 1 % of its travel; the held torque and the speed measured once
    a write lag a little). A model stepped one period per write ran 4 times slow: its current
    lagged by 2 s instead of 0.5 s, and a position loop on top of it went unstable."""
    paths = [run(actuator, backend, VOLTAGE, [(6.0, 1.0), (-3.0, 1.0)], every=every)
             for (actuator, backend), every in zip(terminals_and_torque_drive(PlantParameters()),
                                                   (1, 4))]
    direct_path, drive_path = paths
    moved = max(abs(s.load_position) for s in direct_path)
    assert moved > 1.0, 'the steps move the load'
    gap = max(abs(a.load_position - b.load_position) for a, b in zip(direct_path, drive_path))
    assert gap < 0.01 * moved, (gap, moved)


@pytest.mark.parametrize('late', [0.3, 0.3004], ids=['whole-periods', 'fraction'])
def test_after_a_late_write_the_torque_is_what_the_held_voltage_built_by_then(late):
    """6 V at 1 kHz, then the loop wakes ``late`` s after its last write (the drive holding the
    last torque) and the controller now asks -3 V: the torque written is K_m times the mean
    current of one period at -3 V, from the current 6 V built over the gap at the measured
    speed (the armature equation in closed form). Not the old voltage's current a period on
    (no catch-up, or one a write late), nor one built at -3 V (the new voltage)."""
    params = PlantParameters()
    drive = TorqueDrive(params)
    actuator = Actuator(drive, PERIOD, 50.0)
    run(actuator, drive, VOLTAGE, 6.0, 0.05)
    r, l_h, kb = params.resistance, params.inductance, params.back_emf_constant
    start = actuator._model.current  # A, where the model was at the last write's period end
    for _ in range(round(late / PERIOD) - 1):  # the drive runs on, the node's loop does not
        drive.update(PERIOD)
    feedback = drive.read()
    speed = feedback.motor_velocity
    actuator.write(VOLTAGE, -3.0, feedback, 24.0, elapsed=late)

    def toward(steady, current, seconds):
        return steady + (current - steady) * math.exp(-seconds * r / l_h)
    built = toward((6.0 - kb * speed) / r, start, late - PERIOD)
    steady = (-3.0 - kb * speed) / r
    x = PERIOD * r / l_h
    mean = steady + (built - steady) * (1.0 - math.exp(-x)) / x
    assert drive.torques[-1] == pytest.approx(params.torque_constant * mean, rel=1e-6)
    assert drive.torques[-1] > 1.0, 'the 6 V current, not a -3 V one'


def test_the_torque_drive_limit_saturates_the_model_current():
    drive = TorqueDrive(PlantParameters(), max_torque=0.5)
    actuator = Actuator(drive, PERIOD, 50.0)
    run(actuator, drive, VOLTAGE, 24.0, 0.3)
    assert max(drive.torques) == pytest.approx(0.5)
    assert actuator._model.current <= 0.5 / 2.0 + 1e-12


def test_at_the_torque_limit_the_applied_voltage_is_what_the_motor_got():
    """24 V on a torque drive limited to 0.5 N m: the voltage reported applied is the one that
    stands for the limited current, not the 24 V commanded, so replaying it at the terminals
    of the same plant (as a twin replays voltage_applied) retraces the run (within 1 % of its
    travel); the 24 V replayed would drive the load far ahead."""
    params = PlantParameters()
    drive = TorqueDrive(params, max_torque=0.5)
    actuator = Actuator(drive, PERIOD, 50.0)
    plant = SimulatedConveyor(params, period=PERIOD)
    plant.activate()
    path, replay = [], []
    feedback = drive.read()
    for _ in range(1500):
        actuator.write(VOLTAGE, 24.0, feedback, 24.0)
        drive.update(PERIOD)
        feedback = drive.read()
        path.append(feedback.load_position)
        plant.write(actuator.applied_voltage())
        plant.update(PERIOD)
        replay.append(plant.read().load_position)
    assert max(drive.torques) == pytest.approx(0.5)
    assert actuator.applied_voltage() < 12.0, 'the limit held the motor below 24 V'
    gap = max(abs(a - b) for a, b in zip(path, replay))
    assert path[-1] > 0.1 and gap < 0.01 * path[-1], (gap, path[-1])


@pytest.mark.parametrize('kind, value, voltage_limit, on', [
    (TORQUE, 0.5, 24.0, 1000), (VOLTAGE, 12.0, 24.0, 1000), (TORQUE, 5.0, 24.0, 1000),
    (VOLTAGE, 24.0, 24.0, 1000), (TORQUE, 1.0, 6.0, 4000)])
def test_a_stopped_torque_drive_reports_the_voltage_of_a_coasting_motor(kind, value,
                                                                        voltage_limit, on):
    """A torque drive stopped while the motor turns (the watchdog: no command) holds 0 N m, so
    no current flows and the motor coasts: the voltage that stands for that is the back-emf,
    K_b w, not 0 V, which at the terminals would brake the motor with K_b w / R. Replayed at the
    terminals of the same plant (as a twin replays voltage_applied), the voltages reported
    over the run and the coast after it retrace the load's path within 1 % of its travel.
    Steps the drive's 24 V supply cannot make in a period (5 N m from rest, the stop from 24 V:
    1251 V and -3056 V for one period, with the current there at once) are reported at 24 V,
    the current following as fast as that lets it, as the drive's own current loop does. The
    node's voltage_limit limits voltage commands, not what a torque drive's supply gives: at
    6 V with the motor's back-emf above it, a 1 N m torque still retraces the run (clamping at
    the node's limit sent the model's current to -2.5 A and the replay 20 % short)."""
    params = PlantParameters()
    drive = TorqueDrive(params)
    actuator = Actuator(drive, PERIOD, 50.0)
    plant = SimulatedConveyor(params, period=PERIOD)
    plant.activate()
    path, replay, speeds, volts = [], [], [], []
    feedback = drive.read()
    for k in range(on + 1500):
        if k < on:
            actuator.write(kind, value, feedback, voltage_limit)
        else:
            actuator.stop(feedback)
        drive.update(PERIOD)
        feedback = drive.read()
        path.append(feedback.load_position)
        speeds.append(feedback.motor_velocity)
        volts.append(actuator.applied_voltage())
        plant.write(volts[-1])
        plant.update(PERIOD)
        replay.append(plant.read().load_position)
    assert drive.torques[-1] == 0.0 and abs(speeds[on]) > 1.0, 'stopped while turning'
    assert max(abs(v) for v in volts) <= 24.0
    assert actuator.applied_voltage() == pytest.approx(
        params.back_emf_constant * speeds[-2], rel=1e-6)
    travel = path[-1] - path[on]
    gap = max(abs(a - b) for a, b in zip(path, replay))
    assert travel > 0.05 and gap < 0.01 * path[-1], (gap, travel, path[-1])
    # without feedback (a failed cycle) the stop knows no speed: 0 V, as before
    actuator.stop()
    assert actuator.applied_voltage() == 0.0


def test_a_torque_on_a_torque_drive_goes_through_and_stop_is_its_zero():
    drive = TorqueDrive(PlantParameters())
    actuator = Actuator(drive, PERIOD, 50.0)
    run(actuator, drive, TORQUE, 0.2, 0.1)
    assert drive.torques[-1] == pytest.approx(0.2)
    # the voltage it stood for: at least the resistive drop R i (0.1 A at 1 ohm)
    assert actuator.applied_voltage() > 0.09
    actuator.stop()
    assert drive.torques[-1] == 0.0


class HeldCurrent(ConveyorBackend):
    """A voltage-taking drive whose status (speed, current) is new only every ``every``
    periods, as a VESC's STATUS every 10 ms at a 1 kHz control rate, and says so."""

    name = 'held status'
    command_interface = 'voltage'

    def __init__(self, every: int):
        self.plant = SimulatedConveyor(PlantParameters(), period=PERIOD)
        self.plant.activate()
        self.every, self.updates, self.feedback = every, 0, self.plant.read()

    def configure(self): pass
    def activate(self): pass
    def deactivate(self): pass
    def cleanup(self): pass

    def write(self, voltage):
        self.plant.write(voltage)

    def update(self, period):
        self.plant.update(period)
        self.updates += 1
        if self.updates % self.every == 0:
            self.feedback = self.plant.read()

    def read(self):
        return self.feedback

    def status(self):
        return self.plant.status()

    def applied_voltage(self):
        return self.plant.applied_voltage()

    def motor_constants(self):
        return self.plant.motor_constants()

    def measurement_interval(self, period):
        return self.every * period


@pytest.mark.parametrize('every', [10, 20])
def test_a_torque_on_a_drive_whose_current_comes_every_few_periods_is_held(every):
    """0.3 N m at 1 kHz on a voltage drive whose current is measured every 10 (20) ms: the
    node's current loop slows to a tenth of that rate, and over the last half second the
    motor's torque stays between 80 % and 105 % of 0.3 N m (a slower loop lags the rising
    back-emf of the accelerating motor: 0.27-0.28 N m at 10 Hz, 0.25-0.26 at 5 Hz) with the
    voltage inside its limit. At the 50 Hz asked it swung between -24 and +24 V (torque
    -0.46..+0.59 N m on a 10 ms status)."""
    drive = HeldCurrent(every)
    actuator = Actuator(drive, PERIOD, 50.0)
    assert actuator.bandwidth == pytest.approx(0.1 / (every * PERIOD))
    torques, volts = [], []
    feedback = drive.read()
    for _ in range(1500):
        actuator.write(TORQUE, 0.3, feedback, 24.0)
        drive.update(PERIOD)
        feedback = drive.read()
        torques.append(drive.plant.read().motor_torque)
        volts.append(drive.applied_voltage())
    tail = torques[1000:]
    assert all(0.24 < t < 0.315 for t in tail), (min(tail), max(tail))
    assert max(abs(v) for v in volts[1000:]) < 23.9


def test_the_current_loop_is_at_most_a_tenth_of_the_control_rate():
    plant = SimulatedConveyor(PlantParameters(), period=5e-3)
    assert Actuator(plant, 5e-3, 50.0).bandwidth == pytest.approx(20.0)
    assert Actuator(plant, 5e-3, 5.0).bandwidth == 5.0


def test_motor_file_gives_the_driver_the_fitted_motor_constants(tmp_path):
    fitted = tmp_path / 'fitted.yaml'
    fitted.write_text('conveyor_simulator:\n  ros__parameters:\n    resistance: 1.7\n'
                      '    inductance: 0.002\n    back_emf_constant: 0.05\n'
                      '    torque_constant: 0.05\n    load_mass: 0.7\n')
    assert motor_constants_from(str(fitted)) == {
        'resistance': 1.7, 'inductance': 0.002, 'back_emf_constant': 0.05,
        'torque_constant': 0.05}
    assert motor_constants_from('') == {}
    bad = tmp_path / 'bad.yaml'
    bad.write_text('conveyor_simulator:\n  ros__parameters:\n    resistance: -1.0\n')
    with pytest.raises(ParameterError) as error:
        motor_constants_from(str(bad))
    assert error.value.name == 'motor_file' and 'resistance' in str(error.value)
    with pytest.raises(ParameterError, match='motor_file'):
        motor_constants_from(str(tmp_path / 'missing.yaml'))
