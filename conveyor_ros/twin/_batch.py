"""Many runs of the nonlinear plant at once, for the identification's model evaluations.

One call simulates a batch of B parameter sets, each over S segments of a record (multiple
shooting: every segment from its own start state), and returns the outputs at the record's
sample times and each segment's end state. The stepper is the plant's own compiled RODAS4
(``kernels.rodas4_advance``), so a fit sees exactly what the simulator node runs. The B x S
runs are independent, so they are spread over the CPU cores (numba ``prange``): a
finite-difference Jacobian is one call.
"""
import math

from ..plant import kernels
from ..plant._jit import njit as _jit

try:
    from numba import njit, prange

    def _parallel(function):
        return njit(cache=True, parallel=True, error_model='numpy')(function)
except ImportError:  # pragma: no cover - without numba the same code runs as plain Python
    prange = range

    def _parallel(function):
        return function


@_parallel
def run_segments(starts, seg_begin, seg_end, seg_next, sample_step, sample_volt, out_index, h,
                 mass, fc, fs, ks, bs, scal, coef_a, coef_c, coef_m, outputs, ends):
    """Simulate every (parameter set b, segment s) pair.

    starts (B, S, n): start states; segment s covers samples seg_begin[s] .. seg_end[s] - 1
    and, when seg_next[s] >= 0, runs on to sample seg_end[s] (the next segment's first), whose
    state goes to ends[b, s]. Between samples k and k + 1 the voltage sample_volt[k] is held
    for sample_step[k + 1] - sample_step[k] steps of h. outputs (B, K, n_out) get the states
    out_index at each sample; NaN once a run has become non-finite.
    """
    n_batch, n_seg = starts.shape[0], starts.shape[1]
    n_out = out_index.shape[0]
    for task in prange(n_batch * n_seg):
        b = task // n_seg
        s = task - b * n_seg
        z = starts[b, s].copy()
        ok = True
        last = seg_end[s] if seg_next[s] >= 0 else seg_end[s] - 1
        for k in range(seg_begin[s], seg_end[s]):
            for o in range(n_out):
                outputs[b, k, o] = z[out_index[o]] if ok else math.nan
            if k < last and ok:
                steps = sample_step[k + 1] - sample_step[k]
                ok = kernels.rodas4_advance(z, sample_volt[k], h, steps, mass[b], fc[b], fs[b],
                                            ks[b], bs[b], scal[b], coef_a, coef_c, coef_m)
        if seg_next[s] >= 0:
            for q in range(z.shape[0]):
                ends[b, s, q] = z[q] if ok else math.nan


@_jit
def reset_to_measured(z, measured, radius, sections):
    """Move the state z (in place) onto the measurements ``measured`` = (theta, omega,
    current, x_m, v_m), NaN where not measured. The unmeasured section positions and speeds
    are dragged along (spread between the load and the belt's contact point r theta as the
    two move), so no spring gets a jolt; the bristle states stay."""
    nb = sections + 1
    th, om, ia, v0 = 2 * nb, 2 * nb + 1, 2 * nb + 2, nb
    d_theta = measured[0] - z[th]
    d_x = measured[3] - z[0]
    if math.isnan(d_theta) and math.isnan(d_x):
        d_theta = 0.0
        d_x = 0.0
    elif math.isnan(d_theta):
        d_theta = d_x / radius
    elif math.isnan(d_x):
        d_x = radius * d_theta
    d_omega = 0.0 if math.isnan(measured[1]) else measured[1] - z[om]
    d_v = radius * d_omega if math.isnan(measured[4]) else measured[4] - z[v0]
    z[th] += d_theta
    z[0] += d_x
    z[om] += d_omega
    z[v0] += d_v
    for j in range(1, nb):
        share = j / nb
        z[j] += d_x + share * (radius * d_theta - d_x)
        z[v0 + j] += d_v + share * (radius * d_omega - d_v)
    if not math.isnan(measured[2]):
        z[ia] = measured[2]


@_parallel
def run_with_resets(starts, rec_begin, rec_end, resets, measured, sample_step, sample_volt,
                    out_index, h, mass, fc, fs, ks, bs, scal, coef_a, coef_c, coef_m, outputs):
    """Like ``run_segments`` with one segment per record, but at every sample k with
    ``resets[k]`` the state is first moved onto the measurements there (segment-wise fitting:
    no run can part ways with the data for longer than a segment). starts (B, R, n)."""
    n_batch, n_rec = starts.shape[0], starts.shape[1]
    n_out = out_index.shape[0]
    sections = mass.shape[1] - 1
    for task in prange(n_batch * n_rec):
        b = task // n_rec
        r = task - b * n_rec
        z = starts[b, r].copy()
        ok = True
        for k in range(rec_begin[r], rec_end[r]):
            if resets[k] and k > rec_begin[r] and ok:
                reset_to_measured(z, measured[k], scal[b, kernels.S_RADIUS], sections)
            for o in range(n_out):
                outputs[b, k, o] = z[out_index[o]] if ok else math.nan
            if k + 1 < rec_end[r] and ok:
                steps = sample_step[k + 1] - sample_step[k]
                ok = kernels.rodas4_advance(z, sample_volt[k], h, steps, mass[b], fc[b], fs[b],
                                            ks[b], bs[b], scal[b], coef_a, coef_c, coef_m)


@_parallel
def run_lti(starts, seg_begin, seg_end, seg_next, resets, measured, sample_step, sample_volt,
            out_index, ad, bd, radius, sections, outputs, ends):
    """``run_segments`` for a linear model, z <- Ad z + Bd V per step (the exact zero-order
    hold; ad (B, n, n), bd (B, n) per parameter set), with the resets of
    ``run_with_resets`` where ``resets[k]`` (a segment's own first sample never). Compiled:
    the same loop in numpy spent its time in per-sample calls (a linear fit was 6-14x slower
    than a nonlinear one)."""
    n_batch, n_seg = starts.shape[0], starts.shape[1]
    n_out = out_index.shape[0]
    n = starts.shape[2]
    for task in prange(n_batch * n_seg):
        b = task // n_seg
        s = task - b * n_seg
        z = starts[b, s].copy()
        new = z.copy()
        ok = True
        last = seg_end[s] if seg_next[s] >= 0 else seg_end[s] - 1
        for k in range(seg_begin[s], seg_end[s]):
            if resets[k] and k > seg_begin[s] and ok:
                reset_to_measured(z, measured[k], radius[b], sections)
            for o in range(n_out):
                outputs[b, k, o] = z[out_index[o]] if ok else math.nan
            if k < last and ok:
                volt = sample_volt[k]
                for _ in range(sample_step[k + 1] - sample_step[k]):
                    for i in range(n):
                        acc = bd[b, i] * volt
                        for j in range(n):
                            acc += ad[b, i, j] * z[j]
                        new[i] = acc
                    for i in range(n):
                        z[i] = new[i]
                for i in range(n):
                    if not math.isfinite(z[i]):
                        ok = False
        if seg_next[s] >= 0:
            for q in range(n):
                ends[b, s, q] = z[q] if ok else math.nan
