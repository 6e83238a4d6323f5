"""Imported first by every scenario script (each runs as its own process, from any cwd): puts
the repository, test/helpers and test/scenarios on sys.path, as test/conftest.py does for
pytest."""
import os
import sys

SCENARIOS = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(SCENARIOS))
for path in (os.path.join(ROOT, 'test', 'helpers'), SCENARIOS, ROOT):
    if path not in sys.path:
        sys.path.insert(0, path)
