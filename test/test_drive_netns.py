"""Drive-layer scenarios over udp_multicast (``netns_drive_scenarios.py``), each inside a private
network namespace this test makes with ``unshare -n``: only its own loopback exists there (plus
a multicast route on it), so neither the CAN-over-UDP frames nor DDS reach any other process."""
import json
import pathlib
import warnings

import pytest
from netns_drive_scenarios import MAX_START_UP_RECOVERIES
from netns_helpers import run_in_netns

pytestmark = pytest.mark.timeout(240)
SCENARIOS = pathlib.Path(__file__).resolve().parent / 'scenarios' / 'netns_drive_scenarios.py'


def test_undecodable_datagrams_do_not_hold_back_the_frames_behind_them():
    """50 garbage datagrams/s faulted the CiA 402 driver (10 ms each)."""
    run_in_netns(SCENARIOS, 'garbage')


@pytest.mark.parametrize('protocol', ['cia402', 'vesc'])
def test_a_driver_stopped_for_a_second_faults_and_waits_for_recover(protocol):
    """SIGSTOP 1 s, SIGCONT: 0 V until ~/recover, whatever the backlog says.
    Faults before the stall are recovered only as load effects, each with its cause, which
    the run's warnings summary lists; a fault of the product fails the scenario itself."""
    result = run_in_netns(SCENARIOS, 'stall', protocol)
    recovered = json.loads(result.split('recovered=', 1)[1])
    for cause in recovered:
        warnings.warn(f'{protocol} stall scenario: start-up fault recovered as a load effect: '
                      f'{cause}', stacklevel=1)
    assert len(recovered) <= MAX_START_UP_RECOVERIES, recovered
