#!/usr/bin/env python3
"""Where the driver node's CPU goes: test/scenarios/drive_rig.py (driver node + emulated drive
in this one process) per thread, and the control loop's own time split.

    PYTHONPATH=. python benchmarks/rig_threads.py [SECONDS] [PROTOCOL] [ros args ...]
    e.g. PYTHONPATH=. python benchmarks/rig_threads.py 8 cia402 -p rate_hz:=1000.0

Printed once the loop has run 1 s, over SECONDS (default 8): each thread's CPU (utime + stime
from /proc/self/task/<tid>/stat) in % of a core and in microseconds per control cycle (per
cycle, so a loaded machine that runs fewer cycles still compares), and for the loop thread the
CPU (``time.thread_time``) spent in ``cycle()``, in ``publish_state()`` (rclpy messages and
publish) and in the backend's calls (the drive layer: write, update, read, applied_voltage,
fault). The loop thread's CPU outside ``cycle()`` is its pacing: the sleep and the spin before
each deadline. Environment: ``SPIN_MARGIN=0`` runs the loop without that spin (sleep only),
``SPIN_QUANTILE=q`` with the margin following another quantile of the oversleep,
``YAPPI=1`` adds a yappi profile (CPU clock, every thread; yappi is not a requirement: pip
install it to use this) of the 40 functions with the most time in each thread. The wrappers
measure from outside: nothing in the node or the drive layer is changed.

Also printed: the loop's lateness (deadline to the start of ``cycle()``, median and p99 over the
SECONDS, with its spin margin at the end) beside a bare Python sleep loop run in a helper
process over the same seconds (node_timing.py's, at SCHED_FIFO 50 where granted): the floor is
the loop's p99 within 1.5x the bare SCHED_FIFO loop's.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, 'test', 'scenarios'))
sys.path.insert(0, os.path.join(ROOT, 'test', 'helpers'))

SECONDS = float(sys.argv[1]) if len(sys.argv) > 1 else 8.0
PROTOCOL = sys.argv[2] if len(sys.argv) > 2 else 'cia402'
ROS_ARGS = sys.argv[3:]
LOOP_THREAD = 'conveyor-loop'


def main() -> None:
    yappi = None
    if os.environ.get('YAPPI') == '1':
        import yappi
        yappi.set_clock_type('cpu')
        yappi.start(builtins=True, profile_threads=True)
    from conveyor_ros.drive import backend as drive_backend
    from conveyor_ros.nodes import node_core
    if os.environ.get('SPIN_MARGIN') is not None:
        node_core.SPIN_MARGIN = float(os.environ['SPIN_MARGIN'])
    if os.environ.get('SPIN_QUANTILE') is not None:
        node_core.SPIN_QUANTILE = float(os.environ['SPIN_QUANTILE'])
    import drive_rig
    from node_timing import BARE_LOOP
    spent = {'cycle': 0.0, 'publish_state': 0.0, 'backend': 0.0}
    cycles = [0]
    cores = []  # the node's ConveyorNodeCore, for its lateness and spin margin
    core_init = node_core.ConveyorNodeCore.__init__

    def keep_core(self, *args, **kwargs):
        core_init(self, *args, **kwargs)
        cores.append(self)
    node_core.ConveyorNodeCore.__init__ = keep_core
    lateness = []

    def timed(function, key, count=False, loop_only=False):
        def wrapper(*args, **kwargs):
            if loop_only and threading.current_thread().name != LOOP_THREAD:
                return function(*args, **kwargs)
            start = time.thread_time()
            try:
                return function(*args, **kwargs)
            finally:
                spent[key] += time.thread_time() - start
                if count:
                    cycles[0] += 1
        return wrapper
    core = node_core.ConveyorNodeCore
    core.cycle = timed(core.cycle, 'cycle', count=True)
    core.publish_state = timed(core.publish_state, 'publish_state')
    for name in ('write', 'update', 'read', 'applied_voltage', 'fault'):
        method = getattr(drive_backend.CanDriveBackend, name)
        setattr(drive_backend.CanDriveBackend, name, timed(method, 'backend', loop_only=True))

    def measure():
        while not any(t.name == LOOP_THREAD for t in threading.enumerate()):
            time.sleep(0.1)
        time.sleep(1.0)
        if yappi is not None:
            yappi.clear_stats()
        names = {t.native_id: t.name for t in threading.enumerate()}
        bare = subprocess.Popen([sys.executable, '-c', BARE_LOOP, str(SECONDS), '50'],
                                stdout=subprocess.PIPE, text=True)
        window = cores[0]._lateness
        seen = cycles[0]  # cycles counted so far: the deque's newer entries are the window's
        c0, s0, n0, w0 = drive_rig.task_cpu(), dict(spent), cycles[0], time.monotonic()
        while time.monotonic() - w0 < SECONDS:  # the loop's lateness deque holds 2000 cycles
            time.sleep(0.5)
            fresh = list(window)[-min(len(window), cycles[0] - seen):] if cycles[0] > seen else []
            seen = cycles[0]
            lateness.extend(fresh)
        c1, s1, n1, wall = drive_rig.task_cpu(), dict(spent), cycles[0], time.monotonic() - w0
        if yappi is not None:
            yappi.stop()
        n = max(1, n1 - n0)
        lines = [f'{PROTOCOL} rig {" ".join(ROS_ARGS)}: {n / wall:.0f} cycles/s over {wall:.1f} s, '
                 f'load average {open("/proc/loadavg").read().split()[0]}',
                 f'{"thread":28} {"% core":>7} {"us/cycle":>9}']
        total = 0.0
        for tid in sorted(c1, key=lambda t: c0.get(t, 0.0) - c1[t]):
            used = c1[tid] - c0.get(tid, 0.0)
            total += used
            if used > 0:
                lines.append(f'{names.get(tid, f"tid {tid}"):28} {used / wall * 100:7.1f} '
                             f'{used / n * 1e6:9.1f}')
        lines.append(f'{"all":28} {total / wall * 100:7.1f} {total / n * 1e6:9.1f}')
        lines.append('loop thread, us CPU per cycle: ' + ', '.join(
            f'{key} {(s1[key] - s0[key]) / n * 1e6:.1f}' for key in spent))
        late = np.array(lateness) * 1e3
        bare_p99, _bare_max, how = bare.communicate()[0].split()
        p99 = np.percentile(late, 99)
        lines.append(f'loop lateness ms: median {np.median(late):.3f}, p99 {p99:.3f} over '
                     f'{len(late)} cycles; spin margin {cores[0]._spin_margin * 1e6:.0f} us '
                     f'(quantile {node_core.SPIN_QUANTILE:g}); bare sleep loop p99 '
                     f'{float(bare_p99) * 1e3:.3f} ms ({how.replace("_", " ")}); loop p99 / '
                     f'bare loop p99 {p99 / 1e3 / float(bare_p99):.2f}x')
        print('\n'.join(lines), flush=True)
        if yappi is not None:
            for thread in yappi.get_thread_stats():
                print(f'\n=== yappi: thread {thread.name} (id {thread.id}), '
                      f'{thread.ttot:.3f} s', flush=True)
                stats = yappi.get_func_stats(filter={'ctx_id': thread.id})
                stats.sort('ttot')
                for s in list(stats)[:40]:
                    where = s.module.split('site-packages/')[-1].split(ROOT + '/')[-1]
                    print(f'  ttot {s.ttot:7.3f} tsub {s.tsub:7.3f} n {s.ncall:8d}  '
                          f'{where}:{s.lineno} {s.name}', flush=True)
        os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=measure, daemon=True, name='rig-threads').start()
    sys.argv = ['drive_rig.py', PROTOCOL, f'rig-threads-{os.getpid()}'] + ROS_ARGS
    drive_rig.main()  # its fault-injection commands come on stdin: run it with < /dev/null


if __name__ == '__main__':
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    if 'ROS_DOMAIN_ID' not in os.environ:
        from ros_helpers import new_domain_id
        os.environ['ROS_DOMAIN_ID'] = str(new_domain_id())
    main()
