"""Stepping a model in fixed steps (the real-time path) and a stiff reference solver."""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..config import ParameterError, Settings, setting
from .models import MODEL_NAMES, StateLayout, make_model
from .parameters import PlantParameters

DEFAULT_STEP = 1e-3  # s; the simulator node's default integration step (one per 1 kHz period)
_BIG = 1e9  # bounds of initial values: any finite value a user means
MAX_ACTUATION_DELAY = 50  # control periods: far beyond any rig's (a few), still a short FIFO


def _initial(unit: str, description: str):
    return setting(0.0, description, unit=unit, min=-_BIG, max=_BIG, read_only=True)


@dataclasses.dataclass(frozen=True)
class SimulationSettings(Settings):
    """How the plant is simulated: which model, the step, the linearization, the start."""

    model: str = setting('nonlinear', "which of the paper's models runs", choices=MODEL_NAMES,
                         read_only=True)
    integration_step: float = setting(DEFAULT_STEP, 'fixed integration step; a whole fraction '
                                      'of 1/rate_hz', unit='s', min=0.0, max=0.01,
                                      min_inclusive=False, read_only=True)
    linearization_alpha: float = setting(0.0, 'equilibrium alpha of the linearized model '
                                         '(eq. 15)', unit='m', min=-1e6, max=1e6, read_only=True)
    linearization_q: float = setting(0.5, 'generalized Jacobian weight q', min=0.0, max=1.0,
                                     read_only=True)
    actuation_delay: int = setting(0, 'a command written in period k is applied to the plant '
                                   'in period k + this (a rig\'s timing, from conveyor-model '
                                   'fit); faults and stops act at once', unit='periods', min=0,
                                   max=MAX_ACTUATION_DELAY, read_only=True)
    initial_load_position: float = _initial('m', 'x_m at start and after ~/reset')
    initial_motor_angle: float = _initial('rad', 'theta at start and after ~/reset')
    initial_load_velocity: float = _initial('m/s', 'v_m at start')
    initial_motor_velocity: float = _initial('rad/s', 'omega at start')
    initial_armature_current: float = _initial('A', 'i_a at start')
    initial_section_positions: tuple[float, ...] = setting(
        (), 'x_1..x_N at start (empty: all 0)', unit='m', read_only=True)

    def initial_state(self) -> 'InitialState':
        return InitialState(self.initial_load_position, self.initial_motor_angle,
                            self.initial_load_velocity, self.initial_motor_velocity,
                            self.initial_armature_current, self.initial_section_positions)


@dataclasses.dataclass(frozen=True)
class InitialState:
    """Initial conditions (SI); sections start at rest at ``section_positions`` (0 if empty)."""

    load_position: float = 0.0  # m
    motor_angle: float = 0.0  # rad
    load_velocity: float = 0.0  # m/s
    motor_velocity: float = 0.0  # rad/s
    armature_current: float = 0.0  # A
    section_positions: tuple = ()  # m, N values or empty

    def vector(self, sections: int, n_states: int) -> np.ndarray:
        layout = StateLayout(sections)
        z = np.zeros(n_states)
        if self.section_positions:
            if len(self.section_positions) != sections:
                raise ParameterError('initial_section_positions', list(self.section_positions),
                                     f'0 or {sections} values (one per section)')
            z[1:layout.bodies] = self.section_positions
        z[layout.load_position] = self.load_position
        z[layout.motor_angle] = self.motor_angle
        z[layout.load_velocity] = self.load_velocity
        z[layout.motor_velocity] = self.motor_velocity
        z[layout.armature_current] = self.armature_current
        if not np.all(np.isfinite(z)):
            raise ParameterError('initial state', z.tolist(), 'finite values')
        return z


def steps_in(duration: float, step: float) -> int:
    """Whole steps in ``duration``; refuses durations that are not a whole number of steps."""
    count = round(duration / step)
    if count < 0 or abs(count * step - duration) > 1e-9 * max(1.0, duration):
        raise ValueError(f'duration {duration!r} s is not a whole number of {step!r} s steps')
    return int(count)


class Plant:
    """One conveyor model advanced in fixed steps of simulation time, input held per step.

    This is what the simulator node and the drive emulators drive in real time.
    """

    def __init__(self, params: PlantParameters, model: str = 'nonlinear',
                 step: float = DEFAULT_STEP, initial: InitialState = InitialState(),
                 alpha: float = 0.0, q: float = 0.5):
        SimulationSettings(model=model, integration_step=step)  # the same rules as the node's
        self.params = params
        self.model_name = model
        self.model = make_model(model, params, alpha=alpha, q=q)
        self.layout = StateLayout(params.sections)
        self.step = step
        self.initial = initial
        self._stepper = self.model.stepper(step)
        self._initial_vector = initial.vector(params.sections, self.model.n_states)
        self.reset()

    def reset(self) -> None:
        self.state = self._initial_vector.copy()
        self.steps_taken = 0
        self.finite = True

    @property
    def time(self) -> float:
        """Simulation time in s (an integer count of steps times the step, so no drift)."""
        return self.steps_taken * self.step

    def advance(self, voltage: float, duration: float) -> bool:
        """Advance whole steps covering ``duration`` with voltage (V) held; False if non-finite."""
        return self.advance_steps(voltage, steps_in(duration, self.step))

    def advance_steps(self, voltage: float, count: int = 1) -> bool:
        if not self.finite:
            return False
        if not math.isfinite(voltage):
            raise ValueError(f'voltage {voltage!r} is not finite')
        # the steppers leave the state at its last finite value when a step blows up
        self.finite = self._stepper.advance(self.state, voltage, count)
        if self.finite:
            self.steps_taken += count
        return self.finite

    def _get(self, index: int) -> float:
        return float(self.state[index])

    motor_angle = property(lambda self: self._get(self.layout.motor_angle))
    motor_velocity = property(lambda self: self._get(self.layout.motor_velocity))
    armature_current = property(lambda self: self._get(self.layout.armature_current))
    load_position = property(lambda self: self._get(self.layout.load_position))
    load_velocity = property(lambda self: self._get(self.layout.load_velocity))

    @property
    def motor_torque(self) -> float:
        return self.params.torque_constant * self.armature_current


@dataclasses.dataclass
class Trajectory:
    model: str
    time: np.ndarray  # (T,) s
    states: np.ndarray  # (T, n) in the model's state layout
    voltage: np.ndarray  # (T,) V applied from each time on
    state_names: list

    def column(self, name: str) -> np.ndarray:
        return self.states[:, self.state_names.index(name)]


def simulate(model: str, params: PlantParameters, duration: float, voltage,
             initial: InitialState = InitialState(), step: float = DEFAULT_STEP,
             alpha: float = 0.0, q: float = 0.5, record_every: int = 1) -> Trajectory:
    """Fixed-step run: the input is sampled at each step's start and held (as the node does)."""
    plant = Plant(params, model, step, initial, alpha, q)
    total = steps_in(duration, step)
    times, states = [0.0], [plant.state.copy()]
    for k in range(total):
        plant.advance_steps(float(voltage(k * step)))
        if (k + 1) % record_every == 0 or k + 1 == total:
            times.append(plant.time)
            states.append(plant.state.copy())
    applied = np.array([float(voltage(t)) for t in times])
    return Trajectory(model, np.array(times), np.array(states), applied, plant.model.state_names)


def reference(model: str, params: PlantParameters, duration: float, voltage,
              initial: InitialState = InitialState(), times: np.ndarray | None = None,
              method: str = 'Radau', rtol: float = 1e-10, atol: float = 1e-12,
              alpha: float = 0.0, q: float = 0.5) -> Trajectory:
    """Tight-tolerance stiff solution with scipy's solve_ivp, restarted at every input change."""
    # imported here: scipy.integrate (and scipy.special under it) takes longer to import than
    # the whole real-time plant, which never needs it
    import scipy.integrate
    m = make_model(model, params, alpha=alpha, q=q)
    z = initial.vector(params.sections, m.n_states)
    if times is None:
        times = np.linspace(0.0, duration, int(round(duration * 1000)) + 1)
    edges = sorted({0.0, duration, *[t for t in voltage.breakpoints() if 0.0 < t < duration]})
    out = np.empty((len(times), m.n_states))
    jac = (lambda t, y: m.jacobian(y)) if method in ('Radau', 'BDF', 'LSODA') else None
    for start, end in zip(edges[:-1], edges[1:]):
        u = float(voltage(start))
        mask = (times >= start) & (times <= end)
        t_eval = np.unique(np.append(times[mask], end))  # end last, to restart from
        solution = scipy.integrate.solve_ivp(
            lambda t, y, u=u: m.rhs(y, u), (start, end), z, method=method, rtol=rtol, atol=atol,
            jac=jac, t_eval=t_eval)
        if not solution.success:
            raise RuntimeError(f'reference solver failed: {solution.message}')
        out[mask] = solution.y.T[:int(mask.sum())]
        z = solution.y[:, -1]
    applied = np.array([float(voltage(t)) for t in times])
    return Trajectory(model, times, out, applied, m.state_names)
