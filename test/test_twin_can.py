"""The digital twin end to end through the CAN path, as a user runs it on a real drive.

In a private network namespace (`unshare -n`, udp_multicast frames and DDS stay on its own
loopback): a VESC drive emulator runs a plant whose parameters the fit is not told (its
``--params-file``), the driver records with ``record_file`` while ``play`` sends a PRBS; then
``conveyor-model fit`` on that MCAP from Table 1; then a chirp is played to a fresh emulated drive
(through the driver, recording) and to the simulator loaded with the fitted.yaml (recording):
the drive's chirp run replayed through the fitted model (`validate`) must reproduce its motor
angle with fit >= 90 %, and the simulator node on fitted.yaml must follow the drive.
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
from ros_helpers import ROOT, new_domain_id, ros_env
from twin_helpers import SIX, TRUE_FACTORS

from conveyor_ros.plant.parameters import PlantParameters
from conveyor_ros.twin import data

pytestmark = [pytest.mark.timeout(600), pytest.mark.solo]
GROUP = '239.74.163.9'

SCRIPT = r'''
set -e
ip link set lo up
ip route add 224.0.0.0/4 dev lo
PY="$PYTHON"
until_recording() {  # the node records from the start of its loop: the drive is active then
  for i in $(seq 900); do [ -s "$1" ] && return 0; sleep 0.1; done; echo "no $1"; return 1
}
# stale_min_time 1 s: a stall of the driver's loop beyond the stale limit latches a fault (0 V
# for the rest of the run), which a shared machine's stalls must not cause in a fidelity test
rig() {  # profile, record file: a fresh emulated drive, the driver recording, play
  "$PY" -m conveyor_ros.drive.emulator_cli --protocol vesc --interface udp_multicast \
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
rig "$DIR/prbs.csv" "$DIR/prbs.mcap"
echo "STEP fit"
"$PY" -m conveyor_ros.plant.cli fit --data "$DIR/prbs.mcap" --params "$ROOT/config/conveyor.yaml" \
    --free $FREE --out "$DIR/fitted.yaml" --json > "$DIR/fit.json"
rig "$DIR/chirp.csv" "$DIR/chirp_drive.mcap"
echo "STEP simulator"
"$PY" -m conveyor_ros.nodes.simulator --ros-args --params-file "$DIR/fitted.yaml" \
    -p realtime_priority:=0 -p record_file:="$DIR/chirp_sim.mcap" & SIM=$!
until_recording "$DIR/chirp_sim.mcap"
"$PY" -m conveyor_ros.nodes.play "$DIR/chirp.csv" --wait 90
kill -INT $SIM; wait $SIM
echo "STEP done"
'''


def fit_percent(measured: np.ndarray, simulated: np.ndarray) -> float:
    return 100.0 * (1.0 - np.linalg.norm(measured - simulated)
                    / np.linalg.norm(measured - measured.mean()))


def from_first_voltage(record: data.Record) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(time, voltage, theta - theta at start) from the first period with a voltage on."""
    start = int(np.argmax(record.voltage != 0.0))
    theta = record.signals['theta']
    return (record.time[start:] - record.time[start], record.voltage[start:],
            theta[start:] - theta[start])


def best_lag(reference: np.ndarray, other: np.ndarray, most: int = 50) -> int:
    """The shift (samples) of ``other`` that best matches ``reference``: each run's profile
    reached its node through DDS at its own moments, a few ms apart."""
    n = min(len(reference), len(other)) - most
    scores = [np.dot(reference[most:n], other[most + lag:n + lag]) for lag in range(-most, most)]
    return int(np.argmax(scores)) - most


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
               GROUP=GROUP, FREE=','.join(SIX))
    process = subprocess.Popen(['unshare', '-n', 'bash', '-c', SCRIPT], cwd=ROOT, env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               start_new_session=True)
    try:
        output, _ = process.communicate(timeout=480)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        output, _ = process.communicate()
        pytest.fail(f'the scenario did not finish in 480 s:\n{output[-6000:]}', pytrace=False)
    assert process.returncode == 0 and 'STEP done' in output, output[-6000:]

    result = json.loads((tmp_path / 'fit.json').read_text())
    fitted = yaml.safe_load((tmp_path / 'fitted.yaml').read_text())
    estimates = fitted['conveyor_simulator']['ros__parameters']
    errors = {k: estimates[k] / v - 1.0 for k, v in hidden.items()}
    drive = data.load(str(tmp_path / 'chirp_drive.mcap'))
    assert 'x_m' not in drive.signals  # the driver's load position is r * theta: not fitted
    simulated = data.load(str(tmp_path / 'chirp_sim.mcap'))
    t_drive, v_drive, theta_drive = from_first_voltage(drive)
    t_sim, v_sim, theta_sim = from_first_voltage(simulated)
    end = min(t_drive[-1], t_sim[-1]) - 0.1
    grid = np.arange(0.0, end, 1e-3)
    v_drive, theta_drive = (np.interp(grid, t_drive, y) for y in (v_drive, theta_drive))
    v_sim, theta_sim = (np.interp(grid, t_sim, y) for y in (v_sim, theta_sim))
    lag = best_lag(v_drive, v_sim)
    if lag > 0:
        theta_sim = theta_sim[lag:] - theta_sim[lag]
        theta_drive = theta_drive[:len(theta_sim)]
    elif lag < 0:
        theta_drive = theta_drive[-lag:] - theta_drive[-lag]
        theta_sim = theta_sim[:len(theta_drive)]
    fit = fit_percent(theta_drive, theta_sim)
    print(f'parameter errors {json.dumps({k: round(v, 4) for k, v in errors.items()})}; '
          f'chirp theta fit, simulator on fitted.yaml vs drive: {fit:.1f} % (lag {lag} ms); '
          f"fit NRMSE after {result['nrmse']['after']}")
    # The drive's run replayed through the fitted model with the voltage the drive really got
    # (what `validate` does, the simulator's stepper): the model's own fidelity, >= 90 %.
    replay = subprocess.run([sys.executable, '-m', 'conveyor_ros.plant.cli', 'validate',
                             '--data', str(tmp_path / 'chirp_drive.mcap'), '--params',
                             str(tmp_path / 'fitted.yaml'), '--json'], cwd=ROOT,
                            capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=ROOT))
    assert replay.returncode == 0, replay.stderr
    theta_fit = json.loads(replay.stdout)['records'][0]['fit_percent']['theta']
    assert theta_fit >= 90.0, f'validate: theta fit {theta_fit:.1f} % < 90 %'
    # The simulator node on fitted.yaml against the drive, the same chirp played to each: two
    # live runs whose applied voltages differ by their DDS timing, which stick-slip amplifies
    # (89-98 % in the runs seen here): this floor checks that the node runs the fitted conveyor.
    assert fit >= 85.0, f'simulator vs drive: fit {fit:.1f} % < 85 %; parameter errors {errors}'
