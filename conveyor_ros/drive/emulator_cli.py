"""``drive_emulator``: an emulated CiA 402 drive or VESC on a CAN bus, driving the plant in real
time. No ROS: for hardware-in-the-loop rehearsals against the driver node, or against
`CanDriveBackend` directly.

    drive_emulator --protocol cia402 --interface socketcan --channel vcan0 --node-id 1 \\
        --rate-hz 1000 --params-file config/conveyor.yaml

SIGINT / SIGTERM stop it cleanly (the drive falls silent, as a powered-off drive does).

A drive is real-time hardware; this is a process. So its threads (the plant's steps, the bus
receive thread that answers SYNC and commands, the heartbeat) run at SCHED_FIFO
``--realtime-priority`` (default 60, above the driver's control loop at 50) where the system
allows it, and say so in one line where it does not; ``--no-realtime`` runs them at normal
scheduling (e.g. beside other real-time work on few cores).
"""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time

from conveyor_ros.drive.backend import PROTOCOLS, load_drive_config
from conveyor_ros.drive.bus import BusConfig
from conveyor_ros.drive.emulation import make_emulator, make_plant
from conveyor_ros.drive.protocol import config_from_dict
from conveyor_ros.errors import ConveyorError
from conveyor_ros.realtime import set_fifo

#: SCHED_FIFO priority of the emulated drive: above the driver's loop (realtime_priority 50)
DEFAULT_PRIORITY = 60


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='drive_emulator', description=__doc__.split('\n')[0])
    parser.add_argument('--protocol', choices=sorted(PROTOCOLS), required=True)
    parser.add_argument('--interface', default='socketcan',
                        help='python-can interface (socketcan, virtual, udp_multicast, ...)')
    parser.add_argument('--channel', default='vcan0', help='python-can channel')
    parser.add_argument('--bitrate', type=int, default=0, help='bit/s; 0 = as configured')
    parser.add_argument('--node-id', type=int, default=None,
                        help='CANopen node id (cia402) or VESC controller id (vesc)')
    parser.add_argument('--rate-hz', type=float, default=1000.0,
                        help='plant steps per second of real time')
    parser.add_argument('--params-file', default=None,
                        help='plant parameters (config/conveyor.yaml); Table 1 defaults if omitted')
    parser.add_argument('--drive-file', default=None,
                        help='drive config (config/drive_cia402.yaml or drive_vesc.yaml), so '
                        'the emulator scales like the driver')
    parser.add_argument('--step', type=float, default=1e-3, help='plant integration step, s')
    parser.add_argument('--bus-voltage', type=float, default=24.0,
                        help='vesc: input voltage reported in STATUS_5, V')
    parser.add_argument('--realtime-priority', type=int, default=DEFAULT_PRIORITY,
                        metavar='N', help='SCHED_FIFO priority (1..99) of the emulated '
                        f"drive's threads (default {DEFAULT_PRIORITY}); 0 = normal scheduling")
    parser.add_argument('--no-realtime', dest='realtime_priority', action='store_const',
                        const=0, help='normal scheduling (the same as --realtime-priority 0)')
    parser.add_argument('--report-period', type=float, default=0.0, metavar='SECONDS',
                        help="print the drive's own account every SECONDS: the voltage range it "
                        'applied, its state, commands received, faults; 0 = off')
    parser.add_argument('--log-level', default='WARNING',
                        help="the emulated drive's own log level (DEBUG, INFO, WARNING, ERROR); "
                        "its libraries' (canopen's) stays WARNING")
    return parser


def format_report(report: dict) -> str:
    """One line of the drive's own account (parsed by tests: keep ``key=value`` fields)."""
    return (f"drive_emulator: report time={time.monotonic():.3f} "
            f"applied_min={report['applied_min']:.3f} applied_max={report['applied_max']:.3f} "
            f"state={report['state'].replace(' ', '_') or '-'} commands={report['commands']} "
            f"faults={report['faults']}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING,
                        format='%(asctime)s %(name)s %(levelname)s: %(message)s')
    # canopen logs every SDO transfer at INFO: the drive's own lines would drown in them
    logging.getLogger('conveyor_ros').setLevel(
        getattr(logging, args.log_level.upper(), logging.WARNING))
    drive = {}
    if args.drive_file:
        protocol, _, config = load_drive_config(args.drive_file)
        if protocol != args.protocol:
            print(f'drive_emulator: {args.drive_file} is for {protocol}, not {args.protocol}',
                  file=sys.stderr)
            return 2
        drive = config.to_dict()
    if args.node_id is not None:
        drive['node_id' if args.protocol == 'cia402' else 'controller_id'] = args.node_id
    if not args.rate_hz > 0:
        print('drive_emulator: --rate-hz must be positive', file=sys.stderr)
        return 2
    if not 0 <= args.realtime_priority <= 99:
        print(f'drive_emulator: --realtime-priority {args.realtime_priority} is invalid: '
              f'allowed 0 (normal scheduling) or 1..99 (SCHED_FIFO)', file=sys.stderr)
        return 2
    if not args.report_period >= 0:
        print('drive_emulator: --report-period must be 0 (off) or positive', file=sys.stderr)
        return 2
    try:
        drive_config = config_from_dict(PROTOCOLS[args.protocol][1], drive, prefix='drive.')
        bus_config = BusConfig(interface=args.interface, channel=args.channel,
                               bitrate=args.bitrate)
        bus_config.validate()
        plant = make_plant(args.params_file, step=args.step)
        extra = {'bus_voltage': args.bus_voltage} if args.protocol == 'vesc' else {}
        # a missing or unusable EDS is a ValueError (EdsError) naming drive.eds_file
        emulator = make_emulator(args.protocol, plant, bus_config, drive_config, **extra)
    except (ConveyorError, ValueError, OSError) as exc:
        print(f'drive_emulator: {exc}', file=sys.stderr)
        return 2

    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    # after the plant's numba kernels loaded (seconds of CPU that must not run at SCHED_FIFO),
    # before any thread starts: every thread opened from here inherits the policy
    scheduling = 'normal scheduling'
    if args.realtime_priority:
        problem = set_fifo(args.realtime_priority)
        if problem:
            print(f'drive_emulator: SCHED_FIFO {args.realtime_priority} not granted ({problem}): '
                  f'running at normal scheduling, so on a loaded machine the emulated drive may '
                  f'answer late', file=sys.stderr, flush=True)
        else:
            scheduling = f'SCHED_FIFO {args.realtime_priority}'
    try:
        emulator.open()
    except Exception as exc:  # BackendError from the bus, with the reason
        print(f'drive_emulator: {exc}', file=sys.stderr)
        return 1
    emulator.start(args.rate_hz)
    ident = drive.get('node_id', drive.get('controller_id', 1))
    print(f'drive_emulator: {args.protocol} id {ident} on {args.interface} {args.channel} at '
          f'{args.rate_hz:g} Hz, {scheduling}', flush=True)
    try:
        wait = min(0.2, args.report_period or 0.2)
        next_report = time.monotonic() + args.report_period
        while not stop.wait(wait):
            if args.report_period and time.monotonic() >= next_report:
                next_report += args.report_period
                print(format_report(emulator.take_report()), flush=True)
    finally:
        emulator.close()
    malformed = ', '.join(f'{kind}: {n}' for kind, n in sorted(emulator.malformed.items()))
    print(f'drive_emulator: stopped after {plant.time:.3f} s of plant time'
          + (f'; malformed frames ignored: {malformed}' if malformed else ''), flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
