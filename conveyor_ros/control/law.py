"""The discrete control laws as a node runs them, one call per control period (no ROS here).

``StateFeedbackLaw``: a steady-state Kalman filter (current estimator) on the design model,
state feedback on the estimate, an integrator on the load position error and reference
feedforward; output clamped at ``output_limit`` with conditional-integration anti-windup, and the
filter fed the clamped output (what the plant gets). ``PidLaw``: the example PID.
``StateFeedbackSettings`` is the state-feedback node's whole configuration: ``conveyor-model
design`` writes it, the node declares it field by field (ROS parameters), the offline
simulations here run the same law from it.

Period k, with the prior estimate x-_k of the design state and the integrator xi_k::

    x_k     = x-_k + M (y_k - C x-_k)                        (measurement update)
    u_k     = clamp(N_u r - K (x_k - N_z r) - K_i xi_k)      (V)
    xi_k+1  = xi_k + T (r - C_x x_k)                         (held while clamped further)
    x-_k+1  = A_d x_k + B_d u_k                               (prediction)

y_k is measured at the start of period k and u_k held over it (the simulator and the driver
publish the state after each period; the controller answers before the next). The plant does
not always get u_k (a late interface catches up periods back to back with an older command;
the watchdog; the interface's own limit): given the voltage u'_k really applied over period k
(the interface's ``voltage_applied``), the next step corrects the prior by B_d (u'_k - u_k)
before its measurement update.

With ``input_delay`` d > 0 (the driver: its state is older than the command it sends) u_k is
first held over period k + d: the feedback also weighs the d voltages already commanded for
periods k .. k+d-1 (``delay_gain``, the design's state augmented by them), and the prediction
uses w_k, the voltage commanded for period k. ``voltage_applied`` tells which voltage the plant
really holds over which period (``applied_offset``): known ones replace the assumed ones, in
the prediction and in the feedback alike.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import yaml

from ..config import INF, ParameterError, Settings, setting

NODE_NAME = 'state_feedback_controller'
#: what the interface measures, in the order of the measurement vector y (joint_states of the
#: motor joint: position, velocity, effort = K_m i_a; of the load joint: position)
MEASUREMENTS = ('motor_position', 'motor_velocity', 'load_position', 'motor_effort')
MEASUREMENT_UNITS = {'motor_position': 'rad', 'motor_velocity': 'rad/s', 'load_position': 'm',
                     'motor_effort': 'N m'}


def _field(default, unit, description, low=-INF, high=INF, low_inclusive=True, *,
           runtime: bool = False):
    """``runtime``: may change while the node runs; the rest is the design or wiring."""
    return setting(default, description, unit=unit, min=low, max=high,
                   min_inclusive=low_inclusive, read_only=not runtime)


def _text(default, description):
    return setting(default, description, read_only=True)


def _flag(default, description):
    return setting(default, description, read_only=True)


def _numbers(unit, description):
    return setting((), description, unit=unit, read_only=True)


@dataclasses.dataclass(frozen=True)
class StateFeedbackSettings(Settings):
    """The state-feedback controller node's parameters (SI). The matrices are row-major."""

    setpoint: float = _field(0.0, 'm', 'load position setpoint (also: load_position_setpoint '
                             'topic)', -1e6, 1e6, runtime=True)
    output_limit: float = _field(24.0, 'V', 'output clamp; the integrator stops while clamped',
                                 0.0, 1000.0, runtime=True)
    integral_limit: float = _field(3.0, 'V', 'the integrator contributes at most this much '
                                   '(|K_i xi|), against windup on long moves', 0.0, 1000.0,
                                   low_inclusive=False, runtime=True)
    setpoint_rate: float = _field(0.7, 'm/s', 'the reference follows a setpoint change at '
                                  'most this fast (0: at once, a step)', 0.0, 1e6, runtime=True)
    measurement_timeout: float = _field(0.1, 's', 'no new joint state for this long: 0 V and '
                                        'a warning', 0.0, 60.0, low_inclusive=False, runtime=True)
    best_effort: bool = _flag(False, 'publish voltage_cmd best effort instead of reliable')
    # opt-in: at SCHED_FIFO a 1 kHz Python controller and the interface's loop take both cores
    # of a small machine, and everything at normal scheduling there starves (a test's probe,
    # the interface's own DDS threads). 40 is below the interface's 50 (loop) and 49 (executor)
    realtime_priority: int = setting(0, 'SCHED_FIFO priority of the node\'s threads (0 = '
                                     'normal scheduling; e.g. 40, below the interface\'s loop; '
                                     'needs CAP_SYS_NICE or rtprio)', min=0, max=98,
                                     read_only=True)
    motor_joint_name: str = _text('motor', 'JointState name of the motor joint (as the '
                                  'interface\'s motor_joint_name)')
    load_joint_name: str = _text('load', 'JointState name of the load joint (as the '
                                 'interface\'s load_joint_name)')
    # --- the design (conveyor-model design writes these) ---
    rate_hz: float = _field(1000.0, 'Hz', 'the design\'s control rate: one step per joint '
                            'state, so equal to the interface\'s rate_hz', 0.0, 10000.0,
                            low_inclusive=False)
    design: str = _text('', 'what the design is (model, N, method); informational')
    state_names: str = _text('', 'the design state, comma-separated; informational')
    measurements: str = _text(','.join(MEASUREMENTS), 'the measurement vector y, '
                              'comma-separated, from ' + ', '.join(MEASUREMENTS))
    plant_a: tuple = _numbers('', 'A_d, n x n: the design model, zero-order hold at rate_hz')
    plant_b: tuple = _numbers('', 'B_d, n: input column of A_d (per V)')
    output_c: tuple = _numbers('', 'C, len(measurements) x n: y = C x')
    observer_gain: tuple = _numbers('', 'M, n x len(measurements): Kalman current-estimator '
                                    'gain')
    process_covariance: tuple = _numbers('', 'Q_d, n x n: the noise a period adds to the '
                                         'state (with the next two: periods without a new '
                                         'measurement grow the covariance, and the next gain '
                                         'is larger; empty: M always)')
    noise_variance: tuple = _numbers('', 'R, len(measurements): measurement noise variances')
    prior_covariance: tuple = _numbers('', 'P, n x n: the steady-state prior covariance '
                                       '(every period measured)')
    feedback_gain: tuple = _numbers('V per state unit', 'K, n: u = -K x ...')
    input_delay: int = setting(0, 'd: periods from a joint state to the period its command is '
                               'first held over: the io_delay the node reports (0: the '
                               'simulator; 2: the driver with CiA 402 in sync mode, whose state '
                               'answers the previous SYNC and whose command goes out with the '
                               'next)', min=0, max=20, read_only=True)
    delay_tolerance: int = setting(-1, 'periods of io delay beyond input_delay the design '
                                   'tolerates (its delay margin; conveyor-model design writes '
                                   'it): an io_delay outside input_delay .. input_delay + this '
                                   'is warned about at start (-1: not known, no check)',
                                   min=-1, max=1000, read_only=True)
    delay_gain: tuple = _numbers('V/V', 'K_w, input_delay: ... - K_w (w - N_u r), w the '
                                 'voltages already commanded for the next input_delay periods')
    applied_offset: int = setting(-1, 'the voltage_applied published with a joint state is the '
                                  'voltage held over the period that starts this many periods '
                                  'after the state: -1 on both nodes (the period that ends at '
                                  'it, their one timing contract); other values for other '
                                  'interfaces', min=-20, max=20, read_only=True)
    integral_gain: float = _field(0.0, 'V/(m s)', 'K_i: ... - K_i xi, xi the integral of '
                                  'the load position error', -1e9, 1e9)
    load_row: tuple = _numbers('', 'C_x, n: load position x_m = C_x x')
    reference_state: tuple = _numbers('per m', 'N_z, n: the rest state at setpoint r is N_z r')
    reference_voltage: float = _field(0.0, 'V/m', 'N_u: the voltage holding it is N_u r',
                                      -1e9, 1e9)

    def check_fields(self) -> None:
        for name in ('motor_joint_name', 'load_joint_name'):
            if not getattr(self, name).strip():
                raise ParameterError(name, getattr(self, name), 'a non-empty name')

    @property
    def measured(self) -> list[str]:
        return [name.strip() for name in self.measurements.split(',') if name.strip()]

    def check(self) -> None:
        """A complete, consistent design; ParameterError (one line) otherwise."""
        names = self.measured
        for name in names:
            if name not in MEASUREMENTS:
                raise ParameterError('measurements', self.measurements,
                                     'comma-separated names from ' + ', '.join(MEASUREMENTS))
        if not names or len(set(names)) != len(names):
            raise ParameterError('measurements', self.measurements,
                                 'one or more distinct names from ' + ', '.join(MEASUREMENTS))
        n, m = len(self.feedback_gain), len(names)
        if n == 0:
            raise ParameterError('feedback_gain', [], 'a design: write one with `conveyor-model '
                                 'design ... --out controller.yaml` and load it with '
                                 '--params-file controller.yaml')
        sizes = [('plant_a', n * n), ('plant_b', n), ('output_c', m * n),
                 ('observer_gain', n * m), ('load_row', n), ('reference_state', n),
                 ('delay_gain', self.input_delay)]
        if self.process_covariance or self.noise_variance or self.prior_covariance:
            sizes += [('process_covariance', n * n), ('noise_variance', m),
                      ('prior_covariance', n * n)]
        for name, size in sizes:
            if len(getattr(self, name)) != size:
                raise ParameterError(name, f'{len(getattr(self, name))} values',
                                     f'{size} values (n = {n} states from feedback_gain, '
                                     f'{m} measurements)')

    @classmethod
    def from_mapping(cls, values, *, prefix: str = '', strict: bool = False):
        """Keys that are not settings of this node are ignored (a params file may hold more)."""
        return super().from_mapping(values, prefix=prefix, strict=strict)

    def to_parameters(self) -> dict:
        """The ROS parameter values (lists for the matrices)."""
        return self.to_dict()


def write_params_file(path: str, settings: StateFeedbackSettings, comments: list[str]) -> None:
    """A ROS 2 params file the node loads as it is (``--params-file``)."""
    class _Flow(yaml.SafeDumper):
        pass
    # matrices on one line each: a file a person can still scroll through
    _Flow.add_representer(list, lambda dumper, data: dumper.represent_sequence(
        'tag:yaml.org,2002:seq', data, flow_style=True))
    # every number of a matrix as a float (a list of mixed int/float is no ROS array)
    _Flow.add_representer(float, lambda dumper, data: dumper.represent_scalar(
        'tag:yaml.org,2002:float', _yaml_float(data)))
    body = yaml.dump({NODE_NAME: {'ros__parameters': settings.to_parameters()}}, Dumper=_Flow,
                     sort_keys=False, width=1 << 20)
    header = ''.join(f'# {line}\n' if line else '#\n' for line in comments)
    with open(path, 'w', encoding='utf-8') as stream:
        stream.write(header + body)


def _yaml_float(value: float) -> str:
    """A float as YAML 1.1 (and rcl) reads one back exactly: repr, with a '.' in its
    mantissa ('1e-06' would be a string there)."""
    text = repr(float(value))
    mantissa, e, exponent = text.partition('e')
    return (mantissa if '.' in mantissa else mantissa + '.0') + (e + exponent if e else '')


def measurement_vector(names, motor_angle, motor_velocity, load_position, motor_effort):
    values = {'motor_position': motor_angle, 'motor_velocity': motor_velocity,
              'load_position': load_position, 'motor_effort': motor_effort}
    return np.array([values[name] for name in names], dtype=float)


class StateFeedbackLaw:
    """The observer-based state feedback of ``StateFeedbackSettings`` (see the module doc)."""

    def __init__(self, settings: StateFeedbackSettings):
        settings.check()
        self.settings = settings
        n, m = len(settings.feedback_gain), len(settings.measured)
        self.n, self.m = n, m
        self.period = 1.0 / settings.rate_hz
        self.Ad = np.array(settings.plant_a).reshape(n, n)
        self.Bd = np.array(settings.plant_b)
        self.C = np.array(settings.output_c).reshape(m, n)
        self.M = np.array(settings.observer_gain).reshape(n, m)
        self.K = np.array(settings.feedback_gain)
        self.Ki = settings.integral_gain
        self.Cx = np.array(settings.load_row)
        self.Nz = np.array(settings.reference_state)
        self.Nu = settings.reference_voltage
        self.limit = settings.output_limit
        self.integral_limit = settings.integral_limit
        self._pinv_c = np.linalg.pinv(self.C)
        self.tracking = bool(settings.process_covariance)  # covariance kept per period
        if self.tracking:
            self.Qd = np.array(settings.process_covariance).reshape(n, n)
            self.R = np.diag(settings.noise_variance)
            self.P_steady = np.array(settings.prior_covariance).reshape(n, n)
        self.delay = settings.input_delay
        self.Kw = np.array(settings.delay_gain)
        self.applied_offset = settings.applied_offset
        self.P = None
        self.prior = None  # x-_k; None until the first measurement
        self.estimate = np.zeros(n)  # x_k of the last step
        self.integral = 0.0  # xi, m s
        self.clamped = False
        self.reference = None  # the reference of the last step (m)
        self.output = 0.0  # V, of the last step
        self.held = 0.0  # V: w_k, what the prior was predicted with over the last step's period
        # V: the voltages commanded for the periods after it (d of them; the last one is the
        # output, held beyond), and those voltage_applied told (period offset -> V)
        self.commanded: list = [0.0] * self.delay
        self.known: dict = {}

    def initialize(self, y: np.ndarray) -> None:
        """Start the estimate at rest at the measured position, corrected (least norm) to the
        measurement: the unmeasured states (the belt sections' positions) start where rest
        puts them, not at zero."""
        names = self.settings.measured
        if 'load_position' in names:
            position = y[names.index('load_position')]
        elif 'motor_position' in names:
            # the position the motor angle puts the load at, at rest
            theta_per_m = self.C[names.index('motor_position')] @ self.Nz
            position = y[names.index('motor_position')] / theta_per_m if theta_per_m else 0.0
        else:
            position = 0.0
        rest = self.Nz * position
        self.prior = rest + self._pinv_c @ (y - self.C @ rest)
        if self.tracking:
            self.P = self.P_steady.copy()

    def step(self, y: np.ndarray | None, setpoint: float, integrate: bool = True,
             periods: int = 1, applied=()) -> float:
        """One period: the voltage to hold from period k + input_delay on. ``y`` None: no new
        measurement this period (the prediction stands in); ``integrate`` False holds the
        integrator. ``periods`` > 1: y comes that many periods after the prior (states missed
        in between): the prior is first carried over the missed ones. ``applied``: the
        voltage_applied values since the last step, oldest first; the last one is for the
        period ``applied_offset`` periods after this state, each one before it a period
        earlier. Where a voltage is not known (or not finite) the prediction and the feedback
        take the one this law commanded for that period (held: the last one)."""
        if self.prior is None:
            if y is None:
                return 0.0
            self.initialize(y)
            periods = 1
            applied = ()
            self.known = {}
            self.held = self.output
            self.commanded = [self.output] * self.delay
        if self.tracking and self.P is None:
            self.P = self.P_steady.copy()  # a prior set from outside
        periods = max(1, int(periods))
        # offsets from the last step's state (period 0, the one the prior's prediction used)
        known = dict(self.known)  # voltage_applied told before, offsets from the last state
        applied = list(applied)
        for i, value in enumerate(reversed(applied)):
            if value is not None and math.isfinite(value):
                known.setdefault(periods + self.applied_offset - i, float(value))

        def voltage(j: int) -> float:
            """Over period j (offset from the last step's state)."""
            if j in known:
                return known[j]
            if j == 0:
                return self.held
            return self.commanded[j - 1] if j - 1 < len(self.commanded) else self.output
        # the prior was predicted with w_0 = held: correct it by the difference (linear), then
        # carry it over the missed periods
        self.prior = self.prior + self.Bd * (voltage(0) - self.held)
        for j in range(1, periods):
            self.prior = self.Ad @ self.prior + self.Bd * voltage(j)
            self._predict_covariance()
        if y is None:
            x = self.prior
        else:
            gain = self.M
            if self.tracking:
                # after periods without a measurement P has grown: this one counts for more
                pc = self.P @ self.C.T
                gain = np.linalg.solve(self.C @ pc + self.R, pc.T).T
                keep = np.eye(self.n) - gain @ self.C  # Joseph form: P stays symmetric, >= 0
                self.P = keep @ self.P @ keep.T + gain @ self.R @ gain.T
            x = self.prior + gain @ (y - self.C @ self.prior)
        # the voltages already commanded for this period and the d - 1 after it
        ahead = [voltage(periods + j) for j in range(self.delay)]
        setpoint = self._follow(setpoint, x, periods)
        unclamped = self.Nu * setpoint - self.K @ (x - self.Nz * setpoint) - self.Ki * self.integral
        if self.delay:
            unclamped -= float(self.Kw @ (np.array(ahead) - self.Nu * setpoint))
        if not math.isfinite(unclamped):  # the estimate ran away (the model is badly off)
            self.restart()
            self.output = 0.0
            return 0.0
        u = min(self.limit, max(-self.limit, float(unclamped)))
        self.clamped = u != unclamped
        error = setpoint - float(self.Cx @ x)
        push = -self.Ki * error  # the sign the integrator moves u in
        if integrate and not ((unclamped > self.limit and push > 0.0)
                              or (unclamped < -self.limit and push < 0.0)):
            self.integral += self.period * periods * error
            if self.Ki and abs(self.Ki * self.integral) > self.integral_limit:
                self.integral = math.copysign(self.integral_limit / abs(self.Ki), self.integral)
        self.estimate = x
        self.output = u
        self.known = {j - periods: v for j, v in known.items() if j >= periods}
        if self.delay:
            self.held = ahead[0]
            self.commanded = ahead[1:] + [u]
        else:
            self.held = u
        self.prior = self.Ad @ x + self.Bd * self.held
        self._predict_covariance()
        return u

    def _predict_covariance(self) -> None:
        if self.tracking:
            p = self.Ad @ self.P @ self.Ad.T + self.Qd
            self.P = 0.5 * (p + p.T)

    def _follow(self, target: float, x: np.ndarray, periods: int = 1) -> float:
        """The reference this period: the target, or (setpoint_rate > 0) a ramp from where
        the load was towards it, advanced by the time since the last step (``periods``: a
        loop that runs late must not ramp slower)."""
        rate = self.settings.setpoint_rate
        if rate <= 0.0:
            self.reference = target
            return target
        if self.reference is None:
            self.reference = float(self.Cx @ x)
        largest = rate * self.period * periods
        self.reference += max(-largest, min(largest, target - self.reference))
        return self.reference

    def restart(self) -> None:
        """Forget the estimate (the next measurement starts it again); keep the integrator."""
        self.prior = None


class PidLaw:
    """Discrete PID with clamped output and conditional-integration anti-windup."""

    def __init__(self, kp: float, ki: float, kd: float, limit: float, tau: float):
        self.kp, self.ki, self.kd, self.limit, self.tau = kp, ki, kd, limit, tau
        self.integral = 0.0
        self.derivative = 0.0
        self._previous = None

    def update(self, setpoint: float, measurement: float, dt: float,
               integrate: bool = True) -> float:
        """The output for this period; ``integrate`` False holds the integrator (the plant
        does not apply what we ask)."""
        error = setpoint - measurement
        if self._previous is not None and dt > 0.0:
            # derivative of the measurement (no kick on setpoint steps), first-order filtered
            raw = -(measurement - self._previous) / dt
            self.derivative += dt / (self.tau + dt) * (raw - self.derivative)
        self._previous = measurement
        unclamped = self.kp * error + self.ki * self.integral + self.kd * self.derivative
        output = max(-self.limit, min(self.limit, unclamped))
        # integrate only when that does not push further into the clamp
        if integrate and (output == unclamped or (unclamped > self.limit) != (error > 0.0)):
            self.integral += error * dt
        return output
