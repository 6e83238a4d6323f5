"""Start-ups of the documented rig at the shipped defaults: `drive_emulator` and `driver` started
at the same moment (test/scenarios/netns_defaults_scenario.py), N rounds per protocol, each
enabling and holding 2 V for 10 s as the emulated drive saw it. Prints how many rounds held,
with the reason of each that did not.

    PYTHONPATH=. .venv/bin/python benchmarks/start_ups.py [ROUNDS=20] [cia402 vesc]

Runs in a private network namespace (`unshare -n`, root), its own ROS domain, loopback only.
"""
from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCENARIO = ROOT / 'test' / 'scenarios' / 'netns_defaults_scenario.py'


def main() -> int:
    rounds = int(sys.argv[1]) if len(sys.argv) > 1 else 20
    protocols = sys.argv[2:] or ['cia402', 'vesc']
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_DOMAIN_ID=os.environ.get('ROS_DOMAIN_ID', '91'), PYTHONPATH=str(ROOT))
    env.pop('ROS_LOCALHOST_ONLY', None)
    summary = []
    for protocol in protocols:
        shell = ('ip link set lo up && ip route add 224.0.0.0/4 dev lo && '
                 f'exec "{sys.executable}" "{SCENARIO}" --rounds {rounds} --protocols '
                 f'{protocol} --keep-going --load-reruns 0')
        start = time.monotonic()
        run = subprocess.run(['unshare', '-n', 'sh', '-c', shell], env=env, cwd=ROOT,
                             capture_output=True, text=True, timeout=60 + 40 * rounds)
        took = time.monotonic() - start
        lines = run.stdout.splitlines()
        failures = [line for line in lines if line.startswith('ROUND') and ' fail' in line]
        result = [line for line in lines if line.startswith('RESULT')]
        passed = sum(1 for line in lines if line.startswith('ROUND') and line.endswith(' ok'))
        summary.append(f'{protocol}: {passed}/{rounds} start-ups held 2 V for 10 s ({took:.0f} s)')
        for line in failures:
            print(f'  {line}')
        if not result:
            print(run.stdout[-3000:], run.stderr[-3000:], sep='\n')
    load = os.getloadavg()[0]
    print(f'load average {load:.1f}')
    for line in summary:
        print(line)
    return 0


if __name__ == '__main__':
    sys.exit(main())
