"""The README's `colcon build` line, as written, in a temporary workspace; then each executable
resolved the way `ros2 run conveyor_ros <exe>` does: ament index prefix + lib/conveyor_ros/<exe>."""
import json
import os
import re
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.dirname(sys.executable)


def readme_colcon_commands() -> tuple[str, str]:
    """The README's build line, split into (build, source): what a ROS user copies."""
    text = open(os.path.join(ROOT, 'README.md'), encoding='utf-8').read()
    lines = [line.strip() for line in text.splitlines() if line.startswith('colcon build')]
    assert len(lines) == 1, f'README.md should show one `colcon build` line, found {lines}'
    build, _, source = lines[0].partition(' && ')
    assert source.startswith('source install/'), lines[0]
    return build, source


def console_scripts() -> list[str]:
    text = open(os.path.join(ROOT, 'setup.py'), encoding='utf-8').read()
    return re.findall(r"'([\w-]+) = conveyor_ros[\w.]*:\w+'", text)


@pytest.fixture(scope='module')
def workspace(tmp_path_factory):
    colcon = os.path.join(BIN, 'colcon')
    assert os.path.exists(colcon), f'colcon missing from {BIN}: run `make test` (it installs it)'
    ws = tmp_path_factory.mktemp('ws')
    shutil.copytree(ROOT, ws / 'src' / 'conveyor_ros', ignore=shutil.ignore_patterns(
        '.git', '.venv', 'build', 'install', 'log', '__pycache__', '.cache', 'out', '*.egg-info'))
    env = dict(os.environ, PATH=f'{BIN}:{os.environ["PATH"]}')
    env.pop('PYTHONPATH', None)
    build, source = readme_colcon_commands()
    result = subprocess.run(['bash', '-c', f'{build} && {source}'], cwd=ws, env=env,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    return ws


def in_workspace(ws, command: str) -> subprocess.CompletedProcess:
    """Run a shell command after the README's `source install/setup.bash`, outside the source
    tree."""
    env = {k: v for k, v in os.environ.items() if k not in ('PYTHONPATH', 'AMENT_PREFIX_PATH')}
    env['PATH'] = f'{BIN}:{env["PATH"]}'
    source = readme_colcon_commands()[1]
    return subprocess.run(['bash', '-c', f'cd {ws} && {source} && cd / && {command}'],
                          env=env, capture_output=True, text=True, timeout=300)


def test_executables_resolve_like_ros2_run(workspace):
    scripts = console_scripts()
    assert {'model', 'conveyor-model'} <= set(scripts)
    lookup = in_workspace(workspace, 'python -c "from ament_index_python.packages import '
                                     'get_package_prefix; print(get_package_prefix(\'conveyor_ros\'))"')
    assert lookup.returncode == 0, lookup.stderr
    prefix = lookup.stdout.strip()
    assert os.path.realpath(prefix) == os.path.realpath(workspace / 'install' / 'conveyor_ros')
    for exe in scripts:
        path = os.path.join(prefix, 'lib', 'conveyor_ros', exe)
        assert os.access(path, os.X_OK), f'{exe} not executable at {path}'
        module = in_workspace(workspace, f"python -c \"import importlib.metadata as m; "
                                         f"e = [x for x in m.entry_points(group='console_scripts') "
                                         f"if x.name == '{exe}' and x.value.startswith('conveyor_ros')]; "
                                         f"e[0].load(); print(e[0].value)\"")
        assert module.returncode == 0, f'{exe}: {module.stderr}'


def test_installed_model_executable_runs(workspace):
    result = in_workspace(workspace, 'python -c "from ament_index_python.packages import '
                                     'get_package_prefix as p; import os, sys; '
                                     'os.execv(p(\'conveyor_ros\') + \'/lib/conveyor_ros/model\', '
                                     '[\'model\', \'eig\', \'--model\', \'linear\', \'--json\'])"')
    assert result.returncode == 0, result.stderr
    assert len(json.loads(result.stdout)['eigenvalues']['linear']) == 7
    located = in_workspace(workspace, 'python -c "import conveyor_ros; print(conveyor_ros.__file__)"')
    assert str(workspace / 'install') in located.stdout  # the installed copy, not the source tree


def test_share_holds_package_xml_and_config(workspace):
    share = workspace / 'install' / 'conveyor_ros' / 'share' / 'conveyor_ros'
    assert (share / 'package.xml').read_text() == open(os.path.join(ROOT, 'package.xml')).read()
    for name in os.listdir(os.path.join(ROOT, 'config')):
        assert (share / 'config' / name).is_file(), name
    index = workspace / 'install' / 'conveyor_ros' / 'share' / 'ament_index' / 'resource_index'
    assert (index / 'packages' / 'conveyor_ros').exists()


def test_installed_cia402_driver_and_emulator_find_the_eds(workspace):
    """The installed copy finds config/cia402_drive.eds in its share folder
    (through the ament index), for the driver's protocol and for the emulator alike."""
    script = ('from conveyor_ros.drive.bus import BusConfig; '
              'from conveyor_ros.drive.cia402 import Cia402Config, Cia402Protocol, '
              'default_eds_path; '
              'from conveyor_ros.drive.emulation import Cia402DriveEmulator; '
              'from conveyor_ros.plant.parameters import PlantParameters; '
              'from conveyor_ros.plant.simulation import Plant; '
              'Cia402Protocol(Cia402Config()); '
              "Cia402DriveEmulator(Plant(PlantParameters()), BusConfig(interface='virtual')); "
              'print(default_eds_path())')
    result = in_workspace(workspace, f'python -c "{script}"')
    assert result.returncode == 0, result.stderr
    share = workspace / 'install' / 'conveyor_ros' / 'share' / 'conveyor_ros' / 'config'
    assert os.path.realpath(result.stdout.strip()) == \
        os.path.realpath(share / 'cia402_drive.eds'), result.stdout
