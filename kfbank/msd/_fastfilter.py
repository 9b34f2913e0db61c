"""The gap workflow's nominal filter over a recording (``run``) and its open-loop
simulation (``simulate``), each in one compiled loop (numba), for the reference turbofan
or a model file on it that adds no state (``loop_model``: its polynomials, splines, rate
factors and scale errors evaluated beside the turbofan's equations, in
``AugmentedModel``'s order), and found terms of every kind ``_Known`` enters: rates given
per interval (steps, ramps, health directions: ``_Known.g_time``), output offsets
(``_Known.dy``), rates that depend on the state within each RK4 stage (polynomials,
splines, a sensor's or a spool's lag: ``_Known.state_terms``) and a lagged input
(``_Known.input_shift``). The same arithmetic as
``_run_filter``'s loop over ``Bank.step`` and ``_simulate``'s loop over the model (a test
holds them equal: the same bits, a spline's basis function within rounding), without a
Python call per sample. The filter on a 200 s recording: 0.02 s beside 3.6 s.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from ..bank._kernels import cg_rows, next_band_into, pattern_of
from ..models._compiled import TurbofanTables
from ..models._tf_kernels import MAX_STEP, _f, h_post_tb, h_pre_tb, predict_tb

DONE, MISS = 0, 1
# the kinds of ``_Known.state_terms`` (``_state_arrays``)
LAG, RATE, POLY, SPLINE = 0, 1, 2, 3
MAX_FACTORS = 3  # of a polynomial term (degree 3 at most: three variables of degree 1)
MONOMIAL_FACTORS = 6  # of a model file's monomial (one a variable: the turbofan's 5 states and its input)


@njit(inline="always", error_model="numpy")
def _legendre(v, deg):
    """``_gap._legendre``'s arithmetic (its cube: pow, as numpy's scalar power)."""
    if deg == 1:
        return v
    if deg == 2:
        return 0.5 * (3 * v * v - 1)
    return 0.5 * (5 * v ** 3.0 - 3 * v)


@njit(inline="always", error_model="numpy")
def _cox_de_boor(v, kn, i, d, bi, bi1):
    """Cox-de Boor: the degree-d basis function i at v from the degree d - 1 ones bi, bi1."""
    left = (v - kn[i]) / (kn[i + d] - kn[i]) * bi if bi != 0.0 else 0.0
    right = (kn[i + d + 1] - v) / (kn[i + d + 1] - kn[i + 1]) * bi1 if bi1 != 0.0 else 0.0
    return left + right


@njit(inline="always", error_model="numpy")
def _bspline_basis(v, kn):
    """The cubic B-spline basis function on the five knots kn at v (0 outside
    [kn[0], kn[4])): the Cox-de Boor recursion (``bspline3``'s value within rounding), in
    four scalars (no array per RK4 stage)."""
    if not (kn[0] <= v < kn[4]):
        return 0.0
    b0 = 1.0 if kn[0] <= v < kn[1] else 0.0
    b1 = 1.0 if kn[1] <= v < kn[2] else 0.0
    b2 = 1.0 if kn[2] <= v < kn[3] else 0.0
    b3 = 1.0 if kn[3] <= v < kn[4] else 0.0
    b0, b1, b2 = _cox_de_boor(v, kn, 0, 1, b0, b1), _cox_de_boor(v, kn, 1, 1, b1, b2), _cox_de_boor(v, kn, 2, 1, b2, b3)
    b0, b1 = _cox_de_boor(v, kn, 0, 2, b0, b1), _cox_de_boor(v, kn, 1, 2, b1, b2)
    return _cox_de_boor(v, kn, 0, 3, b0, b1)


@njit(inline="always", error_model="numpy")
def _add_state_terms(z, wf, kr, gg, st):
    """gg (5,) += each state-dependent term's rate at the stage point z (1, 5), the held
    input wf and the model's own rate there kr (1, 5) (``_Known._rate``'s order)."""
    coef, kind, idx, tau, fac, nfac, knots, on_state = st
    for q in range(kind.shape[0]):
        kd = kind[q]
        if kd == LAG:
            sig = tau[q] * kr[0, idx[q]]
        elif kd == RATE:
            sig = kr[0, idx[q]]
        elif kd == SPLINE:
            sig = _bspline_basis(z[0, idx[q]] if on_state[q] else wf, knots[q])
        else:
            sig = 1.0
            for f in range(nfac[q]):
                v = z[0, int(fac[q, f, 1])] if fac[q, f, 0] != 0.0 else wf
                sig *= _legendre((v - fac[q, f, 2]) / fac[q, f, 3], int(fac[q, f, 4]))
        for i in range(5):
            gg[i] += coef[q, i] * sig


@njit(inline="always", error_model="numpy")
def _power(v, k):
    """v ** k for an integer k as numpy takes an array's power (a square a product, the
    rest pow)."""
    if k == 1:
        return v
    if k == 2:
        return v * v
    return v ** float(k)


@njit(inline="always", error_model="numpy")
def _monomial(z, wf, fac, nf):
    """The product of the factors fac[:nf] (on a state or not, index, power) at the point
    z (1, 5) and the input wf (``AugmentedModel._mono``'s order)."""
    v = 1.0
    for f in range(nf):
        v = v * _power(z[0, int(fac[f, 1])] if fac[f, 0] != 0.0 else wf, int(fac[f, 2]))
    return v


@njit(inline="always", error_model="numpy")
def _model_rate_terms(z, wf, kr, mt):
    """A model file's own terms (``loop_model``) on the base's rate kr (1, 5) at z:
    ``AugmentedModel.f``'s order (the rate factors, the polynomials, the splines)."""
    fac, prow, pc, pf, pn, srow, sc, son, sidx, skn = mt[1:11]
    for i in range(5):
        kr[0, i] = kr[0, i] * fac[i]
    for q in range(prow.shape[0]):
        kr[0, prow[q]] = kr[0, prow[q]] + pc[q] * _monomial(z, wf, pf[q], pn[q])
    for q in range(srow.shape[0]):
        kr[0, srow[q]] = kr[0, srow[q]] + sc[q] * _bspline_basis(z[0, sidx[q]] if son[q] else wf, skn[q])


@njit(inline="always", error_model="numpy")
def _model_output_terms(x, u, yhat, mt):
    """A model file's own output terms on the base's outputs yhat (1, m) at x, the input
    u: ``AugmentedModel.h``'s order (plus the polynomials, times the scale)."""
    yrow, yc, yf, yn, scale = mt[11:16]
    for q in range(yrow.shape[0]):
        yhat[0, yrow[q]] = yhat[0, yrow[q]] + yc[q] * _monomial(x, u, yf[q], yn[q])
    for j in range(yhat.shape[1]):
        yhat[0, j] = yhat[0, j] * scale[j]


@njit(inline="always", error_model="numpy")
def _rk4_one(x, wf, p, h, g, use_g, st, tb, mt, kr, z, acc, gg, out):
    """One RK4 step of h of row 0 of x (1, 5) with the burned-fuel reading wf, each stage's
    rate the model's (the base's with a model file's own terms mt, ``loop_model``) plus,
    if use_g, g (5,) and the state-dependent terms st (``_state_arrays``) at the stage's
    point: ``rk4_predict``'s arithmetic (``x + (h / 2) k1`` ..., then
    ``x + (h / 6) (k1 + 2 k2 + 2 k3 + k4)``, summed in that order)."""
    tau, ref, smin, smax, knots, dk, flat, dflat = tb
    for i in range(5):
        z[0, i] = x[0, i]
        acc[i] = 0.0
    for stage in range(4):
        _f(z, 0, wf, p, 0, tau, ref, smin, smax, knots, dk, flat, dflat, kr, 0)
        if mt[0]:
            _model_rate_terms(z, wf, kr, mt)
        if use_g:
            for i in range(5):
                gg[i] = g[i]
            _add_state_terms(z, wf, kr, gg, st)
            for i in range(5):
                kr[0, i] += gg[i]
        for i in range(5):
            acc[i] += kr[0, i] if stage == 0 or stage == 3 else 2 * kr[0, i]
        if stage < 3:
            c = h if stage == 2 else h / 2
            for i in range(5):
                z[0, i] = x[0, i] + c * kr[0, i]
    for i in range(5):
        out[i] = x[0, i] + (h / 6) * acc[i]


@njit(inline="always", error_model="numpy")
def _predict(x, uh, p, dt, tb, mt, g, st, kr, z, acc, gg, xw, scratch, out):
    """The model's prediction of x (1, 5) over dt with the input uh (1, 1) held into out
    (1, 5): the base's (``predict_tb``), or with a model file's own terms mt RK4 in
    mt[16] equal steps (``AugmentedModel.predict``)."""
    if not mt[0]:
        predict_tb(x, uh, p, dt, tb, out, scratch)
        return
    h = dt / mt[16]
    for i in range(5):
        xw[0, i] = x[0, i]
    for _ in range(mt[16]):
        _rk4_one(xw, uh[0, 0], p, h, g, False, st, tb, mt, kr, z, acc, gg, out[0])
        for i in range(5):
            xw[0, i] = out[0, i]


@njit(inline="always", error_model="numpy")
def _work(m):
    """The work arrays of ``run`` and ``simulate`` (m outputs): the held input, the
    prediction, an RK4 step's result, its stage rate, point and sum, the model's scratch,
    the outputs."""
    return (np.empty((1, 1)), np.empty((1, 5)), np.empty(5), np.empty((1, 5)), np.empty((1, 5)), np.empty(5),
            np.empty((6, 16, 5)), np.empty((1, m)))


@njit(inline="always", error_model="numpy")
def _shifted(wf, ushift, k):
    """The input the engine takes over the interval before sample k: the held reading less
    each lagged-input shift, in ``_Known.forced_step``'s order."""
    for j in range(ushift.shape[0]):
        wf = wf - ushift[j, k]
    return wf


@njit(cache=True, error_model="numpy")
def run(tb, mt, U, Y, k0, x, band, u_prev, p, dt, width, hyst, slot_of, b_lo, K, W, logdet, sd, pidx, pms,
        g_time, active, dy, st, ushift, xs_out, band_out, w_out, valid, need):
    """Samples k0 .. N-1 of the recording (U (N, 1), Y (N, m), NaN: missing) through the
    nominal constant-gain filter of one row (x (1, 5), band (1,), u_prev (1,) updated in
    place) of the turbofan (its tables tb) with a model file's own terms mt
    (``loop_model``), the found terms' rates g_time (N, 5) and state-dependent ones st
    where active (N,), input shifts ushift (S, N) and offsets dy (N, m).
    Returns (k, DONE) or (k, MISS) when the gains of (band, pattern) at sample k are not in
    the table (need = [pattern, band]; the sample is redone after Python adds them)."""
    N, m = Y.shape
    uh, xp, forced, kr, z, acc, scratch, yhat = _work(m)
    gg = np.empty(5)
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
    xw = np.empty((1, 5))
    NB = slot_of.shape[0]
    tau, ref, smin, smax, knots, dk, flat, dflat = tb
    for k in range(k0, N):
        u = U[k, 0]
        uh[0, 0] = 0.5 * (u_prev[0] + u)
        _predict(x, uh, p, dt, tb, mt, g_time[k], st, kr, z, acc, gg, xw, scratch, xp)
        if active[k]:  # the terms' change over the interval: RK4 with them minus RK4 without
            _rk4_one(x, _shifted(uh[0, 0], ushift, k), p, dt, g_time[k], True, st, tb, mt, kr, z, acc, gg, forced)
            _rk4_one(x, uh[0, 0], p, dt, g_time[k], False, st, tb, mt, kr, z, acc, gg, plain)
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
            if mt[0]:
                _model_output_terms(xp, u, yhat, mt)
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
def simulate(tb, mt, U, x, p, dt, g_time, active, dy, st, ushift, out):
    """``_simulate``'s open-loop run compiled: from x (1, 5) (updated in place) the model
    with the inputs U (N, 1) held as the bank holds them (the mean of each interval's ends),
    over an interval where ``active`` one RK4 step with the terms' rates g_time and st added
    and the input shifted by ushift (the model's own prediction elsewhere), its outputs at
    every sample plus dy into out (N, m); tb, mt: as ``run``'s."""
    N, m = out.shape
    uh, xp, forced, kr, z, acc, scratch, yhat = _work(m)
    gg = np.empty(5)
    xw = np.empty((1, 5))
    for k in range(N):
        if k:
            uh[0, 0] = 0.5 * (U[k - 1, 0] + U[k, 0])
            if active[k]:
                _rk4_one(x, _shifted(uh[0, 0], ushift, k), p, dt, g_time[k], True, st, tb, mt, kr, z, acc, gg,
                         forced)
                x[0, :] = forced
            else:
                _predict(x, uh, p, dt, tb, mt, g_time[k], st, kr, z, acc, gg, xw, scratch, xp)
                x[0, :] = xp[0, :]
        uh[0, 0] = U[k, 0]
        _h_one(x, uh, p, tb, yhat)
        if mt[0]:
            _model_output_terms(x, U[k, 0], yhat, mt)
        for j in range(m):
            out[k, j] = yhat[0, j] + dy[k, j]


@njit(inline="always", error_model="numpy")
def _h_one(xp, uh, p, tb, out):
    h_pre_tb(xp, uh, p, tb, out)
    h_post_tb(out, p, tb, out)


def _state_arrays(state_terms):
    """``_Known.state_terms`` as the arrays ``_add_state_terms`` reads: (coefficient vectors
    (T, 5), kinds (T,), the variable's or the sensed state's index (T,), a lag's model time
    constant (T,), a polynomial's factors (T, MAX_FACTORS, 5: on a state or not, index,
    centre, half-range, Legendre degree), their number (T,), a spline's knots (T, 5), on a
    state or not (T,))."""
    T = len(state_terms)
    coef, kind, idx, tau = np.zeros((T, 5)), np.zeros(T, np.int64), np.zeros(T, np.int64), np.zeros(T)
    fac, nfac = np.zeros((T, MAX_FACTORS, 5)), np.zeros(T, np.int64)
    knots, on_state = np.zeros((T, 5)), np.zeros(T, bool)
    for q, (c, k, spec) in enumerate(state_terms):
        coef[q] = c
        if k == "lag":
            kind[q], idx[q], tau[q] = LAG, spec[0], spec[1]
        elif k == "rate":
            kind[q], idx[q] = RATE, spec
        elif k == "spline":
            kind[q], on_state[q], idx[q] = SPLINE, spec[0], spec[1]
            knots[q] = spec[2]
        elif k == "poly":
            if len(spec) > MAX_FACTORS:
                raise ValueError(f"a polynomial term of {len(spec)} factors (at most {MAX_FACTORS})")
            kind[q], nfac[q] = POLY, len(spec)
            for f, (is_state, j, centre, half, deg) in enumerate(spec):
                fac[q, f] = (float(is_state), j, centre, half, deg)
        else:  # pragma: no cover - ``_Known`` enters no other kind
            raise ValueError(f"no compiled rate for a {k} term")
    return coef, kind, idx, tau, fac, nfac, knots, on_state


def _monomials(polys):
    """(rows (P,), coefficients (P,), factors (P, MONOMIAL_FACTORS, 3): on a state or not,
    index, power; their number (P,)) of ``AugmentedModel.structure``'s polynomials."""
    P = len(polys)
    row, coef = np.zeros(P, np.int64), np.zeros(P)
    fac, nfac = np.zeros((P, MONOMIAL_FACTORS, 3)), np.zeros(P, np.int64)
    for q, (r, c, factors) in enumerate(polys):
        row[q], coef[q], nfac[q] = r, c, len(factors)
        for f, (on_state, i, k) in enumerate(factors):
            fac[q, f] = (float(on_state), i, k)
    return row, coef, fac, nfac


def loop_model(model, dt: float):
    """(The turbofan's compiled tables, the model's own terms mt) for ``run`` and
    ``simulate``, or None where they cannot run ``model``: the reference turbofan (no
    terms of its own), or a model file on it (an ``AugmentedModel``) that adds no state (a
    lag of a sensor the base reads without one, or of an input, does). mt: (any terms,
    each state's rate factor (5,), the state equations' monomials (``_monomials``), the
    splines (rows, coefficients, on a state or not, index, knots (S, 5)), the output
    equations' monomials, each output's scale (m,), the RK4 steps of a prediction)."""
    base = getattr(model, "base", None)
    structure = getattr(model, "structure", None)
    tables = getattr(model if base is None else base, "compiled", None)
    if tables is None or not isinstance(tables(dt), TurbofanTables):
        return None
    m = len(model.outputs)
    if base is None:
        s = {"added_states": 0, "rate_factors": np.ones(5), "state_polys": [], "splines": [], "output_polys": [],
             "output_scale": np.ones(m)}
    elif structure is None:
        return None
    else:
        s = structure()
    if s["added_states"]:
        return None
    sp = s["splines"]
    splines = (np.array([r for r, *_ in sp], np.int64), np.array([c for _, c, *_ in sp], float),
               np.array([on for _, _, on, _, _ in sp], bool), np.array([j for *_, j, _ in sp], np.int64),
               np.array([kn for *_, kn in sp], float).reshape(len(sp), 5))
    mt = (base is not None, np.ascontiguousarray(s["rate_factors"], float), *_monomials(s["state_polys"]),
          *splines, *_monomials(s["output_polys"]), np.ascontiguousarray(s["output_scale"], float),
          max(1, int(np.ceil(dt / MAX_STEP - 1e-9))))
    return tables(dt), mt


def _term_arrays(known, N: int, m: int):
    """(g_time (N, 5), active (N,), dy (N, m), the state-dependent terms (``_state_arrays``),
    the input shifts (S, N)) of the found terms ``known`` (none for None)."""
    if known is None:
        return np.zeros((N, 5)), np.zeros(N, bool), np.zeros((N, m)), _state_arrays([]), np.zeros((0, N))
    shifts = [d for j, d in known.input_shift]
    if any(j != 0 for j, _ in known.input_shift):  # pragma: no cover - the turbofan's one input
        raise ValueError("a lagged input other than the turbofan's burned fuel")
    return (np.ascontiguousarray(known.g_time, float), np.ascontiguousarray(known.active, bool),
            np.ascontiguousarray(known.dy, float), _state_arrays(known.state_terms),
            np.ascontiguousarray(np.reshape(shifts, (len(shifts), N)), float))


def simulate_outputs(model, u, y, dt, known):
    """``_simulate`` (the turbofan ``model`` open loop with the inputs u from its initial
    state at the first sample, the found terms ``known`` or
    None) through the compiled ``simulate``: the outputs (N, m)."""
    from ..models._hypotheses import Hypothesis

    N, m = y.shape
    p0 = np.ascontiguousarray(model.parameters(Hypothesis("nominal", "nominal"))[None], float)
    x = np.array(model.initial_state(u[0], y[0]), float).reshape(1, -1)
    out = np.empty((N, m))
    tb, mt = loop_model(model, dt)
    simulate(tb, mt, np.ascontiguousarray(u, float).reshape(N, -1), x, p0, float(dt),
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


def gain_table(model, bank):
    """The gain table of ``bank`` (one nominal filter of the turbofan ``model``) over the
    model's operating range, for ``run_filter`` (more entries are added as a run meets them)."""
    from ..bank._bank import GainTable

    tab = GainTable(bank)
    tab.prefill_range(model.operating_range)
    return tab


def run_filter(model, bank, t, u, y, dt, known, tab=None):
    """``_run_filter``'s loop (the recording through ``bank``, one nominal filter of the
    turbofan ``model``) compiled: (band (N,), w (N, m), xs (N, n), valid (N,)). ``known``
    (``_Known``) or None; ``tab``: ``bank``'s gain table (``gain_table``; default: a new one)."""
    N, m = y.shape
    st = bank.init(u[0], y[0])
    if tab is None:
        tab = gain_table(model, bank)
    band, w, xs, valid = filter_outputs(st, N, m)
    x = np.ascontiguousarray(st.x, float).copy()
    b = np.array(st.band, np.int64).copy()
    u_prev = np.array(st.u, float).reshape(1).copy()
    terms = _term_arrays(known, N, m)
    need = np.zeros(2, np.int64)
    U = np.ascontiguousarray(u, float)
    Y = np.ascontiguousarray(y, float)
    tb, mt = loop_model(model, dt)
    k = 1
    while k < N:
        k, code = run(tb, mt, U, Y, k, x, b, u_prev, np.ascontiguousarray(bank.params), float(dt),
                      bank.config.band_width, bank.config.hysteresis, tab.slot_of, tab.b_lo, tab.K, tab.W,
                      tab.logdet, tab.sd, tab.pidx, tab.pms, *terms, xs, band, w, valid, need)
        if code == MISS:
            tab.ensure(np.array([need[1]]), int(need[0]))
    return band, w, xs, valid
