#!/usr/bin/env python3
"""PID vs state feedback on the nonlinear plant: one table, one figure.

0.5 m step of the load from rest, N = 1, 24 V, 1 kHz. The state feedback is the default
``conveyor-model design --model linear`` (designed on the nominal N = 1 model; the N = 5 case
designed on N = 5); the PID is the example node's defaults (kp 2, ki 1, kd 0 at 100 Hz).
Cases and targets for the state feedback:

- nominal: within 1 cm in <= 1.5 s, overshoot <= 2 cm, error <= 1 mm after 5 s, |V| <= 24 V
- spring_k and coulomb_per_kg each +-30 % off the design model (four corners): within 1 cm
  in <= 3 s
- N = 5 designed on N = 5: within 1 cm in <= 2 s
- measurement_delay 2 ms and encoder_resolution 4096: within 1 cm in <= 2 s

Offline (the same simulated conveyor the simulator node runs, stepped here); ``--node`` also
runs the nominal case through the simulator and controller nodes in real time (own
ROS_DOMAIN_ID, LOCALHOST discovery) to show the node matches the offline result.

    .venv/bin/python benchmarks/controllers.py [--node] [--plot docs/controllers.png]
"""
import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from conveyor_ros.control import design as dz  # noqa: E402
from conveyor_ros.control.law import PidLaw, write_params_file  # noqa: E402
from conveyor_ros.plant.backend import SensorModel  # noqa: E402
from conveyor_ros.plant.parameters import PlantParameters  # noqa: E402

SETPOINT = 0.5
RATE = 1000.0
DURATION = 10.0
NOMINAL = PlantParameters()
TARGET = {'nominal': 1.5, 'N = 5': 2.0, 'delay 2 ms, 4096 counts': 2.0}  # s; corners 3 s


def cases():
    yield 'nominal', NOMINAL, NOMINAL, SensorModel()
    for k in (0.7, 1.3):
        for c in (0.7, 1.3):
            yield (f'k {k - 1:+.0%}, Fc {c - 1:+.0%}', NOMINAL,
                   NOMINAL.replace(spring_k=NOMINAL.spring_k * k,
                                   coulomb_per_kg=NOMINAL.coulomb_per_kg * c), SensorModel())
    five = NOMINAL.replace(sections=5)
    yield 'N = 5', five, five, SensorModel()
    yield ('delay 2 ms, 4096 counts', NOMINAL, NOMINAL,
           SensorModel(encoder_resolution=4096, measurement_delay=0.002))


def offline():
    designs, rows, figure_cases = {}, [], []
    for name, design_params, plant_params, sensors in cases():
        if design_params.sections not in designs:
            designs[design_params.sections] = dz.design(design_params, dz.DesignOptions())
        d = designs[design_params.sections]
        sf = dz.run_on_plant(dz.state_feedback_controller(d.law(), SETPOINT), plant_params, RATE,
                             DURATION, sensors, setpoint=SETPOINT)
        pid = dz.run_on_plant(dz.pid_controller(PidLaw(2.0, 1.0, 0.0, 24.0, 0.02), SETPOINT, RATE),
                              plant_params, RATE, DURATION, sensors, setpoint=SETPOINT)
        rows.append((name, dz.metrics(pid), dz.metrics(sf)))
        figure_cases.append((name, [('PID (defaults)', pid.time, pid.load_position, pid.voltage,
                                     'C1', '-'),
                                    ('state feedback', sf.time, sf.load_position, sf.voltage,
                                     'C0', '-')]))
    return rows, figure_cases, designs[1]


def verdict(name, m):
    limit = TARGET.get(name, 3.0)
    ok = m['settling_time'] <= limit and m['peak_voltage'] <= 24.0 + 1e-9
    if name == 'nominal':
        ok = ok and m['overshoot'] <= 0.02 and m['final_error'] <= 1e-3
    return f'{"met" if ok else "MISSED"} (<= {limit:g} s)'


def fmt(m):
    return (f'{m["settling_time"]:6.2f} s {m["overshoot"] * 100:5.2f} cm '
            f'{m["final_error"] * 1e3:6.2f} mm {m["peak_voltage"]:5.1f} V')


def print_table(rows):
    head = 'settle  overshoot  error>5s  peak V'
    print(f'{"case":<26}{"PID: " + head:<44}{"state feedback: " + head:<52}target')
    for name, pid, sf in rows:
        print(f'{name:<26}{fmt(pid):<44}{fmt(sf):<52}{verdict(name, sf)}')


def through_nodes(design):
    """The nominal case with the simulator and state_feedback_controller nodes in real time.
    The response is the simulator's own record of every period (``record_file``): a
    subscriber here would drop samples on a loaded machine and squeeze the time axis. Returns
    it and the simulator's timing (its last diagnostics)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Float64

    from conveyor_ros.twin import data
    domain = 1 + os.getpid() % 100
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_DOMAIN_ID=str(domain),
               PYTHONPATH=ROOT + os.pathsep + os.environ.get('PYTHONPATH', ''))
    env.pop('ROS_LOCALHOST_ONLY', None)
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    folder = tempfile.mkdtemp()
    path = os.path.join(folder, 'controller.yaml')
    record = os.path.join(folder, 'run.mcap')
    write_params_file(path, design.settings.replace(setpoint=SETPOINT), ['benchmark'])
    context = rclpy.context.Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node('benchmark', context=context)
    seen = {'count': 0, 'moved_at': None}

    def on_applied(message):
        seen['count'] += 1
        if message.data != 0.0 and seen['moved_at'] is None:
            seen['moved_at'] = time.monotonic()
    node.create_subscription(Float64, '/voltage_applied', on_applied, 10)
    timing = {}  # the simulator's own timing (diagnostics): how late its loop ran

    def on_diagnostics(message):
        for status in message.status:
            values = {v.key: v.value for v in status.values}
            if 'lateness_max' in values:
                timing.update({k: values[k] for k in ('lateness_max', 'overruns',
                                                      'command_to_state_max')})
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diagnostics, 10)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    sim = subprocess.Popen([sys.executable, '-m', 'conveyor_ros.nodes.simulator', '--ros-args',
                            '-p', 'command_timeout:=0.0', '-p', f'record_file:={record}'],
                           env=env, cwd=ROOT, stdout=subprocess.DEVNULL,
                           stderr=subprocess.STDOUT)
    controller = None
    try:
        deadline = time.monotonic() + 30.0
        while seen['count'] < 100 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        controller = subprocess.Popen([sys.executable, '-m',
                                       'conveyor_ros.nodes.state_feedback_controller',
                                       '--ros-args', '--params-file', path], env=env, cwd=ROOT,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        # from the controller's first non-zero voltage on for DURATION s (and a margin)
        while (seen['moved_at'] is None or time.monotonic() - seen['moved_at'] < DURATION + 1.0) \
                and time.monotonic() < deadline + 60.0:
            executor.spin_once(timeout_sec=0.05)
    finally:
        for process in (controller, sim):
            if process is not None:
                process.send_signal(2)
                process.wait(10)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    run = data.load(record)
    volts = list(run.voltage)
    start = max(0, first_move(volts) - 1)
    n = min(len(volts) - start, int(DURATION * RATE))
    x = np.asarray(run.signals['x_m'][start:start + n])
    u = np.asarray(run.voltage[start:start + n])
    return (dz.Response(np.asarray(run.time[start:start + n]) - run.time[start], x, u, SETPOINT),
            timing)


def first_move(volts):
    return next((i for i, v in enumerate(volts) if v != 0.0), len(volts))


def main():
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--node', action='store_true', help='also through the nodes, real time')
    parser.add_argument('--plot', default=os.path.join(ROOT, 'out', 'controllers.png'))
    args = parser.parse_args()
    started = time.perf_counter()
    rows, figure_cases, nominal_design = offline()
    print(f'offline, {DURATION:g} s each ({time.perf_counter() - started:.1f} s wall):')
    print_table(rows)
    if args.node:
        response, timing = through_nodes(nominal_design)
        m = dz.metrics(response)
        print(f'{"nominal, through the nodes":<26}{"":<44}{fmt(m):<52}{verdict("nominal", m)}')
        # a simulator loop late by more than the design's delay margin (about 18 ms) runs the
        # missed periods back to back on the last command: the controller cannot act meanwhile
        print(f'  simulator loop: lateness max {float(timing.get("lateness_max", "nan")) * 1e3:.0f}'
              f' ms, overruns {timing.get("overruns", "?")}, command to state max '
              f'{float(timing.get("command_to_state_max", "nan")) * 1e3:.0f} ms; load '
              f'{os.getloadavg()[0]:.1f}')
        figure_cases.insert(1, ('nominal, through the nodes (real time)', [
            ('state feedback', response.time, response.load_position, response.voltage, 'C0',
             '-'),
            ('offline', figure_cases[0][1][1][1], figure_cases[0][1][1][2],
             figure_cases[0][1][1][3], 'k', ':')]))
    from conveyor_ros.plant.plotting import save, step_responses_figure
    os.makedirs(os.path.dirname(os.path.abspath(args.plot)), exist_ok=True)
    save(step_responses_figure(figure_cases, SETPOINT, title=f'{SETPOINT:g} m step, 24 V, '
                               f'1 kHz: PID vs state feedback (linear-model LQR)'), args.plot)
    print(f'wrote {args.plot}')


if __name__ == '__main__':
    main()
