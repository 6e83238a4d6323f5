"""Driver node, drive emulator and PID controller in three processes over udp_multicast.

The whole scenario (``netns_driver_scenario.py``) runs in a private network namespace this test
makes with ``unshare -n``: only its own loopback exists there (plus a multicast route on it), so
neither the CAN-over-UDP frames nor DDS can reach any other host or process.
"""
import pathlib

import pytest
from netns_helpers import run_in_netns

pytestmark = pytest.mark.timeout(240)
HERE = pathlib.Path(__file__).resolve().parent
SCENARIO = HERE / 'scenarios' / 'netns_driver_scenario.py'


@pytest.mark.parametrize('protocol', ['cia402', 'vesc'])
def test_driver_pid_and_emulator_in_private_netns(protocol):
    run_in_netns(SCENARIO, protocol)
