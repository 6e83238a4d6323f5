"""What `make run` / `make test` leave in .venv: this package installed, every console script on
the venv's PATH and `python -m conveyor_ros...` working from any directory."""
import os
import re
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.dirname(sys.executable)


def console_scripts() -> list[str]:
    text = open(os.path.join(ROOT, 'setup.py'), encoding='utf-8').read()
    return re.findall(r"'([\w-]+) = conveyor_ros[\w.]*:\w+'", text)


def clean_env() -> dict:
    """No PYTHONPATH: the venv alone must find the package, as a user's shell does."""
    return {k: v for k, v in os.environ.items() if k != 'PYTHONPATH'}


def test_every_console_script_is_in_the_venv():
    scripts = console_scripts()
    assert 'conveyor-model' in scripts
    missing = [name for name in scripts if not os.access(os.path.join(BIN, name), os.X_OK)]
    assert not missing, f'not in {BIN}: {missing} (make venv installs the package editable)'


def test_conveyor_model_runs_from_any_directory():
    as_script = subprocess.run([os.path.join(BIN, 'conveyor-model'), 'eig', '--model', 'linear'],
                               cwd='/', env=clean_env(), capture_output=True, text=True,
                               timeout=120)
    assert as_script.returncode == 0, as_script.stderr
    assert as_script.stdout.startswith('linear (N = 1):')
    as_module = subprocess.run([sys.executable, '-m', 'conveyor_ros.plant.cli', 'eig', '--model',
                                'linear'], cwd='/', env=clean_env(), capture_output=True,
                               text=True, timeout=120)
    assert as_module.returncode == 0, as_module.stderr
    assert as_module.stdout == as_script.stdout
