"""Driver node, drive emulator and PID controller over real SocketCAN, with SocketCAN faults.

The host kernel has no AF_CAN, so the whole scenario (``socketcan_guest_scenario.py``) runs in
the vcan_guest QEMU guest (``tools/vcan_guest``): one boot, one scenario process that starts the
emulator, driver and PID processes on ``vcan0`` and injects bus-off, ENOBUFS, link down/up and
interface delete/re-create against the running driver. See the scenario's docstring.

In CI (``CI`` set) this test never skips: no guest is a failure. Elsewhere it skips only when the
guest (qemu, kernel) cannot be had.
"""
import os
import pathlib
import re
import subprocess
import sys
import time

import pytest
from ros_helpers import new_domain_id

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT / 'tools' / 'vcan_guest'))
from guest import guest_available, run_in_guest  # noqa: E402

pytestmark = [pytest.mark.timeout(900), pytest.mark.solo]
SCENARIO = 'test/scenarios/socketcan_guest_scenario.py'
# Both protocols side by side on vcan0, all four fault cases (see the scenario's docstring).
PLAN = ['cia402', 'vesc']
STEPS = ['settle', 'busoff', 'enobufs', 'linkdown', 'recreate', 'shutdown']
# The guest's budget follows the machine (a loaded host gives the guest's two vCPUs a fraction
# of two cores; the run slows down with it): the scenario times the guest's boot (kernel start
# to its first line, all CPU under TCG) and a fixed Python workload before anything else runs,
# and exits 124 once BUDGET_FACTOR times their sum has passed (on the guest's clock, boot
# included), never less than BUDGET_MIN (the boot alone varies, 3-8 s at the same load).
# 22 x about 8 s gives the 172 s the run had as a constant.
BUDGET_FACTOR = 22
BUDGET_MIN = 172
GUEST_CAP = 620  # s: qemu's own limit, for a guest that hangs before it could time itself
# numba's cache, built on the host for a generic CPU so that the guest (another CPU model)
# can load it instead of compiling the plant kernels under TCG (minutes)
NUMBA_ENV = {'NUMBA_CACHE_DIR': str(ROOT / '.cache' / 'vcan_guest' / 'numba'),
             'NUMBA_CPU_NAME': 'generic'}


def _no_guest(reason: str) -> None:
    if os.environ.get('CI'):
        pytest.fail(f'CI is set, so this test must run, but the vcan_guest QEMU guest cannot be '
                    f'had: {reason}', pytrace=False)
    pytest.skip(f'vcan_guest unavailable: {reason}')


def _warm_numba_cache(env: dict) -> None:
    code = ('from conveyor_ros.drive.emulation import make_plant; '
            'make_plant(None).advance(0.0, 1e-3)')
    done = subprocess.run([sys.executable, '-c', code], env=env, cwd=str(ROOT),
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f'building the numba cache failed:\n{done.stdout}{done.stderr}'


def phase_table(stdout: str, host_rows: list[tuple[str, float]]) -> str:
    """The scenario's PHASE lines (start and duration, s since the guest's kernel started)
    as a table, after the host's own rows."""
    lines = ['phase timing (s)                                                 start   took']
    lines += [f'  host: {name:<55} {"":>6} {took:6.1f}' for name, took in host_rows]
    rows = [line.split(maxsplit=3) for line in stdout.splitlines() if line.startswith('PHASE ')]
    for _, start, took, name in sorted(rows, key=lambda row: float(row[1])):
        lines.append(f'  guest: {name:<54} {float(start):6.1f} {float(took):6.1f}')
    return '\n'.join(lines)


def test_driver_emulator_pid_and_socketcan_faults_in_guest(capsys):
    ok, reason = guest_available()
    if not ok:
        _no_guest(reason)
    pythonpath = str(ROOT) + (os.pathsep + os.environ['PYTHONPATH']
                              if os.environ.get('PYTHONPATH') else '')
    env = {'ROS_DOMAIN_ID': str(new_domain_id()), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
           'PYTHONPATH': pythonpath, **NUMBA_ENV}
    started = time.monotonic()
    _warm_numba_cache({**os.environ, **env})
    warmed = time.monotonic()
    done = run_in_guest([sys.executable, SCENARIO, *PLAN, '--budget-factor', str(BUDGET_FACTOR),
                         '--budget-min', str(BUDGET_MIN)], workdir=str(ROOT), env=env,
                        timeout=GUEST_CAP)
    took = time.monotonic() - started
    budget = re.search(r'^BUDGET ([0-9.]+) s', done.stdout, re.MULTILINE)
    budget = float(budget.group(1)) if budget else None
    guest = took - (warmed - started)
    table = phase_table(done.stdout, [
        ('numba cache warmed (host)', warmed - started),
        ('guest run (qemu start to power-off)', guest),
        (f'budget ({"none" if budget is None else f"{guest / budget:.0%} of it used"})',
         budget or 0.0)])
    with capsys.disabled():
        print('\n' + table)
    output = (f'--- guest output (exit status {done.returncode}; numba cache {warmed - started:.1f}'
              f' s, total {took:.1f} s) ---\n{done.stdout}\n--- run_in_guest.sh ---\n'
              f'{done.stderr}')
    print(output)
    if done.returncode == 125:
        pytest.fail(f'the guest could not be booted or set up (exit status 125)\n{output}',
                    pytrace=False)
    if done.returncode == 124:
        pytest.fail(f'the guest run took longer than its budget ({budget} s; qemu\'s own limit '
                    f'{GUEST_CAP} s)\n{table}\n{output}', pytrace=False)
    results = [line for line in done.stdout.splitlines() if line.startswith('RESULT ')]
    failed = [line for line in results if ' ok' not in line.split(':')[0]]
    assert results, f'no RESULT line (exit status {done.returncode})\n{output}'
    assert not failed, '\n'.join(failed) + '\n' + output
    for protocol in PLAN:
        for step in STEPS:
            assert any(line.startswith(f'RESULT {protocol}.{step} ok') for line in results), \
                f'no RESULT {protocol}.{step} ok line\n{output}'
    assert done.returncode == 0, f'exit status {done.returncode}\n{output}'
