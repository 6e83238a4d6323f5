"""The page of the scope: its files (``static/``: HTML, JS, CSS and the shipped uPlot), where
they are found and how they are served.
"""
from __future__ import annotations

import mimetypes
import os

from ..client import CtlError


def static_dir() -> str:
    """The page's files: ``conveyorctl/static`` in a source tree or editable install, else in the
    package's share/ folder (a colcon install puts them there, see setup.py)."""
    here = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'static')
    if os.path.isfile(os.path.join(here, 'index.html')):
        return here
    try:
        from ament_index_python.packages import get_package_share_directory
        share = os.path.join(get_package_share_directory('conveyor_ros'), 'static')
    except Exception as error:  # noqa: BLE001 - PackageNotFoundError, no ament index
        raise CtlError(f'the scope\'s page is missing: not in {here}, and no installed '
                       f'conveyor_ros share folder ({error})') from None
    if not os.path.isfile(os.path.join(share, 'index.html')):
        raise CtlError(f'the scope\'s page is missing: not in {here} nor in {share}')
    return share


def page_files() -> dict[str, str]:
    """Route (``/index.html``, ``/uplot/uPlot.iife.min.js`` ...; ``/`` the index) to file."""
    files = {}
    static = static_dir()
    for directory, _, names in os.walk(static):
        for name in names:
            path = os.path.join(directory, name)
            route = '/' + os.path.relpath(path, static).replace(os.sep, '/')
            files[route] = path
    files['/'] = files['/index.html']
    return files


def read_page_file(file: str) -> tuple[bytes, str]:
    """A file's bytes and its Content-Type (text in UTF-8)."""
    with open(file, 'rb') as stream:
        body = stream.read()
    kind = mimetypes.guess_type(file)[0] or 'text/plain'
    if kind.startswith('text/') or kind.endswith('javascript'):
        kind += '; charset=utf-8'
    return body, kind
