"""Compiled per-sample kernel of the detector (numba): sizing of the model in force,
pairwise CUSUM statistics, onsets, log posteriors and the declaration rule. The one
implementation; ``Detector.step`` calls it. See ``_cusum`` for the method."""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .._linalg import logpdf_white_row


@njit(cache=True)
def _logsumexp(a):
    mx = a.max()
    s = 0.0
    for v in a:
        s += math.exp(v - mx)
    return mx + math.log(s)


@njit(cache=True)
def detector_step(G, onset, log_post, ll, w, logdet, c, b, t, h, h_iso, armed, quiet, since, iso_wait,
                  dd, bd, scale, scale_lo, scale_hi, switch_p, floor):
    """Returns (G, g, onset, post, j, since, dd, bd, scale); j = -1: nothing declared."""
    M = ll.shape[0]
    ms = w.shape[1]
    ref = ll[c]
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
    any_alarm = False
    for j in range(M):
        if g[j] >= h:
            any_alarm = True
    if not any_alarm:
        return Gn, g, on, post, -1, math.inf, dd, bd, scale
    since = min(since, t)
    if quiet:
        return Gn, g, on, post, -1, since, dd, bd, scale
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
    return Gn, g, on, post, best, since, dd, bd, scale
