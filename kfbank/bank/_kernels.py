"""Compiled per-sample kernels of the bank (numba): the constant-gain measurement update
of every filter at once. The Gaussian log-density inside is ``_linalg.logpdf_white_row``,
the one implementation kfbank has."""
from __future__ import annotations

import numpy as np
from numba import njit, types
from numba.extending import overload

from .._linalg import logpdf_white_row
from ..models._compiled import h_post_into, h_pre_into, op_into, predict_into, scratch_for


@njit(inline="always", error_model="numpy")
def hold_into(u_prev, u, mean, out):
    """The input over the interval for every filter (rows of out): the mean of its two
    ends, or the previous one."""
    for m in range(out.shape[0]):
        for i in range(u.shape[0]):
            out[m, i] = 0.5 * (u_prev[i] + u[i]) if mean else u_prev[i]


@njit(cache=True, error_model="numpy")
def hold(u_prev, u, M, mean):
    out = np.empty((M, u.shape[0]))
    hold_into(u_prev, u, mean, out)
    return out


@njit(cache=True, error_model="numpy")
def inputs(u_prev, u, M, mean):
    """(the input over the interval, the input at the sample) for every filter."""
    return hold(u_prev, u, M, mean), hold(u, u, M, False)


@njit(inline="always", error_model="numpy")
def pattern_of(y):
    """(the dropout pattern of the reading y, the number of channels present): bit j
    set where channel j is finite (the gain table's index)."""
    pat = 0
    present = 0
    for j in range(y.shape[0]):
        if np.isfinite(y[j]):
            pat |= 1 << j
            present += 1
    return pat, present


@njit(cache=True, error_model="numpy")
def next_band(band, sigma, width, hyst):
    """Gain-schedule band of every filter: kept while sigma stays within its band widened
    by the hysteresis, else the band sigma is in. Returns (bands, changed)."""
    out = np.empty_like(band)
    changed = next_band_into(band, sigma, width, hyst, out)
    return out, changed


@njit(inline="always", error_model="numpy")
def next_band_into(band, sigma, width, hyst, out):
    """``next_band`` into out; returns changed."""
    changed = False
    for m in range(band.shape[0]):
        out[m] = band[m]
        lo = band[m] * width - hyst
        hi = (band[m] + 1) * width + hyst
        if sigma[m] < lo or sigma[m] >= hi:
            nb = np.int64(np.floor(sigma[m] / width))
            if nb != band[m]:
                out[m] = nb
                changed = True
    return changed


@njit(cache=True, error_model="numpy")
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


@njit(cache=True, error_model="numpy")
def _cg_update(x_pred, yhat, y, idx, K, W, logdet, sd, x_out, ll, nis, w_out, z_full):
    ms = idx.shape[0]
    M = x_pred.shape[0]
    Kt, Wt, sdt = K.reshape((1,) + K.shape), W.reshape((1,) + W.shape), sd.reshape((1,) + sd.shape)
    cg_rows(x_pred, yhat, y, idx.reshape((1, ms)), 0, ms, np.zeros(M, np.int64), Kt, Wt, logdet.reshape((1, M)), sdt,
            x_out, ll, nis, w_out, z_full, np.empty(M), np.empty((M, ms)), True, True)


@njit(cache=True, error_model="numpy")
def cg_rows(x_pred, yhat, y, pidx, pat, ms, slots, K, W, logdet, sd, x_out, ll, nis, w_out, z_full, ld, nu, want_z,
            want_x):
    """The constant-gain update of every filter m with the gains of its table slot
    slots[m] (see ``cg_row``); ld (M,) receives each filter's log det S, nu (M, >= ms)
    its innovations; the updated state x_out only if want_x (the pipeline loop updates
    the states it keeps afterwards, ``cg_state_row``: a filter restarted from the model in
    force after the detector's step needs none); z_full only if want_z (the pipeline loop
    normalizes the in-force filter's alone, ``z_row``). (A function of its own, not
    inlined into the pipeline loop: LLVM optimizes it 1.6x better so.)"""
    for m in range(x_pred.shape[0]):
        sl = slots[m]
        ld[m] = logdet[sl, m]
        cg_row(m, sl, x_pred, yhat, y, pidx, pat, ms, K, W, ld[m], sd, x_out, ll, nis, w_out, z_full, nu, want_z,
               want_x)


@njit(inline="always", error_model="numpy")
def cg_row(m, sl, x_pred, yhat, y, pidx, pat, ms, K, W, ldm, sd, x_out, ll, nis, w_out, z_full, nu, want_z, want_x):
    """Filter m with the gains of table slot sl: K[sl, m] (n, >= ms), whitening
    W[sl, m] (>= ms, >= ms), log det S ldm and sqrt(diag S) sd[sl, m], over the ms channels
    idx = pidx[pat, :ms]: nu[m] = y[idx] - yhat[m, idx]; w = W nu; ll = log N(nu; 0, S);
    x = x_pred + K nu (if want_x, ``cg_state_row``); z = nu / sqrt(diag S) on the channels
    used (NaN elsewhere). (Indices, not slices: a sliced index array costs 3x here.)"""
    for a in range(ms):
        nu[m, a] = y[pidx[pat, a]] - yhat[m, pidx[pat, a]]
    s2 = 0.0
    for a in range(ms):
        acc = 0.0
        for b in range(a + 1):  # W is lower triangular
            acc += W[sl, m, a, b] * nu[m, b]
        w_out[m, a] = acc
        s2 += acc * acc
    nis[m] = s2
    ll[m] = logpdf_white_row(s2, ldm, ms)
    if want_x:
        cg_state_row(m, sl, x_pred, K, ms, nu, x_out)
    if want_z:
        z_row(m, sl, yhat, y, pidx, pat, ms, sd, z_full[m])


@njit(inline="always", error_model="numpy")
def cg_state_row(m, sl, x_pred, K, ms, nu, x_out):
    """x_out[m] = x_pred[m] + K[sl, m] nu[m] over the ms channels used (``cg_row``)."""
    for i in range(x_pred.shape[1]):
        acc = x_pred[m, i]
        for a in range(ms):
            acc += K[sl, m, i, a] * nu[m, a]
        x_out[m, i] = acc


@njit(inline="always", error_model="numpy")
def z_row(m, sl, yhat, y, pidx, pat, ms, sd, z):
    """z (m_all,) = filter m's innovations over sqrt(diag S) on the channels used (table
    slot sl, see ``cg_row``), NaN elsewhere."""
    for j in range(z.shape[0]):
        z[j] = np.nan
    for a in range(ms):
        j = pidx[pat, a]
        z[j] = (y[j] - yhat[m, j]) / sd[sl, m, a]


def add_rows(a, d):  # pragma: no cover - compiled only
    """a += d (both (M, k)); nothing for d None (``Bank.step`` without known effects)."""
    raise NotImplementedError("compiled kernels only")


@overload(add_rows)
def _add_rows_ov(a, d):
    if isinstance(d, types.NoneType):
        return lambda a, d: None

    def impl(a, d):
        for q in range(a.shape[0]):
            for i in range(a.shape[1]):
                a[q, i] += d[q, i]
    return impl


@njit(inline="always", error_model="numpy")
def _cg_predict_into(tb, scheduled, x, u_prev, u, p, dt, mean, band, width, hyst, frow, flead, dx, dy,
                     uh, U, xp, yhat, nb):
    """The prediction half of ``Bank.step`` in constant gain, through the model's compiled
    kernels (``models._compiled``): xp, yhat and the next bands nb of every filter;
    returns whether a band changed. Row frow takes row flead's band (none for frow < 0);
    dx (M, n) and dy (M, m), or None: known effects added to xp and yhat."""
    hold_into(u_prev, u, mean, uh)
    hold_into(u, u, False, U)
    predict_into(tb, x, uh, p, dt, xp, scratch_for(tb))
    add_rows(xp, dx)
    h_pre_into(tb, xp, U, p, yhat)
    h_post_into(tb, yhat, p, yhat)
    add_rows(yhat, dy)
    if not scheduled:
        nb[:] = band
        return False
    sig = np.empty(x.shape[0])
    op_into(tb, xp, U, sig)
    changed = next_band_into(band, sig, width, hyst, nb)
    if frow >= 0:
        nb[frow] = nb[flead]
        changed = changed or nb[frow] != band[frow]
    return changed


@njit(cache=True, error_model="numpy")
def cg_predict(tb, scheduled, x, u_prev, u, p, dt, mean, band, width, hyst, frow, flead, dx, dy, m):
    """(xp, yhat, next bands, changed): ``_cg_predict_into`` with its outputs new."""
    M, nu = x.shape[0], u.shape[0]
    xp, yhat, nb = np.empty_like(x), np.empty((M, m)), np.empty_like(band)
    changed = _cg_predict_into(tb, scheduled, x, u_prev, u, p, dt, mean, band, width, hyst, frow, flead, dx, dy,
                               np.empty((M, nu)), np.empty((M, nu)), xp, yhat, nb)
    return xp, yhat, nb, changed


CG_DONE, CG_BAND, CG_DROPOUT = 0, 1, 2  # cg_step's answers


@njit(cache=True, error_model="numpy")
def cg_step(tb, scheduled, x, u_prev, u, y, p, dt, mean, band, width, hyst, frow, flead, dx, dy, idx, K, W,
            logdet, sd, nb, x_out, ll, nis, w, z, check):
    """One constant-gain sample of every filter with all channels measured, in one call:
    ``_cg_predict_into`` (the next bands into nb), then the update with the gains given
    (those of the bands in force) into x_out, ll, nis, w, z. Returns CG_DONE; CG_BAND if a
    band changed: then x_out holds the prediction xp and w the predicted outputs yhat, for
    the caller's update with the new bands' gains; CG_DROPOUT if check and a channel of y
    is not finite: then nothing is written and the caller predicts and updates with the
    gains of the bands and channels there are. (The outputs come in, not out: a returned
    array costs numba twice what the caller's ``np.empty`` and its passing cost.)"""
    M, m = x.shape[0], y.shape[0]
    if check and pattern_of(y)[1] != m:
        return CG_DROPOUT
    xp, yhat = np.empty_like(x), np.empty((M, m))
    if _cg_predict_into(tb, scheduled, x, u_prev, u, p, dt, mean, band, width, hyst, frow, flead, dx, dy,
                        np.empty((M, u.shape[0])), np.empty((M, u.shape[0])), xp, yhat, nb):
        x_out[:] = xp
        w[:] = yhat
        return CG_BAND
    _cg_update(xp, yhat, y, idx, K, W, logdet, sd, x_out, ll, nis, w, z)
    return CG_DONE
