"""Signal tests of the driver node, in one process with python-can's virtual bus.

    python test/scenarios/signal_rig.py hold PROTOCOL CHANNEL [ros args...]
        test/scenarios/drive_rig.py (driver + emulated drive, same stdin commands), and at exit also
        ``LAST_NONZERO_AT=<monotonic>``: when the drive last received a command frame that was
        not 0 V (CLOCK_MONOTONIC is system-wide: the test compares it with its signal's time).
    python test/scenarios/signal_rig.py configure CHANNEL [ros args...]
        a CiA 402 driver and no drive: at the master's first SDO request (configure looking for
        the drive) this process sends itself SIGTERM (``SIGNALLED_AT=<monotonic>``); prints
        ``DRIVER_EXIT=<status>`` when the driver's main() returns.
    python test/scenarios/signal_rig.py inside-rclpy [ros args...]
        a node whose timer sends this process SIGINT the way it lands inside rclpy's C++ (a
        message being taken): pybind11 turns the handler's KeyboardInterrupt into a
        RuntimeError. Prints ``ON_EXIT`` from on_exit and ``RUN_EXIT=<status>`` after run().
"""
import os
import signal
import sys
import threading
import time

import _paths  # noqa: E402, F401  (sys.path: the repository, test/helpers)
import can  # noqa: E402
import drive_rig  # noqa: E402

from conveyor_ros.nodes import driver  # noqa: E402

LAST_NONZERO = {'at': None}


def hold() -> None:
    def recording(volts):
        if volts != 0.0:
            LAST_NONZERO['at'] = time.monotonic()

    drive_rig.main([sys.argv[0]] + sys.argv[2:],
                   on_emulator=lambda emulator: emulator.command_listeners.append(recording),
                   on_exit=lambda emulator: drive_rig.emit(f'LAST_NONZERO_AT={LAST_NONZERO["at"]}'))


def configure() -> None:
    channel, ros_args = sys.argv[2], sys.argv[3:]
    node_id = 1
    listener = can.Bus(interface='virtual', channel=channel)

    def signal_at_first_sdo_request():
        while True:
            message = listener.recv(0.1)
            if message is not None and message.arbitration_id == 0x600 + node_id:
                drive_rig.emit(f'SIGNALLED_AT={time.monotonic()}')
                os.kill(os.getpid(), signal.SIGTERM)
                return
    threading.Thread(target=signal_at_first_sdo_request, daemon=True).start()
    args = ['driver', '--ros-args', '-p', 'protocol:=cia402', '-p', 'bus.interface:=virtual',
            '-p', f'bus.channel:={channel}', '-p', f'drive.node_id:={node_id}',
            '-p', 'drive.connect_timeout:=20.0', '-p', 'realtime_priority:=0', *ros_args]
    code = driver.main(args)
    drive_rig.emit(f'DRIVER_EXIT={code}')
    listener.shutdown()
    sys.exit(code)


def inside_rclpy() -> None:
    from rclpy.node import Node

    from conveyor_ros.nodes.run import run

    class Interrupted(Node):
        def __init__(self):
            super().__init__('interrupted')
            self.create_timer(0.05, self.take)

        def take(self):
            try:
                signal.raise_signal(signal.SIGINT)
                time.sleep(1.0)  # the handler runs here, as it would in a message conversion
            except KeyboardInterrupt:
                # what rclpy's take_message raises then (seen in CI)
                raise RuntimeError("Unable to convert call argument '0' to Python object") \
                    from None

    code = run(Interrupted, ['inside-rclpy', *sys.argv[2:]],
               on_exit=lambda node: drive_rig.emit('ON_EXIT'))
    drive_rig.emit(f'RUN_EXIT={code}')
    sys.exit(code)


if __name__ == '__main__':
    {'hold': hold, 'configure': configure, 'inside-rclpy': inside_rclpy}[sys.argv[1]]()
