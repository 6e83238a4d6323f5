import os
import sys

import pytest

# Before rclpy is imported anywhere: this process keeps to loopback as well.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.pop('ROS_LOCALHOST_ONLY', None)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from ros_helpers import NodeProcess, Probe, new_domain_id  # noqa: E402


@pytest.fixture
def domain_id():
    return new_domain_id()


@pytest.fixture
def probe(domain_id):
    p = Probe(domain_id)
    yield p
    p.close()


@pytest.fixture
def launch(domain_id):
    """launch(module, params=..., params_file=...) -> NodeProcess; all stopped at the end."""
    started = []

    def start(module, **kwargs):
        process = NodeProcess(module, domain_id, **kwargs)
        started.append(process)
        return process
    yield start
    for process in started:
        try:
            process.stop()
        except AssertionError:
            pass
