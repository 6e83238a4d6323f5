"""The paper's three models of the conveyor, for any number of sections N >= 1.

- ``NonlinearModel``: cubic springs and LuGre friction (eq. 2-13), 3N + 6 states.
- ``LinearizedModel``: the generalized Jacobian ``(1 - q) J- + q J+`` of the nonlinear model
  at an equilibrium (section 4), same 3N + 6 states.
- ``LinearModel``: no friction, linear springs (section 5), 2N + 5 states, y = [x_m, theta].

State layout (the linear model simply lacks the trailing p's)::

    [x_m, x_1..x_N, v_m, v_1..v_N, theta, omega, i_a, p_m, p_1..p_N]

Units: m, m/s, rad, rad/s, A, and m for the LuGre bristle states p.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from . import kernels
from .parameters import PlantParameters

MODEL_NAMES = ('nonlinear', 'linearized', 'linear')


@dataclasses.dataclass(frozen=True)
class StateLayout:
    """Where each quantity sits in the state vector for N sections."""

    sections: int

    @property
    def bodies(self) -> int:
        return self.sections + 1

    @property
    def load_position(self) -> int:
        return 0

    @property
    def load_velocity(self) -> int:
        return self.bodies

    @property
    def motor_angle(self) -> int:
        return 2 * self.bodies

    @property
    def motor_velocity(self) -> int:
        return 2 * self.bodies + 1

    @property
    def armature_current(self) -> int:
        return 2 * self.bodies + 2

    @property
    def bristles(self) -> int:
        """Index of p_m, the first LuGre state."""
        return 2 * self.bodies + 3

    def names(self, with_friction: bool = True) -> list[str]:
        n = self.sections
        names = (['x_m'] + [f'x_{j}' for j in range(1, n + 1)]
                 + ['v_m'] + [f'v_{j}' for j in range(1, n + 1)]
                 + ['theta', 'omega', 'i_a'])
        if with_friction:
            names += ['p_m'] + [f'p_{j}' for j in range(1, n + 1)]
        return names


def equilibrium(params: PlantParameters, alpha: float = 0.0) -> np.ndarray:
    """Eq. 15: every body at alpha, motor at alpha / r, at rest, no current, bristles relaxed."""
    layout = StateLayout(params.sections)
    z = np.zeros(3 * params.sections + 6)
    z[:layout.bodies] = alpha
    z[layout.motor_angle] = alpha / params.motor_radius
    return z


class _MotorTorque:
    """What every model has: the motor's torque K_m i_a from a state (``params``, ``layout``)."""

    def motor_torque(self, z: np.ndarray) -> float:
        return self.params.torque_constant * z[self.layout.armature_current]


class NonlinearModel(_MotorTorque):
    """Cubic springs + LuGre friction. ``friction=False`` drops friction (p' = 0, F_f = 0)."""

    name = 'nonlinear'

    def __init__(self, params: PlantParameters, friction: bool = True):
        self.params = params
        self.friction = friction
        self.layout = StateLayout(params.sections)
        self.n_states = 3 * params.sections + 6
        n = params.sections
        self._mass = np.array(params.masses, dtype=float)
        self._fc = np.array(params.coulomb_levels, dtype=float)
        self._fs = self._fc * params.stiction_ratio
        self._ks = np.full(n + 2, params.spring_k)
        self._bs = np.full(n + 2, params.spring_b)
        scal = np.zeros(kernels.N_SCALARS)
        scal[kernels.S_J] = params.hub_inertia
        scal[kernels.S_KM] = params.torque_constant
        scal[kernels.S_KB] = params.back_emf_constant
        scal[kernels.S_R] = params.resistance
        scal[kernels.S_L] = params.inductance
        scal[kernels.S_RADIUS] = params.motor_radius
        scal[kernels.S_SIGMA0] = params.lugre_sigma0
        scal[kernels.S_SIGMA1] = params.lugre_sigma1
        scal[kernels.S_FV] = params.viscous_friction
        scal[kernels.S_VS] = params.stribeck_velocity
        scal[kernels.S_FRICTION] = 1.0 if friction else 0.0
        self._scal = scal
        self._args = (self._mass, self._fc, self._fs, self._ks, self._bs, self._scal)

    @property
    def state_names(self) -> list[str]:
        return self.layout.names()

    def rhs(self, z: np.ndarray, voltage: float) -> np.ndarray:
        out = np.empty(self.n_states)
        kernels.rhs(np.asarray(z, dtype=float), float(voltage), *self._args, out)
        return out

    def jacobian(self, z: np.ndarray, side: float = 0.0) -> np.ndarray:
        """df/dz; at a zero velocity ``side`` = -1 gives J-, +1 gives J+ (0: their mean)."""
        out = np.empty((self.n_states, self.n_states))
        kernels.jacobian(np.asarray(z, dtype=float), *self._args, float(side), out)
        return out

    def input_matrix(self) -> np.ndarray:
        b = np.zeros(self.n_states)
        b[self.layout.armature_current] = 1.0 / self.params.inductance
        return b

    def stepper(self, step: float) -> 'NonlinearStepper':
        return NonlinearStepper(self, step)


class NonlinearStepper:
    """Fixed-step RODAS4 (see ``kernels.rodas4_advance``), input held over each step."""

    def __init__(self, model: NonlinearModel, step: float):
        self.model = model
        self.step = float(step)
        self._tail = model._args + (kernels.RODAS4_A, kernels.RODAS4_C, kernels.RODAS4_M)
        # Load the compiled kernel now (about 0.3 s from numba's cache), not in the first
        # real-time period: a scratch step on a copy of the rest state.
        self.advance(np.zeros(model.n_states), 0.0, 1)

    def advance(self, z: np.ndarray, voltage: float, steps: int = 1) -> bool:
        """Advance z in place; False if the state became non-finite (z then left at the last
        finite step). Called once per control period, so kept lean."""
        return kernels.rodas4_advance(z, float(voltage), self.step, int(steps), *self._tail)


class _LinearTimeInvariant(_MotorTorque):
    """Shared by the linear and linearized models: dz/dt = A z + B V, y = C z + D V."""

    name = 'lti'
    A: np.ndarray
    B: np.ndarray
    layout: StateLayout

    @property
    def n_states(self) -> int:
        return self.A.shape[0]

    @property
    def C(self) -> np.ndarray:
        c = np.zeros((2, self.n_states))
        c[0, self.layout.load_position] = 1.0
        c[1, self.layout.motor_angle] = 1.0
        return c

    @property
    def D(self) -> np.ndarray:
        return np.zeros((2, 1))

    def rhs(self, z: np.ndarray, voltage: float) -> np.ndarray:
        return self.A @ z + self.B[:, 0] * voltage

    def jacobian(self, z=None, side: float = 0.0) -> np.ndarray:
        return self.A

    def eigenvalues(self) -> np.ndarray:
        return np.linalg.eigvals(self.A)

    def stepper(self, step: float) -> 'ExactStepper':
        return ExactStepper(self, step)


class ExactStepper:
    """Zero-order-hold discretization: exact for an input held over each step."""

    def __init__(self, model: _LinearTimeInvariant, step: float):
        n = model.n_states
        augmented = np.zeros((n + 1, n + 1))
        augmented[:n, :n] = model.A
        augmented[:n, n] = model.B[:, 0]
        import scipy.linalg  # here, not at the top: the nonlinear plant alone needs no scipy.linalg
        phi = scipy.linalg.expm(augmented * step)
        self.Ad = phi[:n, :n]
        self.Bd = phi[:n, n]
        self.step = step

    def advance(self, z: np.ndarray, voltage: float, steps: int = 1) -> bool:
        new = z
        for _ in range(int(steps)):
            new = self.Ad @ new + self.Bd * voltage
        if not np.all(np.isfinite(new)):
            return False
        z[:] = new
        return True


class LinearizedModel(_LinearTimeInvariant):
    """Generalized Jacobian of the nonlinear model at z* (section 4, eq. 16).

    J- and J+ are the Jacobians with d|v|/dv = -1 and +1 at zero velocities; both are computed
    and kept, and A = (1 - q) J- + q J+. At every eq.-15 equilibrium they agree (p = 0 there).
    Since f(z*) = 0 and J z* = 0 at those equilibria, dz/dt = A z + B V holds in absolute
    coordinates, as the paper writes it.
    """

    name = 'linearized'

    def __init__(self, params: PlantParameters, alpha: float = 0.0, q: float = 0.5,
                 operating_point: np.ndarray | None = None):
        if not 0.0 <= q <= 1.0:
            raise ValueError(f'q = {q!r} is invalid: allowed [0, 1]')
        if not math.isfinite(alpha):
            raise ValueError(f'alpha = {alpha!r} is invalid: allowed a finite position in m')
        self.params = params
        self.layout = StateLayout(params.sections)
        self.alpha = alpha
        self.q = q
        nonlinear = NonlinearModel(params)
        self.operating_point = (equilibrium(params, alpha) if operating_point is None
                                else np.asarray(operating_point, dtype=float))
        self.J_minus = nonlinear.jacobian(self.operating_point, side=-1.0)
        self.J_plus = nonlinear.jacobian(self.operating_point, side=+1.0)
        self.A = (1.0 - q) * self.J_minus + q * self.J_plus
        self.B = nonlinear.input_matrix()[:, None]

    @property
    def state_names(self) -> list[str]:
        return self.layout.names()


class LinearModel(_LinearTimeInvariant):
    """Section 5: no friction, linear springs; A is the frictionless Jacobian without p."""

    name = 'linear'

    def __init__(self, params: PlantParameters):
        self.params = params
        self.layout = StateLayout(params.sections)
        n = 2 * params.sections + 5
        frictionless = NonlinearModel(params.replace(spring_b=0.0), friction=False)
        z0 = np.zeros(frictionless.n_states)
        self.A = frictionless.jacobian(z0)[:n, :n].copy()
        self.B = frictionless.input_matrix()[:n, None]

    @property
    def state_names(self) -> list[str]:
        return self.layout.names(with_friction=False)


def make_model(name: str, params: PlantParameters, alpha: float = 0.0, q: float = 0.5):
    if name == 'nonlinear':
        return NonlinearModel(params)
    if name == 'linearized':
        return LinearizedModel(params, alpha=alpha, q=q)
    if name == 'linear':
        return LinearModel(params)
    raise ValueError(f'model {name!r} is invalid: allowed one of {", ".join(MODEL_NAMES)}')
