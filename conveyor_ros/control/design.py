"""State-feedback design from the paper's linear or linearized model (no ROS, no CAN).

``design(params, DesignOptions(...))`` discretizes the model at the controller's rate (zero-order
hold), keeps its controllable part, augments it with the integral of the load position error,
and computes

- the feedback gain: discrete LQR (``solve_discrete_are``) or pole placement (``place_poles``),
- the reference feedforward: the rest state and holding voltage of each setpoint,
- a steady-state Kalman filter (the DARE of the dual) on what the interface measures,

then ``margins`` (at the plant input: gain, phase, delay) and the step responses on the design
model and on the nonlinear plant (``step_on_model``, ``step_on_plant``, ``metrics``).

Why a controllable part: at an eq.-15 equilibrium the linearized LuGre bristle states move
exactly like their bodies (p_j' = v_j, so p_j - x_j never changes): those N + 1 directions are
uncontrollable, with eigenvalue 0, and no gain can move them. The design keeps a subset of the
physical states that spans the reachable subspace (the bristle states go; in the design model
they follow their bodies, p_j = x_j, which is the linearization's presliding spring sigma_0).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import scipy.linalg
import scipy.signal

from ..plant.backend import SensorModel, SimulatedConveyor
from ..plant.models import StateLayout, make_model
from ..plant.parameters import PlantParameters
from .law import MEASUREMENTS, StateFeedbackLaw, StateFeedbackSettings

DESIGN_MODELS = ('linear', 'linearized')
METHODS = ('lqr', 'poles')
#: LQR weights (Q diagonal per design state; 'integral' on xi, 'voltage' is R), chosen on the
#: nonlinear plant with N = 1 for a 0.5 m step at 24 V with the plant off the model by +-30 %
#: (benchmarks/controllers.py): the load position error and its integral dominate, a little
#: motor angle and velocity damp the belt, the voltage is cheap (the limit clamps it).
DEFAULT_WEIGHTS = {'x_m': 4e3, 'v_m': 80.0, 'theta': 4.0, 'omega': 0.03, 'integral': 3.5e4,
                   'voltage': 1.0}
#: measurement noise standard deviations (SI), the Kalman filter's R
DEFAULT_NOISE = {'motor_position': 1e-3, 'motor_velocity': 1e-2, 'load_position': 1e-3,
                 'motor_effort': 1e-2}
#: process noise: white voltage at the input (V) and a white force on the load (N, it stands
#: for the friction the design model lacks), the Kalman filter's Q
DEFAULT_PROCESS_NOISE = {'voltage': 0.5, 'force': 10.0}
SETTLE_BAND = 0.01  # m: "settled" is within 1 cm of the setpoint from then on
FINAL_AFTER = 5.0  # s: the steady-state error is the worst error from then on


@dataclasses.dataclass(frozen=True)
class DesignOptions:
    model: str = 'linear'
    rate_hz: float = 1000.0
    method: str = 'lqr'
    weights: dict = dataclasses.field(default_factory=dict)  # over DEFAULT_WEIGHTS
    poles: tuple = ()  # continuous-time closed-loop poles, rad/s (method 'poles'; () default)
    bandwidth: float = 6.0  # rad/s: default pole placement moves slower poles out to this
    measurements: tuple = MEASUREMENTS
    noise: dict = dataclasses.field(default_factory=dict)  # over DEFAULT_NOISE
    process_noise: dict = dataclasses.field(default_factory=dict)  # over DEFAULT_PROCESS_NOISE
    voltage_limit: float = 24.0
    input_delay: int = 0  # periods from a state to its command's first period (law.py)
    applied_offset: int = -1  # which period voltage_applied is for (law.py)
    alpha: float = 0.0
    q: float = 0.5


@dataclasses.dataclass
class DesignModel:
    """The controllable part of a model: dz/dt = A z + B V on the kept physical states; the
    full state is ``expand @ z``."""

    name: str
    params: PlantParameters
    A: np.ndarray
    B: np.ndarray
    states: list  # names of the kept states
    expand: np.ndarray  # full state = expand @ kept state
    full_states: list
    left_out: list  # one line per state left out: why, and what it follows in the design
    uncontrollable_eigenvalues: np.ndarray

    def output_matrix(self, measurements) -> np.ndarray:
        """C of the measurement vector on the kept states."""
        layout = StateLayout(self.params.sections)
        rows = {'motor_position': layout.motor_angle, 'motor_velocity': layout.motor_velocity,
                'load_position': layout.load_position, 'motor_effort': layout.armature_current}
        scale = {'motor_effort': self.params.torque_constant}
        full = np.zeros((len(measurements), len(self.full_states)))
        for i, name in enumerate(measurements):
            full[i, rows[name]] = scale.get(name, 1.0)
        return full @ self.expand


def controllable_basis(a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Orthonormal basis of the controllable subspace of (a, b), b one column (Arnoldi on the
    Krylov space, stopping when A v adds nothing new relative to |A|)."""
    n = a.shape[0]
    scale = np.linalg.norm(a, 2) + 1.0
    basis = [b[:, 0] / np.linalg.norm(b[:, 0])]
    while len(basis) < n:
        w = a @ basis[-1]
        for _ in range(2):  # twice: re-orthogonalization keeps the basis orthonormal
            for v in basis:
                w = w - (v @ w) * v
        if np.linalg.norm(w) <= tol * scale:
            break
        basis.append(w / np.linalg.norm(w))
    return np.array(basis).T


def design_model(params: PlantParameters, model: str, alpha: float = 0.0,
                 q: float = 0.5) -> DesignModel:
    if model not in DESIGN_MODELS:
        raise ValueError(f'model {model!r} is invalid: allowed one of {", ".join(DESIGN_MODELS)} '
                         f'(the nonlinear model is linearized by "linearized")')
    m = make_model(model, params, alpha=alpha, q=q)
    a, b, names = m.A, m.B, list(m.state_names)
    n = a.shape[0]
    basis = controllable_basis(a, b)
    # keep physical states, in layout order (positions, velocities, motor; bristles last),
    # while each adds a direction of the controllable subspace
    kept = []
    for i in range(n):
        trial = kept + [i]
        if np.linalg.matrix_rank(basis[trial, :], tol=1e-8) == len(trial):
            kept = trial
        if len(kept) == basis.shape[1]:
            break
    expand = basis @ np.linalg.inv(basis[kept, :])  # full = expand @ kept
    left = [i for i in range(n) if i not in kept]
    left_out = []
    for i in left:
        terms = [f'{expand[i, j]:+.4g} {names[kept[j]]}' for j in range(len(kept))
                 if abs(expand[i, j]) > 1e-9]
        relation = ' '.join(terms).lstrip('+') if terms else '0'
        left_out.append(f'{names[i]}: uncontrollable; in the design model {names[i]} = '
                        f'{relation.strip()}')
    complement = scipy.linalg.null_space(basis.T)
    eig_u = (np.linalg.eigvals(complement.T @ a @ complement) if complement.size
             else np.zeros(0))
    a_kept = a[kept, :] @ expand
    b_kept = b[kept, :]
    return DesignModel(model, params, a_kept, b_kept, [names[i] for i in kept], expand, names,
                       left_out, eig_u)


@dataclasses.dataclass
class Design:
    options: DesignOptions
    model: DesignModel
    settings: StateFeedbackSettings
    Ad: np.ndarray
    Bd: np.ndarray
    C: np.ndarray
    M: np.ndarray  # current-estimator gain
    K: np.ndarray
    Ki: float
    Cx: np.ndarray
    Nz: np.ndarray
    Nu: float
    controller_poles: np.ndarray  # z-plane, of the state + integrator loop
    observer_poles: np.ndarray  # z-plane, of the estimation error

    @property
    def period(self) -> float:
        return 1.0 / self.options.rate_hz

    @property
    def closed_loop_poles(self) -> np.ndarray:
        return np.concatenate([self.controller_poles, self.observer_poles])

    def law(self, **changes) -> StateFeedbackLaw:
        return StateFeedbackLaw(self.settings.replace(**changes) if changes else self.settings)


def _merged(defaults: dict, given: dict, what: str, allowed) -> dict:
    for name, value in given.items():
        if name not in allowed:
            raise ValueError(f'{what} {name!r} is invalid: allowed {", ".join(allowed)}')
        if not (math.isfinite(value) and value >= 0.0):
            raise ValueError(f'{what} {name}={value!r} is invalid: allowed a number >= 0')
    return {**defaults, **given}


def _discrete_noise(a: np.ndarray, g: np.ndarray, qc: np.ndarray, period: float) -> np.ndarray:
    """Van Loan: the covariance a white continuous noise G w (intensity qc) adds over a period."""
    n = a.shape[0]
    block = np.zeros((2 * n, 2 * n))
    block[:n, :n] = -a
    block[:n, n:] = g @ qc @ g.T
    block[n:, n:] = a.T
    phi = scipy.linalg.expm(block * period)
    ad_t = phi[n:, n:]
    q = ad_t.T @ phi[:n, n:]
    return 0.5 * (q + q.T)


def default_poles(a_aug: np.ndarray, period: float, bandwidth: float) -> np.ndarray:
    """z-plane poles for pole placement: every continuous open-loop pole slower than
    ``bandwidth`` moves out to it (spread by 10 % each, so none repeats), every pole gets at
    least 0.7 damping, the fast ones keep their speed."""
    z = np.linalg.eigvals(a_aug)
    s = np.log(z.astype(complex)) / period
    s = s[np.argsort(np.abs(s))]
    out, used = [], np.zeros(len(s), bool)
    slow = 0
    for i, si in enumerate(s):
        if used[i]:
            continue
        used[i] = True
        radius = abs(si)
        if radius < bandwidth:
            radius = bandwidth * (1.0 + 0.1 * slow)
            slow += 1
        if abs(si.imag) > 1e-6 * max(1.0, radius):
            partner = next((j for j in range(len(s)) if not used[j]
                            and abs(s[j] - np.conj(si)) < 1e-6 * max(1.0, radius)), None)
            if partner is not None:
                used[partner] = True
                damping = max(0.7, -si.real / abs(si)) if abs(si) else 0.7
                pole = radius * complex(-damping, math.sqrt(1.0 - damping ** 2))
                out += [pole, pole.conjugate()]
                continue
        out.append(-radius + 0j)
    return np.exp(np.array(out) * period)


def design(params: PlantParameters, options: DesignOptions = DesignOptions()) -> Design:
    if options.method not in METHODS:
        raise ValueError(f'method {options.method!r} is invalid: allowed one of '
                         f'{", ".join(METHODS)}')
    if not (options.rate_hz > 0.0 and math.isfinite(options.rate_hz)):
        raise ValueError(f'rate_hz {options.rate_hz!r} is invalid: allowed (0, inf) Hz')
    if not options.measurements or any(m not in MEASUREMENTS for m in options.measurements):
        raise ValueError(f'measurements {",".join(options.measurements)!r} are invalid: allowed '
                         f'names from {", ".join(MEASUREMENTS)}')
    dm = design_model(params, options.model, options.alpha, options.q)
    period = 1.0 / options.rate_hz
    n = len(dm.states)
    measurements = list(options.measurements)
    c = dm.output_matrix(measurements)
    layout = StateLayout(params.sections)
    cx = np.zeros(n)
    cx[dm.states.index('x_m')] = 1.0
    ad, bd, *_ = scipy.signal.cont2discrete((dm.A, dm.B, c, np.zeros((len(c), 1))), period,
                                            method='zoh')
    bd = bd[:, 0]

    # --- feedback on [state, w_k .. w_k+d-1, integral]: xi_k+1 = xi_k + T (r - C_x x_k);
    # with an input delay d the state is augmented by the voltages already commanded
    # (x_k+1 = A_d x_k + B_d w_k, w shifts, the new u_k is w_k+d)
    d = int(options.input_delay)
    if not 0 <= d <= 20:
        raise ValueError(f'input_delay {options.input_delay!r} is invalid: allowed 0 .. 20 '
                         f'periods')
    size = n + d + 1
    a_aug = np.zeros((size, size))
    a_aug[:n, :n] = ad
    b_aug = np.zeros((size, 1))
    if d:
        a_aug[:n, n] = bd
        for i in range(d - 1):
            a_aug[n + i, n + i + 1] = 1.0
        b_aug[n + d - 1, 0] = 1.0
    else:
        b_aug[:n, 0] = bd
    a_aug[n + d, :n] = -period * cx
    a_aug[n + d, n + d] = 1.0
    if options.method == 'lqr':
        weights = _merged(DEFAULT_WEIGHTS, options.weights, 'weight',
                          dm.states + ['integral', 'voltage'])
        q_full = np.diag([weights.get(name, 0.0) for name in dm.states] + [0.0] * d
                         + [weights['integral']])
        if weights['voltage'] <= 0.0:
            raise ValueError('weight voltage=0 is invalid: allowed a number > 0 (R of the LQR)')
        r = np.array([[weights['voltage']]])
        p = scipy.linalg.solve_discrete_are(a_aug, b_aug, q_full, r)
        gain = np.linalg.solve(r + b_aug.T @ p @ b_aug, b_aug.T @ p @ a_aug)[0]
    else:
        if options.weights:
            raise ValueError('--weights are for --method lqr; pole placement takes --poles')
        if options.poles:
            if len(options.poles) != n + 1:
                raise ValueError(f'{len(options.poles)} poles given: allowed {n + 1} (the '
                                 f'{n} design states {", ".join(dm.states)} and the integrator)')
            target = np.exp(np.array(options.poles, dtype=complex) * period)
            # the delay's states get poles near the origin (the delay itself; distinct, as
            # one input can place each pole once)
            target = np.concatenate([target, np.linspace(0.0, 0.01, d)])
        else:
            plain = np.zeros((n + 1, n + 1))
            plain[:n, :n], plain[n, :n], plain[n, n] = ad, -period * cx, 1.0
            target = np.concatenate([default_poles(plain, period, options.bandwidth),
                                     np.linspace(0.0, 0.01, d)])
        placed = scipy.signal.place_poles(a_aug, b_aug, target)
        gain = placed.gain_matrix[0]
    k, kw, ki = gain[:n], gain[n:n + d], float(gain[n + d])

    # --- feedforward: the rest state at x_m = 1 m and the voltage that holds it
    square = np.zeros((n + 1, n + 1))
    square[:n, :n] = ad - np.eye(n)
    square[:n, n] = bd
    square[n, :n] = cx
    rest = np.linalg.solve(square, np.append(np.zeros(n), 1.0))
    nz, nu = rest[:n], float(rest[n])

    # --- steady-state Kalman filter: DARE of the dual, a priori covariance P
    noise = _merged(DEFAULT_NOISE, options.noise, 'noise of', MEASUREMENTS)
    process = _merged(DEFAULT_PROCESS_NOISE, options.process_noise, 'process noise',
                      tuple(DEFAULT_PROCESS_NOISE))
    g_full = np.zeros((len(dm.full_states), 2))
    g_full[layout.armature_current, 0] = 1.0 / params.inductance  # voltage noise
    g_full[layout.load_velocity, 1] = 1.0 / params.load_mass  # force on the load
    kept_rows = [dm.full_states.index(name) for name in dm.states]
    g = g_full[kept_rows, :]
    qd = _discrete_noise(dm.A, g, np.diag([process['voltage'] ** 2, process['force'] ** 2]),
                         period)
    rv = np.diag([max(noise[name], 1e-12) ** 2 for name in measurements])
    pp = scipy.linalg.solve_discrete_are(ad.T, c.T, qd + 1e-15 * np.eye(n), rv)
    m_gain = pp @ c.T @ np.linalg.inv(c @ pp @ c.T + rv)

    controller_poles = np.linalg.eigvals(a_aug - b_aug @ gain[None, :])
    observer_poles = np.linalg.eigvals(ad @ (np.eye(n) - m_gain @ c))
    description = (f'{options.model} model, N = {params.sections}, {options.method}, '
                   f'{options.rate_hz:g} Hz')
    settings = StateFeedbackSettings(
        output_limit=options.voltage_limit, rate_hz=options.rate_hz, design=description,
        state_names=','.join(dm.states), measurements=','.join(measurements),
        plant_a=tuple(ad.ravel()), plant_b=tuple(bd), output_c=tuple(c.ravel()),
        observer_gain=tuple(m_gain.ravel()), process_covariance=tuple(qd.ravel()),
        noise_variance=tuple(np.diag(rv)), prior_covariance=tuple(pp.ravel()),
        feedback_gain=tuple(k), integral_gain=ki, input_delay=d, delay_gain=tuple(kw),
        applied_offset=int(options.applied_offset),
        load_row=tuple(cx), reference_state=tuple(nz), reference_voltage=nu)
    return Design(options, dm, settings, ad, bd, c, m_gain, k, ki, cx, nz, nu,
                  controller_poles, observer_poles)


# ------------------------------------------------------------------------------- analysis
def controller_matrices(settings: StateFeedbackSettings):
    """The controller as the law runs it, linear (unclamped, r = 0, every period measured):
    state s = [prior estimate, the voltages commanded for the next input_delay periods,
    integrator], s' = A_k s + B_k y, and w = C_k s + D_k y the voltage the plant holds over
    this period (the output itself when input_delay is 0). Read off the law's own step, one
    unit vector at a time, independently of how the design computed its gains."""
    law = StateFeedbackLaw(settings.replace(setpoint_rate=0.0, integral_limit=1000.0,
                                            output_limit=1000.0))
    n, d, m = law.n, law.delay, law.m
    size = n + d + 1
    eps = 1e-6  # small: nothing clamps

    def run(state, y):
        law.prior = state[:n].copy()
        law.commanded = list(state[n:n + d])
        law.integral = float(state[n + d])
        law.held, law.known = 0.0, {}
        law.P = law.P_steady.copy() if law.tracking else None
        law.step(y, 0.0)
        return (np.concatenate([law.prior, law.commanded, [law.integral]]), law.held)
    ak, bk = np.zeros((size, size)), np.zeros((size, m))
    ck, dk = np.zeros(size), np.zeros(m)
    for j in range(size):
        unit = np.zeros(size)
        unit[j] = eps
        after, held = run(unit, np.zeros(m))
        ak[:, j], ck[j] = after / eps, held / eps
    for j in range(m):
        unit = np.zeros(m)
        unit[j] = eps
        after, held = run(np.zeros(size), unit)
        bk[:, j], dk[j] = after / eps, held / eps
    return law, ak, bk, ck, dk


def closed_loop_matrix(settings: StateFeedbackSettings) -> np.ndarray:
    """The discrete closed loop of the design model and the controller as ``settings`` say
    (unclamped, r = 0), state [plant x, controller state (``controller_matrices``)]."""
    law, ak, bk, ck, dk = controller_matrices(settings)
    ad, bd, c = law.Ad, law.Bd, law.C
    top = np.hstack([ad + np.outer(bd, dk @ c), np.outer(bd, ck)])
    bottom = np.hstack([bk @ c, ak])
    return np.vstack([top, bottom])


def loop_transfer(settings: StateFeedbackSettings, omega: np.ndarray) -> np.ndarray:
    """L(e^{j omega T}) with the loop broken at the plant input (the voltage): plant
    P = (A_d, B_d, C), controller from y to the voltage it holds over each period, with its
    own commands fed to its estimator; the loop is 1 + L = 0."""
    law, ak, bk, ck, dk = controller_matrices(settings)
    ad, bd, c, n = law.Ad, law.Bd, law.C, law.n
    z = np.exp(1j * omega * law.period)
    eye_p, eye_k = np.eye(n), np.eye(len(ak))
    plant = np.linalg.solve(z[:, None, None] * eye_p - ad, np.broadcast_to(bd, (len(z), n))[..., None])
    y = np.einsum('mn,fnk->fmk', c, plant)  # (f, m, 1): y per unit u
    inner = np.linalg.solve(z[:, None, None] * eye_k - ak, np.einsum('nm,fmk->fnk', bk, y))
    u_out = np.einsum('n,fnk->fk', ck, inner)[:, 0] + np.einsum('m,fmk->fk', dk, y)[:, 0]
    return -u_out


@dataclasses.dataclass
class Margins:
    gain_margin_db: float  # upper: the loop gain may grow by this much
    gain_reduction_db: float  # lower: ... and shrink by this much (-inf: any); <= 0
    phase_margin_deg: float
    crossover: float  # rad/s, of the phase margin
    delay_margin: float  # s: extra delay at the plant input the loop tolerates

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def tolerated_periods(delay_margin: float, period: float) -> int:
    """Whole periods of extra delay within ``delay_margin`` (s): a delay of k periods is one
    the loop takes when k T < the margin."""
    if not math.isfinite(delay_margin):
        return 1000 if delay_margin > 0 else 0
    return max(0, math.ceil(delay_margin / period) - 1)


def margins(settings: StateFeedbackSettings, points: int = 40000) -> Margins:
    period = 1.0 / settings.rate_hz
    omega = np.logspace(-3, math.log10(math.pi / period * 0.9999), points)
    loop = loop_transfer(settings, omega)
    gains = []
    crossing = np.nonzero(np.sign(loop.imag[:-1]) != np.sign(loop.imag[1:]))[0]
    for i in crossing:
        f = loop.imag[i] / (loop.imag[i] - loop.imag[i + 1])
        re = loop.real[i] + f * (loop.real[i + 1] - loop.real[i])
        if re < 0.0:
            gains.append(-1.0 / re)
    upper = min((g for g in gains if g > 1.0), default=math.inf)
    lower = max((g for g in gains if g < 1.0), default=0.0)
    magnitude = np.abs(loop)
    phases, delays = [], []
    for i in np.nonzero(np.sign(magnitude[:-1] - 1.0) != np.sign(magnitude[1:] - 1.0))[0]:
        f = (magnitude[i] - 1.0) / (magnitude[i] - magnitude[i + 1])
        w = omega[i] + f * (omega[i + 1] - omega[i])
        value = loop[i] + f * (loop[i + 1] - loop[i])
        margin = math.degrees(math.atan2(value.imag, value.real)) + 180.0
        margin = (margin + 180.0) % 360.0 - 180.0
        phases.append((abs(margin), margin, w))
        if margin > 0:
            delays.append(math.radians(margin) / w)
    _, phase, crossover = min(phases, default=(0.0, math.inf, math.nan))
    return Margins(20 * math.log10(upper) if math.isfinite(upper) else math.inf,
                   20 * math.log10(lower) if lower > 0 else -math.inf, phase, crossover,
                   min(delays, default=math.inf))


# ------------------------------------------------------------------------------- responses
@dataclasses.dataclass
class Response:
    time: np.ndarray  # s
    load_position: np.ndarray  # m
    voltage: np.ndarray  # V held from each time on
    setpoint: float
    estimate_error: np.ndarray | None = None  # |x_m estimate - x_m| where known, m


def metrics(response: Response, band: float = SETTLE_BAND, after: float = FINAL_AFTER) -> dict:
    """Settling time to within ``band`` (from then on), overshoot past the setpoint (in the
    step's direction), the worst error from ``after`` on, and the peak |voltage|."""
    t, x, r = response.time, response.load_position, response.setpoint
    error = x - r
    outside = np.nonzero(np.abs(error) > band)[0]
    if not np.all(np.isfinite(x)):
        settling = math.inf
    elif len(outside) == 0:
        settling = 0.0
    elif outside[-1] == len(t) - 1:
        settling = math.inf  # not settled by the end
    else:
        settling = float(t[outside[-1] + 1])
    direction = math.copysign(1.0, r - x[0]) if r != x[0] else 1.0
    tail = t >= after
    return {'settling_time': settling,
            'overshoot': float(max(0.0, np.max(direction * error))),
            'final_error': float(np.max(np.abs(error[tail]))) if tail.any() else math.nan,
            'peak_voltage': float(np.max(np.abs(response.voltage)))}


def step_on_model(d: Design, setpoint: float = 0.5, duration: float = 6.0) -> Response:
    """The step as the design predicts it: the design model (linear) under the controller,
    clamped at the voltage limit as the node clamps."""
    law = d.law()
    steps = int(round(duration / d.period))
    x = np.zeros(len(d.Bd))
    times, loads, volts = [], [], []
    for k in range(steps + 1):
        y = d.C @ x
        # the plant holds w_k, the voltage commanded for this period (u itself without delay)
        u = (law.step(y, setpoint), law.held)[1] if k < steps else 0.0
        times.append(k * d.period)
        loads.append(float(d.Cx @ x))
        volts.append(u)
        x = d.Ad @ x + d.Bd * u
    return Response(np.array(times), np.array(loads), np.array(volts), setpoint)


def run_on_plant(controller, params: PlantParameters, rate_hz: float, duration: float,
                 sensors: SensorModel = SensorModel(), model: str = 'nonlinear',
                 setpoint: float = 0.5, truth=None) -> Response:
    """``controller(feedback) -> volts`` once per period against the simulated conveyor as the
    simulator node runs it (same backend: sensors, delay, voltage held over each period)."""
    period = 1.0 / rate_hz
    plant = SimulatedConveyor(params, model=model, step=period, period=period, sensors=sensors)
    plant.activate()
    steps = int(round(duration / period))
    times, loads, volts, errors = [], [], [], []
    for k in range(steps + 1):
        feedback = plant.read()
        u = float(controller(feedback)) if k < steps else 0.0
        times.append(k * period)
        loads.append(plant.plant.load_position)
        volts.append(u)
        if truth is not None:
            errors.append(truth(plant.plant))
        if k < steps:
            plant.write(u)
            plant.update(period)
            if plant.fault():
                loads[-1] = math.nan
                break
    return Response(np.array(times), np.array(loads), np.array(volts), setpoint,
                    np.array(errors) if truth is not None else None)


def state_feedback_controller(law: StateFeedbackLaw, setpoint: float):
    names = law.settings.measured

    def controller(feedback) -> float:
        y = np.array([{'motor_position': feedback.motor_angle,
                       'motor_velocity': feedback.motor_velocity,
                       'load_position': feedback.load_position,
                       'motor_effort': feedback.motor_torque}[name] for name in names])
        law.step(y, setpoint)
        return law.held  # the voltage commanded for this period (the output without delay)
    return controller


def step_on_plant(d: Design, params: PlantParameters | None = None, setpoint: float = 0.5,
                  duration: float = 6.0, sensors: SensorModel = SensorModel()) -> Response:
    """The step on the nonlinear plant (``params``: the true plant, default the design's),
    the voltage clamped at the limit."""
    law = d.law()
    return run_on_plant(state_feedback_controller(law, setpoint), params or d.model.params,
                        d.options.rate_hz, duration, sensors, setpoint=setpoint)


def pid_controller(pid, setpoint: float, rate_hz: float, pid_rate_hz: float = 100.0):
    """The example PID as its node runs it: at ``pid_rate_hz`` on load_position, its output
    held in between."""
    every = max(1, int(round(rate_hz / pid_rate_hz)))
    state = {'k': 0, 'u': 0.0}

    def controller(feedback) -> float:
        if state['k'] % every == 0:
            state['u'] = pid.update(setpoint, feedback.load_position, every / rate_hz)
        state['k'] += 1
        return state['u']
    return controller
