"""Compiled kernels of the reference turbofan (numba): the one implementation of its
schedule interpolation, dynamics, output map and RK4 prediction, row by row over the bank
axis. ``Turbofan`` calls these, and so does the fused pipeline loop (``kernels``); nothing
else implements the formulas.

Row layout of the interpolated schedule (41 values): A (2x2, row-major), B (2), C (8x2,
row-major), D (8), x_trim (2), u_trim (1), y_trim (8).
Change parameters p (19): [wf_bias, dN1dot, dN2dot, dy_true(8), dy_meas(8)].

The per-row helpers are inlined (``inline="always"``) and index the tables in place: a
call of a non-inlined helper with array arguments costs reference counting, and a slice
costs a view; with IEEE division (``error_model="numpy"``, no zero-division branch) the
RK4 prediction of a 29-row bank runs about 3x faster than with either, same bits.
Tables ``tb`` = (tau, ref, smin, smax, knots, dk, flat, dflat).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

ROW = 41
_A, _B, _C, _D, _XT, _UT, _YT = 0, 4, 6, 22, 30, 32, 33
TEMPS = (3, 5, 6)  # T25, T3, T5 among the 8 outputs
MAX_STEP = 0.02  # s, longest RK4 step of the prediction
LANES = 16  # rows of the bank advanced together by the RK4 prediction

_fast = dict(cache=True, error_model="numpy")
_inl = dict(inline="always", error_model="numpy")


@njit(**_inl)
def _sigma(n1, ref, smin, smax):
    s = (100.0 / ref) * n1
    if s < smin:
        return smin
    if s > smax:
        return smax
    return s


@njit(**_inl)
def _knot(sigma, knots):
    """Index i of the bracketing knots [i, i + 1] (the ends extrapolate)."""
    i = 0
    while i < knots.shape[0] - 2 and knots[i + 1] <= sigma:
        i += 1
    return i


@njit(**_inl)
def _v(flat, dflat, i, w, f):
    return flat[i, f] + w * dflat[i, f]


@njit(**_inl)
def _ytrue_d(d0, d1, dw, p, m, flat, dflat, i, w, j):
    """True output j (temperatures before their lag) of row m at knot interval i, weight w,
    from the state's and the input's offsets from trim d0, d1, dw."""
    return (_v(flat, dflat, i, w, _YT + j) + _v(flat, dflat, i, w, _C + 2 * j) * d0
            + _v(flat, dflat, i, w, _C + 2 * j + 1) * d1 + _v(flat, dflat, i, w, _D + j) * dw + p[m, 3 + j])


@njit(**_inl)
def _ytrue_j(x, wf, p, m, flat, dflat, i, w, j):
    """True output j of row m at state x (5,) and burned-fuel reading wf."""
    d0 = x[0] - _v(flat, dflat, i, w, _XT)
    d1 = x[1] - _v(flat, dflat, i, w, _XT + 1)
    dw = wf - p[m, 0] - _v(flat, dflat, i, w, _UT)
    return _ytrue_d(d0, d1, dw, p, m, flat, dflat, i, w, j)


@njit(**_inl)
def _f(X, r, wf, p, m, tau, ref, smin, smax, knots, dk, flat, dflat, out, ro):
    """xdot of row m at state X[r] (burned-fuel reading wf) into out[ro]."""
    s = _sigma(X[r, 0], ref, smin, smax)
    i = _knot(s, knots)
    w = (s - knots[i]) * dk[i]
    d0 = X[r, 0] - _v(flat, dflat, i, w, _XT)
    d1 = X[r, 1] - _v(flat, dflat, i, w, _XT + 1)
    dw = wf - p[m, 0] - _v(flat, dflat, i, w, _UT)
    out[ro, 0] = (_v(flat, dflat, i, w, _A) * d0 + _v(flat, dflat, i, w, _A + 1) * d1
                  + _v(flat, dflat, i, w, _B) * dw + p[m, 1])
    out[ro, 1] = (_v(flat, dflat, i, w, _A + 2) * d0 + _v(flat, dflat, i, w, _A + 3) * d1
                  + _v(flat, dflat, i, w, _B + 1) * dw + p[m, 2])
    out[ro, 2] = (_ytrue_d(d0, d1, dw, p, m, flat, dflat, i, w, 3) - X[r, 2]) / tau
    out[ro, 3] = (_ytrue_d(d0, d1, dw, p, m, flat, dflat, i, w, 5) - X[r, 3]) / tau
    out[ro, 4] = (_ytrue_d(d0, d1, dw, p, m, flat, dflat, i, w, 6) - X[r, 4]) / tau


@njit(**_fast)
def sched_rows(sigma, knots, dk, flat, dflat):
    """The interpolated schedule row (41 values) at each sigma (already clamped)."""
    out = np.empty((sigma.shape[0], flat.shape[1]))
    for m in range(sigma.shape[0]):
        i = _knot(sigma[m], knots)
        w = (sigma[m] - knots[i]) * dk[i]
        for f in range(flat.shape[1]):
            out[m, f] = _v(flat, dflat, i, w, f)
    return out


@njit(**_fast)
def ytrue_rows(x, u, p, ref, smin, smax, knots, dk, flat, dflat):
    """Engine outputs before the sensors (temperatures before their lag), (M, 8)."""
    M = x.shape[0]
    out = np.empty((M, 8))
    for m in range(M):
        s = _sigma(x[m, 0], ref, smin, smax)
        i = _knot(s, knots)
        w = (s - knots[i]) * dk[i]
        for j in range(8):
            out[m, j] = _ytrue_j(x[m], u[m, 0], p, m, flat, dflat, i, w, j)
    return out


@njit(**_fast)
def f_rows(x, u, p, tau, ref, smin, smax, knots, dk, flat, dflat):
    out = np.empty((x.shape[0], 5))
    for m in range(x.shape[0]):
        _f(x, m, u[m, 0], p, m, tau, ref, smin, smax, knots, dk, flat, dflat, out, m)
    return out


@njit(**_inl)
def _h_into(x, u, p, ref, smin, smax, knots, dk, flat, dflat, out):
    """Measured outputs: true outputs, the temperatures from their sensor states
    (``_h_pre_into``), plus the sensor biases (``_h_post_into``)."""
    _h_pre_into(x, u, p, ref, smin, smax, knots, dk, flat, dflat, out)
    _h_post_into(out, p, out)


@njit(**_inl)
def _h_post_into(pre, p, out):
    """out = the outputs before the sensors ``pre`` plus each row's sensor biases."""
    for m in range(pre.shape[0]):
        for j in range(8):
            out[m, j] = pre[m, j] + p[m, 11 + j]


@njit(**_inl)
def _h_pre_into(x, u, p, ref, smin, smax, knots, dk, flat, dflat, out):
    """The outputs before the sensor biases: true outputs, the temperatures from their
    sensor states. Reads the parameters the prediction reads, no others (p[:, :11])."""
    for m in range(x.shape[0]):
        s = _sigma(x[m, 0], ref, smin, smax)
        i = _knot(s, knots)
        w = (s - knots[i]) * dk[i]
        # the offsets from trim once per row (as _ytrue_j computes them: the same bits)
        d0 = x[m, 0] - _v(flat, dflat, i, w, _XT)
        d1 = x[m, 1] - _v(flat, dflat, i, w, _XT + 1)
        dw = u[m, 0] - p[m, 0] - _v(flat, dflat, i, w, _UT)
        for j in range(8):
            if j == 3:
                y = x[m, 2]
            elif j == 5:
                y = x[m, 3]
            elif j == 6:
                y = x[m, 4]
            else:
                y = _ytrue_d(d0, d1, dw, p, m, flat, dflat, i, w, j)
            out[m, j] = y


@njit(**_fast)
def h_rows(x, u, p, ref, smin, smax, knots, dk, flat, dflat):
    out = np.empty((x.shape[0], 8))
    _h_into(x, u, p, ref, smin, smax, knots, dk, flat, dflat, out)
    return out


@njit(**_inl)
def _nsteps(dt):
    return max(1, int(math.ceil(dt / MAX_STEP - 1e-9)))


@njit(**_inl)
def _rk4_into(x, u, p, dt, nsteps, tau, ref, smin, smax, knots, dk, flat, dflat, out, scratch):
    """State after dt with the input held: classical RK4 in ``nsteps`` equal steps
    (scratch: (6, LANES, 5) work space). The rows go through in groups of LANES, each
    stage for the whole group before the next stage: the rows of a group are independent,
    so the processor overlaps their evaluations (1.9x faster than row after row, the same
    bits)."""
    M = x.shape[0]
    k1, k2, k3, k4, z, xs = scratch[0], scratch[1], scratch[2], scratch[3], scratch[4], scratch[5]
    h = dt / nsteps
    for m0 in range(0, M, LANES):
        L = min(LANES, M - m0)
        for q in range(L):
            for i in range(5):
                xs[q, i] = x[m0 + q, i]
        for _ in range(nsteps):
            for q in range(L):
                _f(xs, q, u[m0 + q, 0], p, m0 + q, tau, ref, smin, smax, knots, dk, flat, dflat, k1, q)
            for q in range(L):
                for i in range(5):
                    z[q, i] = xs[q, i] + 0.5 * h * k1[q, i]
            for q in range(L):
                _f(z, q, u[m0 + q, 0], p, m0 + q, tau, ref, smin, smax, knots, dk, flat, dflat, k2, q)
            for q in range(L):
                for i in range(5):
                    z[q, i] = xs[q, i] + 0.5 * h * k2[q, i]
            for q in range(L):
                _f(z, q, u[m0 + q, 0], p, m0 + q, tau, ref, smin, smax, knots, dk, flat, dflat, k3, q)
            for q in range(L):
                for i in range(5):
                    z[q, i] = xs[q, i] + h * k3[q, i]
            for q in range(L):
                _f(z, q, u[m0 + q, 0], p, m0 + q, tau, ref, smin, smax, knots, dk, flat, dflat, k4, q)
            for q in range(L):
                for i in range(5):
                    xs[q, i] = xs[q, i] + (h / 6.0) * (k1[q, i] + 2.0 * k2[q, i] + 2.0 * k3[q, i] + k4[q, i])
        for q in range(L):
            for i in range(5):
                out[m0 + q, i] = xs[q, i]


@njit(**_fast)
def rk4_rows(x, u, p, dt, nsteps, tau, ref, smin, smax, knots, dk, flat, dflat):
    out = np.empty((x.shape[0], 5))
    _rk4_into(x, u, p, dt, nsteps, tau, ref, smin, smax, knots, dk, flat, dflat, out, np.empty((6, LANES, 5)))
    return out


# ---- the model's kernels for the fused pipeline loop (inlined there; tb = tables) ------
@njit(**_inl)
def predict_tb(x, u, p, dt, tb, out, scratch):
    tau, ref, smin, smax, knots, dk, flat, dflat = tb
    _rk4_into(x, u, p, dt, _nsteps(dt), tau, ref, smin, smax, knots, dk, flat, dflat, out, scratch)


@njit(**_fast)
def predict_into(x, u, p, dt, tb, out):
    predict_tb(x, u, p, dt, tb, out, np.empty((6, LANES, 5)))


@njit(**_inl)
def h_pre_tb(x, u, p, tb, out):
    _tau, ref, smin, smax, knots, dk, flat, dflat = tb
    _h_pre_into(x, u, p, ref, smin, smax, knots, dk, flat, dflat, out)


@njit(**_inl)
def h_post_tb(pre, p, tb, out):
    _h_post_into(pre, p, out)


@njit(**_inl)
def op_tb(x, u, tb, out):
    """Operating point (corrected fan speed, %, clamped) of every row."""
    _tau, ref, smin, smax, _knots, _dk, _flat, _dflat = tb
    for m in range(x.shape[0]):
        out[m] = _sigma(x[m, 0], ref, smin, smax)
