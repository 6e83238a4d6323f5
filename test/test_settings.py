"""One way to declare, check and apply a setting: every group of settings is a
Settings dataclass, the files in config/ cannot drift from them, and a bad value gets the one
message format wherever it is refused."""
import dataclasses
import math
import pathlib

import pytest
import yaml

from conveyor_ros import config
from conveyor_ros.control.law import StateFeedbackSettings
from conveyor_ros.drive.backend import PROTOCOLS
from conveyor_ros.drive.bus import BusConfig
from conveyor_ros.nodes.driver import DriverSettings
from conveyor_ros.nodes.node_core import InterfaceSettings, SimulatedTimeSettings
from conveyor_ros.nodes.pid_controller import PidSettings
from conveyor_ros.nodes.simulator import SIMULATOR_SETTINGS
from conveyor_ros.plant.parameters import PlantParameters

ROOT = pathlib.Path(__file__).resolve().parents[1]
SIMULATOR = (InterfaceSettings, SimulatedTimeSettings, *SIMULATOR_SETTINGS)
GROUPS = [*SIMULATOR, DriverSettings, PidSettings, StateFeedbackSettings, BusConfig,
          *(config_cls for _, config_cls in PROTOCOLS.values())]


def ros_parameters(path: pathlib.Path, node: str) -> dict:
    with open(path) as stream:
        return yaml.safe_load(stream)[node]['ros__parameters']


@pytest.mark.parametrize('group', GROUPS, ids=lambda group: group.__name__)
def test_every_setting_describes_itself_and_its_default_is_allowed(group):
    found = config.specs(group)
    assert found, group
    for spec in found:
        assert spec.description.strip(), spec.name
        if spec.kind in (int, float):
            assert 'min' in spec.meta and 'max' in spec.meta, f'{spec.name}: give both bounds'
        assert spec.check(spec.default) == spec.default, spec.name


def test_one_message_format_names_the_setting_and_what_is_allowed():
    cases = [
        (lambda: PlantParameters(load_mass=0.0), "'load_mass' = 0.0", 'allowed (0, inf) kg'),
        (lambda: PlantParameters(sections=2.5), "'sections' = 2.5", 'allowed integer in [1, 500]'),
        (lambda: InterfaceSettings(rate_hz=math.nan), "'rate_hz' = nan", '[1, 10000] Hz'),
        (lambda: InterfaceSettings(motor_joint_name='load'), "'load_joint_name' = 'load'",
         'a name other than motor_joint_name'),
        (lambda: DriverSettings(protocol='canopen'), "'protocol' = 'canopen'",
         'allowed one of cia402, vesc'),
        (lambda: PidSettings.from_mapping({'kp': -1}, prefix='pid.'), "'pid.kp' = -1.0",
         'allowed [0, 1e+06] V/m'),
        (lambda: BusConfig.from_mapping({'send_retries': '3'}, prefix='bus.'),
         "'bus.send_retries' = '3'",
         'allowed integer in [0, 100]'),
        (lambda: InterfaceSettings.from_mapping({'rate': 5}), "'rate' = 5",
         'allowed a known setting'),
    ]
    for build, named, allowed in cases:
        with pytest.raises(config.ParameterError) as raised:
            build()
        message = str(raised.value)
        assert message.startswith(f'parameter {named} is invalid: '), message
        assert allowed in message, message


def test_settings_are_frozen_and_replace_checks_again():
    settings = InterfaceSettings()
    with pytest.raises(dataclasses.FrozenInstanceError):
        settings.voltage_limit = 5.0
    assert settings.replace(voltage_limit=5).voltage_limit == 5.0
    with pytest.raises(config.ParameterError, match="'voltage_limit' = -5.0"):
        settings.replace(voltage_limit=-5.0)


def test_config_conveyor_yaml_sets_every_simulator_setting_to_its_default():
    """The simulator's entry lists every setting it has, at its default: a setting added to a
    dataclass and not to the file (or the other way round) fails here."""
    values = ros_parameters(ROOT / 'config' / 'conveyor.yaml', 'conveyor_simulator')
    defaults = {spec.name: spec.default for group in SIMULATOR for spec in config.specs(group)}
    # an empty list cannot be written as a ROS parameter value in YAML: documented commented out
    omitted = {'initial_section_positions'}
    assert set(values) == set(defaults) - omitted
    for name, value in values.items():
        assert value == defaults[name], f'{name}: file {value!r}, dataclass {defaults[name]!r}'
    text = (ROOT / 'config' / 'conveyor.yaml').read_text()
    assert '# initial_section_positions:' in text


def test_config_conveyor_yaml_pid_entry_is_every_pid_setting_and_allowed():
    values = ros_parameters(ROOT / 'config' / 'conveyor.yaml', 'pid_controller')
    assert set(values) == {spec.name for spec in config.specs(PidSettings)}
    PidSettings.from_mapping(values)


@pytest.mark.parametrize('protocol', sorted(PROTOCOLS))
def test_drive_yaml_sets_every_bus_and_drive_setting_to_its_default(protocol):
    values = ros_parameters(ROOT / 'config' / f'drive_{protocol}.yaml', '/**')
    assert values['protocol'] == protocol
    for key, group in (('bus', BusConfig), ('drive', PROTOCOLS[protocol][1])):
        defaults = {spec.name: spec.default for spec in config.specs(group)}
        assert set(values[key]) == set(defaults), key
        for name, value in values[key].items():
            assert value == defaults[name], f'{key}.{name}: file {value!r}, ' \
                                            f'dataclass {defaults[name]!r}'


def test_a_refused_change_never_reaches_apply_and_an_accepted_one_arrives_checked(domain_id):
    """params.bind: check in the on-set callback, apply in the post-set callback."""
    import rclpy
    from rclpy.parameter import Parameter

    from conveyor_ros.nodes import params

    context = rclpy.Context()
    rclpy.init(context=context, args=[], domain_id=domain_id)
    try:
        node = rclpy.create_node('settings_probe', context=context)
        settings = params.declare_settings(node, InterfaceSettings)
        applied = []

        def check(changes):
            settings.replace(**changes)
        params.bind(node, config.specs(InterfaceSettings), applied.append, check=check)
        refused = node.set_parameters([Parameter('voltage_limit', value=0.0)])[0]
        assert not refused.successful and "'voltage_limit' = 0.0 is invalid" in refused.reason
        refused = node.set_parameters([Parameter('load_joint_name', value='motor')])[0]
        assert not refused.successful and 'other than motor_joint_name' in refused.reason
        assert applied == []
        assert node.get_parameter('voltage_limit').value == 24.0
        assert node.set_parameters([Parameter('voltage_limit', value=12)])[0].successful
        assert applied == [{'voltage_limit': 12.0}]
        assert isinstance(applied[0]['voltage_limit'], float)
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


def interface_doc_sections() -> dict[str, list[config.Spec]]:
    """docs/interface.md's parameter sections -> the settings each must list."""
    from conveyor_ros.drive.cia402 import Cia402Config
    from conveyor_ros.drive.protocol import DriveConfig
    from conveyor_ros.drive.vesc import VescConfig
    from conveyor_ros.plant.backend import SensorModel
    from conveyor_ros.plant.simulation import SimulationSettings

    common = {spec.name for spec in config.specs(DriveConfig, 'drive.')}
    simulation = config.specs(SimulationSettings)
    return {
        'Plant (Table 1)': config.specs(PlantParameters),
        'Simulation': [s for s in simulation if not s.name.startswith('initial_')],
        'Initial state': [s for s in simulation if s.name.startswith('initial_')],
        'Sensor realism': config.specs(SensorModel),
        'Shared interface': config.specs(InterfaceSettings),
        'Simulated time': config.specs(SimulatedTimeSettings),
        'Driver': config.specs(DriverSettings),
        'Driver: `bus.*`': config.specs(BusConfig, 'bus.'),
        'Driver: `drive.*`, both protocols': config.specs(DriveConfig, 'drive.'),
        'Driver: `drive.*`, CiA 402 (`protocol: cia402`)':
            [s for s in config.specs(Cia402Config, 'drive.') if s.name not in common],
        'Driver: `drive.*`, VESC (`protocol: vesc`)':
            [s for s in config.specs(VescConfig, 'drive.') if s.name not in common],
        'PID controller': config.specs(PidSettings),
    }


def test_docs_parameter_tables_are_the_settings_as_the_code_declares_them():
    """Every parameter section of docs/interface.md lists exactly its group's settings, each
    row as `config.markdown_row` writes it (default, unit, range, description): the docs
    cannot drift from the dataclasses."""
    rows: dict[str, list[str]] = {}
    section = None
    for line in (ROOT / 'docs' / 'interface.md').read_text().splitlines():
        if line.startswith('### '):
            section = line[4:].strip()
        elif line.startswith('| `') and section is not None:
            rows.setdefault(section, []).append(line)
    expected = interface_doc_sections()
    assert set(expected) <= set(rows), f'missing sections: {set(expected) - set(rows)}'
    for title, group in expected.items():
        want = {spec.name: config.markdown_row(spec) for spec in group}
        have = {row.split('`')[1]: row for row in rows[title]}
        assert set(have) == set(want), f'{title}: {set(have) ^ set(want)}'
        for name, row in want.items():
            assert have[name] == row, f'{title}: {name}\n docs: {have[name]}\n code: {row}'
