"""The gap workflow's nominal filter over a recording (``run``) and its open-loop
simulation (``simulate``), each in one compiled loop (numba), for the reference turbofan
and found terms whose rate over each interval is given beforehand (steps, ramps, health
directions: ``_Known.g_time``) and output offsets (``_Known.dy``): the same arithmetic as
``_run_filter``'s loop over ``Bank.step`` and ``_simulate``'s loop over the model (a test
holds them equal), without a Python call per sample. Terms whose rate depends on the
state (polynomials, splines, lags, a lagged input) are not handled here (the Python loops
run them sample by sample). The filter on a 200 s recording: 0.02 s beside 3.6 s.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from ..bank._kernels import cg_rows, next_band_into, pattern_of
from ..models._tf_kernels import _f, h_post_tb, h_pre_tb, predict_tb

DONE, MISS = 0, 1


@njit(inline="always", error_model="numpy")
def _rk4_one(x, wf, p, h, g, use_g, tb, kr, z, acc, out):
    """One RK4 step of h of row 0 of x (1, 5) with the burned-fuel reading wf, each stage's
    rate plus g (5,) if use_g: ``rk4_predict``'s arithmetic (``x + (h / 2) k1`` ...,
    then ``x + (h / 6) (k1 + 2 k2 + 2 k3 + k4)``, summed in that order)."""
    tau, ref, smin, smax, knots, dk, flat, dflat = tb
    for i in range(5):
        z[0, i] = x[0, i]
        acc[i] = 0.0
    for stage in range(4):
        _f(z, 0, wf, p, 0, tau, ref, smin, smax, knots, dk, flat, dflat, kr, 0)
        if use_g:
            for i in range(5):
                kr[0, i] += g[i]
        for i in range(5):
            acc[i] += kr[0, i] if stage == 0 or stage == 3 else 2 * kr[0, i]
        if stage < 3:
            c = h if stage == 2 else h / 2
            for i in range(5):
                z[0, i] = x[0, i] + c * kr[0, i]
    for i in range(5):
        out[i] = x[0, i] + (h / 6) * acc[i]


@njit(inline="always", error_model="numpy")
def _work(m):
    """The work arrays of ``run`` and ``simulate`` (m outputs): the held input, the
    prediction, an RK4 step's result, its stage rate, point and sum, the model's scratch,
    the outputs."""
    return (np.empty((1, 1)), np.empty((1, 5)), np.empty(5), np.empty((1, 5)), np.empty((1, 5)), np.empty(5),
            np.empty((6, 16, 5)), np.empty((1, m)))


@njit(cache=True, error_model="numpy")
def run(tb, U, Y, k0, x, band, u_prev, p, dt, width, hyst, slot_of, b_lo, K, W, logdet, sd, pidx, pms,
        g_time, active, dy, xs_out, band_out, w_out, valid, need):
    """Samples k0 .. N-1 of the recording (U (N, 1), Y (N, m), NaN: missing) through the
    nominal constant-gain filter of one row (x (1, 5), band (1,), u_prev (1,) updated in
    place), the found terms' rates g_time (N, 5) where active (N,) and offsets dy (N, m).
    Returns (k, DONE) or (k, MISS) when the gains of (band, pattern) at sample k are not in
    the table (need = [pattern, band]; the sample is redone after Python adds them)."""
    N, m = Y.shape
    uh, xp, forced, kr, z, acc, scratch, yhat = _work(m)
    xn = np.empty((1, 5))
    plain = np.empty(5)
    ll = np.empty(1)
    nis = np.empty(1)
    wf = np.empty((1, m))
    zf = np.empty((1, m))
    ld = np.empty(1)
    innov = np.empty((1, m))
    slots = np.zeros(1, np.int64)
    sig = np.empty(1)
    nb = np.empty(1, np.int64)
    NB = slot_of.shape[0]
    tau, ref, smin, smax, knots, dk, flat, dflat = tb
    for k in range(k0, N):
        u = U[k, 0]
        uh[0, 0] = 0.5 * (u_prev[0] + u)
        predict_tb(x, uh, p, dt, tb, xp, scratch)
        if active[k]:  # the terms' change over the interval: RK4 with them minus RK4 without
            _rk4_one(x, uh[0, 0], p, dt, g_time[k], True, tb, kr, z, acc, forced)
            _rk4_one(x, uh[0, 0], p, dt, g_time[k], False, tb, kr, z, acc, plain)
            for i in range(5):
                xp[0, i] = xp[0, i] + (forced[i] - plain[i])
        pat, present = pattern_of(Y[k])
        if present == 0:  # nothing measured: the prediction stands
            x[0, :] = xp[0, :]
        else:
            uh[0, 0] = u
            # the model's h (``_h_into``) at the prediction, plus the terms' offsets
            s = (100.0 / ref) * xp[0, 0]
            s = smin if s < smin else (smax if s > smax else s)
            sig[0] = s
            _h_one(xp, uh, p, tb, yhat)
            for j in range(m):
                yhat[0, j] = yhat[0, j] + dy[k, j]
            next_band_into(band, sig, width, hyst, nb)
            r = nb[0] - b_lo
            if r < 0 or r >= NB or slot_of[r, pat] < 0:
                need[0] = pat
                need[1] = nb[0]
                return k, MISS
            slots[0] = slot_of[r, pat]
            cg_rows(xp, yhat, Y[k], pidx, pat, pms[pat], slots, K, W, logdet, sd, xn, ll, nis, wf, zf, ld, innov,
                    False, True)
            x[0, :] = xn[0, :]
            band[0] = nb[0]
            if present == m:
                w_out[k, :] = wf[0, :]
                valid[k] = True
        u_prev[0] = u
        xs_out[k, :] = x[0, :]
        band_out[k] = band[0]
    return N, DONE


@njit(cache=True, error_model="numpy")
def simulate(tb, U, x, p, dt, g_time, active, dy, out):
    """``_simulate``'s open-loop run compiled: from x (1, 5) (updated in place) the model
    with the inputs U (N, 1) held as the bank holds them (the mean of each interval's ends),
    over an interval where ``active`` one RK4 step with the terms' rates g_time added (the
    model's own prediction elsewhere), its outputs at every sample plus dy into out (N, m)."""
    N, m = out.shape
    uh, xp, forced, kr, z, acc, scratch, yhat = _work(m)
    for k in range(N):
        if k:
            uh[0, 0] = 0.5 * (U[k - 1, 0] + U[k, 0])
            if active[k]:
                _rk4_one(x, uh[0, 0], p, dt, g_time[k], True, tb, kr, z, acc, forced)
                x[0, :] = forced
            else:
                predict_tb(x, uh, p, dt, tb, xp, scratch)
                x[0, :] = xp[0, :]
        uh[0, 0] = U[k, 0]
        _h_one(x, uh, p, tb, yhat)
        for j in range(m):
            out[k, j] = yhat[0, j] + dy[k, j]


@njit(inline="always", error_model="numpy")
def _h_one(xp, uh, p, tb, out):
    h_pre_tb(xp, uh, p, tb, out)
    h_post_tb(out, p, tb, out)


def _term_arrays(known, N: int, m: int):
    """(g_time (N, 5), active (N,), dy (N, m)) of the found terms ``known`` (zeros for None)."""
    if known is None:
        return np.zeros((N, 5)), np.zeros(N, bool), np.zeros((N, m))
    return (np.ascontiguousarray(known.g_time, float), np.ascontiguousarray(known.active, bool),
            np.ascontiguousarray(known.dy, float))


def simulate_outputs(model, u, y, dt, known):
    """``_simulate`` (the turbofan ``model`` open loop with the inputs u from its initial
    state at the first sample, the found terms ``known`` without state-dependent ones, or
    None) through the compiled ``simulate``: the outputs (N, m)."""
    from ..models._hypotheses import Hypothesis

    N, m = y.shape
    p0 = np.ascontiguousarray(model.parameters(Hypothesis("nominal", "nominal"))[None], float)
    x = np.array(model.initial_state(u[0], y[0]), float).reshape(1, -1)
    out = np.empty((N, m))
    simulate(model.compiled(dt), np.ascontiguousarray(u, float).reshape(N, -1), x, p0, float(dt),
             *_term_arrays(known, N, m), out)
    return out


def filter_outputs(st, N: int, m: int):
    """The arrays of a filter run over N samples (band (N,), w (N, m), xs (N, n), valid
    (N,)), sample 0 from the initial state ``st`` (row 0)."""
    band = np.zeros(N, np.int64)
    w = np.zeros((N, m))
    xs = np.zeros((N, st.x.shape[1]))
    valid = np.zeros(N, bool)
    xs[0] = st.x[0]
    band[0] = st.band[0]
    return band, w, xs, valid


def run_filter(model, bank, t, u, y, dt, known):
    """``_run_filter``'s loop (the recording through ``bank``, one nominal filter of the
    turbofan ``model``) compiled: (band (N,), w (N, m), xs (N, n), valid (N,)). ``known``
    (``_Known`` without state-dependent terms) or None."""
    from ..bank._bank import GainTable

    N, m = y.shape
    st = bank.init(u[0], y[0])
    tab = GainTable(bank)
    tab.prefill_range(model.operating_range)
    band, w, xs, valid = filter_outputs(st, N, m)
    x = np.ascontiguousarray(st.x, float).copy()
    b = np.array(st.band, np.int64).copy()
    u_prev = np.array(st.u, float).reshape(1).copy()
    g_time, active, dy = _term_arrays(known, N, m)
    need = np.zeros(2, np.int64)
    U = np.ascontiguousarray(u, float)
    Y = np.ascontiguousarray(y, float)
    k = 1
    while k < N:
        k, code = run(model.compiled(dt), U, Y, k, x, b, u_prev, np.ascontiguousarray(bank.params), float(dt),
                      bank.config.band_width, bank.config.hysteresis, tab.slot_of, tab.b_lo, tab.K, tab.W,
                      tab.logdet, tab.sd, tab.pidx, tab.pms, g_time, active, dy, xs, band, w, valid, need)
        if code == MISS:
            tab.ensure(np.array([need[1]]), int(need[0]))
    return band, w, xs, valid
