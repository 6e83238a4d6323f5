"""``python -m conveyor_ros.cli``: ``conveyor-model``."""
import sys

from .main import main

sys.exit(main())
