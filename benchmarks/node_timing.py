#!/usr/bin/env python3
"""Timing of the simulator node at 1 kHz, beside the machine's own noise measured in the same run.

For N = 1 and N = 20, the node runs for DURATION s (default 30) while this process, a second
process, commands it and listens. Printed:
- period jitter of the received voltage_applied (one per period, like joint_states)
  (p50 / p99 / max of |interval - 1 ms|);
- the node's own lateness p99 (from /diagnostics) beside that of a bare Python sleep loop run at
  the same time in another process (the machine's noise);
- simulation-minus-wall drift, as the node measures it (from /diagnostics);
- command-to-state path in the node (from /diagnostics): command received -> state published
  with it (p99, max);
- command-to-state latency from this process: a new voltage published -> first voltage_applied
  carrying it (median, p99): the node's path plus DDS both ways plus this process's own
  scheduling;
- CPU use of the node process.
Floors (issue 3): drift within two periods, lateness p99 within 1.5x the bare loop's,
command-to-state latency median under 2 ms.

    .venv/bin/python benchmarks/node_timing.py [DURATION]
"""
import os
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, 'test', 'helpers'))
sys.path.insert(0, os.path.join(ROOT, 'test', 'scenarios'))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from ros_helpers import NodeProcess, Probe, diagnostic_values, new_domain_id  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

PRIORITY = int(os.environ.get('REALTIME_PRIORITY', '50'))  # the node's realtime_priority
BARE_LOOP = '''
import time, sys, numpy as np
period, end = 1e-3, time.monotonic() + float(sys.argv[1])
deadline, late = time.monotonic(), []
while time.monotonic() < end:
    now = time.monotonic()
    if now < deadline:
        time.sleep(min(deadline - now, 0.05)); continue
    late.append(now - deadline); deadline += period
print(np.percentile(late, 99), max(late))
'''


def cpu_seconds(pid: int) -> float:
    fields = open(f'/proc/{pid}/stat').read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def run(sections: int, duration: float) -> dict:
    domain = new_domain_id()
    probe = Probe(domain)
    # one 1 kHz topic only: this process shares the 2 cores with the node and the bare loop
    applied = probe.record(Float64, '/voltage_applied', depth=200000, reliable=False)
    probe.record(DiagnosticArray, '/diagnostics')
    sim = NodeProcess('conveyor_ros.nodes.simulator', domain,
                      params={'sections': sections, 'command_timeout': 0.0,
                              'diagnostics_period': 0.5, 'realtime_priority': PRIORITY})
    probe.wait_for(lambda: len(applied) > 100, 60.0, 'voltage_applied', sim)
    publisher = probe.publisher(Float64, '/voltage_cmd')
    bare = subprocess.Popen([sys.executable, '-c', BARE_LOOP, str(duration)],
                            stdout=subprocess.PIPE, text=True)
    cpu0, wall0 = cpu_seconds(sim.process.pid), time.monotonic()
    latencies = []
    value = 0.0
    while time.monotonic() - wall0 < duration:
        value = 1.0 if value != 1.0 else -1.0
        mark = len(applied)
        sent = time.monotonic()
        publisher.publish(Float64(data=value))
        while time.monotonic() - sent < 0.05:
            with probe.lock:
                hit = next((t for t, m in applied[mark:] if m.data == value), None)
            if hit is not None:
                latencies.append(hit - sent)
                break
            time.sleep(0.0002)
        time.sleep(0.05)
    cpu = (cpu_seconds(sim.process.pid) - cpu0) / (time.monotonic() - wall0)
    bare_p99, bare_max = map(float, bare.communicate()[0].split())
    diag = diagnostic_values(probe.latest('/diagnostics'))
    sim.stop()
    with probe.lock:
        arrivals = np.array([t for t, _ in applied if t >= wall0])
    probe.close()
    jitter = np.abs(np.diff(arrivals) - 1e-3)
    return dict(sections=sections, jitter=np.percentile(jitter, [50, 99]).tolist() + [jitter.max()],
                lateness_p99=float(diag['lateness_p99']), bare_p99=bare_p99, bare_max=bare_max,
                lateness_max=float(diag['lateness_max']),
                drift=(float(diag['drift_min']), float(diag['drift_max'])), latency=(np.median(latencies),
                                                           np.percentile(latencies, 99)),
                path=(float(diag['command_to_state_p99']), float(diag['command_to_state_max'])),
                scheduling=diag['scheduling'],
                cpu=cpu, overruns=int(diag['overruns']), samples=len(arrivals))


def main() -> int:
    duration = float(sys.argv[1]) if len(sys.argv) > 1 else 30.0
    ok = True
    for sections in [int(n) for n in os.environ.get("SECTIONS", "1,20").split(",")]:
        r = run(sections, duration)
        period = 1e-3
        drift_ok = max(abs(r['drift'][0]), abs(r['drift'][1])) <= 2 * period
        late_ok = r['lateness_p99'] <= 1.5 * r['bare_p99']
        latency_ok = r['latency'][0] < 2e-3
        ok &= drift_ok and late_ok and latency_ok
        ms = 1e3
        print(f'N = {sections}: {r["samples"]} states in {duration:g} s, loop {r["scheduling"]}')
        print(f'  period jitter p50 / p99 / max: {r["jitter"][0] * ms:.3f} / {r["jitter"][1] * ms:.3f} '
              f'/ {r["jitter"][2] * ms:.3f} ms (at the receiver)')
        print(f'  lateness p99: node {r["lateness_p99"] * ms:.3f} ms, bare sleep loop '
              f'{r["bare_p99"] * ms:.3f} ms -> {"ok" if late_ok else "MISSED"} (<= 1.5x); '
              f'overruns {r["overruns"]}; max: node {r["lateness_max"] * ms:.3f} ms, bare loop '
              f'{r["bare_max"] * ms:.3f} ms')
        print(f'  sim - wall drift: {r["drift"][0] * ms:+.3f} .. {r["drift"][1] * ms:+.3f} ms -> '
              f'{"ok" if drift_ok else "MISSED"} (within 2 periods, measured in the node)')
        print(f'  command -> state latency from this process: median {r["latency"][0] * ms:.3f} '
              f'ms, p99 {r["latency"][1] * ms:.3f} ms -> {"ok" if latency_ok else "MISSED"} '
              f'(median < 2 ms); in the node: p99 {r["path"][0] * ms:.3f} ms, max '
              f'{r["path"][1] * ms:.3f} ms')
        print(f'  node CPU: {r["cpu"] * 100:.0f} % of one core')
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
