"""Compiled kernels of the nonlinear conveyor model: right-hand side, partial derivatives,
dense Jacobian and the real-time RODAS4 step.

State layout for N sections (nb = N + 1 bodies, body 0 is the load, bodies 1..N the sections)::

    [x_0 .. x_N,  v_0 .. v_N,  theta, omega, i_a,  p_0 .. p_N]      (3N + 6 states)

Springs, N + 2 of them, F(d) = k d + b d^3, packed as ``ks``/``bs`` in this order::

    0: motor--load (k0)   1: load--s1 (km)   2..N: s_{j-1}--s_j (k_j)   N+1: s_N--motor (kN)

The motor sees the full cubic tension of its two springs (T1 = F(x_m - r theta),
T2 = F(r theta - x_N)), not the paper's linear-only eq. 9: that keeps action = reaction
(see ``test_plant_models.py::test_spring_forces_balance``).

``scal`` packs the scalar parameters; indices below.
"""
import math

import numpy as np

from ._jit import njit

S_J, S_KM, S_KB, S_R, S_L, S_RADIUS, S_SIGMA0, S_SIGMA1, S_FV, S_VS, S_FRICTION = range(11)
N_SCALARS = 11


@njit
def _lugre(v, p, fc, fs, sigma0, sigma1, fv, vs, sign_at_zero):
    """LuGre friction of one body: (p', F_f, dp'/dv, dp'/dp, dF_f/dv, dF_f/dp).

    ``sign_at_zero`` is d|v|/dv at v == 0: -1 gives the left Jacobian, +1 the right one.
    """
    stribeck = math.exp(-(v / vs) ** 2)
    g = (fc + (fs - fc) * stribeck) / sigma0
    if v > 0.0:
        sign = 1.0
    elif v < 0.0:
        sign = -1.0
    else:
        sign = sign_at_zero
    a = abs(v) / g
    pdot = v - a * p
    force = sigma0 * p + sigma1 * pdot + fv * v
    dg_dv = (fs - fc) * stribeck * (-2.0 * v / (vs * vs)) / sigma0
    da_dv = sign / g - abs(v) * dg_dv / (g * g)
    dpdot_dv = 1.0 - p * da_dv
    dpdot_dp = -a
    return pdot, force, dpdot_dv, dpdot_dp, sigma1 * dpdot_dv + fv, sigma0 + sigma1 * dpdot_dp


@njit
def rhs(z, voltage, mass, fc, fs, ks, bs, scal, out):
    """out = dz/dt of the nonlinear model at state z and input voltage (V)."""
    nb = mass.shape[0]
    n = nb - 1
    v0, th, om, ia, p0 = nb, 2 * nb, 2 * nb + 1, 2 * nb + 2, 2 * nb + 3
    r = scal[S_RADIUS]
    friction = scal[S_FRICTION] != 0.0
    for k in range(nb):
        out[v0 + k] = 0.0
    # chain springs between body j and j + 1
    for j in range(n):
        d = z[j + 1] - z[j]
        f = ks[j + 1] * d + bs[j + 1] * d * d * d
        out[v0 + j] += f
        out[v0 + j + 1] -= f
    d = z[0] - r * z[th]
    tension1 = ks[0] * d + bs[0] * d * d * d
    out[v0] -= tension1
    d = r * z[th] - z[n]
    tension2 = ks[n + 1] * d + bs[n + 1] * d * d * d
    out[v0 + n] += tension2
    for k in range(nb):
        v = z[v0 + k]
        out[k] = v
        if friction:
            pdot, force, _a, _b, _c, _d = _lugre(v, z[p0 + k], fc[k], fs[k], scal[S_SIGMA0],
                                                 scal[S_SIGMA1], scal[S_FV], scal[S_VS], 0.0)
            out[p0 + k] = pdot
            out[v0 + k] -= force
        else:
            out[p0 + k] = 0.0
        out[v0 + k] /= mass[k]
    out[th] = z[om]
    out[om] = (scal[S_KM] * z[ia] + r * (tension1 - tension2)) / scal[S_J]
    out[ia] = (voltage - scal[S_R] * z[ia] - scal[S_KB] * z[om]) / scal[S_L]


@njit
def partials(z, mass, fc, fs, ks, bs, scal, sign_at_zero, slope, dpdv, dpdp, dfdv, dfdp):
    """Fill spring slopes dF/dd (per spring) and friction partials (per body)."""
    nb = mass.shape[0]
    n = nb - 1
    v0, th, p0 = nb, 2 * nb, 2 * nb + 3
    r = scal[S_RADIUS]
    d = z[0] - r * z[th]
    slope[0] = ks[0] + 3.0 * bs[0] * d * d
    for j in range(n):
        d = z[j + 1] - z[j]
        slope[j + 1] = ks[j + 1] + 3.0 * bs[j + 1] * d * d
    d = r * z[th] - z[n]
    slope[n + 1] = ks[n + 1] + 3.0 * bs[n + 1] * d * d
    friction = scal[S_FRICTION] != 0.0
    for k in range(nb):
        if friction:
            _p, _f, a, b, c, e = _lugre(z[v0 + k], z[p0 + k], fc[k], fs[k], scal[S_SIGMA0],
                                        scal[S_SIGMA1], scal[S_FV], scal[S_VS], sign_at_zero)
            dpdv[k], dpdp[k], dfdv[k], dfdp[k] = a, b, c, e
        else:
            dpdv[k], dpdp[k], dfdv[k], dfdp[k] = 0.0, 0.0, 0.0, 0.0


@njit
def jacobian(z, mass, fc, fs, ks, bs, scal, sign_at_zero, out):
    """Dense df/dz; ``sign_at_zero`` picks the one-sided derivative of |v| at v == 0."""
    nb = mass.shape[0]
    n = nb - 1
    v0, th, om, ia, p0 = nb, 2 * nb, 2 * nb + 1, 2 * nb + 2, 2 * nb + 3
    r = scal[S_RADIUS]
    slope = np.empty(n + 2)
    dpdv, dpdp, dfdv, dfdp = np.empty(nb), np.empty(nb), np.empty(nb), np.empty(nb)
    partials(z, mass, fc, fs, ks, bs, scal, sign_at_zero, slope, dpdv, dpdp, dfdv, dfdp)
    out[:, :] = 0.0
    for k in range(nb):
        m = mass[k]
        out[k, v0 + k] = 1.0
        if k > 0:
            out[v0 + k, k - 1] += slope[k] / m
            out[v0 + k, k] -= slope[k] / m
        if k < n:
            out[v0 + k, k + 1] += slope[k + 1] / m
            out[v0 + k, k] -= slope[k + 1] / m
        out[v0 + k, v0 + k] = -dfdv[k] / m
        out[v0 + k, p0 + k] = -dfdp[k] / m
        out[p0 + k, v0 + k] = dpdv[k]
        out[p0 + k, p0 + k] = dpdp[k]
    out[v0, 0] -= slope[0] / mass[0]
    out[v0, th] += r * slope[0] / mass[0]
    out[v0 + n, n] -= slope[n + 1] / mass[n]
    out[v0 + n, th] += r * slope[n + 1] / mass[n]
    out[th, om] = 1.0
    out[om, ia] = scal[S_KM] / scal[S_J]
    out[om, 0] = r * slope[0] / scal[S_J]
    out[om, n] += r * slope[n + 1] / scal[S_J]
    out[om, th] = -r * r * (slope[0] + slope[n + 1]) / scal[S_J]
    out[ia, om] = -scal[S_KB] / scal[S_L]
    out[ia, ia] = -scal[S_R] / scal[S_L]


# RODAS4 (Hairer & Wanner, Solving ODEs II, sec. IV.7): 6 stages, order 4, L-stable and
# stiffly accurate. Form used: (I/(h gamma) - J) K_i = f(y + sum_j A_ij K_j) + sum_j C_ij/h K_j,
# y_new = y + sum_j M_j K_j.
RODAS4_GAMMA = 0.25
RODAS4_A = np.array([
    [0.0, 0.0, 0.0, 0.0, 0.0],
    [1.544, 0.0, 0.0, 0.0, 0.0],
    [0.9466785280815826, 0.2557011698983284, 0.0, 0.0, 0.0],
    [3.314825187068521, 2.896124015972201, 0.9986419139977817, 0.0, 0.0],
    [1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950, 0.0],
    [1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950, 1.0],
])
RODAS4_C = np.array([
    [0.0, 0.0, 0.0, 0.0, 0.0],
    [-5.6688, 0.0, 0.0, 0.0, 0.0],
    [-2.430093356833875, -0.2063599157091915, 0.0, 0.0, 0.0],
    [-0.1073529058151375, -9.594562251023355, -20.47028614809616, 0.0, 0.0],
    [7.496443313967647, -10.24680431464352, -33.99990352819905, 11.70890893206160, 0.0],
    [8.083246795921522, -7.981132988064893, -31.52159432874371, 16.31930543123136,
     -6.058818238834054],
])
RODAS4_M = np.array([1.221224509226641, 6.019134481288629, 12.53708332932087,
                     -0.6878860361058950, 1.0, 1.0])


@njit
def rodas4_advance(z, voltage, h, steps, mass, fc, fs, ks, bs, scal, coef_a, coef_c, coef_m):
    """Advance z in place by ``steps`` RODAS4 steps of h seconds, voltage held.

    Why RODAS4: the LuGre states are stiff at speed (|v|/g(v) ~ 1e4 1/s at 10 m/s, far past
    any explicit method's stability at h = 1 ms) and the belt modes (63 rad/s) need 4th order
    for 1e-3 rad over seconds. Rosenbrock needs no Newton iteration: one Jacobian and one
    factorization per step. The factorization exploits the structure: x, p, theta and i_a are
    eliminated by hand, leaving a tridiagonal system in the body velocities bordered by omega
    (the motor closes the belt loop), solved in O(N).
    Returns False (and leaves z at the last finite state) if the state stops being finite.
    """
    nb = mass.shape[0]
    n = nb - 1
    ns = 3 * nb + 3
    v0, th, om, ia, p0 = nb, 2 * nb, 2 * nb + 1, 2 * nb + 2, 2 * nb + 3
    r = scal[S_RADIUS]
    jm, kmot, kb_, res, ind = scal[S_J], scal[S_KM], scal[S_KB], scal[S_R], scal[S_L]
    c = h * RODAS4_GAMMA
    slope = np.empty(n + 2)
    dpdv, dpdp, dfdv, dfdp = np.empty(nb), np.empty(nb), np.empty(nb), np.empty(nb)
    denp, p1, avp = np.empty(nb), np.empty(nb), np.empty(nb)
    lft, rgt, dia, tth = np.empty(nb), np.empty(nb), np.empty(nb), np.empty(nb)
    sub, sup, den, cp = np.empty(nb), np.empty(nb), np.empty(nb), np.empty(nb)
    bcol, y2, y1, d = np.empty(nb), np.empty(nb), np.empty(nb), np.empty(nb)
    k_stage = np.zeros((6, ns))
    y = np.empty(ns)
    f = np.empty(ns)
    rr = np.empty(ns)
    for _ in range(steps):
        partials(z, mass, fc, fs, ks, bs, scal, 0.0, slope, dpdv, dpdp, dfdv, dfdp)
        # --- factor (I - c J) in reduced form ---
        for k in range(nb):
            m = mass[k]
            avv = -dfdv[k] / m
            avp[k] = -dfdp[k] / m
            denp[k] = 1.0 - c * dpdp[k]
            p1[k] = c * dpdv[k] / denp[k]
            lft[k] = slope[k] if k > 0 else 0.0
            rgt[k] = slope[k + 1] if k < n else 0.0
            dd = -(lft[k] + rgt[k])
            tt = 0.0
            if k == 0:
                dd -= slope[0]
                tt += r * slope[0]
            if k == n:
                dd -= slope[n + 1]
                tt += r * slope[n + 1]
            dia[k] = dd
            tth[k] = tt
            sub[k] = -c * c * lft[k] / m
            sup[k] = -c * c * rgt[k] / m
            bcol[k] = -c * c * tt / m
            den[k] = 1.0 - c * avv - c * avp[k] * p1[k] - c * c * dd / m
        j_om_i = kmot / jm
        j_om_th = -r * r * (slope[0] + slope[n + 1]) / jm
        j_om_x0 = r * slope[0] / jm
        j_om_xn = r * slope[n + 1] / jm
        j_i_om = -kb_ / ind
        j_i_i = -res / ind
        deni = 1.0 - c * j_i_i
        i1 = c * j_i_om / deni
        diag_om = 1.0 - c * j_om_i * i1 - c * c * j_om_th
        brow0 = -c * c * j_om_x0
        brown = -c * c * j_om_xn
        # Thomas factorization of the velocity chain (diagonally dominant: no pivoting)
        cp[0] = sup[0] / den[0]
        for k in range(1, nb):
            den[k] = den[k] - sub[k] * cp[k - 1]
            cp[k] = sup[k] / den[k]
        # y2 = T^-1 bcol, then the Schur complement of the omega border
        y2[0] = bcol[0] / den[0]
        for k in range(1, nb):
            y2[k] = (bcol[k] - sub[k] * y2[k - 1]) / den[k]
        for k in range(nb - 2, -1, -1):
            y2[k] -= cp[k] * y2[k + 1]
        schur = diag_om - brow0 * y2[0] - brown * y2[n]
        # --- stages ---
        for s in range(6):
            for q in range(ns):
                acc = z[q]
                for j in range(s):
                    acc += coef_a[s, j] * k_stage[j, q]
                y[q] = acc
            rhs(y, voltage, mass, fc, fs, ks, bs, scal, f)
            for q in range(ns):
                acc = f[q]
                for j in range(s):
                    acc += coef_c[s, j] / h * k_stage[j, q]
                rr[q] = c * acc
            # reduce to the velocity chain
            for k in range(nb):
                m = mass[k]
                p0k = rr[p0 + k] / denp[k]
                xs = dia[k] * rr[k] + tth[k] * rr[th]
                if k > 0:
                    xs += lft[k] * rr[k - 1]
                if k < n:
                    xs += rgt[k] * rr[k + 1]
                d[k] = rr[v0 + k] + c * avp[k] * p0k + c / m * xs
            i0 = rr[ia] / deni
            om_rhs = (rr[om] + c * j_om_i * i0 + c * j_om_th * rr[th] + c * j_om_x0 * rr[0]
                      + c * j_om_xn * rr[n])
            y1[0] = d[0] / den[0]
            for k in range(1, nb):
                y1[k] = (d[k] - sub[k] * y1[k - 1]) / den[k]
            for k in range(nb - 2, -1, -1):
                y1[k] -= cp[k] * y1[k + 1]
            domega = (om_rhs - brow0 * y1[0] - brown * y1[n]) / schur
            ks_row = k_stage[s]
            for k in range(nb):
                dv = y1[k] - y2[k] * domega
                ks_row[v0 + k] = dv
                ks_row[k] = rr[k] + c * dv
                ks_row[p0 + k] = rr[p0 + k] / denp[k] + p1[k] * dv
            ks_row[om] = domega
            ks_row[th] = rr[th] + c * domega
            ks_row[ia] = i0 + i1 * domega
        finite = True
        for q in range(ns):
            acc = z[q]
            for s in range(6):
                acc += coef_m[s] * k_stage[s, q]
            y[q] = acc
            if not math.isfinite(acc):
                finite = False
        if not finite:
            return False
        for q in range(ns):
            z[q] = y[q]
    return True
