#!/usr/bin/env python3
"""``record_file`` at 1 kHz: dropped records, periods in the file against the node's cycles, and
the node's CPU with recording beside the same run without it (same machine, same run).

    .venv/bin/python benchmarks/recording.py [DURATION]                 # simulator, 60 s each
    .venv/bin/python benchmarks/recording.py --driver [PROTOCOL] [DURATION]  # vesc or cia402

``--driver``: the driver node with an emulated drive in one process on python-can's virtual bus
(test/scenarios/drive_rig.py), so the CPU is the driver's and the emulator's together; its loop
lives in wall time and skips the periods a stall costs it (``skipped_periods``), so the file
holds the periods it ran: ``cycles``.

Floor: 0 dropped records in a 60 s run at 1 kHz.
"""
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
for _folder in ('test', os.path.join('test', 'helpers'), os.path.join('test', 'scenarios')):
    sys.path.insert(0, os.path.join(ROOT, _folder))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from ros_helpers import NodeProcess, Probe, diagnostic_values, new_domain_id  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402


def cpu_seconds(pid: int) -> float:
    fields = open(f'/proc/{pid}/stat').read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def start_simulator(domain: int, record_file: str):
    sim = NodeProcess('conveyor_ros.nodes.simulator', domain,
                      params={'command_timeout': 0.0,
                              **({'record_file': record_file} if record_file else {})})
    return sim, sim.process, sim.stop


def start_driver(protocol: str, domain: int, record_file: str):
    from test_driver_node import DriverRig  # the tests' rig: driver + emulated drive
    rig = DriverRig(protocol, domain, '-p', 'command_timeout:=0.0',
                    *(['-p', f'record_file:={record_file}'] if record_file else []))
    return rig, rig.process, rig.stop


def run(duration: float, record_file: str, driver: str = '') -> dict:
    domain = new_domain_id()
    probe = Probe(domain)
    probe.record(DiagnosticArray, '/diagnostics')
    node, process, stop = (start_driver(driver, domain, record_file) if driver
                           else start_simulator(domain, record_file))
    try:
        probe.wait_for(lambda: probe.count('/diagnostics') > 0, 60, 'diagnostics', node)
        publisher = probe.publisher(Float64, '/voltage_cmd')
        start_cpu, start = cpu_seconds(process.pid), time.monotonic()
        k = 0
        while time.monotonic() - start < duration:
            publisher.publish(Float64(data=3.0 if (k // 50) % 2 else -3.0))  # 1 Hz square wave
            k += 1
            time.sleep(0.01)
        cpu = (cpu_seconds(process.pid) - start_cpu) / (time.monotonic() - start)
        last = diagnostic_values(probe.latest('/diagnostics'))
    finally:
        stop()
        probe.close()
    result = {'cpu': cpu, 'cycles': int(last['cycles']),
              'skipped': int(last.get('skipped_periods', 0)), 'faults': last.get('faults_total')}
    if record_file:
        with open(record_file, 'rb') as stream:
            summary = make_reader(stream).get_summary()
        counts = {summary.channels[c].topic: n
                  for c, n in summary.statistics.channel_message_counts.items()}
        result.update(dropped=int(last['record_dropped']),
                      states=counts.get('/joint_states', 0), size=os.path.getsize(record_file))
    return result


def main() -> None:
    args = sys.argv[1:]
    driver = ''
    if args and args[0] == '--driver':
        args.pop(0)
        driver = args.pop(0) if args and not args[0].replace('.', '').isdigit() else 'vesc'
    duration = float(args[0]) if args else 60.0
    with tempfile.TemporaryDirectory() as folder:
        plain = run(duration, '', driver)
        recorded = run(duration, os.path.join(folder, 'run.mcap'), driver)
    load = os.getloadavg()
    what = f'driver ({driver}, emulated drive in its process)' if driver else 'simulator N = 1'
    print(f'{duration:g} s at 1 kHz, {what}, load {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}:')
    for name, r in (('without recording', plain), ('with record_file', recorded)):
        loop = (f', {r["cycles"]} cycles, {r["skipped"]} periods skipped, faults {r["faults"]}'
                if driver else '')
        print(f'  {name + ":":18} CPU {r["cpu"] * 100:.1f} % of a core{loop}')
    print(f'  with record_file: {recorded["cpu"] / plain["cpu"]:.2f}x the CPU, dropped '
          f'{recorded["dropped"]} records (floor 0: '
          f'{"ok" if recorded["dropped"] == 0 else "MISSED"}), {recorded["states"]} '
          f'joint_states in the file for {recorded["cycles"]}+ cycles at the last diagnostics, '
          f'{recorded["size"] / 1e6:.1f} MB')


if __name__ == '__main__':
    main()
