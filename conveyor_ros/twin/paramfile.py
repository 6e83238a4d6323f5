"""The simulator's ROS 2 params file: read a base, write the fitted one (``fitted.yaml``).

``fitted.yaml`` is ``config/conveyor.yaml``'s ``conveyor_simulator`` entry (or the --params
file's) with the fitted values put in, so ``ros2 run conveyor_ros simulator --ros-args
--params-file fitted.yaml`` loads it as it is; a comment block at the top says which data and
which fit produced it.
"""
from __future__ import annotations

import os

import yaml

from ..plant.parameters import ParameterError, PlantParameters

NODE = 'conveyor_simulator'
PACKAGE = 'conveyor_ros'


def default_config() -> str | None:
    """config/conveyor.yaml of this source tree, else of the installed package, else None."""
    here = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(
        os.path.abspath(__file__)))), 'config', 'conveyor.yaml')
    if os.path.isfile(here):
        return here
    try:  # an installed (colcon) copy: share/conveyor_ros/config
        from ament_index_python.packages import get_package_share_directory
        path = os.path.join(get_package_share_directory(PACKAGE), 'config', 'conveyor.yaml')
        return path if os.path.isfile(path) else None
    except Exception:  # no ament index: Table 1 defaults
        return None


def read_simulator_parameters(path: str) -> dict:
    """The simulator node's ``ros__parameters`` in a params file (its own entry, else
    ``/**``, else the first entry that has some); a plain mapping of values works too."""
    try:
        with open(path, encoding='utf-8') as stream:
            document = yaml.safe_load(stream)
    except OSError as error:
        raise ParameterError('params', path, f'a readable YAML file ({error.strerror})') from None
    except yaml.YAMLError as error:
        reason = str(error).replace('\n', ' ')
        raise ParameterError('params', path, f'valid YAML ({reason})') from None
    if not isinstance(document, dict):
        raise ParameterError('params', path, 'a YAML mapping')
    for key in (NODE, '/' + NODE, '/**'):
        entry = document.get(key)
        if isinstance(entry, dict) and isinstance(entry.get('ros__parameters'), dict):
            return dict(entry['ros__parameters'])
    for entry in document.values():
        if isinstance(entry, dict) and isinstance(entry.get('ros__parameters'), dict):
            return dict(entry['ros__parameters'])
    return dict(document)


def base_values(path: str | None) -> tuple[dict, str]:
    """(values, where from): --params, else config/conveyor.yaml, else Table 1."""
    if path:
        return read_simulator_parameters(path), path
    found = default_config()
    if found:
        return read_simulator_parameters(found), found
    return dict(PlantParameters().to_dict(), model='nonlinear'), 'Table 1 defaults'


def write_fitted(path: str, values: dict, comments: list[str]) -> None:
    body = yaml.safe_dump({NODE: {'ros__parameters': values}}, sort_keys=False,
                          default_flow_style=False, width=100)
    header = ''.join(f'# {line}'.rstrip() + '\n' for line in comments)
    try:
        with open(path, 'w', encoding='utf-8') as stream:
            stream.write(header + body)
    except OSError as error:
        raise ParameterError('out', path, f'a writable file ({error.strerror})') from None
