"""The digital twin end to end through the CAN path, as a user runs it on a real drive.

In a private network namespace (`unshare -n`, udp_multicast frames and DDS stay on its own
loopback): a VESC drive emulator runs a plant whose parameters the fit is not told (its
``--params-file``), the driver records with ``record_file`` while ``play`` sends a PRBS; then
``conveyor-model fit`` on that MCAP from Table 1; then a chirp (the validation profile) is played
to a fresh emulated drive through the driver, recording. The drive's chirp run replayed through
the fitted model (`validate`) must reproduce its motor angle with fit >= 90 %; and the simulator
node on fitted.yaml, played the chirp as the drive got it, must follow the drive live with fit
>= 90 % on theta.

Why "as the drive got it": a profile reaches each node through DDS at that node's own moments, and
on a loaded machine those differ by more than stick-slip forgives. Measured here (load 10-12 on
2 cores): `play` delivered 70 % of the chirp's 1 ms rows to the driver, each 9 ms early to 13 ms
late; the driver's loop skipped 40 % of its periods (the drive holds the last command); the
simulator's simulated clock fell up to 0.2 s behind the wall clock and caught up in bursts, so the
same row reached the two plants up to 40 ms apart, varying along the run: the chirp played to both
gave a 31-97 % fit with a fitted model that `validate` scores at > 98 %. So the profile is played
once, to the drive, and what the drive really got (its recorded ``voltage_applied``: every
command it sent, at its time) is played to the simulator node, at a quarter of real time
(``real_time_factor`` 0.25) so that DDS delivery and loop wake-ups, ms of wall time, are a
quarter of that in the plant's time. Whether the simulator then got the drive's input is checked
on its own record (its ``voltage_applied`` against the drive's), independently of theta; a run
the machine stalled (its input differs) is measured again, at most ATTEMPTS times, and named in
the failure if none got through. Likewise a drive run is checked against the plant its emulator
runs (``validate`` with hidden.yaml, theta >= OWN_PLANT): a run the machine spoilt (the emulator
lost plant time, the feedback stalled) is not data to fit or compare with; it is run again, and
named in the failure if none got through. (At a load of 10 and more on 2 cores, with other nodes at
SCHED_FIFO, the simulator's loop was seen to stall for 1-4 s: no replay in real time survives
that, and the failure says so.)
"""
import json
import os
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from ros_helpers import ROOT, new_domain_id, ros_env
from twin_helpers import SIX, TRUE_FACTORS, health, run_account, validate_theta

from conveyor_ros.plant.parameters import PlantParameters
from conveyor_ros.twin import data

pytestmark = [pytest.mark.timeout(900), pytest.mark.solo]
GROUP = '239.74.163.9'
#: the simulator's simulated seconds per wall second while it replays the drive's input
REAL_TIME_FACTOR = 0.25
#: the simulator got the drive's input: its applied voltage against the drive's (fit %) at
#: least this, and no stall of its loop longer than MAX_STALL (wall s; 60 ms of plant time at
#: 0.25: a stall is caught up at the latest command; 0.77 s took theta from 99 % to 60 %, 0.35 s
#: to 91 %, 0.16 s left 96 %)
INPUT_AGREEMENT = 85.0
MAX_STALL = 0.25
#: the simulator's watchdog (wall s) while it replays: a stalled play must not make it apply 0 V
#: where the drive had a voltage (the drive's own watchdog trips are in its applied voltage)
COMMAND_TIMEOUT = 2.0
#: a drive run replayed through the plant the emulator runs (hidden.yaml) fits its theta this
#: well at least (>= 97 % seen), or the machine spoilt it: a stalled emulator steps its plant
#: through the missed periods at the latest command, or loses them past 0.1 s (38-91 % seen)
OWN_PLANT = 95.0
#: drive runs and simulator replays at most, for one whose input the machine's stalls spoilt
#: (a fresh-clone CI run at load 1.4-1.7 had three PRBS drive runs its own plant replayed
#: at 89.7-93.2 %; the same commit's next run on a quiet machine, 97.4 % at the first)
ATTEMPTS = 5

PRELUDE = r'''
set -e
ip link set lo up
ip route add 224.0.0.0/4 dev lo
PY="$PYTHON"
until_recording() {  # the node records from the start of its loop: the drive is active then
  for i in $(seq 900); do [ -s "$1" ] && return 0; sleep 0.1; done; echo "no $1"; return 1
}
'''
DRIVE_SCRIPT = PRELUDE + r'''
# one run: $PROFILE played to a fresh emulated drive through the driver, recorded to $OUT
# stale_min_time 1 s: a stall of the driver's loop beyond the stale limit latches a fault (0 V
# for the rest of the run), which a shared machine's stalls must not cause in a fidelity test
# The emulated drive at SCHED_FIFO 60 (chrt), above the nodes of whatever else runs here: a
# drive is hardware with its own real-time controller. At normal priority, a stall made it step
# its plant through the missed periods at the latest command (up to 0.1 s; the chirp's 20 Hz end
# has a period of 50 ms), which moved the belt where the recorded voltages would not.
# (Without the right to SCHED_FIFO, at normal priority: the runs' own-plant check then decides.)
REALTIME=""; chrt -f 60 true 2>/dev/null && REALTIME="chrt -f 60"
rig() {  # profile, record file: a fresh emulated drive, the driver recording, play
  $REALTIME "$PY" -m conveyor_ros.drive.emulator_cli --protocol vesc --interface udp_multicast \
      --channel $GROUP --params-file "$DIR/hidden.yaml" & EMU=$!
  "$PY" -m conveyor_ros.nodes.driver --ros-args -p protocol:=vesc \
      -p bus.interface:=udp_multicast -p bus.channel:=$GROUP -p drive.angle_source:=pid_pos \
      -p drive.connect_timeout:=60.0 -p drive.stale_min_time:=1.0 -p realtime_priority:=0 \
      -p record_file:="$2" & DRV=$!
  until_recording "$2"
  "$PY" -m conveyor_ros.nodes.play "$1" --wait 90
  kill -INT $DRV; wait $DRV
  kill -INT $EMU; wait $EMU
}
rig "$PROFILE" "$OUT"
echo "STEP done"
'''
SIMULATOR_SCRIPT = PRELUDE + r'''
# at its default realtime_priority (SCHED_FIFO 50), as a user runs it: at normal priority its
# loop stalled 0.15-0.4 s at a load of 6-7 (others' nodes at SCHED_FIFO)
"$PY" -m conveyor_ros.nodes.simulator --ros-args --params-file "$DIR/fitted.yaml" \
    -p real_time_factor:=$RTF -p command_timeout:=$TIMEOUT \
    -p record_file:="$OUT" & SIM=$!
until_recording "$OUT"
"$PY" -m conveyor_ros.nodes.play "$PROFILE" --wait 90
kill -INT $SIM; wait $SIM
echo "STEP done"
'''


def in_netns(script: str, env: dict, timeout: float, records=()) -> str:
    """Run ``script`` in a private network namespace; its output, or the test fails naming
    what the machine did to the ``records`` made so far (see ``health``)."""
    process = subprocess.Popen(['unshare', '-n', 'bash', '-c', script], cwd=ROOT, env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               start_new_session=True)
    try:
        output, _ = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        output, _ = process.communicate()
        pytest.fail(f'the scenario did not finish in {timeout:g} s:\n{output[-6000:]}',
                    pytrace=False)
    if process.returncode != 0 or 'STEP done' not in output:
        accounts = '\n'.join(health(path) for path in records if os.path.exists(path))
        pytest.fail(f'the scenario failed (exit status {process.returncode}); load '
                    f'{os.getloadavg()[0]:.1f}; the runs recorded so far:\n{accounts}\n'
                    f'its output:\n{output[-4000:]}', pytrace=False)
    return output


def drive_run(kind: str, folder, env: dict) -> tuple:
    """The profile ``kind`` played to a fresh emulated drive through the driver, recorded: a
    run whose record its own plant reproduces (``OWN_PLANT``), measured again up to ATTEMPTS
    times; (its path, an account of every attempt)."""
    accounts = []
    for attempt in range(ATTEMPTS):
        path = folder / f'{kind}_drive_{attempt}.mcap'
        in_netns(DRIVE_SCRIPT, dict(env, PROFILE=str(folder / f'{kind}.csv'), OUT=str(path)),
                 timeout=240, records=(path,))
        own = validate_theta(path, folder / 'hidden.yaml')
        accounts.append(f'{kind} attempt {attempt + 1}: its own plant replays it at {own:.1f} %; '
                        f'{health(path)}; load {os.getloadavg()[0]:.1f}')
        print(accounts[-1])
        if own >= OWN_PLANT:
            return path, accounts
    pytest.fail(f'no {kind} run of the emulated drive that its own plant (hidden.yaml) '
                f'reproduces >= {OWN_PLANT:g} % in {ATTEMPTS} runs: the emulator or the bus '
                f'stalled (see the longest feedback gap, lateness_max), the machine is '
                f'overloaded: not a fidelity failure.\n' + '\n'.join(accounts), pytrace=False)


def fit_percent(measured: np.ndarray, simulated: np.ndarray) -> float:
    return 100.0 * (1.0 - np.linalg.norm(measured - simulated)
                    / np.linalg.norm(measured - measured.mean()))


def applied_messages(path) -> np.ndarray:
    """(log time ns, volts) of every recorded ``voltage_applied``: each period's voltage, at it."""
    with open(path, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        return np.array([(message.log_time, decoded.data) for _schema, _channel, message, decoded
                         in reader.iter_decoded_messages(topics=['/voltage_applied'])])


def write_applied_profile(record_path, csv_path, real_time_factor: float) -> None:
    """The drive's applied voltage, from its first volt on, as a ``play`` profile with time
    stretched by 1 / ``real_time_factor``: a row per change, held until the next (as the drive
    held each command it sent until the next, through the periods its loop skipped)."""
    applied = applied_messages(record_path)
    applied = applied[int(np.argmax(applied[:, 1] != 0.0)):]
    change = np.concatenate(([True], np.diff(applied[:, 1]) != 0.0))
    times = (applied[change, 0] - applied[0, 0]) * 1e-9 / real_time_factor
    end = (applied[-1, 0] - applied[0, 0]) * 1e-9 / real_time_factor + 1e-3
    rows = [f'{t:.6f},{v:.9g}' for t, v in zip(times, applied[change, 1])]
    (csv_path).write_text('time,voltage\n' + '\n'.join(rows) + f'\n{end:.6f},0\n')


def from_first_voltage(record: data.Record) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(time, voltage, theta - theta at start) from the first period with a voltage on."""
    start = int(np.argmax(record.voltage != 0.0))
    theta = record.signals['theta']
    return (record.time[start:] - record.time[start], record.voltage[start:],
            theta[start:] - theta[start])


def best_lag(reference: np.ndarray, other: np.ndarray, most: int = 50) -> int:
    """The shift (samples) of ``other`` that best matches ``reference``."""
    n = min(len(reference), len(other)) - most
    scores = [np.dot(reference[most:n], other[most + lag:n + lag]) for lag in range(-most, most)]
    return int(np.argmax(scores)) - most


def compare(drive_path, sim_path) -> dict:
    """The two runs on one 1 ms grid from each one's first volt, aligned on their recorded
    applied voltages: fit % of the simulator's theta to the drive's, and of its input."""
    t_drive, v_drive, theta_drive = from_first_voltage(data.load(str(drive_path)))
    t_sim, v_sim, theta_sim = from_first_voltage(data.load(str(sim_path)))
    end = min(t_drive[-1], t_sim[-1]) - 0.1
    grid = np.arange(0.0, end, 1e-3)
    v_drive, theta_drive = (np.interp(grid, t_drive, y) for y in (v_drive, theta_drive))
    v_sim, theta_sim = (np.interp(grid, t_sim, y) for y in (v_sim, theta_sim))
    lag = best_lag(v_drive, v_sim)
    drive_from, sim_from = max(0, -lag), max(0, lag)
    n = min(len(grid) - drive_from, len(grid) - sim_from)
    v_drive, theta_drive = (y[drive_from:drive_from + n] for y in (v_drive, theta_drive))
    v_sim, theta_sim = (y[sim_from:sim_from + n] for y in (v_sim, theta_sim))
    return {'theta': fit_percent(theta_drive - theta_drive[0], theta_sim - theta_sim[0]),
            'input': fit_percent(v_drive, v_sim), 'lag_ms': lag}


def test_fit_through_the_can_path_reproduces_the_drive(tmp_path):
    for tool in ('unshare', 'ip'):
        if shutil.which(tool) is None:
            pytest.fail(f'`{tool}` not found: this test needs util-linux and iproute2',
                        pytrace=False)
    table1 = PlantParameters()
    hidden = {k: getattr(table1, k) * f for k, f in TRUE_FACTORS.items()}
    base = yaml.safe_load(open(os.path.join(ROOT, 'config', 'conveyor.yaml')))
    base['conveyor_simulator']['ros__parameters'].update(hidden)
    (tmp_path / 'hidden.yaml').write_text(yaml.safe_dump(base))
    for kind, duration in (('prbs', 20), ('chirp', 10)):
        subprocess.run([sys.executable, '-m', 'conveyor_ros.plant.cli', 'excite', '--kind', kind,
                        '--amplitude', '4', '--duration', str(duration), '--seed', '1',
                        '--out', str(tmp_path / f'{kind}.csv')], check=True, cwd=ROOT,
                       env=dict(os.environ, PYTHONPATH=ROOT))
    env = dict(ros_env(new_domain_id()), PYTHON=sys.executable, DIR=str(tmp_path), ROOT=ROOT,
               GROUP=GROUP)
    prbs_path, accounts = drive_run('prbs', tmp_path, env)
    fit = subprocess.run([sys.executable, '-m', 'conveyor_ros.plant.cli', 'fit', '--data',
                          str(prbs_path), '--params', os.path.join(ROOT, 'config', 'conveyor.yaml'),
                          '--free', ','.join(SIX), '--out', str(tmp_path / 'fitted.yaml'),
                          '--json'], cwd=ROOT, capture_output=True, text=True,
                         env=dict(os.environ, PYTHONPATH=ROOT))
    assert fit.returncode == 0, f'fit failed: {fit.stderr[-3000:]}\n' + '\n'.join(accounts)
    (tmp_path / 'fit.json').write_text(fit.stdout)
    drive_path, chirp_accounts = drive_run('chirp', tmp_path, env)
    drive_health = f'{accounts[-1]}; {chirp_accounts[-1]}'

    result = json.loads((tmp_path / 'fit.json').read_text())
    fitted = yaml.safe_load((tmp_path / 'fitted.yaml').read_text())
    estimates = fitted['conveyor_simulator']['ros__parameters']
    errors = {k: round(estimates[k] / v - 1.0, 4) for k, v in hidden.items()}
    assert 'x_m' not in data.load(str(drive_path)).signals  # the driver's x_m is r * theta
    print(f'parameter errors {json.dumps(errors)}; fit NRMSE after {result["nrmse"]["after"]}; '
          f'{drive_health}')
    # The drive's run replayed through the fitted model with the voltage the drive really got
    # (what `validate` does, the simulator's stepper): the model's own fidelity, >= 90 %.
    theta_fit = validate_theta(drive_path, tmp_path / 'fitted.yaml')
    print(f'validate, chirp drive run through fitted.yaml: theta fit {theta_fit:.1f} %')
    assert theta_fit >= 90.0, (f'validate: theta fit {theta_fit:.1f} % < 90 %; parameter '
                               f'errors {errors}; {drive_health}')

    # The simulator node on fitted.yaml, live, played the chirp as the drive got it.
    profile = tmp_path / 'chirp_as_driven.csv'
    write_applied_profile(drive_path, profile, REAL_TIME_FACTOR)
    attempts, stalls = [], []
    for attempt in range(ATTEMPTS):
        sim_path = tmp_path / f'chirp_sim_{attempt}.mcap'
        in_netns(SIMULATOR_SCRIPT, dict(env, RTF=str(REAL_TIME_FACTOR), OUT=str(sim_path),
                                        TIMEOUT=str(COMMAND_TIMEOUT),
                                        PROFILE=str(profile)), timeout=240, records=(sim_path,))
        figures = compare(drive_path, sim_path)
        stalls.append(float(run_account(sim_path)[0].get('lateness_max', 'nan')))
        attempts.append(f'attempt {attempt + 1}: theta fit {figures["theta"]:.1f} %, input '
                        f'agreement {figures["input"]:.1f} % (lag {figures["lag_ms"]} ms); '
                        f'{health(sim_path)}; load {os.getloadavg()[0]:.1f}')
        print(f'simulator on fitted.yaml vs drive, chirp, {attempts[-1]}')
        if figures['input'] >= INPUT_AGREEMENT and stalls[-1] <= MAX_STALL:
            break
    else:
        pytest.fail(f'the simulator never got the drive\'s input in {ATTEMPTS} runs (its '
                    f'voltage_applied against the drive\'s >= {INPUT_AGREEMENT:g} %, no loop '
                    f'stall > {MAX_STALL:g} s): its loop stalled up to {max(stalls):.2f} s of '
                    f'wall time (lateness_max), the machine is overloaded: not a fidelity '
                    f'failure.\n' + '\n'.join(attempts), pytrace=False)
    assert figures['theta'] >= 90.0, (
        f'simulator on fitted.yaml vs drive: theta fit {figures["theta"]:.1f} % < 90 % with the '
        f'drive\'s own input; parameter errors {errors}; {drive_health}\n' + '\n'.join(attempts))
