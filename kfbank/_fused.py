"""The pipeline's compiled loop: bank step, detector, resync over a block of samples in
one call (numba), for the constant-gain bank of a model with compiled kernels
(``models._compiled``). ``Pipeline`` drives it; the streaming node calls it with blocks
of one sample, replay with the whole recording. It computes what ``Pipeline`` computes
sample by sample through ``Bank.step`` and ``Detector.step`` (the same kernels:
``cg_update``'s ``_cg_update``, ``next_band_into``, ``detector_advance``), a test holds them equal.

The loop returns to Python when it needs what only Python does:

- ``MISS``: the gains of a (band, dropout pattern) are not in the table yet (the DARE is
  solved in Python, once per entry); the sample is redone;
- ``EVENT``: the sample was processed and the detector declared (Python builds the event);
- ``RESTART``: a gap in ``seq`` longer than the pipeline predicts across;
- ``RECENTRE``: the sample was processed and the model in force is due to be re-centred at
  its size estimate (``detect._kernels.recentre_due``; ``ev[0]`` the factor).

It runs without the GIL (``nogil``): in the node its zenoh callback and recorder threads
run beside it on the other core instead of waiting for it. Measured (session 11, 1 kHz
through a real node, every sample timed from publication to processed, 12,000 per run,
alternating on one machine): p99 1.9 to 2.5 ms (4 runs) with it, 1.7 to 4.8 ms (median
4.0; 5 runs) holding the GIL; p99.9 4.4 to 5.3 ms beside 4.1 to 17 ms.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from .bank._kernels import cg_rows, cg_state_row, hold_into, next_band_into, pattern_of, z_row
from .detect._kernels import ACTIVE, NONE, P_BASE, SCALE, UNEXPL, V, advance, recentre_due
from .models._compiled import h_post_into, h_pre_into, op_into, predict_into, scratch_for

__all__ = ["DONE", "EVENT", "MISS", "RECENTRE", "RESTART", "resync_rows", "run_block", "C_LAST", "COUNTS"]

DONE, MISS, EVENT, RESTART, RECENTRE = 0, 1, 2, 3, 4
# per-sample status
S_PROCESSED, S_DUPLICATE, S_LATE, S_SKIPPED, S_STARTED = 0, 1, 2, 3, 4  # started: the filters (re)started
# counters: [last seq, then the pipeline's counts in this order]
C_LAST = 0
COUNTS = ("processed", "duplicates", "late", "gaps", "gap_samples", "dropouts", "restarts", "detections", "recentred")
_PROC, _DUP, _LATE, _GAPS, _GAPN, _DROP, _RESTART, _DET = range(1, 9)


@njit(cache=True, nogil=True)
def resync_rows(g, zrun, c, base, resync_after, below, signature, qq, dyn, resync, sel):
    """The resync rule, after the detector's step (the compiled loop and ``Pipeline``'s step
    path both call it): zrun (M,) counts the samples each row has been quiet: its CUSUM g
    at 0, or, for a row whose dynamics differ from the model in force's (dyn (M,): the
    dynamics classes), below ``below`` nats while its signature this sample (qq (M,), the
    detector's lle[2]) is at least ``signature``: its filter predicts unlike the model in
    force and the data have not followed it. With ``resync``, sel (M,) is set to the rows
    to restart from the model in force c, those whose count has reached resync_after, not
    c itself, and not the base model while another is in force (the detector sizes that
    one from the base filter's own trajectory). Returns whether any row is selected."""
    any_ = False
    for q in range(g.shape[0]):
        quiet = g[q] == 0.0 or (g[q] < below and qq[q] >= signature and dyn[q] != dyn[c])
        zrun[q] = zrun[q] + 1 if quiet else 0
        sel[q] = resync and q != c and zrun[q] >= resync_after and (q != base or c == base)
        any_ = any_ or sel[q]
    return any_


@njit(cache=True, error_model="numpy", nogil=True)
def run_block(tb, scheduled, seqs, ts, U, Y, k0,
              x, band, u_prev, params, dt, mean_hold, width, hyst,
              slot_of, b_lo, K, W, logdet, sd, pidx, pms,
              di, df, g, onset, post, G, e, e_on, sz, prm,
              ctr, resync, resync_after, resync_below, resync_signature, max_gap, dyn, zrun, rok,
              keep, r_ll, r_nis, r_z, r_g, r_post, r_f, r_act, status, ev, need):
    """Samples k0 .. len(seqs) - 1; dyn (M,): the rows' dynamics classes (rows of a
    class advance alike from the same state and input); zrun (M,): samples each row
    has been quiet (``resync_rows``; a row is resynced once that reaches resync_after);
    rok (M,): the rows that may be re-centred in force (``recentre_due``). Returns
    (k, code): DONE (k = len), MISS at sample k (need = [pattern, band of every filter]), EVENT after
    sample k - 1 (ev filled), RECENTRE after sample k - 1 (ev[0] the factor),
    RESTART at sample k. State arrays are updated in place; ev (4,) = the detector's
    event [from, onset, llr] and the declared code."""
    N = seqs.shape[0]
    M, n = x.shape
    m = Y.shape[1]
    nu = U.shape[1]
    NB = slot_of.shape[0]
    uk = np.empty(nu)
    Ub = np.empty((M, nu))
    Uh = np.empty((M, nu))
    xs = np.empty((M, n))
    xb = xs.view(np.int64)  # its bits
    xp = np.empty((M, n))
    yhat = np.empty((M, m))
    ypre = np.empty((M, m))  # the outputs before the sensors (h_pre_into)
    ypre_u = np.empty((M, m))  # ... of the distinct rows
    sig_u = np.empty(M)
    sig = np.empty(M)
    xn = np.empty((M, n))  # cg_rows' x_out: not written (want_x False; the states are updated after the detector)
    ll = np.empty(M)
    lle = np.zeros((3, M))
    nis = np.empty(M)
    wf = np.empty((M, m))
    z = np.empty((1, m))  # cg_rows' z_full: not written (want_z False; z_row normalizes the in-force row)
    ld = np.empty(M)
    slots = np.empty(M, np.int64)
    nb = np.empty(M, np.int64)
    innov = np.empty((M, m))  # every filter's innovations (cg_rows)
    scratch = scratch_for(tb)
    base = int(prm[P_BASE])
    sel = np.zeros(M, np.bool_)
    xu = np.empty((M, n))  # the distinct rows of a prediction (see below)
    xpu = np.empty((M, n))
    pu = np.empty_like(params)
    uq = np.empty(M, np.int64)
    pos = np.empty(M, np.int64)
    npar = params.shape[1]
    for k in range(k0, N):
        s = seqs[k]
        last = ctr[C_LAST]
        if s <= last:
            if s == last:
                ctr[_DUP] += 1
                status[k] = S_DUPLICATE
            else:
                ctr[_LATE] += 1
                status[k] = S_LATE
            continue
        if s - last > max_gap:
            return k, RESTART
        for i in range(nu):  # no input, no prediction: hold the last input
            uk[i] = U[k, i] if np.isfinite(U[k, i]) else u_prev[i]
        pat, present = pattern_of(Y[k])
        # predict across a gap in seq (on copies: a cache miss redoes the sample)
        xs[:, :] = x
        gap = s - last - 1
        for _ in range(gap):
            hold_into(u_prev, u_prev, mean_hold, Uh)
            predict_into(tb, xs, Uh, params, dt, xp, scratch)
            xs[:, :] = xp
        hold_into(u_prev, uk, mean_hold, Uh)
        # a row resynced to the model in force (the same state bits) with the same dynamics
        # predicts the same bits: advance the distinct rows only, copy the rest
        c = di[ACTIVE]
        nq = 0
        for q in range(M):
            same = q != c and dyn[q] == dyn[c]
            if same:
                for i in range(n):
                    if xb[q, i] != xb[c, i]:
                        same = False
                        break
            if same:
                pos[q] = -1
            else:
                pos[q] = nq
                uq[nq] = q
                nq += 1
        if nq == M:
            predict_into(tb, xs, Uh, params, dt, xp, scratch)
        else:
            for j in range(nq):  # (index loops: a row slice costs a view here)
                for i in range(n):
                    xu[j, i] = xs[uq[j], i]
                for i in range(npar):
                    pu[j, i] = params[uq[j], i]
            predict_into(tb, xu[:nq], Uh[:nq], pu[:nq], dt, xpu[:nq], scratch)
            pc = pos[c]
            for q in range(M):
                r = pos[q] if pos[q] >= 0 else pc
                for i in range(n):
                    xp[q, i] = xpu[r, i]
            for q in range(M):  # (the row of each in the distinct ones, for the outputs below)
                if pos[q] < 0:
                    pos[q] = pc
        ms = pms[pat]
        if present == 0:  # nothing measured: the prediction stands
            ll[:] = 0.0
            nis[:] = 0.0
            ld[:] = 0.0
            nb[:] = band
        else:
            hold_into(uk, uk, False, Ub)
            # the outputs before the sensors, and the operating point, are the same bits
            # for the rows that share a prediction: computed for the distinct rows only
            if nq == M:
                h_pre_into(tb, xp, Ub, params, ypre)
                if scheduled:
                    op_into(tb, xp, Ub, sig)
            else:
                h_pre_into(tb, xpu[:nq], Ub[:nq], pu[:nq], ypre_u[:nq])
                for q in range(M):
                    for j in range(m):
                        ypre[q, j] = ypre_u[pos[q], j]
                if scheduled:
                    op_into(tb, xpu[:nq], Ub[:nq], sig_u[:nq])
                    for q in range(M):
                        sig[q] = sig_u[pos[q]]
            h_post_into(tb, ypre, params, yhat)
            if scheduled:
                next_band_into(band, sig, width, hyst, nb)
                if c != base:  # the base filter on the band of the model in force (``Bank.step``'s follow)
                    nb[base] = nb[c]
            else:
                nb[:] = band
            miss = False
            for q in range(M):
                r = nb[q] - b_lo
                if r < 0 or r >= NB or slot_of[r, pat] < 0:
                    miss = True
                else:
                    slots[q] = slot_of[r, pat]
            if miss:
                need[0] = pat
                need[1:] = nb
                return k, MISS
            cg_rows(xp, yhat, Y[k], pidx, pat, ms, slots, K, W, logdet, sd, xn, ll, nis, wf, z, ld, innov, False, False)
        # commit the bank (the states after the detector's step: see below)
        band[:] = nb
        u_prev[:] = uk
        if gap > 0:
            ctr[_GAPS] += 1
            ctr[_GAPN] += gap
        if present < m:
            ctr[_DROP] += 1
        code = advance(di, df, g, onset, post, G, e, e_on, sz, ll, wf, nis, ms, ld, ts[k], prm, ev, lle)
        c = di[ACTIVE]
        # the filters' updated states, except those restarted from the model in force
        # (the resync rule selects them from the detector's statistics): theirs is its
        resync_rows(g, zrun, c, base, resync_after, resync_below, resync_signature, lle[2], dyn, resync, sel)
        for q in range(M):
            if not sel[q]:
                if present == 0:
                    x[q, :] = xp[q, :]
                else:
                    cg_state_row(q, slots[q], xp, K, ms, innov, x)
        for q in range(M):
            if sel[q]:
                x[q, :] = x[c, :]
        ctr[C_LAST] = s
        ctr[_PROC] += 1
        status[k] = S_PROCESSED
        if keep:
            r_ll[k, :] = ll
            r_nis[k, :] = nis
            r_g[k, :] = g
            r_post[k, :] = post
            if present == 0:
                r_z[k, :] = np.nan
            else:
                z_row(c, slots[c], yhat, Y[k], pidx, pat, ms, sd, r_z[k])
            r_f[k, 0] = df[SCALE]
            r_f[k, 1] = df[V]
            r_act[k, 0] = c
            r_act[k, 1] = di[UNEXPL]
        if code != NONE:
            ev[3] = code
            ctr[_DET] += 1
            return k + 1, EVENT
        a = recentre_due(di, df, rok, ts[k], dt)
        if a != 0.0:
            ev[0] = a
            return k + 1, RECENTRE
    return N, DONE
