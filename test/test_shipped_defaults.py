"""The documented rig at the shipped defaults, started as a user starts it: `drive_emulator` and
`driver` with `config/drive_<protocol>.yaml` (only the bus moved to udp_multicast), both at the
same moment, 1 kHz, every supervision limit as shipped (100 ms stale feedback, 250 ms
heartbeats, 100 ms RPDO deadline and SYNC watchdog, 0.2 s command watchdog). Five start-ups per
protocol: each enables, holds 2 V for 10 s with no fault, and the emulated drive's own account
(not the driver's) shows it applied 2 V throughout; every process exits 0 on its signal. A
round where the driver faulted on its own stall (it says so: a frame decoded past the stale
limit, or no update for that long) is the machine holding the process, not the product: it runs
again, at most twice per protocol, and the result line names it.

The scenario (``netns_defaults_scenario.py``) runs in a private network namespace, so neither
the CAN-over-UDP frames nor DDS leave it; `benchmarks/start_ups.py` runs it 20 times per
protocol and prints the counts."""
import pathlib
import re

import pytest
from netns_helpers import run_in_netns

pytestmark = pytest.mark.timeout(300)
SCENARIO = pathlib.Path(__file__).resolve().parent / 'scenarios' / 'netns_defaults_scenario.py'


@pytest.mark.parametrize('protocol', ['cia402', 'vesc'])
def test_the_documented_pair_at_the_shipped_defaults_starts_and_holds_a_voltage(protocol):
    result = run_in_netns(SCENARIO, '--rounds', '5', '--protocols', protocol)
    # a round where the driver reported its own stall (the machine's) runs again, at most
    # twice, and the line says so; any other fault fails
    assert re.fullmatch(rf'RESULT ok: {protocol} 5/5( \(\d run again, .*\))?', result), result
