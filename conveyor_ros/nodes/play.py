"""``ros2 run conveyor_ros play PROFILE.csv``: play a voltage profile on ``voltage_cmd``.

Node ``voltage_player``. The profile is a CSV of ``time,voltage`` rows (s, V; a header row is
allowed, e.g. what ``conveyor-model excite`` writes); each voltage is held until the next row's
time. It is published at every row's time stamp, and re-sent at ``--rate-hz`` in between so the
interface's command watchdog stays fed. 0 V at the end, on Ctrl-C and on SIGTERM. It talks only
to the shared interface's topic, so it plays to the simulator and the driver alike.

    play excitation.csv [--loop] [--rate-hz 100] [--wait 10] [--ros-args -r __ns:=/rig]
"""
from __future__ import annotations

import argparse
import sys
import threading
import time

import numpy as np
import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64

from ..plant import inputs
from .run import run

#: how often the trailing 0 V is sent: the interface subscribes best effort
ZERO_REPEATS = 3


class VoltagePlayer(Node):
    def __init__(self, profile: inputs.PiecewiseConstant, loop: bool, rate_hz: float,
                 wait: float, progress=sys.stderr):
        super().__init__('voltage_player')
        self.profile = profile
        self.loop = loop
        self.resend = 1.0 / rate_hz
        self.wait = wait
        self.duration = float(profile.times[-1])
        self.progress = progress
        self.publisher = self.create_publisher(
            Float64, 'voltage_cmd', QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        self.finished = threading.Event()
        self.failed = False
        self._destroyed = False
        self._stop = threading.Event()
        self._zeroed = False
        self._lock = threading.Lock()
        # the profile's end ends the spin: a guard condition wakes the executor at once
        self._guard = self.create_guard_condition(self._end_of_profile)
        self._thread = threading.Thread(target=self._play, name='voltage-player', daemon=True)
        self._thread.start()

    def _next_time(self, elapsed: float) -> float:
        """The next row's time after ``elapsed`` (inf past the last row)."""
        k = int(np.searchsorted(self.profile.times, elapsed, side='right'))
        return float(self.profile.times[k]) if k < len(self.profile.times) else float('inf')

    def _play(self) -> None:
        deadline = time.monotonic() + self.wait
        while self.count_subscribers('voltage_cmd') == 0 and not self._stop.is_set():
            if time.monotonic() > deadline:
                self.get_logger().error(f'nobody subscribes {self.publisher.topic_name} after '
                                        f'{self.wait:g} s: is the simulator or driver running '
                                        f'(same ROS_DOMAIN_ID and namespace)?')
                self.failed = True
                self._finish()
                return
            time.sleep(0.05)
        self.get_logger().info(f'playing {self.duration:g} s on {self.publisher.topic_name}'
                               f'{" in a loop" if self.loop else ""}')
        start = time.monotonic()
        shown = -1.0
        while not self._stop.is_set():
            elapsed = time.monotonic() - start
            if elapsed >= self.duration:
                if not self.loop:
                    break
                start += self.duration
                elapsed -= self.duration
            voltage = self.profile(elapsed)
            with self._lock:
                if self._stop.is_set():
                    break
                self.publisher.publish(Float64(data=voltage))
            if elapsed - shown >= 0.2 or elapsed < shown:
                shown = elapsed
                self._show(elapsed, voltage)
            wake = min(self._next_time(elapsed), elapsed + self.resend, self.duration)
            self._stop.wait(max(0.0, start + wake - time.monotonic()))
        stopped = self._stop.is_set()  # from outside: a signal; the spin ends by itself
        self.zero()
        self._show(elapsed if stopped else self.duration, 0.0, end='\n')
        if not stopped:
            self._finish()

    def _finish(self) -> None:
        self.finished.set()
        with self._lock:
            if not self._destroyed:
                self._guard.trigger()

    def _end_of_profile(self) -> None:
        raise ProfileFinished

    def destroy_node(self):
        with self._lock:
            self._destroyed = True
        self._stop.set()
        return super().destroy_node()

    def _show(self, elapsed: float, voltage: float, end: str = '') -> None:
        if self.progress is None:
            return
        width = 30
        done = int(width * min(1.0, elapsed / self.duration)) if self.duration else width
        line = (f'\rplay [{"#" * done}{"." * (width - done)}] {elapsed:7.2f} / '
                f'{self.duration:g} s  {voltage:+7.3f} V')
        self.progress.write(line + end)
        self.progress.flush()

    def zero(self) -> None:
        """0 V, a few times (best-effort subscribers may miss one); once."""
        self._stop.set()
        with self._lock:
            if self._zeroed:
                return
            self._zeroed = True
            for _ in range(ZERO_REPEATS):
                self.publisher.publish(Float64(data=0.0))
                time.sleep(0.005)


class ProfileFinished(Exception):
    """Raised out of the spin when the profile has been played (or nobody listens)."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='play', description=__doc__.split('\n')[0])
    parser.add_argument('profile', help='CSV of time,voltage rows (s, V)')
    parser.add_argument('--loop', action='store_true', help='start again at the end')
    parser.add_argument('--rate-hz', type=float, default=100.0,
                        help='re-send rate between rows, Hz (keeps the command watchdog fed)')
    parser.add_argument('--wait', type=float, default=10.0,
                        help='wait this long for a subscriber on voltage_cmd, s')
    return parser


def main(args=None) -> int:
    argv = list(sys.argv if args is None else args)
    options = build_parser().parse_args(rclpy.utilities.remove_ros_args(argv)[1:])
    if not 0.1 <= options.rate_hz <= 10000.0:
        print(f'play: error: --rate-hz {options.rate_hz:g} is invalid: allowed [0.1, 10000] Hz',
              file=sys.stderr)
        return 2
    try:
        profile = inputs.from_csv(options.profile)
    except inputs.InputError as error:
        print(f'play: error: {error}', file=sys.stderr)
        return 2
    player: list[VoltagePlayer] = []

    def make_node() -> VoltagePlayer:
        player.append(VoltagePlayer(profile, options.loop, options.rate_hz, options.wait))
        return player[0]

    status = run(make_node, argv, on_exit=lambda node: node.zero(),
                 on_signal=lambda node: node.zero(), stop_on=(ProfileFinished,))
    if status == 0 and player and player[0].failed:
        return 1
    return status


if __name__ == '__main__':
    sys.exit(main())
