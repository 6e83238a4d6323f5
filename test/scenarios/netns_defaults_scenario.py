"""The documented rig at the shipped defaults: ``drive_emulator`` and ``driver`` (with
``config/drive_cia402.yaml`` or ``config/drive_vesc.yaml``, only the bus moved to
udp_multicast) started at the same moment, as two terminals or a launch file would, 1 kHz, every
supervision limit as shipped. Both protocols at once, each on its own multicast group and in its
own namespace (a rig with two drives).

Run INSIDE a private network namespace only (``test/test_shipped_defaults.py`` and
``benchmarks/start_ups.py`` do)::

    python test/scenarios/netns_defaults_scenario.py --rounds 5 [--keep-going]

One round, per protocol: start both processes; wait for the driver's "drive enabled"; hold
``--volts`` with ``conveyorctl voltage`` (a separate process, as a user's controller is) for
``--hold`` seconds; judge from the emulated drive's own account (``drive_emulator
--report-period``: the voltage range its power stage applied in each half second, its faults),
not from the driver's: the drive applied the voltage for the whole hold, and nothing faulted;
then Ctrl-C the commander, SIGTERM both, exit status 0. Prints ``ROUND <protocol> <n> ok|fail:
...`` per round and a last ``RESULT ok|fail: cia402 5/5 vesc 5/5``; without ``--keep-going``
the first failed round ends the run.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import sys
import threading
import time

import _paths  # noqa: E402, F401  (sys.path: the repository, test/helpers)
from drive_rigs import own_stall  # noqa: E402
from scenario_children import Child, scenario_ros_env  # noqa: E402

GROUPS = {'cia402': '239.74.163.11', 'vesc': '239.74.163.12'}
REPORT_PERIOD = 0.5  # s, the emulated drive's account
ENABLE_TIMEOUT = 30.0  # s, start to "drive enabled" (imports and DDS discovery under load)
TOLERANCE = 0.005  # V: CiA 402 counts are 1 mV, a VESC duty 1e-5 of 24 V
#: a user's controller is real-time too: the commander at SCHED_FIFO below the driver's loop
COMMANDER_PRIORITY = 30
REPORT = re.compile(r'drive_emulator: report time=(?P<time>\S+) applied_min=(?P<min>\S+) '
                    r'applied_max=(?P<max>\S+) state=(?P<state>\S+) commands=\d+ '
                    r'faults=(?P<faults>\d+)')
ENABLED = '; control loop running'  # after 'drive enabled at 0 V' (0 N m on a torque drive)


def reports(child: Child) -> list[dict]:
    out = []
    for line in list(child.lines):
        match = REPORT.search(line)
        if match:
            out.append({'time': float(match['time']), 'min': float(match['min']),
                        'max': float(match['max']), 'state': match['state'],
                        'faults': int(match['faults'])})
    return out


def fault_lines(child: Child) -> list[str]:
    words = ('fault', 'faulting', 'EMCY', 'releasing the motor', 'Traceback')
    return [line.strip() for line in list(child.lines)
            if any(word in line for word in words) and 'faults=' not in line]


class Pair:
    """One protocol's emulator + driver (+ commander), started at the same moment."""

    def __init__(self, protocol: str, env: dict):
        self.protocol = protocol
        self.children: dict[str, Child] = {}
        group = GROUPS[protocol]
        python = sys.executable
        # the documented recipe (docs/drive-setup.md), with the drive's own account added
        self.children['emulator'] = Child('emulator', [
            python, '-m', 'conveyor_ros.drive.emulator_cli', '--protocol', protocol,
            '--interface', 'udp_multicast', '--channel', group,
            '--report-period', str(REPORT_PERIOD)], env)
        self.children['driver'] = Child('driver', [
            python, '-m', 'conveyor_ros.nodes.driver', '--ros-args', '--params-file',
            f'config/drive_{protocol}.yaml', '-p', 'bus.interface:=udp_multicast',
            '-p', f'bus.channel:={group}', '-r', f'__ns:=/{protocol}'], env)
        self.env = env
        self.started = time.monotonic()

    def enabled(self) -> bool:
        return any(ENABLED in line for line in list(self.children['driver'].lines))

    def hold(self, volts: float, seconds: float) -> None:
        command = [sys.executable, '-m', 'conveyor_ros.conveyorctl.cli',
                   '--ns', f'/{self.protocol}', 'voltage', f'{volts:g}', '--for', f'{seconds + 30:g}']
        if shutil.which('chrt') and os.geteuid() == 0:
            command = ['chrt', '-f', str(COMMANDER_PRIORITY)] + command
        self.children['commander'] = Child('commander', command, self.env)

    def dead(self) -> list[str]:
        return [name for name, child in self.children.items() if not child.alive()]

    def stop(self) -> str:
        """'' when every process ended as it should."""
        why = ''
        commander = self.children.get('commander')
        if commander is not None:
            rc = commander.stop(signal.SIGINT)
            if rc not in (0, 130, -signal.SIGINT):
                why = why or f'conveyorctl exit status {rc} on SIGINT'
        for name in ('driver', 'emulator'):
            rc = self.children[name].stop(signal.SIGTERM)
            if rc != 0:
                why = why or f'{name} exit status {rc} on SIGTERM (0 expected)'
        return why

    def kill(self) -> None:
        for child in self.children.values():
            child.kill()
            child.close()

    def tails(self) -> str:
        return ''.join(f'--- {self.protocol} {name} (rc={child.poll()}) ---\n{child.tail(40)}'
                       for name, child in self.children.items())


def judge_hold(pair: Pair, volts: float, seconds: float, deadline: float) -> str:
    """Wait for ``seconds`` of the drive's reports at ``volts``; '' or why not."""
    emulator = pair.children['emulator']
    needed = int(round(seconds / REPORT_PERIOD))
    while True:
        dead = pair.dead()
        if dead:
            return f'{", ".join(dead)} exited early'
        faults = fault_lines(pair.children['driver']) + fault_lines(emulator)
        if faults:
            return f'fault: {faults[0]}'
        seen = reports(emulator)
        if seen and seen[-1]['faults']:
            return f'the emulated drive counts {seen[-1]["faults"]} fault(s)'
        at = [i for i, r in enumerate(seen) if abs(r['min'] - volts) <= TOLERANCE
              and abs(r['max'] - volts) <= TOLERANCE]
        if at:
            window = seen[at[0]:at[0] + needed]
            off = [r for r in window if abs(r['min'] - volts) > TOLERANCE
                   or abs(r['max'] - volts) > TOLERANCE]
            if off:
                return (f'the emulated drive applied {off[0]["min"]:.3f}..{off[0]["max"]:.3f} V '
                        f'at {off[0]["time"] - pair.started:.1f} s, not {volts:g} V '
                        f'(state {off[0]["state"]})')
            if len(window) >= needed:
                span = window[-1]['time'] - seen[at[0] - 1]['time'] if at[0] else None
                if span is not None and span < seconds - REPORT_PERIOD:
                    return f'the reports cover {span:.1f} s, not {seconds:g} s'
                return ''
        if time.monotonic() > deadline:
            last = seen[-1] if seen else None
            return (f'the emulated drive did not apply {volts:g} V for {seconds:g} s in time '
                    f'(last report: {last})')
        time.sleep(0.1)


def run_round(env: dict, protocols: list[str], volts: float, hold: float) -> dict[str, str]:
    """One start-up of every protocol at once: protocol -> '' (ok) or why it failed."""
    pairs = {p: Pair(p, env) for p in protocols}  # the same moment, all of them
    result: dict[str, str] = {}
    try:
        deadline = time.monotonic() + ENABLE_TIMEOUT
        pending = set(protocols)
        while pending and time.monotonic() < deadline:
            for protocol in list(pending):
                pair = pairs[protocol]
                faults = fault_lines(pair.children['driver']) + fault_lines(
                    pair.children['emulator'])
                if faults:
                    result[protocol] = f'fault at start: {faults[0]}'
                    pending.discard(protocol)
                elif pair.dead():
                    result[protocol] = f'{", ".join(pair.dead())} exited during start'
                    pending.discard(protocol)
                elif pair.enabled():
                    pair.enabled_after = time.monotonic() - pair.started
                    pair.hold(volts, hold)
                    pending.discard(protocol)
            time.sleep(0.05)
        for protocol in pending:
            result[protocol] = f'the driver did not enable within {ENABLE_TIMEOUT:g} s'
        judges = {}
        for protocol in protocols:
            if protocol in result:
                continue

            def judge(protocol=protocol):
                result[protocol] = judge_hold(pairs[protocol], volts, hold,
                                              time.monotonic() + hold + 25.0)
            judges[protocol] = threading.Thread(target=judge)
            judges[protocol].start()
        for thread in judges.values():
            thread.join()
        for protocol, pair in pairs.items():
            why = pair.stop()
            if not result[protocol] and why:
                result[protocol] = why
            if result[protocol]:
                result[protocol] += '\n' + pair.tails()
            else:
                result[protocol] = ''
                print(f'  {protocol}: enabled {pair.enabled_after:.1f} s after the start',
                      flush=True)
    finally:
        for pair in pairs.values():
            pair.kill()
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--rounds', type=int, default=5)
    parser.add_argument('--protocols', nargs='+', default=['cia402', 'vesc'])
    parser.add_argument('--volts', type=float, default=2.0)
    parser.add_argument('--hold', type=float, default=10.0)
    parser.add_argument('--keep-going', action='store_true',
                        help='run every round whatever fails (benchmarks/start_ups.py)')
    parser.add_argument('--load-reruns', type=int, default=2,
                        help='per protocol: rounds run again where the driver reported its own '
                             'stall (the machine, not the product), each one reported')
    args = parser.parse_args()
    env = scenario_ros_env()
    if env is None:
        return 2
    start = time.monotonic()
    passed = {p: 0 for p in args.protocols}
    reruns = {p: args.load_reruns for p in args.protocols}
    failed: list[str] = []
    rerun: list[str] = []
    for n in range(1, args.rounds + 1):
        todo = list(args.protocols)
        while todo:
            result = run_round(env, todo, args.volts, args.hold)
            todo = []
            for protocol, why in result.items():
                first = why.splitlines()[0] if why else ''
                if why and reruns[protocol] > 0 and own_stall(first):
                    reruns[protocol] -= 1
                    rerun.append(f'{protocol} round {n}: {first}')
                    print(f'ROUND {protocol} {n} run again (the driver stalled): {why}',
                          flush=True)
                    todo.append(protocol)
                elif why:
                    failed.append(f'{protocol} round {n}: {first}')
                    print(f'ROUND {protocol} {n} fail: {why}', flush=True)
                else:
                    passed[protocol] += 1
                    print(f'ROUND {protocol} {n} ok', flush=True)
        if failed and not args.keep_going:
            break
    counts = ' '.join(f'{p} {passed[p]}/{args.rounds}' for p in args.protocols)
    if rerun:
        counts += f' ({len(rerun)} run again, the driver reporting its own stall: ' \
                  f'{"; ".join(rerun)})'
    print(f'scenario took {time.monotonic() - start:.1f} s', flush=True)
    if failed:
        print(f'RESULT fail: {counts}; ' + '; '.join(failed), flush=True)
        return 1
    print(f'RESULT ok: {counts}', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
