"""``drive_emulator``: an emulated CiA 402 drive or VESC on a CAN bus, driving the plant in real
time. No ROS: for hardware-in-the-loop rehearsals against the driver node, or against
`CanDriveBackend` directly.

    drive_emulator --protocol cia402 --interface socketcan --channel vcan0 --node-id 1 \\
        --rate-hz 1000 --params-file config/conveyor.yaml

SIGINT / SIGTERM stop it cleanly (the drive falls silent, as a powered-off drive does).
"""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from conveyor_ros.drive.backend import PROTOCOLS, load_drive_config
from conveyor_ros.drive.bus import BusConfig
from conveyor_ros.drive.emulation import make_emulator, make_plant
from conveyor_ros.drive.protocol import config_from_dict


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
    parser.add_argument('--log-level', default='WARNING')
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level.upper(), logging.WARNING),
                        format='%(asctime)s %(name)s %(levelname)s: %(message)s')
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
    try:
        drive_config = config_from_dict(PROTOCOLS[args.protocol][1], drive, prefix='drive.')
        bus_config = BusConfig(interface=args.interface, channel=args.channel,
                               bitrate=args.bitrate)
        bus_config.validate()
        plant = make_plant(args.params_file, step=args.step)
        extra = {'bus_voltage': args.bus_voltage} if args.protocol == 'vesc' else {}
        # a missing or unusable EDS is a ValueError (EdsError) naming drive.eds_file
        emulator = make_emulator(args.protocol, plant, bus_config, drive_config, **extra)
    except (ValueError, OSError) as exc:
        print(f'drive_emulator: {exc}', file=sys.stderr)
        return 2

    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        emulator.open()
    except Exception as exc:  # BackendError from the bus, with the reason
        print(f'drive_emulator: {exc}', file=sys.stderr)
        return 1
    emulator.start(args.rate_hz)
    ident = drive.get('node_id', drive.get('controller_id', 1))
    print(f'drive_emulator: {args.protocol} id {ident} on {args.interface} {args.channel} at '
          f'{args.rate_hz:g} Hz', flush=True)
    try:
        while not stop.wait(0.2):
            pass
    finally:
        emulator.close()
    malformed = ', '.join(f'{kind}: {n}' for kind, n in sorted(emulator.malformed.items()))
    print(f'drive_emulator: stopped after {plant.time:.3f} s of plant time'
          + (f'; malformed frames ignored: {malformed}' if malformed else ''), flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
