"""Start-up errors of every node are one line ``error: ...`` and exit status 2,
and command-line values override a params file with their own type."""
import os
import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.parameter import Parameter
from ros_helpers import ROOT, diagnostic_values

from conveyor_ros.backend import BackendError
from conveyor_ros.drive.backend import make_backend

SIM = 'conveyor_ros.nodes.simulator'
DRIVER = 'conveyor_ros.nodes.driver'
PID = 'conveyor_ros.nodes.pid_controller'
SIM_CONFIG = os.path.join(ROOT, 'config', 'conveyor.yaml')
CIA402_CONFIG = os.path.join(ROOT, 'config', 'drive_cia402.yaml')
STARTUP = 30.0


def one_error_line(process) -> str:
    """The process exits 2 with exactly one line of output, which starts with ``error:``."""
    code = process.wait(STARTUP)
    lines = [line for line in process.output if line.strip()]
    assert code == 2, process.text
    assert len(lines) == 1 and lines[0].startswith('error: '), process.text
    return lines[0]


@pytest.mark.parametrize('module', [SIM, DRIVER, PID])
def test_missing_params_file(launch, module, tmp_path):
    missing = str(tmp_path / 'nowhere.yaml')
    line = one_error_line(launch(module, params_file=missing))
    assert missing in line and 'not found' in line


@pytest.mark.parametrize('text', ['/**:\n  ros__parameters:\n    sections: [\n',
                                  '/**:\n  ros__parameters:\n    - 1\n    - 2\n'],
                         ids=['unclosed', 'list'])
@pytest.mark.parametrize('module', [SIM, DRIVER])
def test_malformed_params_file(launch, module, text, tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text(text)
    line = one_error_line(launch(module, params_file=str(bad)))
    assert str(bad) in line


def test_missing_eds_file(launch, tmp_path):
    missing = str(tmp_path / 'drive.eds')
    line = one_error_line(launch(DRIVER, params_file=CIA402_CONFIG,
                                 params={'drive.eds_file': missing}))
    assert missing in line and 'eds' in line.lower()


@pytest.mark.parametrize('with_file', [True, False], ids=['with_params_file', 'alone'])
def test_non_integer_node_id_refused_with_or_without_params_file(launch, with_file):
    line = one_error_line(launch(DRIVER, params_file=CIA402_CONFIG if with_file else None,
                                 params={'drive.node_id': 1.5, 'autostart': False}))
    assert "'drive.node_id' = 1.5" in line and 'allowed integer' in line


def wildcard_sim_config(tmp_path, *replacements):
    """config/conveyor.yaml for every node (``/**``), as drive_*.yaml are: the -p values and the
    file's then share one entry in rcl, where the command line used to lose."""
    text = open(SIM_CONFIG).read().replace('conveyor_simulator:', '/**:', 1)
    for old, new in replacements:
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / 'conveyor.yaml'
    path.write_text(text)
    return str(path)


def test_non_integer_sections_refused_with_params_file(launch, tmp_path):
    line = one_error_line(launch(SIM, params_file=wildcard_sim_config(tmp_path),
                                 params={'sections': 2.5}))
    assert "'sections' = 2.5" in line


def test_command_line_value_of_another_type_overrides_params_file(launch, probe, tmp_path):
    """rate_hz: 1000 (an integer) in the file, -p rate_hz:=500.0 (a double): 500 Hz."""
    params_file = wildcard_sim_config(tmp_path, ('rate_hz: 1000.0', 'rate_hz: 1000'))
    diagnostics = probe.record(DiagnosticArray, '/diagnostics')
    sim = launch(SIM, params_file=str(params_file), params={'rate_hz': '500.0'})
    probe.wait_for(lambda: len(diagnostics) > 0, STARTUP, 'diagnostics', sim)
    values = diagnostic_values(probe.latest('/diagnostics'))
    assert float(values['period']) == pytest.approx(1.0 / 500.0)


# --- the parsing behind it, without ROS processes -------------------------------------------
def overrides(*args, node='conveyor_driver'):
    from conveyor_ros.nodes.params import command_line_overrides
    return {p.name: (p.type_, p.value)
            for p in command_line_overrides(['exe', *args], node)}


def test_command_line_values_typed_as_rcl_types_them():
    found = overrides('--ros-args', '-p', 'a:=1.5', '-p', 'b:=7', '-p', 'c:=true', '-p',
                      "d:='3'", '-p', 'e:=0x10', '-p', 'f:=1e3', '-p', 'g:=[1.0, 2.5]',
                      '--param', 'h:=text', '-p', 'i:=.inf')
    assert found == {'a': (Parameter.Type.DOUBLE, 1.5), 'b': (Parameter.Type.INTEGER, 7),
                     'c': (Parameter.Type.BOOL, True), 'd': (Parameter.Type.STRING, '3'),
                     'e': (Parameter.Type.INTEGER, 16), 'f': (Parameter.Type.DOUBLE, 1000.0),
                     'g': (Parameter.Type.DOUBLE_ARRAY, [1.0, 2.5]),
                     'h': (Parameter.Type.STRING, 'text'),
                     'i': (Parameter.Type.DOUBLE, float('inf'))}


def test_command_line_integers_of_several_digits_are_decimal_unless_they_start_with_0():
    """Regression: every integer of two or more digits was read as octal, so
    ``-p realtime_priority:=10`` gave 8 and ``-p drive.load_index:=8193`` failed."""
    found = overrides('--ros-args', '-p', 'a:=10', '-p', 'b:=1000', '-p', 'c:=8193',
                      '-p', 'd:=010', '-p', 'e:=-25', '-p', 'f:=0')
    assert found == {'a': (Parameter.Type.INTEGER, 10), 'b': (Parameter.Type.INTEGER, 1000),
                     'c': (Parameter.Type.INTEGER, 8193), 'd': (Parameter.Type.INTEGER, 8),
                     'e': (Parameter.Type.INTEGER, -25), 'f': (Parameter.Type.INTEGER, 0)}


def test_an_integer_rate_on_the_command_line_is_that_rate(launch, probe):
    """``-p rate_hz:=500`` (no decimal point) runs at 500 Hz, not at 320 (octal 500)."""
    diagnostics = probe.record(DiagnosticArray, '/diagnostics')
    sim = launch(SIM, params={'rate_hz': '500'})
    probe.wait_for(lambda: len(diagnostics) > 0, STARTUP, 'diagnostics', sim)
    values = diagnostic_values(probe.latest('/diagnostics'))
    assert float(values['period']) == pytest.approx(1.0 / 500.0)


def test_command_line_values_order_sections_and_node_prefixes():
    # the last -p counts; outside --ros-args ... -- nothing does; other nodes' rules neither
    assert overrides('-p', 'x:=1', '--ros-args', '-p', 'a:=1', '-p', 'a:=2.5', '--',
                     '-p', 'b:=1', '--ros-args', '-p', 'conveyor_driver:c:=3',
                     '-p', 'other:d:=4', '-r', '__ns:=/x') == {
        'a': (Parameter.Type.DOUBLE, 2.5), 'c': (Parameter.Type.INTEGER, 3)}


def test_a_later_params_file_wins_over_an_earlier_command_line_value(tmp_path):
    later = tmp_path / 'later.yaml'
    later.write_text('/**:\n  ros__parameters:\n    drive:\n      node_id: 4\n')
    assert overrides('--ros-args', '-p', 'drive.node_id:=1.5', '-p', 'rate_hz:=10.5',
                     '--params-file', str(later)) == {'rate_hz': (Parameter.Type.DOUBLE, 10.5)}


# --- item 3: a configure failure carries its reason; a signal is not a failure ---------------
def _backend_whose_connect_raises(error, domain_id):
    backend = make_backend('vesc', {'interface': 'virtual', 'channel': f'raise-{domain_id}'},
                           {'connect_timeout': 0.05})

    def connect(bus, timeout):
        raise error
    backend.protocol.connect = connect
    return backend


def test_configure_failure_without_a_message_still_says_what(domain_id):
    backend = _backend_whose_connect_raises(RuntimeError(), domain_id)
    with pytest.raises(BackendError) as failure:
        backend.configure()
    assert 'RuntimeError' in str(failure.value)


def test_keyboard_interrupt_during_configure_is_not_a_configure_failure(domain_id):
    backend = _backend_whose_connect_raises(KeyboardInterrupt(), domain_id)
    with pytest.raises(KeyboardInterrupt):
        backend.configure()
    assert backend.bus is None  # nothing left open


def _warning_for(process, name) -> str:
    """The one warning line about ``name`` (the node keeps running)."""
    end = time.monotonic() + STARTUP
    while time.monotonic() < end:
        lines = [line for line in process.output if f"parameter '{name}'" in line]
        if lines:
            return lines[0]
        assert process.process.poll() is None, process.text
        time.sleep(0.1)
    raise AssertionError(f'no warning about {name!r}:\n{process.text}')


def test_a_misspelt_parameter_is_named_with_the_nearest_known_one(launch, probe):
    """`-p secitons:=3` used to run N = 1 in silence."""
    diagnostics = probe.record(DiagnosticArray, '/diagnostics')
    sim = launch(SIM, params_file=SIM_CONFIG, params={'secitons': 3})
    line = _warning_for(sim, 'secitons')
    assert 'WARN' in line and "did you mean 'sections'?" in line, line
    probe.wait_for(lambda: len(diagnostics) > 0, STARTUP, 'diagnostics', sim)
    values = diagnostic_values(probe.latest('/diagnostics'))
    assert str(values.get('sections')) == '1', values  # ignored, as the warning says


def test_a_misspelt_driver_parameter_is_named_too(launch):
    driver = launch(DRIVER, params_file=CIA402_CONFIG,
                    params={'drive.comand_timeout': 0.2, 'autostart': False})
    line = _warning_for(driver, 'drive.comand_timeout')
    assert "did you mean 'drive.command_timeout'?" in line, line


@pytest.mark.parametrize('module', [SIM, DRIVER])
def test_strict_parameters_makes_an_unknown_parameter_an_error(launch, module):
    params_file = SIM_CONFIG if module == SIM else CIA402_CONFIG
    line = one_error_line(launch(module, params_file=params_file,
                                 params={'secitons': 3, 'strict_parameters': True,
                                         'autostart': False} if module == DRIVER else
                                 {'secitons': 3, 'strict_parameters': True}))
    assert "'secitons'" in line and 'strict_parameters' in line, line


def test_an_unknown_executor_is_a_start_up_error(launch, monkeypatch):
    monkeypatch.setenv('CONVEYOR_EXECUTOR', 'multi')
    line = one_error_line(launch(SIM, params_file=SIM_CONFIG))
    assert "CONVEYOR_EXECUTOR='multi'" in line and 'single, events' in line


@pytest.mark.parametrize('setting', [None, 'single', 'events'])
def test_each_node_spins_in_its_executor_unless_conveyor_executor_says(monkeypatch, setting,
                                                                      domain_id):
    """The simulator in rclpy's EventsExecutor (its CPU at 1 kHz commands), the driver in the
    SingleThreadedExecutor; CONVEYOR_EXECUTOR, when set, for both."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from conveyor_ros.nodes import driver, run, simulator

    defaults = {}
    for module in (simulator, driver):
        monkeypatch.setattr(module, 'run', lambda *args, module=module, **kwargs: defaults.update(
            {module: kwargs.get('executor', 'single')}) or 0)
        module.main([])
    assert defaults == {simulator: 'events', driver: 'single'}
    if setting is None:
        monkeypatch.delenv('CONVEYOR_EXECUTOR', raising=False)
    else:
        monkeypatch.setenv('CONVEYOR_EXECUTOR', setting)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    try:
        for module, default in defaults.items():
            executor = run.make_executor(default=default, context=context)
            try:
                assert isinstance(executor, SingleThreadedExecutor) == (
                    (setting or default) == 'single'), (module.__name__, setting, executor)
            finally:
                executor.shutdown()
    finally:
        rclpy.shutdown(context=context)
