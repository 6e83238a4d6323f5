"""``conveyor-model design``: a state-feedback controller (handler in ``control/cli.py``)."""
from __future__ import annotations

from ..plant.argtypes import positive_float, positive_int
from .common import handler

#: ``control.design.DESIGN_MODELS`` / ``METHODS`` and ``control.law.MEASUREMENTS``, here so
#: that building the parser does not load control (design.py loads scipy.signal);
#: test_design.py checks they agree
DESIGN_MODELS = ('linear', 'linearized')
METHODS = ('lqr', 'poles')
MEASUREMENTS = ('motor_position', 'motor_velocity', 'load_position', 'motor_effort')
SETPOINT = 0.5  # m: the step of the predictions, and the node's setpoint in the file


def add_subcommands(subparsers) -> None:
    p = subparsers.add_parser(
        'design', help='a state-feedback controller (LQR or poles, Kalman filter) as a params '
        'file', description='Discrete design at the controller rate on the linear or '
        'linearized model (its controllable part): state feedback plus an integral of the '
        'load position error, reference feedforward, a steady-state Kalman filter on the '
        'measurements; the params file runs in state_feedback_controller as it is.')
    p.add_argument('--model', choices=DESIGN_MODELS, required=True)
    p.add_argument('--sections', '-N', type=positive_int, default=None,
                   help='belt sections N (default from the parameters: 1)')
    p.add_argument('--params', help='a ROS 2 params YAML of the plant (e.g. config/conveyor.yaml '
                   'or a fitted.yaml)')
    p.add_argument('--alpha', type=float, default=0.0, help='linearized: equilibrium, m')
    p.add_argument('--q', type=float, default=0.5, help='linearized: generalized-Jacobian weight')
    p.add_argument('--rate-hz', type=positive_float, default=1000.0,
                   help='controller rate = the interface\'s rate_hz (default 1000)')
    p.add_argument('--method', choices=METHODS, default='lqr')
    p.add_argument('--weights', action='append', default=[], metavar='NAME=W[,NAME=W]',
                   help='LQR: Q weights by design state (x_m, v_m, theta, omega, i_a, x_1, ...), '
                   '"integral" for the integrator, "voltage" for R (defaults in '
                   'conveyor_ros/control/design.py)')
    p.add_argument('--poles', action='append', default=[], metavar='S[,S...]',
                   help='poles: the continuous-time closed-loop poles, rad/s, one per design '
                   'state and one for the integrator (default: from --bandwidth)')
    p.add_argument('--bandwidth', type=positive_float, default=6.0,
                   help='poles without --poles: slower open-loop poles move out to this, rad/s')
    p.add_argument('--measure', default=','.join(MEASUREMENTS),
                   help=f'what the observer uses, from {",".join(MEASUREMENTS)} (default all; '
                   f'leave out load_position where the drive has no load sensor)')
    p.add_argument('--noise', action='append', default=[], metavar='NAME=STD',
                   help='measurement noise std. dev. by measurement name, SI (Kalman R)')
    p.add_argument('--process-noise', action='append', default=[], metavar='NAME=STD',
                   help='voltage=V (at the input) and force=N (on the load), Kalman Q')
    p.add_argument('--input-delay', type=int, default=None, metavar='D',
                   help="periods from a joint state to the period its command is first held "
                   "over, the io_delay the node reports (default: the params file's "
                   "actuation_delay, a rig's as conveyor-model fit writes it into fitted.yaml; "
                   "0 without one)")
    p.add_argument('--applied-offset', type=int, default=-1, metavar='A',
                   help='voltage_applied with a joint state is the voltage of the period '
                   'starting A periods after it: -1 on both nodes (the period that ends at '
                   'the state; default); for records of other interfaces')
    p.add_argument('--voltage-limit', type=positive_float, default=24.0,
                   help='the output clamp, V (the node\'s output_limit)')
    p.add_argument('--integral-limit', type=positive_float, default=None,
                   help='the integrator contributes at most this, V (default: the tuned one)')
    p.add_argument('--setpoint-rate', type=float, default=None,
                   help='the reference ramps to a new setpoint this fast, m/s (0: a step; '
                   'default: the tuned one)')
    p.add_argument('--setpoint', type=float, default=SETPOINT,
                   help=f'the step of the predictions, m, and the node\'s setpoint (default '
                   f'{SETPOINT:g})')
    p.add_argument('--duration', type=positive_float, default=6.0,
                   help='length of the predicted steps, s')
    p.add_argument('--out', required=True, help='the controller params YAML to write')
    p.add_argument('--json', action='store_true', help='the result as JSON on standard output')
    p.add_argument('--plot', help='PNG: the step on the design model and on the nonlinear plant')
    p.add_argument('--force', action='store_true',
                   help='write --out even when the step does not settle on the nonlinear plant '
                   'or needs more than --voltage-limit (a warning still; exit status 0)')
    p.set_defaults(func=handler('conveyor_ros.control.cli', 'cmd_design'))
