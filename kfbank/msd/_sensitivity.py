"""Candidate terms seen through the nominal filter.

If the true engine has an extra term theta * phi(t) in a state equation (forcing g) or an
output equation (offset b), the nominal constant-gain filter's innovations are its white
innovations plus theta times the term's *innovation signature* r(k):

    r(k) = H_k e(k) + b(k),   e(k+1) = A_k (e(k) - K_k r(k)) + G_k g(k),   e(0) = 0

(A_k, H_k, K_k the filter's band at sample k, G_k the ZOH of a constant forcing over a
step). With the innovations whitened by S_k^-1/2, the regression w = sum theta_i W r_i +
white unit noise is ordinary least squares: no prewhitening is needed because the filter's
innovations are white under the right model (coloured process noise included).
"""
from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["SIGSTEP", "VEC", "signatures", "signatures_split"]

STEP, RAMP, SIGNAL, VEC, SIGSTEP = 0, 1, 2, 3, 4
# SIGSTEP: a signal from a change time on (a sensor's scale that changes during the run)
# VEC: a term whose direction moves with the sample (a lagged input, its effect on every
# state and output through the model's slopes at that sample): its forcing on state l at
# sample k is signals[sig + l, k], its offset on output i signals[sig + n + i, k]


@njit(cache=True)
def forcing(kind, tau, tk, dt, sig):
    """(a, c) of a term at sample time tk: its state forcing averaged over (tk, tk + dt]
    and its output offset at tk. The one place the term shapes are written."""
    if kind == STEP:
        a = (tk + dt - max(tau, tk)) / dt
        a = 0.0 if a < 0.0 else (1.0 if a > 1.0 else a)
        return a, (1.0 if tk >= tau else 0.0)
    if kind == RAMP:
        a = tk + 0.5 * dt - tau
        c = tk - tau
        return (a if a > 0.0 else 0.0), (c if c > 0.0 else 0.0)
    if kind == SIGSTEP:
        a = (tk + dt - max(tau, tk)) / dt
        a = 0.0 if a < 0.0 else (1.0 if a > 1.0 else a)
        return sig * a, (sig if tk >= tau else 0.0)
    return sig, sig


@njit(cache=True)
def forcing_series(kind, tau, t, dt, signal):
    N = t.shape[0]
    a = np.empty(N)
    c = np.empty(N)
    for k in range(N):
        a[k], c[k] = forcing(kind, tau, t[k], dt, signal[k])
    return a, c


@njit(cache=True)
def _block(k0, k1, t, dt, band, A, G, H, K, W, fvec, hvec, kind, tau, sig_idx, signals, e, start, out):
    """Whitened signatures of every candidate for samples k0..k1-1 into out (p, (k1-k0)*m);
    e (p, n) carries the error states across blocks. start (p,), increasing: the first
    sample of each candidate's signature (``_starts``); before it a candidate's signature
    and error state are zero, so it is not computed (its row of out is left as it is: the
    caller's zeros). The candidates are independent: each operation runs over all the
    started ones at once (the innermost loops, which the compiler turns into vector
    instructions), each candidate's arithmetic in the order of one at a time."""
    p, n = e.shape
    m = H.shape[1]
    E = np.ascontiguousarray(e.T)  # (n, p)
    R = np.empty((m, p))
    FV = np.empty((n, p))
    TMP = np.empty((n, p))
    O = np.empty(p)
    pa = 0  # the candidates started by sample k
    for k in range(k0, k1):
        while pa < p and start[pa] <= k:
            pa += 1
        bi = band[k]
        tk = t[k]
        for c in range(pa):
            s = sig_idx[c]
            if kind[c] == VEC:
                for j in range(n):
                    FV[j, c] = signals[s + j, k]
                for i in range(m):
                    R[i, c] = signals[s + n + i, k]
            else:
                a, cc = forcing(kind[c], tau[c], tk, dt, signals[s, k])
                for j in range(n):
                    FV[j, c] = fvec[c, j] * a
                for i in range(m):
                    R[i, c] = hvec[c, i] * cc
        # r = H e + b
        for i in range(m):
            Ri = R[i]
            for j in range(n):
                h = H[bi, i, j]
                Ej = E[j]
                for c in range(pa):
                    Ri[c] += h * Ej[c]
        # the whitened signature W r
        col = (k - k0) * m
        for i in range(m):
            for c in range(pa):
                O[c] = 0.0
            for j in range(i + 1):
                wij = W[bi, i, j]
                Rj = R[j]
                for c in range(pa):
                    O[c] += wij * Rj[c]
            for c in range(pa):
                out[c, col + i] = O[c]
        # e <- A (e - K r) + G fv
        for j in range(n):
            Tj = TMP[j]
            Ej = E[j]
            for c in range(pa):
                Tj[c] = Ej[c]
            for i in range(m):
                kji = K[bi, j, i]
                Ri = R[i]
                for c in range(pa):
                    Tj[c] -= kji * Ri[c]
        for j in range(n):
            Ej = E[j]
            for c in range(pa):
                Ej[c] = 0.0
            for l in range(n):
                ajl = A[bi, j, l]
                gjl = G[bi, j, l]
                Tl = TMP[l]
                Fl = FV[l]
                for c in range(pa):
                    Ej[c] += ajl * Tl[c] + gjl * Fl[c]
    e[:, :] = E.T


def signatures(t, dt, band, A, G, H, K, W, colour, fvec, hvec, kind, tau, sig_idx, signals, w, valid, *,
               block: int = 400):
    """Cross products of the whitened signatures with themselves and with the whitened
    innovations ``w`` (N, m): (XtX (p, p), Xtw (p,), wtw, n_obs). Rows where ``valid`` is
    False (the first sample, dropouts) are left out of the sums (the recursion runs on).
    ``colour`` (``_colour.ColourFilter``) or None: signatures and innovations through that
    filter before the sums (GLS), for a sensor whose noise wanders."""
    return signatures_split(t, dt, band, A, G, H, K, W, colour, fvec, hvec, kind, tau, sig_idx, signals, w,
                            [valid], block=block)[0]


def _starts(t, dt, kind, tau) -> np.ndarray:
    """The first sample of each candidate's signature, where its forcing or offset is first
    non-zero (``forcing``): a step's (and a scale's from a time on) the first sample k with
    t_k + dt > tau, a ramp's the first with t_k + dt / 2 > tau, every other term's 0."""
    start = np.zeros(len(kind), np.int64)
    stepped = (kind == STEP) | (kind == SIGSTEP)
    start[stepped] = np.searchsorted(t + dt, tau[stepped], side="right")
    ramped = kind == RAMP
    start[ramped] = np.searchsorted(t + 0.5 * dt, tau[ramped], side="right")
    return start


def signatures_split(t, dt, band, A, G, H, K, W, colour, fvec, hvec, kind, tau, sig_idx, signals, w, masks, *,
                     block: int = 400):
    """``signatures`` summed over each of several row masks from one run of the
    recursion: a list of (XtX, Xtw, wtw, n_obs), one per mask.

    The candidates run in the order of their signatures' first samples (``_starts``), and
    each block's cross products take only those started by its end: a step or ramp at a
    late knot costs nothing before it (with ``_block``'s loops over the candidates, an
    analysis of a 200 s recording 1.6 to 1.9 times as fast). The sums are the same to
    rounding: BLAS sums a product of the reordered rows in another order (1e-14)."""
    N = len(t)
    p, n = fvec.shape
    m = H.shape[1]
    start = _starts(t, dt, kind, tau)
    order = np.argsort(start, kind="stable")
    start, fvec, hvec = start[order], np.ascontiguousarray(fvec[order]), np.ascontiguousarray(hvec[order])
    kind, tau, sig_idx = kind[order], tau[order], sig_idx[order]
    e = np.zeros((p, n))
    sums = [[np.zeros((p, p)), np.zeros(p), 0.0, 0] for _ in masks]
    wp = w if colour is None else colour.series(w)
    zc = None if colour is None else colour.state(p)  # the colour filter's state of each signature
    for k0 in range(0, N, block):
        k1 = min(N, k0 + block)
        out = np.zeros((p, (k1 - k0) * m))
        _block(k0, k1, t, dt, band, A, G, H, K, W, fvec, hvec, kind, tau, sig_idx, signals, e, start, out)
        # the rows of the candidates started by the block's end (the others are zero; at
        # least two: one row's product with itself is another BLAS routine's)
        q = min(p, max(2, int(np.searchsorted(start, k1 - 1, side="right"))))
        if colour is not None:  # the candidates not started have zero signatures and states so far
            L = k1 - k0
            X = np.ascontiguousarray(out[:q].reshape(q, L, m).transpose(1, 2, 0))
            zq = np.ascontiguousarray(zc[:, :q])
            colour.rows(X, k0, zq)
            zc[:, :q] = zq
            out[:q] = X.transpose(2, 0, 1).reshape(q, L * m)
        for acc, mask in zip(sums, masks):
            keep = np.repeat(mask[k0:k1], m)
            if not keep.any():
                continue
            Z = out[:, keep]
            wz = wp[k0:k1].reshape(-1)[keep]
            acc[0][:q, :q] += Z[:q] @ Z[:q].T
            acc[1] += Z @ wz  # (BLAS sums a matrix-vector product in an order that depends on its rows)
            acc[2] += float(wz @ wz)
    back = np.argsort(order)  # each candidate's row in the order it was given
    for acc, mask in zip(sums, masks):
        acc[0] = acc[0][np.ix_(back, back)]
        acc[1] = acc[1][back]
        acc[3] = int(np.count_nonzero(mask)) * m
    return [tuple(a) for a in sums]
