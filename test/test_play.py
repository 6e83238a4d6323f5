"""``play``: a voltage profile on voltage_cmd, played to the simulator as separate processes."""
import signal

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from ros_helpers import diagnostic_values
from std_msgs.msg import Float64

pytestmark = pytest.mark.timeout(120)
PLAYER = 'conveyor_ros.nodes.play'


def applied_values(probe):
    with probe.lock:
        return [m.data for _, m in probe.messages.get('voltage_applied', [])]


def commands_seen(probe):
    """The simulator's own account of the last voltage command it had received, from each of
    its diagnostics in order: (requested_voltage, commands_received, command_source)."""
    with probe.lock:
        values = [diagnostic_values(m) for _, m in probe.messages.get('/diagnostics', [])]
    return [(float(v['requested_voltage']), int(v['commands_received']), v['command_source'])
            for v in values]


def wait_for_play_zero(probe, after: float, what: str):
    """Wait until the simulator's diagnostics say the last command it received was play's 0 V,
    received after the last one it reported as ``after`` V: play itself sent the 0 V (the
    simulator's watchdog zeroes what it applies, never the command it holds)."""
    def zero_received():
        seen = commands_seen(probe)
        floor = max((count for volts, count, _ in seen if volts == after), default=0)
        volts, count, source = seen[-1] if seen else (None, 0, None)
        return volts == 0.0 and count > floor and source == 'voltage_cmd'
    probe.wait_for(zero_received, 10, what)


def start_simulator(launch, probe, command_timeout):
    sim = launch('conveyor_ros.nodes.simulator', params={'command_timeout': command_timeout,
                                                         'diagnostics_period': 0.1})
    probe.record(Float64, 'voltage_applied', reliable=False)
    probe.record(DiagnosticArray, '/diagnostics')
    probe.wait_for(lambda: probe.count('voltage_applied') > 0, 60, 'simulator states', sim)
    return sim


@pytest.fixture
def simulator(launch, probe):
    return start_simulator(launch, probe, command_timeout=0.2)


@pytest.fixture
def simulator_without_watchdog(launch, probe):
    """command_timeout 0: the simulator holds the last command for good, so only play's own
    0 V can bring what it applies back to 0."""
    return start_simulator(launch, probe, command_timeout=0.0)


def test_play_applies_the_profile_then_zero_volts_and_exits(tmp_path, simulator, launch, probe):
    profile = tmp_path / 'steps.csv'
    profile.write_text('time [s],voltage [V]\n0,0\n0.3,4\n1.3,-2\n2.3,-2\n')
    player = launch(PLAYER, argv=[str(profile), '--rate-hz', '50'])
    probe.wait_for(lambda: 4.0 in applied_values(probe), 30, '4 V applied', player)
    probe.wait_for(lambda: -2.0 in applied_values(probe), 10, '-2 V applied', player)
    assert player.wait(20) == 0, player.text
    probe.wait_for(lambda: applied_values(probe)[-1] == 0.0, 5, '0 V after the profile')
    # and the 0 V is play's own, not the watchdog's (0.2 s): the last command received was 0 V
    wait_for_play_zero(probe, -2.0, "play's 0 V after the profile received by the simulator")
    # held through the end of the profile by the re-sends, not by the watchdog (0.2 s)
    values = applied_values(probe)
    first, last = values.index(-2.0), len(values) - 1 - values[::-1].index(-2.0)
    assert last - first > 600, f'-2 V held {last - first} periods, expected about 1000'
    assert 'play [' in player.text


@pytest.mark.parametrize('sig', [signal.SIGTERM, signal.SIGINT])
def test_a_signal_mid_profile_leaves_zero_volts(tmp_path, simulator_without_watchdog, launch,
                                                probe, sig):
    profile = tmp_path / 'long.csv'
    profile.write_text('0,5\n60,5\n')
    player = launch(PLAYER, argv=[str(profile), '--loop'])
    probe.wait_for(lambda: 5.0 in applied_values(probe), 30, '5 V applied', player)
    assert player.stop(sig, timeout=5) == 0, player.text
    # the player's last word was 0 V: the simulator received it (its diagnostics) ...
    wait_for_play_zero(probe, 5.0, "play's 0 V after the signal received by the simulator")
    probe.clear('voltage_applied')
    # ... and holds it: with its watchdog off, nothing else could have brought it to 0 V. The
    # first states after the clear may still be ones published before the 0 V (delivery to
    # this test process lags on a loaded machine: a CI run got 5 V first); the topic keeps
    # their order, so from the first 0 V on every state must be 0 V
    def zeros_after_the_stop():
        values = applied_values(probe)
        return 0.0 in values and len(values) - values.index(0.0) > 50
    probe.wait_for(zeros_after_the_stop, 10, '50 states from the first 0 V on')
    values = applied_values(probe)
    assert values[values.index(0.0):][:50] == [0.0] * 50, values
    assert set(values[:values.index(0.0)]) <= {5.0}, values
    assert 'Traceback' not in player.text, player.text


def test_bad_profile_is_one_line_and_exit_2(tmp_path, launch):
    bad = tmp_path / 'bad.csv'
    bad.write_text('0,1\n0.5,x\n')
    player = launch(PLAYER, argv=[str(bad)])
    assert player.wait(30) == 2
    lines = player.text.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('play: error:') and 'bad.csv:2' in lines[0]
