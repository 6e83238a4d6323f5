#!/usr/bin/env python3
"""``record_file`` at 1 kHz: dropped records, periods in the file against the node's cycles, and
the node's CPU with recording beside the same run without it (same machine, same run).

    .venv/bin/python benchmarks/recording.py [DURATION]      # default 60 s each

Floor (issue 10): 0 dropped records in a 60 s run at 1 kHz.
"""
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, 'test', 'helpers'))
sys.path.insert(0, os.path.join(ROOT, 'test', 'scenarios'))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from ros_helpers import NodeProcess, Probe, diagnostic_values, new_domain_id  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402


def cpu_seconds(pid: int) -> float:
    fields = open(f'/proc/{pid}/stat').read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def run(duration: float, record_file: str) -> dict:
    domain = new_domain_id()
    probe = Probe(domain)
    probe.record(DiagnosticArray, '/diagnostics')
    sim = NodeProcess('conveyor_ros.nodes.simulator', domain,
                      params={'command_timeout': 0.0,
                              **({'record_file': record_file} if record_file else {})})
    try:
        probe.wait_for(lambda: probe.count('/diagnostics') > 0, 60, 'diagnostics', sim)
        publisher = probe.publisher(Float64, '/voltage_cmd')
        start_cpu, start = cpu_seconds(sim.process.pid), time.monotonic()
        k = 0
        while time.monotonic() - start < duration:
            publisher.publish(Float64(data=3.0 if (k // 50) % 2 else -3.0))  # 1 Hz square wave
            k += 1
            time.sleep(0.01)
        cpu = (cpu_seconds(sim.process.pid) - start_cpu) / (time.monotonic() - start)
        last = diagnostic_values(probe.latest('/diagnostics'))
    finally:
        sim.stop()
        probe.close()
    result = {'cpu': cpu, 'cycles': int(last['cycles'])}
    if record_file:
        with open(record_file, 'rb') as stream:
            summary = make_reader(stream).get_summary()
        counts = {summary.channels[c].topic: n
                  for c, n in summary.statistics.channel_message_counts.items()}
        result.update(dropped=int(last['record_dropped']),
                      states=counts.get('/joint_states', 0), size=os.path.getsize(record_file))
    return result


def main() -> None:
    duration = float(sys.argv[1]) if len(sys.argv) > 1 else 60.0
    with tempfile.TemporaryDirectory() as folder:
        plain = run(duration, '')
        recorded = run(duration, os.path.join(folder, 'run.mcap'))
    print(f'{duration:g} s at 1 kHz, simulator N = 1:')
    print(f'  without recording: CPU {plain["cpu"] * 100:.1f} % of a core')
    print(f'  with record_file:  CPU {recorded["cpu"] * 100:.1f} % of a core '
          f'({recorded["cpu"] / plain["cpu"]:.2f}x), dropped {recorded["dropped"]} records '
          f'(floor 0: {"ok" if recorded["dropped"] == 0 else "MISSED"}), '
          f'{recorded["states"]} joint_states in the file for {recorded["cycles"]}+ cycles at '
          f'the last diagnostics, {recorded["size"] / 1e6:.1f} MB')


if __name__ == '__main__':
    main()
