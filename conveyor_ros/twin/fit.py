"""Identification: the plant parameters that make the model reproduce a record.

Nonlinear least squares (``scipy.optimize.least_squares``, trust-region reflective, bounded) on
the simulated output error, each signal normalized by its spread, ``||y - mean(y)||``, so the
cost is the sum of the signals' squared NRMSE. Positive parameters are fitted as logarithms
(relative steps, positivity for free, bounds at 1/1000 and 1000 times the start); ``spring_b``,
which may be negative, and initial states as they are.

Two stages, because the output error of a long record with stick-slip is not convex in the
parameters: a slightly wrong friction level makes the load stick a period earlier or later,
and from there the simulated and the measured run part ways for good.

1. **Segment-wise**: the record is cut into segments (``segment``, 1 s), and at every segment
   start the simulated state is moved onto the measured one (theta, x_m, omega, current where
   recorded; the unmeasured section positions and speeds dragged along, the bristle states
   kept, ``_batch.reset_to_measured``). No simulated run can part ways with the data for more
   than a segment, so this cost is close to convex; it brings the parameters into the basin.
   (It is slightly biased: each reset takes a noisy sample for the truth.)
2. **Single-shooting polish**: one run per record over the whole record from its start, what
   ``validate`` measures, from stage 1's estimate; its Jacobian gives the covariance.

The measured start positions (theta, x_m) are unknowns too, "estimated along": a single noisy,
quantized first sample is not the start, and a position error there never decays (friction
holds it and a spring stays stretched by it), so it would bend the parameters. So are the
motor's start speed and current where the record does not measure them.

Sensitivities: forward finite differences over the compiled stepper, all runs of one
Jacobian in one batch spread over the cores (``_batch``); both stages cost (free values + 1)
record simulations per Jacobian. A perturbed run that becomes non-finite gives no derivative
(its clipped residual over a 1e-6 step was once taken for one, and steered the fit to the edge
of what the model can simulate): that column is a backward difference, or zero.

The covariance's Jacobian is checked: central differences at two steps (1e-4 and 1e-3,
relative), which must agree within 5 % and whose runs must all stay finite. With stick-slip
the outputs are only piecewise smooth in some parameters (a load that sticks a period
earlier), and a derivative that changes with its step is no basis for an interval: such a
parameter is flagged and gets none. So is an interval narrower than 1e-8 (relative), below
what the fit resolves.

The weak pull towards the start (``PRIOR``) biases a parameter the record barely shows; one
Gauss-Newton step on the outputs alone takes it back where that matters.

95 % intervals: from the Jacobian at the optimum, as a sandwich covariance whose middle term
is estimated from the residuals themselves (Newey-West, Bartlett window, the window from the
residuals' autocorrelation), over the scores of all signals at each sample summed: residuals
of a quantized angle or of a stuck load are neither white nor independent across signals
(one trajectory error moves theta and x_m alike), and the plain s^2 (J'J)^-1 would claim far
too much. Over 20 PRBS records (``benchmarks/fit_coverage.py``, seeds 100-119) they covered
the truth in 97 % of 120 cases; with a middle term per signal, the cross terms left out, in
87 % (83 % on seeds 0-19).

Flags: a parameter is not identifiable when its interval is wider than its estimate, when it
correlates beyond 0.99 with another, when the record does not move the outputs with it, alone
or together with others (a null direction of the Jacobian, e.g. torque_constant, resistance
and inductance scaled together when the current is not recorded), or when its derivative
fails the check above; weakly identified when a 10 % change of it moves the outputs by less
than 1e-3 of their spread (section_mass from a slow sine): its interval then holds only as far
as the model is exact. A fit that leaves theta or x_m below what a validation asks (95 %,
90 %), or any signal worse than the start, says so.
"""
from __future__ import annotations

from .fit_problem import (
    CORRELATION_LIMIT,
    INITIAL_NAMES,
    NULL_EIGENVALUE,
    PARAMETER_NAMES,
    PRIOR,
    Z95,
    FitError,
    FitResult,
    Options,
    Problem,
    Unknown,
    _cost,
    _finite_residual,
    delay_shifts,
    initial_index,
    initial_state,
    parse_free,
    plant_metadata,
)
from .fit_report import (
    CHECK_STEPS,
    DERIVATIVE_LIMIT,
    FD_STEP,
    RESOLUTION,
    WEAK,
    _covariance,
    _gauss_newton_step,
    _identifiability,
    _newey_west,
    _nrmse_warnings,
    _window,
    fd_steps,
)
from .fit_solve import MAX_DELAY_FITS, _SingleShooting, _stages, run

__all__ = [
    'PARAMETER_NAMES',
    'INITIAL_NAMES',
    'Z95',
    'PRIOR',
    'CORRELATION_LIMIT',
    'NULL_EIGENVALUE',
    'plant_metadata',
    'FitError',
    'Unknown',
    'parse_free',
    'initial_index',
    'initial_state',
    'Options',
    'FitResult',
    'Problem',
    'delay_shifts',
    '_finite_residual',
    '_cost',
    'FD_STEP',
    'CHECK_STEPS',
    'DERIVATIVE_LIMIT',
    'RESOLUTION',
    'WEAK',
    'fd_steps',
    '_gauss_newton_step',
    '_nrmse_warnings',
    '_covariance',
    '_window',
    '_newey_west',
    '_identifiability',
    '_SingleShooting',
    '_stages',
    'MAX_DELAY_FITS',
    'run',
]
