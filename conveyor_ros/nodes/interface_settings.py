"""Settings and constants of the conveyor interface: the shared parameters and loop tuning."""

from __future__ import annotations

import dataclasses

from ..config import ParameterError, Settings, setting

#: m: load_position_min at -this, load_position_max at +this (their defaults) is no limit
TRAVEL_OFF = 1e9


def _name(default: str, description: str):
    return setting(default, description)


@dataclasses.dataclass(frozen=True)
class InterfaceSettings(Settings):
    """What every conveyor node has (simulator and driver alike)."""

    rate_hz: float = setting(1000.0, 'control rate: one command and one state per period',
                             unit='Hz', min=1.0, max=10000.0, read_only=True)
    voltage_limit: float = setting(24.0, 'voltage commands beyond +-limit are clamped; also the '
                                   'most the current loop of a torque command applies',
                                   unit='V', min=0.0, max=1000.0, min_inclusive=False)
    effort_limit: float = setting(10.0, 'motor torque commands (joint_commands effort) beyond '
                                  '+-limit are clamped', unit='N m', min=0.0, max=1e4,
                                  min_inclusive=False)
    current_loop_bandwidth: float = setting(50.0, 'bandwidth of the current loop that makes a '
                                            'voltage-taking plant produce a commanded torque '
                                            '(at most a tenth of the rate the current is '
                                            'measured at: rate_hz, or a slower drive feedback; '
                                            'diagnostics show the one in use)', unit='Hz', min=0.1,
                                            max=1000.0, read_only=True)
    command_timeout: float = setting(0.2, 'no command for this long: 0 V (0 disables)',
                                     unit='s', min=0.0, max=3600.0)
    # end stops: finite, as every float setting is; the range's end (the default) is off
    load_position_min: float = setting(-TRAVEL_OFF, 'travel limit: a load position below it is '
                                       'a fault at 0 V (-1e+09: off)', unit='m',
                                       min=-TRAVEL_OFF, max=TRAVEL_OFF)
    load_position_max: float = setting(TRAVEL_OFF, 'travel limit: a load position above it is '
                                       'a fault at 0 V (1e+09: off)', unit='m',
                                       min=-TRAVEL_OFF, max=TRAVEL_OFF)
    diagnostics_period: float = setting(1.0, 'period of /diagnostics', unit='s', min=0.05,
                                        max=60.0)
    # 50 as ros2_control's controller_manager asks for its loop; without the right to it the
    # loop runs on with normal scheduling and a warning
    realtime_priority: int = setting(50, 'SCHED_FIFO priority of the control loop thread '
                                     '(0 = normal scheduling; needs CAP_SYS_NICE or rtprio)',
                                     min=0, max=98, read_only=True)
    motor_joint_name: str = _name('motor', 'JointState name of the motor joint')
    load_joint_name: str = _name('load', 'JointState name of the load joint')
    record_file: str = setting('', 'MCAP file recording every control period (empty: off); '
                               '~/reset and each new start continue in NAME-1.mcap, ...')

    def check_fields(self) -> None:
        """Two distinct, non-empty JointState names (a controller finds its joint by name)."""
        for name in JOINT_NAMES:
            if not getattr(self, name).strip():
                raise ParameterError(name, getattr(self, name), 'a non-empty name')
        if self.motor_joint_name == self.load_joint_name:
            raise ParameterError('load_joint_name', self.load_joint_name,
                                 f'a name other than motor_joint_name ({self.motor_joint_name!r})')
        if not self.load_position_min < self.load_position_max:
            raise self.travel_limit_error('load_position_max', self.load_position_min,
                                          self.load_position_max)

    @staticmethod
    def travel_limit_error(name: str, low: float, high: float) -> ParameterError:
        """load_position_min ``low`` >= load_position_max ``high``, blamed on ``name``."""
        if name == 'load_position_min':
            return ParameterError(name, low, f'[-1e+09, {high:g}) m: below load_position_max '
                                             f'({high:g} m)')
        return ParameterError(name, high, f'({low:g}, 1e+09] m: above load_position_min '
                                          f'({low:g} m)')

    def travel_limits(self) -> str:
        """The limits as diagnostics show them, e.g. ``[-0.1, 0.5] m``, ``(-inf, 0.5] m``,
        ``off``."""
        low, high = self.load_position_min, self.load_position_max
        if low == -TRAVEL_OFF and high == TRAVEL_OFF:
            return 'off'
        return (f'{"(-inf" if low == -TRAVEL_OFF else f"[{low:g}"}, '
                f'{"inf)" if high == TRAVEL_OFF else f"{high:g}]"} m')

    def travel_outside(self, position: float) -> str:
        """'' while ``position`` (m) is within the travel limits that are on, else why not
        (the limit and the position). Not a number is outside while a limit is on."""
        low, high = self.load_position_min, self.load_position_max
        if high != TRAVEL_OFF and not position <= high:
            if position != position:
                return f'load_position is not a number (limits {self.travel_limits()})'
            return f'load_position {position:.4g} m above load_position_max {high:g} m'
        if low != -TRAVEL_OFF and not position >= low:
            if position != position:
                return f'load_position is not a number (limits {self.travel_limits()})'
            return f'load_position {position:.4g} m below load_position_min {low:g} m'
        return ''


@dataclasses.dataclass(frozen=True)
class SimulatedTimeSettings(Settings):
    """Only for a backend whose time is its own (``ConveyorBackend.can_freeze_time``)."""

    publish_clock: bool = setting(False, 'publish /clock with the simulation time',
                                  read_only=True)
    real_time_factor: float = setting(1.0, 'simulated seconds per wall second (0 = as fast as '
                                      'possible)', min=0.0, max=1000.0)


JOINT_NAMES = ('motor_joint_name', 'load_joint_name')
SPIN_MARGIN = 0.0002  # s: the longest the loop spins before a deadline
# The loop sleeps until deadline - margin, then spins to the deadline. The margin follows this
# quantile of the kernel's oversleep (measured every period): 100-200 us of spin a period on
# this VM. Lower quantiles save some of it and let the lateness grow: in 12 runs of the CiA 402
# driver rig at 1 kHz, lateness p99 went above 1.5x a bare SCHED_FIFO loop's in 8 with the 95th
# percentile and in 5 with the 98th, for a saving within the noise between runs; the median
# spoilt test_twin_can's 1 kHz drive records (docs/benchmarks.md, "CPU at 1 kHz").
# rig_threads.py's SPIN_QUANTILE compares them.
SPIN_QUANTILE = 0.98
# A backend with its own clock (the simulator) follows the median: its plant runs on simulated
# time, so a wake-up some 100 us late moves no state, only when it is published; and in the
# EventsExecutor (the simulator's) no executor thread holds the GIL at its deadlines. There the
# median kept lateness p99 at 0.6-1.3x the bare loop's, at 10-13 % of a core against 20-22 %.
SIMULATED_SPIN_QUANTILE = 0.5
SPIN_STEP = 2e-6  # s: the margin's step towards that quantile (a stochastic-approximation step)
LATENESS_WINDOW = 2000  # cycles kept for the lateness percentiles in diagnostics
SENSOR_QOS = 10
APPLIED_LOG = 256  # periods of applied voltage kept for pairing with older feedback
