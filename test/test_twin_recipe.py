"""The twin recipe, end to end through the driver and an emulated drive, as a user runs it on a
real one: record a PRBS through the driver (the emulated drive runs a plant the fit is not
told), fit, ONE design command (the README's, as written) from the resulting fitted.yaml, and
that one controller.yaml,
unchanged, holds a 0.3 m step within 1 cm for 2 s on (a) the simulator running fitted.yaml and
(b) the driver with the emulated drive. fitted.yaml carries the rig's rate and delay (the
driver's io_delay), so the design is for the rig and the twin reproduces its timing.

The driver and the emulated drive share one process here (test/scenarios/drive_rig.py, on
python-can's virtual bus) at 200 Hz with feedback every period, as docs/control.md's real-drive
recipe runs a drive.

A record the emulated drive's own plant (hidden.yaml) does not reproduce is one the machine
spoilt, not data to fit (on a loaded 2-core machine the rig's loop stalled, the driver skipped
most of its periods, the fit kept 4 s of the record and found a softening spring the design
rightly refused): it is recorded again, at most RECORD_ATTEMPTS times, each attempt named in
the failure."""
import os
import subprocess
import sys

import pytest
import yaml
from ros_helpers import ROOT
from std_msgs.msg import Float64
from test_driver_node import (
    FEEDBACK_EVERY_PERIOD,
    MEASURED,
    STATE_FEEDBACK,
    held_at,
    hold_on_the_driver,
    readme_drive_design,
    what_the_load_did,
)
from test_driver_node import rig_factory as rig_factory  # the fixture: rigs stopped at the end
from twin_helpers import SIX, TRUE_FACTORS, health, validate_theta

from conveyor_ros.plant.parameters import PlantParameters

SIMULATOR = 'conveyor_ros.nodes.simulator'
RATE = 200.0  # Hz: the rig's, the design's and (through fitted.yaml) the twin's
# s: the step is held after 2-6 s on a quiet machine; the VESC's (its current in 0.1 A steps,
# its speed unmeasured) hunted up to a minute on the stiction in a loaded CI run before it held
HOLD_TIMEOUT = 180.0
#: the emulated drive's plant, which the fit is not told: the twin tests' factors, but Table 1's
#: Coulomb friction (with 1.5 times it the VESC's coarse speed made the loop hunt +-1.5 cm on
#: the stiction, the limit docs/control.md gives, where the hold asks for 1 cm)
HIDDEN = dict(TRUE_FACTORS, coulomb_per_kg=1.0)
#: a PRBS record replayed through the plant the emulated drive runs (`validate` with
#: hidden.yaml) fits its theta this well at least, or the machine spoilt it. Quiet-machine
#: records replay at 96-98.5 %; below test_twin_can's 95 % because this only screens out a
#: record a stall spoilt outright: the recipe's own steps (the fit's report, the design's check
#: on the nonlinear plant, the two holds) judge what the rest gives
OWN_PLANT = 90.0
RECORD_ATTEMPTS = 3


def hold(probe, loads, what, node):
    """The load held within 1 cm of 0.3 m for 2 s; else what it did, to see why."""
    try:
        probe.wait_for(lambda: held_at(probe, loads, 0.3), HOLD_TIMEOUT,
                       f'{what}: the load held within 1 cm of 0.3 m for 2 s', node)
    except AssertionError as error:
        raise AssertionError(f'{error}\n{what_the_load_did(probe, loads)}') from None


def model_cli(*args) -> subprocess.CompletedProcess:
    run = subprocess.run([sys.executable, '-m', 'conveyor_ros.cli.main', *args], cwd=ROOT,
                         capture_output=True, text=True)
    assert run.returncode == 0, f'conveyor-model {" ".join(args)}:\n{run.stdout}\n{run.stderr}'
    return run


@pytest.mark.parametrize('protocol', ['cia402', 'vesc'])
def test_record_fit_design_once_holds_on_the_twin_and_on_the_drive(
        tmp_path, rig_factory, launch, probe, protocol):
    table1 = PlantParameters()
    hidden = tmp_path / 'hidden.yaml'
    hidden.write_text(yaml.safe_dump({'conveyor_simulator': {'ros__parameters': {
        k: getattr(table1, k) * f for k, f in HIDDEN.items()}}}))
    rig_args = ('-p', f'rate_hz:={RATE}', *FEEDBACK_EVERY_PERIOD[protocol])
    plant = {'RIG_PLANT_PARAMS': str(hidden)}

    # record: a PRBS played through the driver, every period recorded
    prbs = tmp_path / 'prbs.csv'
    model_cli('excite', '--kind', 'prbs', '--amplitude', '4', '--duration', '8', '--seed', '1',
              '--out', str(prbs))
    applied = probe.record(Float64, '/voltage_applied')
    accounts = []
    for attempt in range(RECORD_ATTEMPTS):
        record = tmp_path / f'prbs_{attempt}.mcap'
        with probe.lock:
            applied.clear()
        rig = rig_factory(protocol, *rig_args, '-p', f'record_file:={record}', '-p',
                          'command_timeout:=5.0', env=plant)
        probe.wait_for(lambda: len(applied) > 10, 60.0, 'the driver to publish', None)
        player = launch('conveyor_ros.nodes.play', argv=[str(prbs), '--wait', '30'])
        assert player.wait(90.0) == 0, player.text
        assert rig.stop() == 0, rig.text
        own = validate_theta(record, hidden)
        accounts.append(f'record {attempt + 1}: its own plant replays it at {own:.1f} %; '
                        f'{health(record)}; load {os.getloadavg()[0]:.1f}')
        print(accounts[-1])
        if own >= OWN_PLANT:
            break
    else:
        pytest.fail(f'{protocol}: no PRBS record that the emulated drive\'s own plant '
                    f'(hidden.yaml) reproduces >= {OWN_PLANT:g} % in {RECORD_ATTEMPTS} runs: the '
                    f'rig stalled, the machine is overloaded: not data to fit.\n'
                    + '\n'.join(accounts), pytrace=False)

    # fit from Table 1, then one design from what it wrote
    fitted = tmp_path / 'fitted.yaml'
    fit = model_cli('fit', '--data', str(record), '--params', f'{ROOT}/config/conveyor.yaml',
                    '--free', ','.join(SIX), '--out', str(fitted))
    twin = yaml.safe_load(fitted.read_text())['conveyor_simulator']['ros__parameters']
    assert twin['rate_hz'] == RATE, twin
    assert twin['actuation_delay'] >= 1, (twin['actuation_delay'], fit.stdout[-2000:])
    controller = tmp_path / 'controller.yaml'
    words = [str(fitted) if w == 'fitted.yaml' else str(controller)
             if w == 'drive_controller.yaml' else w for w in readme_drive_design()]
    words[words.index('--measure') + 1] = ','.join(MEASURED[protocol])
    design = model_cli(*words)
    assert f'designed for an io_delay of {twin["actuation_delay"]} periods' in design.stdout
    print(f'{protocol}: actuation_delay {twin["actuation_delay"]}; '
          + ', '.join(f'{k} x{twin[k] / getattr(table1, k):.3f}' for k in SIX))

    # (a) the twin: the simulator on fitted.yaml, the controller unchanged
    loads = probe.record(Float64, '/load_position')
    simulator = launch(SIMULATOR, params_file=str(fitted))
    node = launch(STATE_FEEDBACK, params_file=str(controller), params={'setpoint': 0.3})
    hold(probe, loads, 'the twin', node)
    assert 'reports io_delay' not in node.text  # within the design's tolerance
    node.stop()
    simulator.stop()

    # (b) the drive: a fresh driver and emulated drive, the same controller file (a run in
    # which the driver latched a fault on its own stall is run again: hold_on_the_driver)
    def run():
        return (rig_factory(protocol, *rig_args, env=plant),
                launch(STATE_FEEDBACK, params_file=str(controller), params={'setpoint': 0.3}))
    rig, node = hold_on_the_driver(probe, loads, run, f'{protocol}: the drive', HOLD_TIMEOUT)
    assert 'reports io_delay' not in node.text, node.text
    assert rig.process.poll() is None, rig.text
