"""The drive layer's import rules, read from the source (``ast``) and checked in a fresh
interpreter: nothing in conveyor_ros/drive imports ROS or the node layer, and an emulator uses
its protocol's config / frame / object-dictionary / state modules, never the protocol's master
(nor a package ``__init__`` that loads the master). The drive test rigs
(test/helpers/drive_rigs.py) keep to the same rule: tests and benchmarks use them without ROS."""
import ast
import importlib.util
import json
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
DRIVE = ROOT / 'conveyor_ros' / 'drive'
EMULATION = DRIVE / 'emulation'
RIGS = ROOT / 'test' / 'helpers' / 'drive_rigs.py'
#: what an emulator must not import: the masters, the packages that load them, the backend
MASTERS = ('conveyor_ros.drive.cia402.master', 'conveyor_ros.drive.vesc.master',
           'conveyor_ros.drive.cia402', 'conveyor_ros.drive.vesc', 'conveyor_ros.drive.backend')
NOT_BELOW_NODES = ('rclpy', 'rosidl', 'conveyor_ros.nodes')

pytestmark = pytest.mark.timeout(60)


def module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(ROOT).with_suffix('').parts
    return '.'.join(parts[:-1] if parts[-1] == '__init__' else parts)


def drive_modules() -> list[pathlib.Path]:
    return sorted(DRIVE.rglob('*.py'))


def imported_modules(path: pathlib.Path, source: str | None = None) -> set[str]:
    """Every module ``path`` (or ``source`` as if it were there) imports, anywhere in it
    (function bodies too): for ``from X import a`` the module X.a where that is a module,
    else X (whose ``__init__`` then runs)."""
    name = module_name(path)
    package = name if path.name == '__init__.py' else name.rpartition('.')[0]
    out = set()
    tree = ast.parse(path.read_text() if source is None else source, str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ''
            if node.level:
                base = importlib.util.resolve_name('.' * node.level + base, package)
            for alias in node.names:
                sub = f'{base}.{alias.name}'
                out.add(sub if base.startswith('conveyor_ros') and is_module(sub) else base)
    return out


def is_module(name: str) -> bool:
    return (ROOT / (name.replace('.', '/') + '.py')).is_file() or \
        (ROOT / name.replace('.', '/') / '__init__.py').is_file()


def under(imports: set[str], forbidden: tuple[str, ...]) -> list[str]:
    """The imports that are, or are inside, a forbidden package."""
    return sorted(m for m in imports if any(m == f or m.startswith(f + '.') for f in forbidden))


def exactly(imports: set[str], forbidden: tuple[str, ...]) -> list[str]:
    return sorted(set(imports) & set(forbidden))


def test_the_drive_packages_are_all_checked():
    packages = {module_name(p) for p in drive_modules() if p.name == '__init__.py'}
    assert {'conveyor_ros.drive', 'conveyor_ros.drive.cia402', 'conveyor_ros.drive.vesc',
            'conveyor_ros.drive.emulation'} <= packages
    assert {p.name for p in EMULATION.glob('*.py')} >= {'base.py', 'cia402.py', 'vesc.py'}


@pytest.mark.parametrize('path', drive_modules(), ids=module_name)
def test_no_drive_module_imports_ros_or_the_nodes(path):
    assert under(imported_modules(path), NOT_BELOW_NODES) == []


def test_the_drive_rigs_import_no_ros_nor_the_nodes():
    assert under(imported_modules(RIGS), NOT_BELOW_NODES) == []


@pytest.mark.parametrize('path', sorted(EMULATION.glob('*.py')), ids=module_name)
def test_an_emulator_never_imports_a_master(path):
    if path.name == '__init__.py':  # make_emulator and the re-exports: emulation's own modules
        assert exactly(imported_modules(path), MASTERS) == []
        return
    imports = imported_modules(path)
    assert exactly(imports, MASTERS) == []
    protocol = path.stem
    if protocol in ('cia402', 'vesc'):  # it does use its protocol's shared modules
        assert any(m.startswith(f'conveyor_ros.drive.{protocol}.') for m in imports), imports


def test_the_parser_sees_a_master_import():
    """The check above can fail: the imports of the old emulator module, which took its
    helpers from the CiA 402 master module and the vesc package."""
    source = ('from conveyor_ros.drive import vesc\n'
              'from conveyor_ros.drive.cia402 import BusNetwork\n'
              'def f():\n    from conveyor_ros.drive.cia402.master import Cia402Protocol\n')
    found = imported_modules(EMULATION / 'base.py', source)
    assert exactly(found, MASTERS) == ['conveyor_ros.drive.cia402',
                                     'conveyor_ros.drive.cia402.master',
                                     'conveyor_ros.drive.vesc']


def test_importing_every_drive_module_loads_no_ros():
    """In a fresh interpreter: the whole drive layer (protocols, emulators, CLI) and the test
    rigs (test/helpers/drive_rigs.py) import without rclpy or the node layer being loaded."""
    code = ('import importlib, json, sys\n'
            'sys.path.insert(1, "test/helpers")\n'
            'for name in sys.argv[1:]:\n'
            '    importlib.import_module(name)\n'
            'print(json.dumps(sorted(m for m in sys.modules if m.split(".")[0] in '
            '("rclpy", "rosidl_runtime_py") or m.startswith("conveyor_ros.nodes"))))\n')
    modules = [module_name(p) for p in drive_modules()] + [RIGS.stem]
    done = subprocess.run([sys.executable, '-c', code, *modules], cwd=str(ROOT),
                          capture_output=True, text=True, timeout=50)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.strip().splitlines()[-1]) == []
