"""Compiled per-sample kernels of the bank (numba): the constant-gain measurement update
of every filter at once. The Gaussian log-density inside is ``_linalg.logpdf_white_row``,
the one implementation kfbank has."""
from __future__ import annotations

import numpy as np
from numba import njit

from .._linalg import logpdf_white_row


@njit(cache=True)
def hold(u_prev, u, M, mean):
    """The input over the interval for every filter: the mean of its two ends, or the
    previous one."""
    out = np.empty((M, u.shape[0]))
    for m in range(M):
        for i in range(u.shape[0]):
            out[m, i] = 0.5 * (u_prev[i] + u[i]) if mean else u_prev[i]
    return out


@njit(cache=True)
def inputs(u_prev, u, M, mean):
    """(the input over the interval, the input at the sample) for every filter."""
    return hold(u_prev, u, M, mean), hold(u, u, M, False)


@njit(cache=True)
def next_band(band, sigma, width, hyst):
    """Gain-schedule band of every filter: kept while sigma stays within its band widened
    by the hysteresis, else the band sigma is in. Returns (bands, changed)."""
    out = band.copy()
    changed = False
    for m in range(band.shape[0]):
        lo = band[m] * width - hyst
        hi = (band[m] + 1) * width + hyst
        if sigma[m] < lo or sigma[m] >= hi:
            nb = np.int64(np.floor(sigma[m] / width))
            if nb != band[m]:
                out[m] = nb
                changed = True
    return out, changed


@njit(cache=True)
def cg_update(x_pred, yhat, y, idx, K, W, logdet, sd, m_all):
    M = x_pred.shape[0]
    ms = idx.shape[0]
    x_out = np.empty_like(x_pred)
    ll = np.empty(M)
    nis = np.empty(M)
    w_out = np.empty((M, ms))
    z_full = np.empty((M, m_all))
    _cg_update(x_pred, yhat, y, idx, K, W, logdet, sd, x_out, ll, nis, w_out, z_full)
    return x_out, ll, nis, w_out, z_full


@njit(cache=True)
def _cg_update(x_pred, yhat, y, idx, K, W, logdet, sd, x_out, ll, nis, w_out, z_full):
    """For every filter m: nu = y[idx] - yhat[m, idx]; w = W[m] nu; ll = log N(nu; 0, S);
    x = x_pred + K[m] nu; z = nu / sqrt(diag S) on the channels used (NaN elsewhere)."""
    M, n = x_pred.shape
    ms = idx.shape[0]
    nu = np.empty(ms)
    for m in range(M):
        for a in range(ms):
            nu[a] = y[idx[a]] - yhat[m, idx[a]]
        s2 = 0.0
        for a in range(ms):
            acc = 0.0
            for b in range(a + 1):  # W is lower triangular
                acc += W[m, a, b] * nu[b]
            w_out[m, a] = acc
            s2 += acc * acc
        nis[m] = s2
        ll[m] = logpdf_white_row(s2, logdet[m], ms)
        for i in range(n):
            acc = x_pred[m, i]
            for a in range(ms):
                acc += K[m, i, a] * nu[a]
            x_out[m, i] = acc
        for j in range(z_full.shape[1]):
            z_full[m, j] = np.nan
        for a in range(ms):
            z_full[m, idx[a]] = nu[a] / sd[m, a]
