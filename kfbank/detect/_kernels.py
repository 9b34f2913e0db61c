"""Compiled per-sample kernel of the detector (numba): sizing of the model in force,
pairwise CUSUM statistics, onsets, log posteriors, the declaration rule and the restart
after a declaration. The one implementation: ``Detector.step`` calls it for one sample,
the fused pipeline loop for every sample. See ``_cusum`` for the method.

State, packed so the kernel updates it in place: ``di`` (int64) [active, unexplained];
``df`` (float64) the scalars below (``Q_UNTIL`` ...); arrays g (M,), onset (M,),
post (M,) posterior probabilities (floored, normalized; the log posterior is their log),
G (M, M), e (M,), e_on (M,), sz (4, M) each alternative's size sums (rows 0, 1: since its
restart; rows 2, 3: the background sums, never restarted by its CUSUM). Parameters ``prm``
(float64) ``P_H`` ...
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .._linalg import logpdf_white_row

UNEXPLAINED = -2  # detector_advance's code for "no hypothesis explains the data"
NONE = -1  # nothing declared

# di
ACTIVE, UNEXPL = 0, 1
# df
Q_UNTIL, FIT_DD, FIT_BD, SCALE, ALARM_SINCE, ARMED_AT, V, V_ON, V_SINCE, DECLARED_AT = range(10)
V_BB, V_BD, V_DD, V_K0 = range(10, 14)  # v's sums since its restart (see advance)
N_DF = 14
# prm
(P_H, P_H_ISO, P_ISO_WAIT, P_SCALE_LO, P_SCALE_HI, P_SWITCH_P, P_FLOOR, P_LAM, P_SETTLE, P_CHATTER,
 P_PRIOR, P_BASE, P_FORGET, P_UNEXPL_WAIT) = range(14)
N_PRM = 14  # then per hypothesis the upper end of its size range as an alternative, in its
# hypothesis' size (0: not sized), then per hypothesis the lower end, then per hypothesis
# 1.0 if it is a sentinel (a change outside the bank: when it fits best, "unexplained")
SENTINEL_ISO = 2.0  # a sentinel isolates at this many times the isolation margin
ALT_PRIOR = 1.0  # samples at a = 1 in an alternative's size estimate
BG_T = 3.0  # the background size estimate's t-statistic that moves an alternative's prior to it


@njit(cache=True, error_model="numpy")
def detector_advance(di, df, g, onset, post, G, e, e_on, sz, ll, w, logdet, t, prm, ev, lle):
    """One sample (see ``advance``); w (M, ms); lle (3, M) work space."""
    M, ms = w.shape
    nis = np.zeros(M)
    for k in range(M):
        for a in range(ms):
            nis[k] += w[k, a] * w[k, a]
    return advance(di, df, g, onset, post, G, e, e_on, sz, ll, w, nis, ms, logdet, t, prm, ev, lle)


@njit(inline="always", error_model="numpy")
def advance(di, df, g, onset, post, G, e, e_on, sz, ll, w, nis, ms, logdet, t, prm, ev, lle):
    """One sample: ll (M,) log-likelihoods, w[:, :ms] whitened innovations, nis (M,)
    their squared norms (summed over a = 0 .. ms - 1 in order); logdet (M,); lle (3, M)
    work space, and on return lle[2] each sized alternative's signature this sample, the
    squared norm of the difference of its whitened innovations and the base model's (0
    for the others and while another model is in force; the resync rule reads it).
    Returns the declared index j, ``NONE`` or ``UNEXPLAINED``; on a declaration ``ev`` = [from (index or UNEXPLAINED), onset time, llr] and the state is
    restarted (the declared model in force, re-armed, settling)."""
    M = ll.shape[0]
    c = di[ACTIVE]
    b = int(prm[P_BASE])
    h = prm[P_H]
    armed = t >= df[ARMED_AT]
    quiet = t < df[Q_UNTIL]
    recent = t - df[DECLARED_AT] < prm[P_CHATTER]
    sen = N_PRM + 2 * M  # the sentinel flags in prm
    # a sentinel in force: the change is unexplained, and the sentinel (sized) is its model,
    # so its end is an ordinary detection against it
    c_sen = prm[sen + c] != 0.0
    was_unexplained = di[UNEXPL] != 0 and not c_sen
    dd, bd, scale = df[FIT_DD], df[FIT_BD], df[SCALE]
    ref = ll[c]
    zz_c = 0.0
    for a in range(ms):
        zz_c += w[c, a] * w[c, a]
    s_dd = 0.0
    s_bd = 0.0
    s_bb = zz_c
    if c != b and ms > 0:
        s_bb = 0.0
        for a in range(ms):
            d = w[c, a] - w[b, a]
            s_dd += d * d
            s_bd += w[b, a] * d
            s_bb += w[b, a] * w[b, a]
        dd += s_dd
        bd += s_bd
        scale = 1.0
        if dd > 0:
            scale = min(max(-bd / dd, prm[P_SCALE_LO]), prm[P_SCALE_HI])
        zz = 0.0
        for a in range(ms):
            v = w[b, a] + scale * (w[c, a] - w[b, a])
            zz += v * v
        ref = logpdf_white_row(zz, logdet[c], ms)
        zz_c = zz
    # consistency: log-likelihood ratio of "innovation covariance lam S" against S, for
    # the (sized) model in force (v, a CUSUM: evidence it does not explain the data) and
    # for every hypothesis (e, capped at 2 h: evidence it does)
    lam = prm[P_LAM]
    k1 = 0.5 * (1.0 - 1.0 / lam)
    k0 = 0.5 * ms * math.log(lam)
    # v: sum over the samples since its restart of k1 nis - k0, the nis of the model in
    # force at its current size (its innovations w_b + a d, so the sum is a quadratic in a
    # kept as three sums): evidence gathered while the size was still being estimated is
    # re-weighed at the estimate (a +25 sigma bias sized from the prior alone left 50 nats
    # of "misfit" that took more than a second to decay, and was declared unexplained)
    vc, v_on, v_since = df[V], df[V_ON], df[V_SINCE]
    vbb, vbd, vdd, vk0 = df[V_BB], df[V_BD], df[V_DD], df[V_K0]
    if not armed or ms == 0:
        vc = 0.0
        v_on = t
        vbb = vbd = vdd = vk0 = 0.0
    else:
        vbb += s_bb
        vbd += s_bd
        vdd += s_dd
        vk0 += k0
        vc = k1 * (vbb + 2.0 * scale * vbd + scale * scale * vdd) - vk0
        if vc <= 0.0:
            vc = 0.0
            v_on = t
            vbb = vbd = vdd = vk0 = 0.0
        # each hypothesis at its own size (its nis, as the bank computed it); the in-force
        # one too when it is sized (that it fits again at a re-estimated size is no news)
        for k in range(M):
            x = e[k] - (k1 * nis[k] - k0)
            if x <= 0.0:
                x = 0.0
                e_on[k] = t
            e[k] = min(x, 2.0 * h)
    if vc >= h:
        v_since = min(v_since, t)
    else:
        v_since = math.inf
    # the alternatives marked sizable (prm[N_PRM + j] > 0) at their sizes, while the base model is
    # in force: the sample's log-likelihood ratio against it of j's change at a times its
    # hypothesis' size, innovations v + a d, d = w_j - v (a = 1: j as given), with a
    # estimated from the samples before this one since j's restart (sums with an exponential
    # memory, a prior of ALT_PRIOR samples at a = 1): a non-anticipating estimate keeps every
    # increment a likelihood ratio, so the threshold and its false-alarm rate stay (Lorden
    # and Pollak). Not with another model in force: there v + a d mixes that change with
    # j's (a = 1/2 of the opposite bias of the same sensor is the base model).
    # lle[1]: the same as an opponent in the pairwise statistics, sized by maximum
    # likelihood on the samples since its restart, the current one too, without the prior
    # (the declared j must beat every alternative at that alternative's best size: at its
    # first sample a -10 sigma bias fits its -5 sigma hypothesis sized from the prior alone
    # worse than a health change that moves that sensor at once; with the prior, an HPT
    # flow change of -1 % (Ps3 +5.9 sigma at once) sized half-way to the bank's -2 % lost
    # to a Ps3 bias within 3 samples)
    lle[0, :] = ll
    lle[0, c] = ref
    lle[1, :] = lle[0, :]
    lle[2, :] = 0.0
    if ms > 0 and c == b:
        lam_s, prior = prm[P_FORGET], ALT_PRIOR
        for j in range(M):
            if j == c or prm[N_PRM + j] == 0.0:  # j in force, or not to be sized
                continue
            lo, hi = prm[N_PRM + M + j], prm[N_PRM + j]  # j's size range, in its hypothesis' size
            qv = 0.0
            qq = 0.0
            for a in range(ms):
                dj = w[j, a] - w[c, a]
                qv += dj * w[c, a]
                qq += dj * dj
            lle[2, j] = qq
            if qq > 0.0:
                dl = 0.5 * (logdet[c] - logdet[j])
                # the prior's place: 1 (j as given), or where the recent samples put j's size
                # when they do so significantly (t > BG_T). The sums since the restart are
                # restarted with g_j, so a change less than half j's size, whose increments at
                # a = 1 have a negative mean, restarted g_j at every sample and with it the
                # estimate, which never left the prior (an HPT flow change of -0.5 % where the
                # bank holds -2 %, 100 nats a sample, was declared a Ps3 bias). The
                # background sums, with the same memory, are not restarted; they are the
                # samples before this one, so the estimate stays predictable.
                a0 = 1.0
                if sz[3, j] > 0.0 and -sz[2, j] > BG_T * math.sqrt(sz[3, j]):
                    a0 = min(max(-sz[2, j] / sz[3, j], lo), hi)
                aj = (prior * qq * a0 - sz[0, j]) / (prior * qq + sz[1, j])
                aj = min(max(aj, lo), hi)
                lle[0, j] = ref - aj * qv - 0.5 * aj * aj * qq + aj * dl
                ao = (-sz[0, j] - qv) / (sz[1, j] + qq)
                ao = min(max(ao, lo), hi)
                lle[1, j] = ref - ao * qv - 0.5 * ao * ao * qq + ao * dl
            sz[0, j] = lam_s * sz[0, j] + qv
            sz[1, j] = lam_s * sz[1, j] + qq
            sz[2, j] = lam_s * sz[2, j] + qv
            sz[3, j] = lam_s * sz[3, j] + qq
    # pairwise CUSUMs on the (sized) log-likelihoods, each opponent at its best size
    # (g_j = G[j, c] is unchanged by that: the model in force is not sized as an opponent)
    # (a row j whose g_j was 0 is all 0, see below, and is updated only if g_j leaves 0).
    # The sentinels take part only while the base model is in force: each is the base
    # model plus its change, so with another model in force (a bias, say) a sentinel of a
    # small size is the base model again, and the return to it would wait for them
    sen_on = c == b
    for j in range(M):
        lj = lle[0, j]
        gj = 0.0
        if j != c and armed and (sen_on or prm[sen + j] == 0.0):
            gj = G[j, c] + lj - lle[1, c]
        if gj > 0.0:
            for i in range(M):
                v = G[j, i] + lj - lle[1, i]
                G[j, i] = v if v > 0.0 else 0.0
            G[j, j] = 0.0
            g[j] = gj
        else:  # a restarted g_j restarts j's pairwise evidence too
            if g[j] != 0.0:
                for i in range(M):
                    G[j, i] = 0.0
            g[j] = 0.0
            onset[j] = t
            sz[0, j] = 0.0  # and its size estimate (not the background sums sz[2:])
            sz[1, j] = 0.0
    # posterior with a Markov switching prior (probability p of a switch to each other
    # model per sample), floored, normalized; in probabilities: one exp per model
    switch_p = prm[P_SWITCH_P]
    tot = 0.0
    for v in post:
        tot += v
    llmax = ll.max()
    s = 0.0
    for j in range(M):
        post[j] = (post[j] * (1.0 - (M - 1) * switch_p) + switch_p * tot) * math.exp(ll[j] - llmax)
        s += post[j]
    floor = prm[P_FLOOR]
    s2 = 0.0
    for j in range(M):
        post[j] = max(post[j] / s, floor)
        s2 += post[j]
    for j in range(M):
        post[j] /= s2
    since = df[ALARM_SINCE]
    best = NONE
    sentinel = NONE  # the sentinel that fits best, when it is why the change is unexplained
    if was_unexplained:  # until some hypothesis explains the data again
        since = math.inf
        if armed and not quiet:
            for k in range(M):
                if e[k] >= 2.0 * h and prm[sen + k] == 0.0 and (best < 0 or post[k] > post[best]):
                    best = k
    else:
        any_alarm = False
        for j in range(M):
            if g[j] >= h:
                any_alarm = True
        if not any_alarm:
            since = math.inf
            if armed and not quiet and not c_sen and t - v_since >= prm[P_UNEXPL_WAIT]:  # inconsistent, and no hypothesis alarms
                best = UNEXPLAINED
        else:
            since = min(since, t)
            if not quiet:
                best_g = -1.0
                fall, fall_m = -1, -math.inf
                for j in range(M):
                    if g[j] < h:
                        continue
                    margin = math.inf
                    for i in range(M):
                        if i != j and i != c and G[j, i] < margin and (sen_on or prm[sen + i] == 0.0):
                            margin = G[j, i]
                    # a sentinel (a change outside the bank) must be told from the bank's
                    # hypotheses by more: they come first where the data cannot yet tell
                    need = prm[P_H_ISO] * (SENTINEL_ISO if prm[sen + j] != 0.0 else 1.0)
                    if margin >= need and g[j] > best_g:
                        best, best_g = j, g[j]
                    if g[j] > fall_m:
                        fall, fall_m = j, g[j]
                # not isolated in time: the one with the most evidence against the model in force
                # (the margins compare each with its opponents at their best sizes, so where none
                # isolates they are all near 0 and noise picks among them; g compares each, at
                # its predictable size, with the same reference)
                if best < 0 and t - since >= prm[P_ISO_WAIT]:
                    best = fall
                if best >= 0 and prm[sen + best] != 0.0:  # a sentinel: in no hypothesis
                    sentinel = best
                if best >= 0 and sentinel < 0 and not c_sen and recent and vc >= h:
                    # the model declared moments ago does not explain the data and another
                    # would replace it: none of them does (a change outside the bank), say so once
                    best = UNEXPLAINED
    if best == NONE:
        df[FIT_DD], df[FIT_BD], df[SCALE] = dd, bd, scale
        df[ALARM_SINCE], df[V], df[V_ON], df[V_SINCE] = since, vc, v_on, v_since
        df[V_BB], df[V_BD], df[V_DD], df[V_K0] = vbb, vbd, vdd, vk0
        return NONE
    # a declaration: the event, then every statistic restarts
    code = best
    if best == UNEXPLAINED:  # the model in force stays the bank's reference (and its size)
        ev[0], ev[1], ev[2] = c, v_on, vc
        di[UNEXPL] = 1
    else:
        if was_unexplained:
            ev[0], ev[1], ev[2] = UNEXPLAINED, e_on[best], e[best]
        else:
            ev[0], ev[1], ev[2] = UNEXPLAINED if c_sen else c, onset[best], g[best]
        dd0 = 0.0
        if ms > 0 and best != b:
            s = 0.0
            for a in range(ms):
                d = w[best, a] - w[b, a]
                s += d * d
            dd0 = prm[P_PRIOR] * max(s, 1e-12)
        # prior: PRIOR_SAMPLES samples' worth of evidence at scale 1 (bd = -dd); an
        # alternative sized against the base model brings its evidence on its size (the same
        # sums: d = w_best - w_b; from the prior alone a +20 sigma bias was fitted too slowly,
        # and its misfit meanwhile declared "unexplained" a second later)
        bd0 = -dd0
        if c == b and prm[N_PRM + best] > 0.0:
            dd0 += sz[1, best]
            bd0 += sz[0, best]
        di[ACTIVE] = best
        di[UNEXPL] = 0
        if sentinel >= 0:  # declared as unexplained, the sentinel in force
            di[UNEXPL] = 1
            code = UNEXPLAINED
        df[FIT_DD], df[FIT_BD] = dd0, bd0
        df[SCALE] = min(max(-bd0 / dd0, prm[P_SCALE_LO]), prm[P_SCALE_HI]) if dd0 > 0.0 else 1.0
    g[:] = 0.0
    onset[:] = t
    G[:, :] = 0.0
    sz[:, :] = 0.0
    df[Q_UNTIL] = t + prm[P_SETTLE]
    df[ALARM_SINCE] = math.inf
    df[V], df[V_ON], df[V_SINCE] = 0.0, t, math.inf
    df[V_BB], df[V_BD], df[V_DD], df[V_K0] = 0.0, 0.0, 0.0, 0.0
    df[DECLARED_AT] = t
    return code


# the model in force is re-centred at its size estimate once that is this far from its
# filter's size (a factor; see ``recentre_due``)
RECENTRE_AT = 1.5


@njit(cache=True, error_model="numpy", nogil=True)
def recentre_due(di, df, ok, t, dt):
    """The factor by which to re-centre the model in force (0.0: none is due). Its size is
    estimated along the difference of its filter's and the base filter's innovations,
    ``nu_0 + a (nu_c - nu_0)``, linear in the size while both filters' trajectories are;
    far from a = 1 that is an extrapolation (a -6 % HPC flow change in force as the bank's
    -2 %, a = 3, fitted within noise until the engine went to idle, where the two filters'
    trajectories part, then its misfit was declared "unexplained"; a filter at -6 % fitted
    throughout). So once the model in force has settled (armed, and at the last sample of
    the settling time after its declaration, dt before its end, or later) and its estimate
    is more than ``RECENTRE_AT`` times from 1, its filter is moved to the estimate (at the
    last sample of the settling time, not the first after it: a +60 sigma N1 bias declared
    as the bank's +5 sigma, fitted by an extrapolation 12 times out for that second, had its
    misfit declared "unexplained" at the first sample after it, before the re-centring;
    re-centred whenever due while it settled, at size estimates still on their way, a -6 %
    HPC flow change's filter was left misfitting, its normalized innovations squared about
    30 for 8 channels over the run's last 30 s)
    (``Pipeline._recentre``). ``ok`` (M,): the rows that may be (changes additive in their
    size: the sized kinds, not the base model and not a sentinel); not while unexplained."""
    c = di[ACTIVE]
    if not ok[c] or di[UNEXPL] != 0 or t < df[ARMED_AT] or t + 1.5 * dt < df[Q_UNTIL]:
        return 0.0
    a = df[SCALE]
    if a >= RECENTRE_AT or a * RECENTRE_AT <= 1.0:
        return a
    return 0.0


@njit(cache=True, error_model="numpy")
def recentre_state(df, a, t):
    """The detector's sums for the model in force re-centred by the factor a: its filter now
    has a times the size, so the difference d of its innovations from the base filter's is
    a times what it was; the size fit's sums (``FIT_DD`` = sum |d|^2, ``FIT_BD`` = sum
    w_b . d) are rescaled to that and the estimate becomes 1 / a of what it was (about 1).
    v, the evidence that the model in force misfits, restarts at t: it was gathered on the
    extrapolation the re-centred filter replaces (kept, a +60 sigma N1 bias re-centred
    within its settling time was declared "unexplained" 1 s after its declaration, on the
    evidence gathered before the re-centring)."""
    df[FIT_DD] *= a * a
    df[FIT_BD] *= a
    df[SCALE] /= a
    df[V] = 0.0
    df[V_SINCE] = math.inf
    df[V_BB] = df[V_BD] = df[V_DD] = df[V_K0] = 0.0
    df[V_ON] = t
