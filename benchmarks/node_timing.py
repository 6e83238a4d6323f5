#!/usr/bin/env python3
"""Timing of the simulator node at 1 kHz, beside the machine's own noise measured in the same run.

For N = 1 and N = 20, the node runs for DURATION s (default 30) while this process, a second
process, commands it and listens. Printed:
- period jitter of the received voltage_applied (one per period, like joint_states)
  (p50 / p99 / max of |interval - 1 ms|);
- the node's own lateness p99 (from /diagnostics) beside that of a bare Python sleep loop run at
  the same time in another process (the machine's noise); both as the diagnostics compute it,
  p99 of the last 2000 periods, and of those the median over the run (one stall of this shared
  machine would otherwise decide a single window's figure);
- simulation-minus-wall drift, as the node measures it (from /diagnostics);
- command-to-state path in the node (from /diagnostics): command received -> state published
  with it (p99, max);
- command-to-state latency from this process: a new voltage published -> first voltage_applied
  carrying it (median, p99): the node's path plus DDS both ways plus this process's own
  scheduling;
- CPU use of the node process.
Floors: drift within two periods, lateness p99 within 1.5x the bare loop's,
command-to-state latency median under 2 ms. The bare loop runs at the node's SCHED_FIFO priority
when the machine grants it (as the node's loop does), else with normal scheduling (printed).

Then as fast as possible: N = 1, ``real_time_factor: 0``, ``publish_clock: true``,
normal scheduling (a loop that never sleeps must not hold a core at SCHED_FIFO): the simulated
seconds the node advances per wall second, with nobody subscribed to its state topics and with
a /clock listener (as a use_sim_time node is), beside the plant stepper alone (one
``advance_steps`` per period, as the node calls it) in the same run. Target: >= 50x.

    .venv/bin/python benchmarks/node_timing.py [DURATION]
    SECTIONS=1 AFAP=0 ...   (the 1 kHz part for N = 1 only; AFAP=only: the AFAP part only)
"""
import os
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, 'test', 'helpers'))
sys.path.insert(0, os.path.join(ROOT, 'test', 'scenarios'))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from ros_helpers import NodeProcess, Probe, diagnostic_values, new_domain_id  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from conveyor_ros.plant.parameters import PlantParameters  # noqa: E402
from conveyor_ros.plant.simulation import DEFAULT_STEP, Plant  # noqa: E402

PRIORITY = int(os.environ.get('REALTIME_PRIORITY', '50'))  # the node's realtime_priority
BARE_LOOP = '''
import os, time, sys, numpy as np
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(sys.argv[2])))
    scheduling = 'SCHED_FIFO_' + sys.argv[2]
except (PermissionError, OSError, ValueError):
    scheduling = 'normal'
period, end = 1e-3, time.monotonic() + float(sys.argv[1])
deadline, late = time.monotonic(), []
while time.monotonic() < end:
    now = time.monotonic()
    if now < deadline:
        time.sleep(min(deadline - now, 0.05)); continue
    late.append(now - deadline); deadline += period
# as the node's diagnostics see it: p99 of the last 2000 periods, every 500 (their median)
windows = [np.percentile(late[i - 2000:i], 99) for i in range(2000, len(late) + 1, 500)]
print(np.median(windows), max(late), scheduling)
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
    bare = subprocess.Popen([sys.executable, '-c', BARE_LOOP, str(duration), str(PRIORITY)],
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
    bare_p99, bare_max, bare_scheduling = bare.communicate()[0].split()
    bare_p99, bare_max = float(bare_p99), float(bare_max)
    diag = diagnostic_values(probe.latest('/diagnostics'))
    with probe.lock:  # the node's lateness p99 (last 2000 periods) in each diagnostics of the run
        windows = [float(diagnostic_values(m)['lateness_p99'])
                   for t, m in probe.messages['/diagnostics'] if t >= wall0 + 2.0]
    sim.stop()
    with probe.lock:
        arrivals = np.array([t for t, _ in applied if t >= wall0])
    probe.close()
    jitter = np.abs(np.diff(arrivals) - 1e-3)
    return dict(sections=sections, jitter=np.percentile(jitter, [50, 99]).tolist() + [jitter.max()],
                lateness_p99=float(np.median(windows)), bare_p99=bare_p99, bare_max=bare_max,
                bare_scheduling=bare_scheduling.replace('_', ' '),
                lateness_max=float(diag['lateness_max']),
                drift=(float(diag['drift_min']), float(diag['drift_max'])), latency=(np.median(latencies),
                                                           np.percentile(latencies, 99)),
                path=(float(diag['command_to_state_p99']), float(diag['command_to_state_max'])),
                scheduling=diag['scheduling'],
                cpu=cpu, overruns=int(diag['overruns']), samples=len(arrivals))


def plant_alone(seconds: float) -> tuple[float, float]:
    """Simulated s per wall s and per CPU s of the N = 1 plant stepped one 1 ms period per call
    at 0 V (the node's default step, and its voltage without a command)."""
    plant = Plant(PlantParameters(sections=1), 'nonlinear', DEFAULT_STEP)
    steps, start, cpu = 0, time.perf_counter(), time.thread_time()
    while time.perf_counter() - start < seconds:
        for _ in range(1000):
            plant.advance_steps(0.0)
        steps += 1000
    return (steps * DEFAULT_STEP / (time.perf_counter() - start),
            steps * DEFAULT_STEP / (time.thread_time() - cpu))


def afap(duration: float, clock_listener: bool) -> tuple[float, float, float]:
    """Simulated s per wall s, per CPU s of the node process, and the node's CPU share of one
    core, as fast as possible (on a loaded machine the node gets less than a core: the rate per
    CPU s is what it would do on a core of its own)."""
    domain = new_domain_id()
    probe = Probe(domain)
    probe.record(DiagnosticArray, '/diagnostics')
    clocks = [0]
    if clock_listener:  # counts only: a 50 kHz /clock must not make this process the bottleneck
        probe.node.create_subscription(
            Clock, '/clock', lambda _: clocks.__setitem__(0, clocks[0] + 1),
            QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
    sim = NodeProcess('conveyor_ros.nodes.simulator', domain,
                      params={'sections': 1, 'real_time_factor': 0.0, 'publish_clock': True,
                              'command_timeout': 0.0, 'diagnostics_period': 0.5,
                              'realtime_priority': 0})
    probe.wait_for(lambda: probe.count('/diagnostics') >= 3, 60.0, 'diagnostics', sim)
    if clock_listener:
        probe.wait_for(lambda: clocks[0] > 0, 30.0, '/clock', sim)

    def sample():  # (arrival s, plant cycles) of the latest diagnostics
        with probe.lock:
            arrival, message = probe.messages['/diagnostics'][-1]
        return arrival, int(diagnostic_values(message)['cycles'])
    time.sleep(1.0)  # past the start-up
    (t0, c0), cpu0 = sample(), cpu_seconds(sim.process.pid)
    wall0 = time.monotonic()
    time.sleep(duration)
    (t1, c1), cpu1 = sample(), cpu_seconds(sim.process.pid)
    wall = time.monotonic() - wall0
    sim.stop()
    probe.close()
    simulated = (c1 - c0) * 1e-3
    return simulated / (t1 - t0), simulated / (cpu1 - cpu0), (cpu1 - cpu0) / wall


def main() -> int:
    duration = float(sys.argv[1]) if len(sys.argv) > 1 else 30.0
    ok = True
    mode = os.environ.get('AFAP', '1')
    sections_list = [] if mode == 'only' else os.environ.get("SECTIONS", "1,20").split(",")
    for sections in [int(n) for n in sections_list]:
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
              f'({r["bare_scheduling"]}) '
              f'{r["bare_p99"] * ms:.3f} ms -> {"ok" if late_ok else "MISSED"} (<= 1.5x; '
              f'{"at or below" if r["lateness_p99"] <= r["bare_p99"] else "ABOVE"} it); '
              f'overruns {r["overruns"]}; max: node {r["lateness_max"] * ms:.3f} ms, bare loop '
              f'{r["bare_max"] * ms:.3f} ms')
        print(f'  sim - wall drift: {r["drift"][0] * ms:+.3f} .. {r["drift"][1] * ms:+.3f} ms -> '
              f'{"ok" if drift_ok else "MISSED"} (within 2 periods, measured in the node)')
        print(f'  command -> state latency from this process: median {r["latency"][0] * ms:.3f} '
              f'ms, p99 {r["latency"][1] * ms:.3f} ms -> {"ok" if latency_ok else "MISSED"} '
              f'(median < 2 ms); in the node: p99 {r["path"][0] * ms:.3f} ms, max '
              f'{r["path"][1] * ms:.3f} ms')
        print(f'  node CPU: {r["cpu"] * 100:.0f} % of one core')
    if mode != '0':
        seconds = min(duration, 10.0)
        before = plant_alone(3.0)
        quiet = afap(seconds, clock_listener=False)
        listened = afap(seconds, clock_listener=True)
        after = plant_alone(3.0)
        alone = (max(before[0], after[0]), max(before[1], after[1]))  # the better of the two
        afap_ok = quiet[0] >= 50.0
        ok &= afap_ok
        print(f'as fast as possible, N = 1, publish_clock (normal scheduling, {seconds:g} s each; '
              f'simulated s per wall s, per CPU s of the node):')
        for label, (wall, cpu, share) in (('no state subscriber', quiet),
                                          ('a /clock listener', listened)):
            print(f'  node, {label}: {wall:.1f}x wall, {cpu:.1f}x CPU ({share * 100:.0f} % of '
                  f'a core)' + (f' -> {"ok" if afap_ok else "MISSED"} (>= 50x wall)'
                                if wall is quiet[0] else ''))
        print(f'  plant stepper alone (this process, same run): {alone[0]:.1f}x wall, '
              f'{alone[1]:.1f}x CPU')
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
