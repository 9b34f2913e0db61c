"""Compiled per-sample kernel of the detector (numba): sizing of the model in force,
pairwise CUSUM statistics, onsets, log posteriors and the declaration rule. The one
implementation; ``Detector.step`` calls it. See ``_cusum`` for the method."""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .._linalg import logpdf_white_row

UNEXPLAINED = -2  # detector_step's code for "no hypothesis explains the data"


@njit(cache=True)
def _logsumexp(a):
    mx = a.max()
    s = 0.0
    for v in a:
        s += math.exp(v - mx)
    return mx + math.log(s)


@njit(cache=True)
def detector_step(G, onset, log_post, ll, w, logdet, c, b, t, h, h_iso, armed, quiet, since, iso_wait,
                  dd, bd, scale, scale_lo, scale_hi, switch_p, floor,
                  vc, v_on, v_since, e, e_on, unexplained, recent, lam, h_v):
    """Returns (G, g, onset, post, j, since, dd, bd, scale, vc, v_on, v_since, e, e_on);
    j = -1: nothing declared; j = UNEXPLAINED: the model in force does not explain the
    data and no hypothesis does."""
    M = ll.shape[0]
    ms = w.shape[1]
    ref = ll[c]
    zz_c = 0.0
    for a in range(ms):
        zz_c += w[c, a] * w[c, a]
    if c != b and ms > 0:
        s_dd = 0.0
        s_bd = 0.0
        for a in range(ms):
            d = w[c, a] - w[b, a]
            s_dd += d * d
            s_bd += w[b, a] * d
        dd += s_dd
        bd += s_bd
        scale = 1.0
        if dd > 0:
            scale = min(max(-bd / dd, scale_lo), scale_hi)
        zz = 0.0
        for a in range(ms):
            v = w[b, a] + scale * (w[c, a] - w[b, a])
            zz += v * v
        ref = logpdf_white_row(zz, logdet[c], ms)
        zz_c = zz
    # consistency: log-likelihood ratio of "innovation covariance lam S" against S, for
    # the (sized) model in force (v, a CUSUM: evidence it does not explain the data) and
    # for every hypothesis (e, capped at h_v: evidence it does)
    k1 = 0.5 * (1.0 - 1.0 / lam)
    k0 = 0.5 * ms * math.log(lam)
    en = e.copy()
    eon = e_on.copy()
    if not armed or ms == 0:
        vc = 0.0
        v_on = t
    else:
        vc = vc + k1 * zz_c - k0
        if vc <= 0.0:
            vc = 0.0
            v_on = t
        for k in range(M):
            nis_k = zz_c
            if k != c:
                nis_k = 0.0
                for a in range(ms):
                    nis_k += w[k, a] * w[k, a]
            x = en[k] - (k1 * nis_k - k0)
            if x <= 0.0:
                x = 0.0
                eon[k] = t
            en[k] = min(x, 2.0 * h_v)
    if vc >= h_v:
        v_since = min(v_since, t)
    else:
        v_since = math.inf
    lle = ll.copy()
    lle[c] = ref
    Gn = np.empty((M, M))
    g = np.empty(M)
    for j in range(M):
        for i in range(M):
            v = G[j, i] + lle[j] - lle[i]
            Gn[j, i] = v if v > 0.0 and i != j else 0.0
    for j in range(M):
        g[j] = 0.0 if j == c else Gn[j, c]
    on = onset.copy()
    for j in range(M):
        if g[j] == 0.0 or not armed:  # a restarted g_j restarts j's pairwise evidence too
            for i in range(M):
                Gn[j, i] = 0.0
            g[j] = 0.0
            on[j] = t
    # log posterior with a Markov switching prior, floored, normalized
    mx = log_post.max()
    tot = 0.0
    for v in log_post:
        tot += math.exp(v - mx)
    post = np.empty(M)
    for j in range(M):
        post[j] = mx + math.log(math.exp(log_post[j] - mx) * (1.0 - (M - 1) * switch_p) + switch_p * tot) + ll[j]
    post -= _logsumexp(post)
    for j in range(M):
        if post[j] < floor:
            post[j] = floor
    post -= _logsumexp(post)
    if unexplained:  # until some hypothesis explains the data again
        best = -1
        if armed and not quiet:
            for k in range(M):
                if en[k] >= 2.0 * h_v and (best < 0 or post[k] > post[best]):
                    best = k
        return Gn, g, on, post, best, math.inf, dd, bd, scale, vc, v_on, v_since, en, eon
    any_alarm = False
    for j in range(M):
        if g[j] >= h:
            any_alarm = True
    if not any_alarm:
        j = -1
        if armed and not quiet and t - v_since >= iso_wait:  # inconsistent, and no hypothesis alarms
            j = UNEXPLAINED
        return Gn, g, on, post, j, math.inf, dd, bd, scale, vc, v_on, v_since, en, eon
    since = min(since, t)
    if quiet:
        return Gn, g, on, post, -1, since, dd, bd, scale, vc, v_on, v_since, en, eon
    best, best_g = -1, -1.0
    fall, fall_m = -1, -math.inf
    for j in range(M):
        if g[j] < h:
            continue
        margin = math.inf
        for i in range(M):
            if i != j and i != c and Gn[j, i] < margin:
                margin = Gn[j, i]
        if margin >= h_iso and g[j] > best_g:
            best, best_g = j, g[j]
        if margin > fall_m:
            fall, fall_m = j, margin
    if best < 0 and t - since >= iso_wait:  # not isolated in time: the best separated one
        best = fall
    if best >= 0 and recent and vc >= h_v:
        # the model declared moments ago does not explain the data and another would
        # replace it: none of them does (a change outside the bank), say so once
        best = UNEXPLAINED
    return Gn, g, on, post, best, since, dd, bd, scale, vc, v_on, v_since, en, eon
