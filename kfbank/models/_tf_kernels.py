"""Compiled kernels of the reference turbofan (numba): the one implementation of its
schedule interpolation, dynamics, output map and RK4 prediction, row by row over the bank
axis. ``Turbofan`` calls these; nothing else implements the formulas.

Row layout of the interpolated schedule (41 values): A (2x2, row-major), B (2), C (8x2,
row-major), D (8), x_trim (2), u_trim (1), y_trim (8).
Change parameters p (19): [wf_bias, dN1dot, dN2dot, dy_true(8), dy_meas(8)].
"""
from __future__ import annotations

import numpy as np
from numba import njit

ROW = 41
_A, _B, _C, _D, _XT, _UT, _YT = 0, 4, 6, 22, 30, 32, 33
TEMPS = (3, 5, 6)  # T25, T3, T5 among the 8 outputs


@njit(cache=True)
def sched_row(sigma, knots, dk, flat, dflat, out):
    K = knots.shape[0]
    i = np.searchsorted(knots, sigma, side="right") - 1
    if i < 0:
        i = 0
    if i > K - 2:
        i = K - 2
    w = (sigma - knots[i]) * dk[i]
    for f in range(out.shape[0]):
        out[f] = flat[i, f] + w * dflat[i, f]


@njit(cache=True)
def sched_rows(sigma, knots, dk, flat, dflat):
    out = np.empty((sigma.shape[0], flat.shape[1]))
    for m in range(sigma.shape[0]):
        sched_row(sigma[m], knots, dk, flat, dflat, out[m])
    return out


@njit(cache=True)
def _sigma(n1, ref, smin, smax):
    s = (100.0 / ref) * n1
    if s < smin:
        return smin
    if s > smax:
        return smax
    return s


@njit(cache=True)
def ytrue_row(x, wf, p, r, y):
    """Engine outputs before the sensors (temperatures before their lag)."""
    d0 = x[0] - r[_XT]
    d1 = x[1] - r[_XT + 1]
    dw = wf - p[0] - r[_UT]
    for j in range(8):
        y[j] = r[_YT + j] + r[_C + 2 * j] * d0 + r[_C + 2 * j + 1] * d1 + r[_D + j] * dw + p[3 + j]


@njit(cache=True)
def f_row(x, wf, p, tau, r, y, out):
    ytrue_row(x, wf, p, r, y)
    d0 = x[0] - r[_XT]
    d1 = x[1] - r[_XT + 1]
    dw = wf - p[0] - r[_UT]
    out[0] = r[_A] * d0 + r[_A + 1] * d1 + r[_B] * dw + p[1]
    out[1] = r[_A + 2] * d0 + r[_A + 3] * d1 + r[_B + 1] * dw + p[2]
    out[2] = (y[3] - x[2]) / tau
    out[3] = (y[5] - x[3]) / tau
    out[4] = (y[6] - x[4]) / tau


@njit(cache=True)
def f_rows(x, u, p, tau, ref, smin, smax, knots, dk, flat, dflat):
    M = x.shape[0]
    out = np.empty((M, 5))
    r = np.empty(flat.shape[1])
    y = np.empty(8)
    for m in range(M):
        sched_row(_sigma(x[m, 0], ref, smin, smax), knots, dk, flat, dflat, r)
        f_row(x[m], u[m, 0], p[m], tau, r, y, out[m])
    return out


@njit(cache=True)
def ytrue_rows(x, u, p, ref, smin, smax, knots, dk, flat, dflat):
    M = x.shape[0]
    out = np.empty((M, 8))
    r = np.empty(flat.shape[1])
    for m in range(M):
        sched_row(_sigma(x[m, 0], ref, smin, smax), knots, dk, flat, dflat, r)
        ytrue_row(x[m], u[m, 0], p[m], r, out[m])
    return out


@njit(cache=True)
def h_rows(x, u, p, ref, smin, smax, knots, dk, flat, dflat):
    """Measured outputs: true outputs, the temperatures from their sensor states, plus
    the sensor biases."""
    out = ytrue_rows(x, u, p, ref, smin, smax, knots, dk, flat, dflat)
    for m in range(x.shape[0]):
        out[m, 3] = x[m, 2]
        out[m, 5] = x[m, 3]
        out[m, 6] = x[m, 4]
        for j in range(8):
            out[m, j] += p[m, 11 + j]
    return out


@njit(cache=True)
def rk4_rows(x, u, p, dt, nsteps, tau, ref, smin, smax, knots, dk, flat, dflat):
    """State after dt with the input held: classical RK4 in ``nsteps`` equal steps."""
    M = x.shape[0]
    out = np.empty((M, 5))
    r = np.empty(flat.shape[1])
    y = np.empty(8)
    k1 = np.empty(5)
    k2 = np.empty(5)
    k3 = np.empty(5)
    k4 = np.empty(5)
    z = np.empty(5)
    xs = np.empty(5)
    h = dt / nsteps
    for m in range(M):
        for i in range(5):
            xs[i] = x[m, i]
        wf = u[m, 0]
        for _ in range(nsteps):
            sched_row(_sigma(xs[0], ref, smin, smax), knots, dk, flat, dflat, r)
            f_row(xs, wf, p[m], tau, r, y, k1)
            for i in range(5):
                z[i] = xs[i] + 0.5 * h * k1[i]
            sched_row(_sigma(z[0], ref, smin, smax), knots, dk, flat, dflat, r)
            f_row(z, wf, p[m], tau, r, y, k2)
            for i in range(5):
                z[i] = xs[i] + 0.5 * h * k2[i]
            sched_row(_sigma(z[0], ref, smin, smax), knots, dk, flat, dflat, r)
            f_row(z, wf, p[m], tau, r, y, k3)
            for i in range(5):
                z[i] = xs[i] + h * k3[i]
            sched_row(_sigma(z[0], ref, smin, smax), knots, dk, flat, dflat, r)
            f_row(z, wf, p[m], tau, r, y, k4)
            for i in range(5):
                xs[i] = xs[i] + (h / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        for i in range(5):
            out[m, i] = xs[i]
    return out
