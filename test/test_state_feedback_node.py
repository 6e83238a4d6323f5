"""The state_feedback_controller node from outside, as separate processes in their own domain:
the designed controller against the simulator, and its 0 V on NaN measurements, on silence
and on SIGTERM. (Through the driver: test_driver_node.py.)"""
import math
import signal
import time

import pytest
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from test_simulator_node import STARTUP, held_near, start_sim

from conveyor_ros.control.design import DesignOptions, design
from conveyor_ros.control.law import write_params_file
from conveyor_ros.plant.parameters import PlantParameters

CONTROLLER = 'conveyor_ros.nodes.state_feedback_controller'


@pytest.fixture(scope='module')
def controller_yaml(tmp_path_factory):
    """The default design (linear model, N = 1, 1 kHz), written as conveyor-model design does."""
    path = tmp_path_factory.mktemp('design') / 'controller.yaml'
    d = design(PlantParameters(), DesignOptions(model='linear'))
    write_params_file(str(path), d.settings.replace(setpoint=0.5), ['test design'])
    return str(path)


def test_step_settles_and_holds_on_the_simulator(launch, probe, controller_yaml):
    start_sim(launch, probe)
    loads = probe.record(Float64, '/load_position')
    commands = probe.record(Float64, '/voltage_cmd')
    controller = launch(CONTROLLER, params_file=controller_yaml)
    # within 1 cm of 0.5 m and held there for 2 s (offline it settles in about 1 s)
    held_near(probe, loads, 0.5, 0.01, controller, hold=2.0, timeout=60.0)
    with probe.lock:
        peak = max(abs(m.data) for _, m in commands)
    assert 0.0 < peak <= 24.0
    # a new setpoint on the topic is followed as well
    probe.publisher(Float64, '/load_position_setpoint').publish(Float64(data=0.2))
    held_near(probe, loads, 0.2, 0.01, controller, hold=1.0, timeout=60.0)
    assert 'Traceback' not in controller.text


def joint_state(stamp_ns, motor=0.0, load=0.0):
    message = JointState()
    message.header.stamp.sec, message.header.stamp.nanosec = divmod(stamp_ns, 10**9)
    message.name = ['motor', 'load']
    message.position = [motor, load]
    message.velocity = [0.0, 0.0]
    message.effort = [0.0, math.nan]
    return message


def test_zero_volts_on_nan_on_silence_and_on_sigterm(launch, probe, controller_yaml):
    probe.record(Float64, '/voltage_cmd')
    controller = launch(CONTROLLER, params_file=controller_yaml,
                        params={'measurement_timeout': 0.3})
    publisher = probe.publisher(JointState, '/joint_states', timeout=STARTUP)
    clock = {'ns': 0}

    def feed(seconds, load=0.0, motor=0.0):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            clock['ns'] += 10**6
            publisher.publish(joint_state(clock['ns'], motor, load))
            time.sleep(0.002)

    def latest():
        message = probe.latest('/voltage_cmd')
        return None if message is None else message.data

    def feed_until(predicate, what, load=0.0, motor=0.0, timeout=10.0):
        deadline = time.monotonic() + timeout
        while not predicate():
            assert time.monotonic() < deadline, f'timed out: {what} (last {latest()!r}):\n' \
                                                f'{controller.text}'
            feed(0.05, load, motor)

    # the load at rest at 0, setpoint 0.5 m: the controller pushes
    feed_until(lambda: (latest() or 0.0) > 0.05, 'a positive command')
    # NaN measurements: 0 V at once, and a warning
    feed_until(lambda: latest() == 0.0, '0 V on NaN', load=math.nan)
    probe.wait_for(lambda: 'non-finite measurement' in controller.text, 5.0, 'the warning')
    feed(0.3, load=math.nan)
    assert latest() == 0.0
    # finite again: it controls again
    feed_until(lambda: (latest() or 0.0) > 0.05, 'control after NaN')
    # silence: 0 V after measurement_timeout, and a warning
    probe.wait_for(lambda: latest() == 0.0, 5.0, '0 V on silence', controller)
    assert 'no new joint state for 0.3 s' in controller.text
    count = probe.count('/voltage_cmd')
    time.sleep(0.3)
    assert probe.count('/voltage_cmd') > count and latest() == 0.0  # it keeps saying 0 V
    # back, then SIGTERM while pushing: the last command is 0 V
    feed_until(lambda: (latest() or 0.0) > 0.05, 'control after silence')
    feed(0.2)
    code = controller.stop(signal.SIGTERM, timeout=10.0)
    assert code == 0, controller.text
    probe.wait_for(lambda: latest() == 0.0, 5.0, 'a last 0 V command')
    assert 'Traceback' not in controller.text


def test_missing_design_is_one_clear_line(launch):
    controller = launch(CONTROLLER)
    assert controller.wait(STARTUP) == 2
    errors = [line for line in controller.output if line.startswith('error:')]
    assert len(errors) == 1 and "'feedback_gain'" in errors[0] and 'conveyor-model design' \
        in errors[0], controller.text


@pytest.mark.parametrize('input_delay, actuation_delay, said', [
    (0, 0, "io_delay 0 periods: within this design's 0..1"),
    (4, 0, 'reports io_delay 0 periods; this design is for 4 and tolerates 4..5'),
    (0, 3, 'reports io_delay 3 periods; this design is for 0 and tolerates 0..1'),
])
def test_a_design_for_another_io_delay_is_one_warning_line_at_start(
        launch, probe, tmp_path, input_delay, actuation_delay, said):
    """The simulator measures all of its io delay (its actuation_delay): a design that covers
    it says so in one line, one for more or for less warns in one line naming both and the
    fix."""
    path = tmp_path / 'controller.yaml'
    d = design(PlantParameters(), DesignOptions(model='linear', rate_hz=200.0,
                                                input_delay=input_delay))
    write_params_file(str(path), d.settings.replace(delay_tolerance=1), ['test design'])
    start_sim(launch, probe, rate_hz=200.0, actuation_delay=actuation_delay)
    controller = launch(CONTROLLER, params_file=str(path))
    probe.wait_for(lambda: said in controller.text, 20.0, said, controller)
    lines = [line for line in controller.text.splitlines() if 'io_delay' in line]
    assert len(lines) == 1, lines
