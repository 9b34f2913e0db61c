"""The gap workflow: where the model and the data disagree, which term explains it, and
how much of the gap it closes on data not used for fitting.

1. The nominal constant-gain filter runs over the recording; its whitened innovations are
   the gap (white under the right model).
2. Candidate terms (steps and ramps on a coarse time grid, and at the times where the
   innovations' mean changes most (``_change_knots``), in every dynamic state
   equation and every output equation, health-direction steps and ramps, Legendre
   polynomials (degree <= 3, with cross terms, the linear terms and the constant) of the
   normalized states and input, sensor scale errors) are seen through the same filter
   (``_sensitivity``); forward stepwise regression on their cross products at a small
   alpha selects terms (F-ratio ranking, BIC on the path). A polynomial term enters with
   its lower orders as one family (a missing (N1 - c)(Wf - d) is four Legendre terms);
   the best subset of the entered families (branch and bound) keeps whole hierarchies;
   found polynomials are reported as raw-unit monomials (``N2^2``, ``N1*Wf``).
3. Change times of the selected steps and ramps are refined continuously (bounded
   scalar minimization of the residual sum of squares, around the coarse knot).
4. Rounds: the found terms are entered into the filter as the model would have them
   (``_Known``) and re-estimated on what is left; each is tested against its look-alikes
   on that run (``_swap``); the final fit is Gauss-Newton through the filter itself
   (``_exact_fit``: coefficients, change times, their covariance).
5. The gap before and after, per channel, on the validation segment (the last part of
   the recording, not used for fitting), and the whiteness of what is left (Ljung-Box).
"""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import stats
from scipy.optimize import least_squares, minimize_scalar
from scipy.signal import lfilter, lfilter_zi, savgol_filter

from .._errors import HypothesisError, KfbankError
from ..bank import Bank
from ..models._augmented import bspline3
from ..models._discretize import zoh
from ..models._hypotheses import Hypothesis
from ..models._protocol import rk4_predict
from . import _fastfilter
from ._regress import CRITERIA, _partialled, ar_fit, best_subset, entry_penalty, stepwise
from ._colour import ColourFilter, fit_wander
from ._grid import off_grid
from ._sensitivity import RAMP, SIGNAL, SIGSTEP, STEP, VEC, forcing_series, signatures, signatures_split

__all__ = ["Effect", "GapReport", "analyze", "colour_factor", "effect_hypotheses"]

HEALTH = ("fan_eta", "fan_flow", "booster_eta", "booster_flow", "hpc_eta", "hpc_flow", "hpt_eta",
          "hpt_flow", "lpt_eta", "lpt_flow")
# the health candidates' kinds, and the kind report.json gives each (a health step is
# "health", a health ramp "ramp": its equation, health:<scaler>, says it is a health term)
HEALTH_STEP, HEALTH_RAMP = "health", "health_ramp"
HEALTH_REPORT_KIND = {HEALTH_STEP: "health", HEALTH_RAMP: "ramp"}
# every health candidate, as (equation, kind): what the analysis leaves out to see whether a
# single health term found stands for changes in several equations (``_analyze_best``)
HEALTH_KINDS = frozenset((f"health:{h}", k) for h in HEALTH for k in HEALTH_REPORT_KIND)


@dataclass(frozen=True)
class Effect:
    equation: str
    kind: str
    term: str
    label: str
    coefficient: float
    unit: str
    ci95: tuple[float, float]
    f_ratio: float
    t_change: float | None
    expression: str | None = None  # poly: the whole polynomial found in the equation, raw units
    monomials: tuple = ()  # poly: that polynomial as ((((var, power), ...), coefficient), ...)
    look_alike: dict | None = None  # the single candidate that would best take its place
    spline: tuple = ()  # spline: (variable, its five knots in that variable's units)
    output_error: dict | None = None  # the output-error fit's coefficient, interval, change time
    t_change_ci95: tuple | None = None  # the change time's 95 % interval, where the fit through the filter moved it

    def to_dict(self) -> dict:
        d = {"equation": self.equation, "kind": self.kind, "term": self.term, "label": self.label,
             "coefficient": self.coefficient, "unit": self.unit, "ci95": list(self.ci95),
             "f_ratio": self.f_ratio, "t_change": self.t_change}
        if self.expression is not None:
            d["expression"] = self.expression
        if self.monomials:
            d["monomials"] = [{"powers": dict(m), "coefficient": c} for m, c in self.monomials]
        if self.spline:
            d["variable"], d["knots"] = self.spline[0], list(self.spline[1])
        if self.look_alike is not None:
            d["look_alike"] = self.look_alike
        if self.output_error is not None:
            d["output_error"] = self.output_error
        if self.t_change_ci95 is not None:
            d["t_change_ci95"] = list(self.t_change_ci95)
        return d


@dataclass(frozen=True)
class GapReport:
    effects: tuple[Effect, ...]
    gap: dict
    validation: dict
    path: tuple[dict, ...] = field(default_factory=tuple)
    candidates: int = 0
    series: dict = field(default_factory=dict, repr=False)  # arrays for plots; not in to_dict
    disagreement: dict = field(default_factory=dict)
    selection: dict = field(default_factory=dict)  # the criterion and its level

    def to_dict(self) -> dict:
        return {"effects": [e.to_dict() for e in self.effects], "gap": self.gap, "validation": self.validation,
                "disagreement": self.disagreement, "path": list(self.path), "candidates": self.candidates,
                "selection": self.selection}


@dataclass(eq=False)  # candidates are compared by identity
class _Cand:
    equation: str
    kind: str  # step | ramp | poly | spline | scale | lag | input_lag | health | health_ramp
    shape: int  # STEP | RAMP | SIGNAL | SIGSTEP | VEC (its rows of the signals: sig .. sig + n + m - 1)
    fvec: np.ndarray
    hvec: np.ndarray
    tau: float = 0.0
    sig: int = 0
    term: str = ""
    unit: str = ""
    label: str = ""
    poly: tuple = ()  # poly: ((variable, Legendre degree), ...)
    tau_model: float = 0.0  # lag: the model's sensor time constant (s)
    tau_se: float | None = None  # a change time's standard error from the fit through the filter (``_exact_fit``)
    tau_profile: tuple | None = None  # a change time's profile interval (``_refine_tau``)
    coef_profile: tuple | None = None  # the coefficient's profile interval less its value (``_refine_tau``)
    norm: dict = field(default_factory=dict)  # poly: variable -> (centre, half-range, unit)
    spline: tuple = ()  # spline: (variable, its five knots)
    values: dict = field(default_factory=dict, repr=False)  # spline: the variables on the latest filter run


def _compiled_ok(model, u, dt) -> bool:
    """Whether ``_fastfilter`` runs this filter: the reference turbofan's kernels, or a
    model file on it that adds no state (``_fastfilter.loop_model``; any found terms:
    ``_Known``'s kinds are all compiled), and every input read."""
    return _fastfilter.loop_model(model, dt) is not None and bool(np.isfinite(u).all())


class _NominalFilter:
    """The nominal filter of one model at one sample time, kept across the many runs of
    one analysis (``_run_filter``): its bank (each band's linearization and gains, computed
    once), the compiled loop's gain table and each band's matrices for the signatures."""

    def __init__(self, model, dt: float) -> None:
        self.model = model
        self.bank = Bank(model, (Hypothesis("nominal", "nominal"),), dt)
        self._table = None
        self.bands: dict[int, tuple] = {}  # band -> (A, G, H, K, W)

    def table(self):
        """``_fastfilter``'s gain table over the model's operating range (filled on first use)."""
        if self._table is None:
            self._table = _fastfilter.gain_table(self.model, self.bank)
        return self._table

    def band(self, b: int) -> tuple:
        """(A, G, H, K, W) of band b: the transition, the state-noise ZOH and the output map
        as the filter's errors move (the Jacobians of the model's dynamics and output map at
        the band's schedule point, central differences), the gain and the whitening of the
        innovations. The gains are designed on the frozen-schedule linearization (ENGINE.md),
        which leaves out how A(sigma) and the trims move with N1; the nonlinear filter's
        errors do not. A reading of N1 held 8 rpm off for one sample: the frozen matrices
        predicted the next 400 samples' change of the N2 innovations with an error 0.70 to
        0.78 of that change, of T5's 0.99 to 1.08 (the wrong sign); these, 0.05 to 0.06 and
        0.01 to 0.04 (three samples of an independent stand's recording). A step of
        40 rpm/s in d(N1)/dt, the next 22.5 s: errors of 0.62 on N2, 0.74 on T5, 0.41 on Fn
        against 0.06, 0.03 and 0.01."""
        if b not in self.bands:
            bank, model, m, n = self.bank, self.model, self.bank.m, len(self.model.states)
            gains = bank._gains_for(np.array([b]), np.ones(m, bool))
            x0, u0 = model.schedule_point((b + 0.5) * bank.config.band_width)
            x0 = np.asarray(x0, float)
            d = JACOBIAN_STEP * np.maximum(1.0, np.abs(x0))
            # all 2n displaced points in one call: rows c (x0 + d_c e_c) and n + c (x0 - d_c e_c)
            xs = np.tile(x0, (2 * n, 1))
            xs[np.arange(n), np.arange(n)] += d
            xs[n + np.arange(n), np.arange(n)] -= d
            us = np.tile(np.asarray(u0, float), (2 * n, 1))
            p = np.repeat(bank.params[:1], 2 * n, axis=0)
            fx, hx = model.f(xs, us, p), model.h(xs, us, p)
            F = ((fx[:n] - fx[n:]) / (2 * d[:, None])).T
            H = ((hx[:n] - hx[n:]) / (2 * d[:, None])).T
            A, G = zoh(F, np.eye(n), bank.dt)
            self.bands[b] = (A, G, H, gains.K[0], gains.W[0])
        return self.bands[b]


JACOBIAN_STEP = 1e-4  # relative step of ``_NominalFilter.band``'s central differences


FILTER_CACHE = 4  # models whose nominal filters ``_nominal_filter`` keeps (the latest used)
_FILTERS: OrderedDict = OrderedDict()


def _nominal_filter(model, dt: float) -> _NominalFilter:
    """The kept ``_NominalFilter`` of (model, dt), made on first use. Keyed by the model
    object's identity: an entry holds the model, so its id is not reused while kept."""
    key = (id(model), float(dt))
    nf = _FILTERS.pop(key, None)
    if nf is None or nf.model is not model:
        nf = _NominalFilter(model, dt)
    _FILTERS[key] = nf
    while len(_FILTERS) > FILTER_CACHE:
        _FILTERS.popitem(last=False)
    return nf


def _run_filter(model, t, u, y, dt, known=None, *, compiled: bool | None = None):
    """The nominal filter over the recording; ``known`` (``_Known``): effects already
    found, entered as the model would have them (so the next round sees what is left).
    ``compiled`` (default: where ``_compiled_ok``): the loop in ``_fastfilter`` (the same
    bits, a test holds them equal), else sample by sample through ``Bank.step``. The
    filter's gains and matrices are the model's kept ones (``_nominal_filter``)."""
    nf = _nominal_filter(model, dt)
    bank = nf.bank
    N, m = y.shape
    if compiled is None:
        compiled = _compiled_ok(model, u, dt)
    if compiled:
        band, w, xs, valid = _fastfilter.run_filter(model, bank, t, u, y, dt, known, nf.table())
    else:
        st = bank.init(u[0], y[0])
        band, w, xs, valid = _fastfilter.filter_outputs(st, N, m)
        for k in range(1, N):
            kn = None
            if known is not None:
                kn = (known.increment(k, st.x, bank._hold(st, u[k])), known.dy[k])
            st, out = bank.step(st, u[k], y[k], known=kn)
            band[k] = st.band[0]
            xs[k] = st.x[0]
            if out.w.shape[1] == m:
                w[k] = out.w[0]
                valid[k] = True
    bands = sorted(set(band.tolist()))
    index = {b: i for i, b in enumerate(bands)}
    n = len(model.states)
    A = np.empty((len(bands), n, n))
    G = np.empty((len(bands), n, n))
    H = np.empty((len(bands), m, n))
    K = np.empty((len(bands), n, m))
    W = np.empty((len(bands), m, m))
    for b, i in index.items():
        A[i], G[i], H[i], K[i], W[i] = nf.band(b)
    bidx = np.array([index[b] for b in band.tolist()], np.int64)
    return bank, bidx, A, G, H, K, W, w, xs, valid


def _sensor_tau(model, o):
    """The time constant (s) of lagged sensor o: the model's own per sensor where it says
    (a model file may have changed one), else its one sensor_tau."""
    taus = getattr(model, "sensor_taus", None)
    return float(taus[o]) if taus and o in taus else float(model.sensor_tau)


def _nominal_rows(model, N):
    """The nominal parameters, one row per sample (N, n_p)."""
    return np.ascontiguousarray(np.broadcast_to(model.parameters(Hypothesis("nominal", "nominal")),
                                                (N, len(model.param_names))))


def _model_rate(model, xs, u, i):
    return np.asarray(model.f(xs, u, _nominal_rows(model, len(xs))), float)[:, i]


RATE_WINDOW_S = 0.3  # s, the Savitzky-Golay window of the inputs' rates (lag candidates at tau = 0)


def _savgol_rate(v, dt):
    """d/dt of the samples v (N, ...) along axis 0 by a Savitzky-Golay differentiator
    (quadratic over RATE_WINDOW_S), never by raw differences of noisy readings."""
    N = len(v)
    if N <= 5:
        return np.zeros_like(v)
    win = max(5, int(round(RATE_WINDOW_S / dt)) | 1)
    return savgol_filter(v, min(win, N - (1 - N % 2)), 2, deriv=1, delta=dt, axis=0)


def _lag_rate(v, dt, tau):
    """The rate (v - v_lag) / tau of the samples v (N,) read through a first-order lag of
    time constant tau (s), exact for v linear between samples, the lag at rest at the
    first sample: v_lag = v - tau times it, exactly."""
    a = math.exp(-dt / tau)
    c = tau * (1.0 - a) / dt
    b, den = [1.0 - c, c - a], [1.0, -a]
    vl, _ = lfilter(b, den, v, zi=lfilter_zi(b, den) * v[0])
    return (v - vl) / tau


def _output_rate(model, xp, uf, j, dt):
    """The rate of the model's reading j along the filter's predicted states xp (N, n)
    (``_prior``) and the held inputs uf (N, nu) (``_held``): d/dt h(x, u) = h's
    directional derivative along (f(x, u), du/dt), by a central difference; du/dt by
    ``_savgol_rate``."""
    p0 = _nominal_rows(model, len(xp))
    udot = _savgol_rate(uf, dt)
    xdot = np.asarray(model.f(xp, uf, p0), float)
    eps = 1e-3  # s
    hp = model.h(xp + eps * xdot, uf + eps * udot, p0)[:, j]
    hm = model.h(xp - eps * xdot, uf - eps * udot, p0)[:, j]
    return (hp - hm) / (2 * eps)


def _lagged_rate(model, xp, uf, j, dt, tau):
    """The rate of reading j of a sensor with time constant ``tau`` (s) that reads the
    model's output along the filter's predicted states xp: the output passed through the
    lag (``_lag_rate``). With it the reading is y - tau times this rate exactly, linear in
    tau: the lag's coefficient is re-estimated with the rate of the previous estimate
    until it settles. At tau = 0 (or below a fifth of a sample) the rate of the output
    itself (``_output_rate``)."""
    if not tau > 0.2 * dt:
        return _output_rate(model, xp, uf, j, dt)
    yh = np.asarray(model.h(xp, uf, _nominal_rows(model, len(xp))), float)[:, j]
    return _lag_rate(yh, dt, tau)


def _input_lag_rows(model, xp, uf, j, dt, tau):
    """A time constant between input j as measured and as the engine takes it (fuel that
    reaches the burner later than the flowmeter reads it): the engine's input is
    u_j - tau r, r the rate of the lagged input (``_lag_rate``; at tau = 0 du/dt,
    ``_savgol_rate``), exact and linear in tau once r is that of the current estimate.
    Returns (rows (n + m, N), r (N,)): per second of tau, the change of each state's rate
    (f(x, u - r e_j) - f(x, u), over the interval after each sample) and of each reading
    (h likewise), by central differences along the filter's predicted states xp (exact for
    a model linear in its input at a fixed operating point, the reference engine's)."""
    N = len(xp)
    p0 = _nominal_rows(model, N)
    r = _lag_rate(uf[:, j], dt, tau) if tau > 0.2 * dt else _savgol_rate(uf[:, j], dt)
    r_next = r.copy()
    r_next[:-1] = 0.5 * (r[:-1] + r[1:])  # over (t_k, t_k+1], the interval the bank holds the mean over
    eps = 1e-3  # s

    def slope(fn, rr):
        du = np.zeros_like(uf)
        du[:, j] = eps * rr
        return (np.asarray(fn(xp, uf + du, p0), float) - np.asarray(fn(xp, uf - du, p0), float)) / (2 * eps)

    return -np.concatenate([slope(model.f, r_next), slope(model.h, r)], axis=1).T, r


def _prior(model, xs, u, dt):
    """The filter's predictions x(k | k-1) from its estimates xs (N, n): a signal made of
    x(k | k) would carry sample k's own noise through the gain and be correlated with the
    innovation it is regressed on (that cost a Ps3 lag 3 % of its size)."""
    uf = _held(u)
    xp = xs.copy()
    xp[1:] = model.predict(np.ascontiguousarray(xs[:-1]), 0.5 * (uf[:-1] + uf[1:]),
                           _nominal_rows(model, len(xs) - 1), dt)
    return xp


def _held(u):
    """The inputs with a missing reading holding the last one (the first: the mean)."""
    u = np.asarray(u, float)
    ok = np.isfinite(u)
    last = np.maximum.accumulate(np.where(ok, np.arange(len(u))[:, None], 0), axis=0)
    return np.nan_to_num(np.take_along_axis(u, last, axis=0), nan=float(np.nanmean(u)) if ok.any() else 0.0)


def _legendre(v, deg):
    return {1: v, 2: 0.5 * (3 * v * v - 1), 3: 0.5 * (5 * v ** 3 - 3 * v)}[deg]


CHANGE_KNOTS = 6  # at most this many change times from the data beside the grid's (``_change_knots``)
CHANGE_KNOT_ALPHA = 1e-4  # ... each a local maximum of the scan above this pointwise level


def _change_knots(t, w, valid, dt, lo, hi) -> np.ndarray:
    """Times in [lo, hi] where the plain filter's whitened innovations w (unit variance
    under the model) change their mean most: the two-window scan, the difference of the
    means over WINDOW_S before and after each sample, squared over its variance and summed
    over the channels (chi-square with one degree of freedom per channel under the
    model); its largest local maxima above the CHANGE_KNOT_ALPHA level, at least WINDOW_S
    apart, at most CHANGE_KNOTS of them. They join the coarse grid as knots of every timed
    family (``_candidates``): at the grid's knots alone a step of -80 rpm/s in d(N2)/dt at
    54.22 s, on the independent stand, ranked below a B-spline of Wf (the fuel flow rose
    at about the same time, and the grid's steps from 50 and 60 s misfit 4 or 6 s of it),
    and the analysis named an N1 spline, a step from 30.12 s and a linear Wf term; the
    scan's knot was 54.44 s. Not in the GLS run (``_analyze`` with ``wander``): where the
    noise is coloured the scan finds the wander, and the AR then fitted to it (GLS by each
    channel's AR, before the wander was a state) did not whiten it enough for a knot
    chosen on the same data (an independent stand's Ps3 with AR(0.95)
    noise twice its white noise, nothing else: Ps3 scale errors from 133.28 and 120.75 s
    passed the GLS test at the scan's knot 135.06 s, also with the scan prewhitened by
    that AR; at the grid's times alone nothing does)."""
    L = int(round(WINDOW_S / dt))
    N, m = w.shape
    if N < 2 * L + 1 or hi <= lo:
        return np.zeros(0)
    ok = valid & np.all(np.isfinite(w), axis=1)
    c = np.vstack([np.zeros((1, m)), np.cumsum(np.where(ok[:, None], w, 0.0), axis=0)])
    cn = np.concatenate([[0.0], np.cumsum(ok)])
    k = np.arange(L, N - L + 1)
    nb, na = cn[k] - cn[k - L], cn[k + L] - cn[k]
    full = (nb >= L // 2) & (na >= L // 2) & (t[k] >= lo) & (t[k] <= hi)  # k <= N - L: inside t
    nb, na = np.maximum(nb, 1.0)[:, None], np.maximum(na, 1.0)[:, None]
    d = (c[k + L] - c[k]) / na - (c[k] - c[k - L]) / nb
    stat = np.where(full, np.sum(d ** 2 / (1.0 / na + 1.0 / nb), axis=1), 0.0)
    level = stats.chi2.isf(CHANGE_KNOT_ALPHA, m)
    picked: list[int] = []
    for i in np.argsort(-stat, kind="stable"):
        if stat[i] <= level or len(picked) >= CHANGE_KNOTS:
            break
        if all(abs(int(i) - j) > L for j in picked):
            picked.append(int(i))
    return np.sort(t[k[picked]]) if picked else np.zeros(0)


def _candidates(model, bank, t, u, y, xs, grid_s, knots=()):
    """The candidate terms (see the module docstring, 2) and their signal rows; steps,
    ramps, health steps and ramps and timed scale errors at the coarse grid's times and
    at ``knots`` (``_change_knots``), except those within two samples of a grid time."""
    n, m = len(model.states), len(model.outputs)
    states = [c.name for c in model.states]
    outs = [c.name for c in model.outputs]
    units_x = {c.name: c.unit for c in model.states}
    units_y = {c.name: c.unit for c in model.outputs}
    Qd = np.diag(model.process_noise(bank.dt))
    dyn = [i for i in range(n) if Qd[i] > 0]
    taus = np.arange(t[0] + grid_s, t[-1] - grid_s / 2, grid_s)
    extra = [float(k) for k in knots if np.min(np.abs(taus - k), initial=math.inf) > 2.0 * bank.dt]
    taus = np.sort(np.concatenate([taus, extra]))
    cands: list[_Cand] = []
    signals: list[np.ndarray] = []
    zero_n, zero_m = np.zeros(n), np.zeros(m)
    for i in dyn:
        eq = f"d({states[i]})/dt"
        e = np.zeros(n)
        e[i] = 1.0
        for tau in taus:
            cands.append(_Cand(eq, "step", STEP, e, zero_m, tau, unit=f"{units_x[states[i]]}/s"))
            cands.append(_Cand(eq, "ramp", RAMP, e, zero_m, tau, unit=f"{units_x[states[i]]}/s^2"))
    # polynomials of the normalized dynamic states and the inputs (Legendre, degree <= 3)
    vars_ = [(states[i], xs[:, i]) for i in dyn] + [(c.name, u[:, j]) for j, c in enumerate(model.inputs)]
    units_v = {**units_x, **{c.name: c.unit for c in model.inputs}}
    norm = {}
    for name, v in vars_:
        lo, hi = np.percentile(v, [1, 99])
        c, h = 0.5 * (lo + hi), max(0.5 * (hi - lo), 1e-9)
        norm[name] = ((v - c) / h, c, h)
    poly_terms = [()]  # the constant: an offset present from the start
    for a in range(len(vars_)):
        for deg in (1, 2, 3):
            poly_terms.append(((vars_[a][0], deg),))
        for b in range(a + 1, len(vars_)):
            poly_terms.append(((vars_[a][0], 1), (vars_[b][0], 1)))
    for i in dyn:
        eq = f"d({states[i]})/dt"
        e = np.zeros(n)
        e[i] = 1.0
        for pt in poly_terms:
            sig = np.ones(len(t))
            for name, deg in pt:
                sig = sig * _legendre(norm[name][0], deg)
            signals.append(sig)
            term = "*".join(f"P{deg}({name}; {norm[name][1]:.6g}, {norm[name][2]:.6g})" for name, deg in pt) or "1"
            cands.append(_Cand(eq, "poly", SIGNAL, e, zero_m, sig=len(signals) - 1, term=term,
                               unit=f"{units_x[states[i]]}/s", poly=pt,
                               norm={name: (norm[name][1], norm[name][2], units_v[name]) for name, _ in pt}))
    # cubic B-splines of the same variables: SPLINE_SEGMENTS equal knot intervals over the
    # central 98 % of each, one basis function centred on each of its knots (a local
    # nonlinearity: more or less in some range of speed or fuel flow)
    values = dict(vars_)  # shared by the spline candidates, refreshed in place (_refresh_signals)
    for i in dyn:
        eq = f"d({states[i]})/dt"
        e = np.zeros(n)
        e[i] = 1.0
        for name, v in vars_:
            lo, hi = np.percentile(v, [1, 99])
            hk = max(hi - lo, 1e-9) / SPLINE_SEGMENTS
            for j in range(SPLINE_SEGMENTS + 1):
                kn = tuple(float(lo + hk * (j - 2 + q)) for q in range(5))
                signals.append(bspline3(kn)[0](values[name]))
                cands.append(_Cand(eq, "spline", SIGNAL, e, zero_m, sig=len(signals) - 1,
                                   term=f"bspline3({name}; {kn[0]:.6g}, {kn[-1]:.6g})",
                                   unit=f"{units_x[states[i]]}/s", spline=(name, kn), values=values))
    # a spool whose time constants are not the model's (its inertia, a lag the model
    # lacks): its rate is (1 + theta) times the model's, theta times the model's rate
    # along the filter's states added (zero at equilibrium: it shows in transients only),
    # refreshed with the states of each run
    for i in dyn:
        signals.append(_model_rate(model, xs, u, i))
        e = np.zeros(n)
        e[i] = 1.0
        cands.append(_Cand(f"d({states[i]})/dt", "spool_lag", SIGNAL, e, zero_m, sig=len(signals) - 1,
                           term=f"lag({states[i]})", unit="1"))
    xp = uf = None  # the filter's predicted states and the held inputs, for the lag candidates
    yh = None  # the model's readings along them, for the scale candidates
    for j, o in enumerate(outs):
        e = np.zeros(m)
        e[j] = 1.0
        for tau in taus:  # a sensor that jumps, or drifts
            cands.append(_Cand(o, "step", STEP, zero_n, e, tau, unit=units_y[o]))
            cands.append(_Cand(o, "ramp", RAMP, zero_n, e, tau, unit=f"{units_y[o]}/s"))
        # a scale error: the reading is (1 + s) times the model's; the signal is the
        # model's reading along the filter's predictions (not the reading itself: s times
        # it would scale the sensor's noise too, and a step would fit better), refreshed
        # with the states of each run (``_refresh_signals``)
        if xp is None:
            xp, uf = _prior(model, xs, u, bank.dt), _held(u)
        if yh is None:
            yh = _model_readings(model, xp, uf)
        signals.append(yh[:, j].copy())
        cands.append(_Cand(o, "scale", SIGNAL, zero_n, e, sig=len(signals) - 1, term=f"scale({o})", unit="1"))
        for tau in taus:  # a scale that changes during the run (a gain switched, a calibration applied)
            cands.append(_Cand(o, "scale", SIGSTEP, zero_n, e, tau, sig=len(signals) - 1, term=f"scale({o})",
                               unit="1"))
        if f"{o}_sensed" not in states:
            # a sensor the model reads without a lag that has one (a pressure line, a speed
            # pickup's filter): the reading is y - tau r, r the rate of the lagged reading;
            # here at tau = 0 (the reading's own rate), refreshed at the estimate once found
            # (_lagged_rate)
            if xp is None:
                xp, uf = _prior(model, xs, u, bank.dt), _held(u)
            signals.append(-_output_rate(model, xp, uf, j, bank.dt))
            cands.append(_Cand(o, "lag", SIGNAL, zero_n, e, sig=len(signals) - 1, term=f"lag({o})", unit="s",
                               values={"signal": signals[-1]}))
        elif hasattr(model, "sensor_tau"):
            # a lagged sensor whose time constant is tau + dtau: its state equation gains
            # kappa (y_true - x_s), kappa = 1/(tau + dtau) - 1/tau, exactly linear in kappa;
            # y_true - x_s = tau times the model's rate of the sensed state
            i = states.index(f"{o}_sensed")
            ei = np.zeros(n)
            ei[i] = 1.0
            tau_o = _sensor_tau(model, o)
            signals.append(tau_o * _model_rate(model, xs, u, i))
            cands.append(_Cand(o, "lag", SIGNAL, ei, zero_m, sig=len(signals) - 1, term=f"lag({o})", unit="1/s",
                               tau_model=tau_o))
    # a time constant between an input as measured and as the engine takes it (the
    # flowmeter upstream of a fuel system's volume, a missing actuator lag): its direction
    # is the model's slope in that input, which moves with the operating point (VEC);
    # here at tau = 0, refreshed at the estimate once found
    if xp is None:
        xp, uf = _prior(model, xs, u, bank.dt), _held(u)
    for j, c in enumerate(model.inputs):
        rows, r = _input_lag_rows(model, xp, uf, j, bank.dt, 0.0)
        signals.extend(rows)
        cands.append(_Cand(c.name, "input_lag", VEC, zero_n, zero_m, sig=len(signals) - len(rows),
                           term=f"lag({c.name})", unit="s", values={"input": j, "rate": r, "dy": rows[n:].T.copy()}))
    # health directions (models that have them), steps and ramps
    x0, u0 = model.schedule_point(float(np.median(model.operating_point(xs, u))))
    for sc in HEALTH:
        try:
            p1 = model.parameters(Hypothesis(f"health:{sc}", "health", sc, 1.0))[None]
        except HypothesisError:
            continue
        p0 = np.zeros_like(p1)
        fv = (model.f(x0[None], u0[None], p1) - model.f(x0[None], u0[None], p0))[0]
        hv = (model.h(x0[None], u0[None], p1) - model.h(x0[None], u0[None], p0))[0]
        for tau in taus:
            cands.append(_Cand(f"health:{sc}", HEALTH_STEP, STEP, fv, hv, tau, unit="%"))
            cands.append(_Cand(f"health:{sc}", HEALTH_RAMP, RAMP, fv, hv, tau, unit="%/s"))
    sigs = np.array(signals) if signals else np.zeros((1, len(t)))
    for c in cands:
        if c.kind == "scale":
            c.values["signal"] = sigs[c.sig]  # (a view: the latest run's, for _Known)
    return cands, sigs


def _model_readings(model, xp, uf):
    """The model's readings (N, outputs), nominal parameters, along the filter's predicted states xp."""
    return np.asarray(model.h(xp, uf, _nominal_rows(model, len(xp))), float)


def _pack(cands):
    return (np.array([c.fvec for c in cands]), np.array([c.hvec for c in cands]),
            np.array([c.shape for c in cands], np.int64), np.array([c.tau for c in cands], float),
            np.array([c.sig for c in cands], np.int64))


def _unphysical(c: _Cand, coef: float) -> bool:
    """A lag whose time constant would not be positive: the reading (or the engine's
    input, or the spool) would lead the model, which no first-order lag does. Such a
    coefficient fits something else (the regression is linear in it and takes either
    sign), so the analysis does not keep the term; the model file could not hold it
    either (``AugmentedModel``: time constants must be positive)."""
    if c.kind == "input_lag" or (c.kind == "lag" and c.hvec.any()):
        return not coef > 0.0  # tau itself (s)
    if c.kind == "lag":  # kappa (1/s): the time constant 1 / (1/tau + kappa)
        return not 1.0 / c.tau_model + coef > 0.0
    if c.kind == "spool_lag":  # the rate 1 + theta times the model's
        return not 1.0 + coef > 0.0
    return False


def _leading(cs, coefs, fs, free) -> int | None:
    """Of the terms ``free`` to go, the one to drop first because it is a lag that would
    lead (``_unphysical``; the least F-ratio ``fs`` among such), or None."""
    lead = [i for i in free if _unphysical(cs[i], float(coefs[i]))]
    return min(lead, key=lambda i: fs[i]) if lead else None


def _coef_interval(c: _Cand, coef: float, se: float) -> tuple[float, float]:
    """The coefficient's 95 % interval: coef +- 1.96 se, and for a term with a change time
    the hull of that with its profile interval over the change time (``c.coef_profile``,
    about coef). A ramp's slope trades against its start: an N2 ramp of 1.85 rpm/s^2 from
    81.74 s (independent stand) was fitted from 79.92 s, 77.65 .. 82.15, its slope 1.768
    (1.704 .. 1.832) from the curvature alone, 1.701 .. 1.838 with the profile (the truth
    still outside: refitted at any start in that interval, 81.74 s among them, the slope
    stays short of it)."""
    lo, hi = coef - 1.96 * se, coef + 1.96 * se
    if c.shape in TIMED and c.coef_profile is not None:
        lo, hi = min(lo, coef + min(c.coef_profile)), max(hi, coef + max(c.coef_profile))
    return lo, hi


def _describe(c: _Cand, coef: float, se: float, f: float) -> Effect:
    ci = _coef_interval(c, coef, se)
    if c.kind in ("step", "ramp"):
        term = f"{c.kind}(t-{c.tau:.2f})"
        if c.equation.startswith("d("):
            what = "a step" if c.kind == "step" else "a ramp"
            label = f"{what} of {coef:.4g} {c.unit} in {c.equation} from {c.tau:.2f} s"
        elif c.kind == "step":
            label = f"{c.equation} sensor reads {coef:+.4g} {c.unit} off from {c.tau:.2f} s"
        else:
            label = f"{c.equation} sensor drifting at {coef:+.4g} {c.unit} from {c.tau:.2f} s"
        return Effect(c.equation, c.kind, term, label, coef, c.unit, ci, f, round(c.tau, 3),
                      t_change_ci95=_tau_interval(c))
    if c.kind in HEALTH_REPORT_KIND:
        sc = c.equation.split(":", 1)[1]
        kind = HEALTH_REPORT_KIND[c.kind]
        term = f"{'step' if c.kind == HEALTH_STEP else 'ramp'}(t-{c.tau:.2f})*health({sc})"
        label = (f"{sc.replace('_', ' ')} changed by {coef:.3g} % at {c.tau:.2f} s" if c.kind == HEALTH_STEP
                 else f"{sc.replace('_', ' ')} degrading at {coef:.3g} %/s from {c.tau:.2f} s")
        return Effect(c.equation, kind, term, label, coef, c.unit, ci, f, round(c.tau, 3),
                      t_change_ci95=_tau_interval(c))
    if c.kind == "input_lag":  # tau itself (s), between the input as measured and as the engine takes it
        return Effect(c.equation, "lag", c.term, f"the engine takes {c.equation} lagged by a time constant of "
                      f"{coef:.3g} s behind its reading (a time constant the model's spool equations lack)",
                      coef, "s", ci, f, None)
    if c.kind == "lag" and c.hvec.any():  # tau itself (s): the model has no lag on this sensor
        return Effect(c.equation, "lag", c.term, f"{c.equation} sensor lags its reading with a time constant of "
                      f"{coef:.3g} s (the model has none)", coef, "s", ci, f, None)
    if c.kind == "spool_lag":  # theta (the rate is 1 + theta times the model's) -> its time constants' factor - 1
        spool = c.equation[2:-4]
        kap = [1.0 / (1.0 + v) - 1.0 if 1.0 + v > 0 else math.inf for v in (coef, *ci)]
        lo, hi = sorted(kap[1:])
        return Effect(c.equation, "lag", c.term, f"the {spool} spool's time constants {100 * kap[0]:+.3g} % off the "
                      f"model's (its inertia, or a lag its equation lacks)", kap[0], "1", (lo, hi), f, None)
    if c.kind == "lag":  # kappa (1/s) -> the change of the time constant (s), monotone
        tau = c.tau_model
        dtau = [1.0 / (1.0 / tau + k) - tau if 1.0 / tau + k > 0 else math.inf for k in (coef, *ci)]
        lo, hi = sorted(dtau[1:])
        return Effect(c.equation, "lag", c.term, f"{c.equation} sensor time constant {tau + dtau[0]:.3g} s, "
                      f"not the model's {tau:g} s", dtau[0], "s", (lo, hi), f, None)
    if c.kind == "scale":  # s: the reading is (1 + s) times the model's
        if c.shape == SIGSTEP:
            return Effect(c.equation, "scale", f"step(t-{c.tau:.2f})*{c.term}",
                          f"{c.equation} sensor reads {100 * coef:.3g} % off scale from {c.tau:.2f} s",
                          coef, c.unit, ci, f, round(c.tau, 3), t_change_ci95=_tau_interval(c))
        return Effect(c.equation, "scale", c.term, f"{c.equation} sensor reads {100 * coef:.3g} % off scale",
                      coef, c.unit, ci, f, None)
    if c.kind == "spline":
        name, kn = c.spline
        return Effect(c.equation, "spline", f"bspline3({name}; {kn[0]:.6g}, {kn[-1]:.6g})",
                      f"{c.equation} off by up to {2 * coef / 3:.4g} {c.unit} for {name} between {kn[0]:.6g} and "
                      f"{kn[-1]:.6g} (most at {kn[2]:.6g})", coef, c.unit, ci, f, None,
                      spline=(name, tuple(round(k, 6) for k in kn)))
    return Effect(c.equation, "poly", c.term, f"missing polynomial term {c.term} in {c.equation}", coef, c.unit,
                  ci, f, None)


SPLINE_SEGMENTS = 6  # knot intervals of the B-spline candidates over each variable's range
KNOT_OFFSETS = np.array([-1.0, -0.5, 0.0, 0.5, 1.0])  # a spline's five knots: centre + half-width times these
STARTUP_S = 6.0  # s, the filter's start-up transient, not fitted (see analyze)
MAX_POLY_POOL = 30  # exhaustive search of one equation's polynomial family up to this size
POLISH_TOL = 0.05  # stop correcting the coefficients when each moves less than this many standard errors


def _poly_families(cands, n_known) -> tuple[tuple[int, ...], ...]:
    """Each polynomial candidate with its lower orders in the same variables (its
    hierarchical family), as one stepwise move: a missing (N1 - c)(Wf - d) is the
    Legendre terms P1 P1, P1(N1), P1(Wf) and 1 together, and entered one at a time it
    loses to a single look-alike."""
    index = {}
    for i, c in enumerate(cands):
        if i >= n_known and c.kind == "poly":
            index[(c.equation, tuple(sorted(c.poly)))] = i
    fams = []
    for (eq, pt), i in index.items():
        if sum(d for _, d in pt) < 2:
            continue
        degs = dict(pt)
        fam = [j for (eq2, pt2), j in index.items()
               if eq2 == eq and all(v in degs and d <= degs[v] for v, d in pt2)]
        fams.append(tuple(sorted(fam)))
    return tuple(fams)


# A spool's acceleration is first a function of its own speed: where the data hardly tell
# a polynomial in the equation's own state from the same polynomial in another state (on an
# operating line N1 and N2 move together: an independent stand's N1*Wf in d(N1)/dt was named
# N2*Wf, which fitted better by 2.2 in chi-square), the own state's is named. Prior odds of
# 20 to 1, in chi-square units (twice the log-likelihood ratio): the cross-state family must
# fit better by more than this to be named.
OWN_STATE_PRIOR = 2.0 * math.log(20.0)


def _state_of(equation: str) -> str | None:
    """X for a state equation "d(X)/dt", else None."""
    return equation[2:-4] if equation.startswith("d(") and equation.endswith(")/dt") else None


def _poly_prior(cands, states) -> float:
    """OWN_STATE_PRIOR for each state equation whose polynomial terms among ``cands`` use
    another state (of ``states``) and not the equation's own."""
    used: dict[str, set] = {}
    for c in cands:
        if c.kind == "poly" and _state_of(c.equation) is not None:
            used.setdefault(c.equation, set()).update(v for v, _ in c.poly)
    return OWN_STATE_PRIOR * sum(1 for eq, vs in used.items()
                                 if _state_of(eq) not in vs and vs & (set(states) - {_state_of(eq)}))


GAP_SETTLE = 3  # after a run of L samples without outputs, min(GAP_SETTLE L, the start-up's) are not fitted


def _settled(valid, k_start) -> np.ndarray:
    """``valid`` less the filter's settling after each run of samples without outputs (a
    dropout, a gap in the recording filled by ``on_grid``): after a run of L of them, the
    next min(GAP_SETTLE L, k_start) samples, the start-up's at most. Across a gap the filter
    predicts open loop, and its first updates after it pull the states back: a transient in
    the innovations that a sensor lag's signature, a derivative of those states, fitted (two
    spurious lags on an independent stand's 2 s gap in a fuel slam: scratch, session 41)."""
    out = valid.copy()
    bad = np.flatnonzero(~valid)
    if bad.size == 0:
        return out
    cuts = np.flatnonzero(np.diff(bad) > 1)
    for a, b in zip(np.concatenate([[0], cuts + 1]), np.concatenate([cuts, [bad.size - 1]])):
        end = bad[b] + 1
        out[end:end + min(GAP_SETTLE * (bad[b] - bad[a] + 1), k_start)] = False
    return out


def _segments(valid, k_fit, k_start=0):
    """(fit, validation) sample masks: the valid samples from ``k_start`` to ``k_fit``,
    and from ``k_fit`` on, each less the filter's settling after a dropout (``_settled``)."""
    valid = _settled(valid, k_start)
    fit, val = valid.copy(), valid.copy()
    fit[k_fit:] = False
    fit[:k_start] = False
    val[:k_fit] = False
    return fit, val


def _refresh_signals(model, library, sigs, xs, u, dt, known=()) -> None:
    """Polynomial, spline and lag signals evaluated on the states of the latest filter run (the
    terms found so far entered): the plain filter's states are biased by the very effect
    sought, and a polynomial of them mis-states it. Same normalization as before."""
    values = {c.name: xs[:, i] for i, c in enumerate(model.states)}
    values.update({c.name: u[:, j] for j, c in enumerate(model.inputs)})
    states = [c.name for c in model.states]
    n = len(states)
    xp = uf = yh = None
    found = {id(kc): th for kc, th in known}
    for c in library:
        tau = found.get(id(c), 0.0)
        if xp is None and (c.kind in ("input_lag", "scale") or (c.kind == "lag" and c.hvec.any())):
            xp, uf = _prior(model, xs, u, dt), _held(u)  # once per refresh
        if c.kind == "input_lag":  # at its estimate
            rows, r = _input_lag_rows(model, xp, uf, c.values["input"], dt, tau)
            sigs[c.sig:c.sig + len(rows)] = rows
            c.values.update(rate=r, dy=rows[n:].T.copy())
        elif c.kind == "lag" and c.hvec.any():  # a lag of a sensor the model has without one, at its estimate
            sigs[c.sig] = -_lagged_rate(model, xp, uf, int(np.flatnonzero(c.hvec)[0]), dt, tau)
            c.values["signal"] = sigs[c.sig].copy()
        elif c.kind == "lag":
            sigs[c.sig] = c.tau_model * _model_rate(model, xs, u, states.index(f"{c.equation}_sensed"))
        elif c.kind == "spool_lag":
            sigs[c.sig] = _model_rate(model, xs, u, int(np.flatnonzero(c.fvec)[0]))
        elif c.kind == "scale" and c.shape == SIGNAL:  # (its timed ones share the row)
            if yh is None:
                yh = _model_readings(model, xp, uf)
            sigs[c.sig] = yh[:, int(np.flatnonzero(c.hvec)[0])]
        if c.kind == "poly":
            sig = np.ones(len(u))
            for name, deg in c.poly:
                centre, half, _ = c.norm[name]
                sig = sig * _legendre((values[name] - centre) / half, deg)
            sigs[c.sig] = sig
        if c.kind == "spline":
            c.values.update(values)
            sigs[c.sig] = bspline3(c.spline[1])[0](values[c.spline[0]])


def _contains(a: _Cand, b: _Cand) -> bool:
    """Polynomial candidate a contains b (b is one of its lower orders: the same equation,
    b's variables among a's, no degree higher), a is not b."""
    if a is b or a.kind != "poly" or b.kind != "poly" or a.equation != b.equation:
        return False
    da = dict(a.poly)
    return all(v in da and d <= da[v] for v, d in b.poly) and sum(d for _, d in b.poly) < sum(da.values())


def _required_by(cands) -> dict[int, frozenset]:
    """Each polynomial candidate -> the candidates that contain it (the hierarchy a
    polynomial keeps: its lower orders stay while it is in)."""
    polys = [i for i, c in enumerate(cands) if c.kind == "poly"]
    out = {}
    for i in polys:
        sup = frozenset(j for j in polys if _contains(cands[j], cands[i]))
        if sup:
            out[i] = sup
    return out


def _exhaustive_poly(cands, selected, n_known, XtX, Xtw, wtw, n_obs, penalty):
    """Where stepwise entered polynomial terms in an equation (whole families at a time),
    the best subset of them (branch and bound, penalty the F test's critical value), the
    other selected terms kept, among the subsets that keep a polynomial's lower orders
    with it (a hierarchical polynomial: its fit does not depend on where the variables are
    centred, as a polynomial without its lower orders does: an N2 * Wf interaction fitted
    without its N2 term, which an operating line makes look redundant, came out 6 % off,
    its interval six times too narrow). Drops whole families the data do not need.
    Only among the entered terms: over the equation's whole polynomial library the
    linearized signatures let a look-alike (P2(N1), N1 N2 for N2^2 on an operating line)
    fit a few nats better than the true family, which stepwise by families does not pick."""
    sel = list(selected)
    eqs = sorted({cands[i].equation for i in sel if i >= n_known and cands[i].kind == "poly"})
    for eq in eqs:
        pool = [i for i in sel if i >= n_known and cands[i].kind == "poly" and cands[i].equation == eq]
        if len(pool) > MAX_POLY_POOL:
            continue
        forced = [i for i in sel if i not in pool]

        def hierarchical(sub, pool=pool):
            chosen = set(sub)
            return all(j in chosen for i in sub for j in pool if _contains(cands[i], cands[j]))

        best, _, _ = best_subset(XtX, Xtw, wtw, n_obs, pool, forced=forced, penalty=penalty,
                                 admissible=hierarchical)
        sel = forced + list(best)
    return tuple(sel)


def _raw_polynomial(c: _Cand) -> dict[tuple, float]:
    """A Legendre candidate as a polynomial in the raw variables: {((var, power), ...): coef}."""
    out = {(): 1.0}
    for name, deg in c.poly:
        centre, half, _ = c.norm[name]
        pv = np.polynomial.Legendre.basis(deg).convert(kind=np.polynomial.Polynomial)
        px = pv(np.polynomial.Polynomial([-centre / half, 1.0 / half])).coef  # in x = the raw value
        nxt: dict[tuple, float] = {}
        for mono, a in out.items():
            for pw, b in enumerate(px):
                key = tuple(sorted(mono + (((name, pw),) if pw else ())))
                nxt[key] = nxt.get(key, 0.0) + a * b
        out = nxt
    return out


def _mono_name(mono) -> str:
    return "*".join(v if k == 1 else f"{v}^{k}" for v, k in mono) or "1"


def _poly_effects(cs, coefs, cov) -> list[Effect]:
    """The polynomial terms found in one equation, as monomials of the raw variables (the
    model's channel names, in their own units): one effect per highest-order monomial (one
    no other present monomial contains), its coefficient and interval transformed exactly
    (the raw coefficients are linear in the fitted ones); ``expression`` holds the whole
    polynomial, lower orders included."""
    raws = [_raw_polynomial(c) for c in cs]
    monos = sorted({m for r in raws for m in r}, key=lambda m: (-sum(k for _, k in m), m))
    J = np.array([[r.get(m, 0.0) for r in raws] for m in monos])  # (monomials, terms)
    val = J @ coefs
    cov_raw = J @ cov @ J.T
    units = {v: un for c in cs for v, (_, _, un) in c.norm.items()}
    eq, eq_unit = cs[0].equation, cs[0].unit

    def contains(a, b):  # monomial a contains b (b divides a), a != b
        da, db = dict(a), dict(b)
        return a != b and all(da.get(v, 0) >= k for v, k in db.items())

    expr = " + ".join(f"{val[i]:.6g}*{_mono_name(m)}" if m else f"{val[i]:.6g}" for i, m in enumerate(monos))
    whole = tuple((m, float(val[i])) for i, m in enumerate(monos))
    out = []
    for i, m in enumerate(monos):
        if any(contains(o, m) for o in monos):
            continue
        se = math.sqrt(max(cov_raw[i, i], 0.0))
        per = "*".join(units[v] if k == 1 else f"{units[v]}^{k}" for v, k in m)
        unit = f"{eq_unit}/({per})" if per else eq_unit
        name = _mono_name(m)
        out.append(Effect(eq, "poly", name, f"missing term {name} in {eq} (with its lower orders: {expr})",
                          float(val[i]), unit, (float(val[i] - 1.96 * se), float(val[i] + 1.96 * se)),
                          float(val[i] ** 2 / max(se * se, 1e-300)), None, expr, whole))
    return out


def effect_hypotheses(model, effects) -> tuple[Hypothesis, ...]:
    """The found changes that are bank hypotheses: a step in a state equation (a
    ``state_offset``), in an output equation (a ``sensor_bias``) or along a health
    direction (``health``), at the size found. Ramps, scale errors and polynomial terms
    are not changes a constant hypothesis can hold; they stay terms of the model file.
    Each returned hypothesis is checked against ``model`` (it must have parameters)."""
    outs = {c.name for c in model.outputs}
    found = []
    for e in effects:
        if e.kind == "step" and e.equation.startswith("d(") and e.equation.endswith(")/dt"):
            kind, target = "state_offset", e.equation[2:-4]
        elif e.kind == "step" and e.equation in outs:
            kind, target = "sensor_bias", e.equation
        elif e.kind == "health":
            kind, target = "health", e.equation.split(":", 1)[1]
        else:
            continue
        unit = e.unit.replace(" ", "")
        h = Hypothesis(f"{kind}:{target}:{e.coefficient:+.4g}{unit}", kind, target, float(e.coefficient), e.unit)
        try:
            model.parameters(h)
        except HypothesisError:
            continue
        found.append(h)
    return tuple(found)


WINDOW_S = 5.0  # disagreement windows in time
BIN_PCT = 5.0  # and operating-point bins, in the model's operating-point unit
DISAGREE_ALPHA = 0.01  # family-wise significance of the windows and bins flagged, per channel


def _flag(w, groups, alpha):
    """Groups (lists of sample indices) where the whitened innovations w (unit variance
    under the model) are too large: sum w^2 against chi-square(n), Bonferroni over the
    groups. Returns [(group index, rms ratio)]."""
    out = []
    for g, idx in enumerate(groups):
        if len(idx) < 10:
            continue
        q = float(np.sum(w[idx] ** 2))
        if stats.chi2.logsf(q, len(idx)) < math.log(alpha / max(len(groups), 1)):
            out.append((g, math.sqrt(q / len(idx))))
    return out


def _disagreement(model, t, u, xs, w, valid) -> dict:
    """Where the model disagrees with the data, per channel: time windows of WINDOW_S and
    operating-point bins of BIN_PCT in which the whitened innovations of the plain
    filter exceed the noise (chi-square test, family-wise level DISAGREE_ALPHA per channel
    and kind), adjacent windows merged; each with the innovation rms over its expected 1."""
    outs = [o.name for o in model.outputs]
    k = np.flatnonzero(valid)
    if k.size == 0:
        return {"alpha": DISAGREE_ALPHA, "channels": {}}
    wins = np.floor((t[k] - t[0]) / WINDOW_S).astype(int)
    tg = [k[wins == i] for i in range(int(wins.max()) + 1)]
    sig = np.asarray(model.operating_point(xs, u), float)[k] if hasattr(model, "operating_point") else None
    bins = None
    if sig is not None:
        b = np.floor(sig / BIN_PCT).astype(int)
        b0 = int(b.min())
        bins = [k[b == i] for i in range(b0, int(b.max()) + 1)]
    channels = {}
    for j, o in enumerate(outs):
        ent = {}
        merged = []
        for g, r in _flag(w[:, j], tg, DISAGREE_ALPHA):
            t0, t1 = float(t[tg[g][0]]), float(t[tg[g][-1]])
            if merged and g == merged[-1]["_g"] + 1:
                merged[-1].update(t_end=t1, _g=g, rms_ratio=max(merged[-1]["rms_ratio"], r))
            else:
                merged.append({"t_start": t0, "t_end": t1, "rms_ratio": r, "_g": g})
        if merged:
            ent["windows"] = [{k2: round(v, 3) for k2, v in m.items() if k2 != "_g"} for m in merged]
        if bins is not None:
            fl = _flag(w[:, j], bins, DISAGREE_ALPHA)
            if fl:
                ent["operating_points"] = [{"lo": (b0 + g) * BIN_PCT, "hi": (b0 + g + 1) * BIN_PCT,
                                            "rms_ratio": round(r, 3)} for g, r in fl]
        if ent:
            channels[o] = ent
    return {"alpha": DISAGREE_ALPHA, "window_s": WINDOW_S, "bin_width": BIN_PCT, "channels": channels}


LATE_MIN_S = WINDOW_S  # s: a late effect's fit sees at least one disagreement window of it, and one is left to validate on


def _fit_end(t, disagreement, k_fit):
    """The end of the fit segment (a sample index) and the time that moved it, or None.
    The fit segment is the first ``fit_fraction`` of the recording; but a channel whose
    disagreement starts after that and lasts to the end (an effect switched on late: a
    spool step at 161.7 s of 200 s was not seen by the fit at all) moves it on to halfway
    between the earliest such start and the end, where that leaves the fit at least
    LATE_MIN_S (one disagreement window) of it and as much for validation: an effect
    switched on 14 s before the end of a 200 s recording was not fitted while the last
    10 % were kept for validation; one switched on in the last 10 s is only reported (an
    N2 step fitted on the 3 s it had was taken for a ramp that widened the gap). Neither
    a channel that disagrees in the fit segment already (a lag shows at every transient)
    nor a late window that ends before the end (noise, or a transient: a 5 s window of P25
    at 1.14 times its noise moved the fit of an N1*Wf recording) moves it; the start of
    the earliest late one is returned either way."""
    t_fit = t[min(k_fit, len(t) - 1)]
    late = [ch["windows"][0]["t_start"] for ch in disagreement.get("channels", {}).values()
            if ch.get("windows") and ch["windows"][0]["t_start"] >= t_fit
            and ch["windows"][-1]["t_end"] >= t[-1] - WINDOW_S]
    if not late:
        return k_fit, None
    t_new = min(late)
    if float(t[-1]) - t_new < 2.0 * LATE_MIN_S:
        return k_fit, float(t_new)
    k_new = int(np.searchsorted(t, 0.5 * (t_new + float(t[-1]))))
    return max(k_fit, k_new), float(t_new)


def _simulate(model, t, u, y, dt, known=None, *, compiled: bool | None = None):
    """Output error: the model run open loop with the measured inputs (held as the bank
    holds them: the mean of the two ends of each interval) from its initial state at the
    first sample; ``known`` (``_Known``) adds found terms. Returns the outputs (N, m).
    ``compiled`` (default: where ``_compiled_ok``): ``_fastfilter``'s loop, the same bits
    (a test holds them equal)."""
    if compiled is None:
        compiled = _compiled_ok(model, u, dt)
    if compiled:
        return _fastfilter.simulate_outputs(model, u, y, dt, known)
    p0 = model.parameters(Hypothesis("nominal", "nominal"))[None]
    x = np.asarray(model.initial_state(u[0], y[0]), float)[None]
    out = np.empty_like(y)
    for k in range(len(t)):
        if k:
            uh = (0.5 * (u[k - 1] + u[k]))[None]
            if known is not None and known.active[k]:  # the model's step with the terms in it
                x = known.forced_step(k, x, uh)
            else:
                x = model.predict(x, uh, p0, dt)
        out[k] = model.h(x, u[k][None], p0)[0] + (0.0 if known is None else known.dy[k])
    return out


def _ljung_box(x, lags=20):
    x = x - x.mean()
    n = len(x)
    d = float(x @ x)
    if d <= 0:
        return 1.0
    q = sum((float(x[:-k] @ x[k:]) / d) ** 2 / (n - k) for k in range(1, lags + 1)) * n * (n + 2)
    return float(stats.chi2.sf(q, lags))


class _Known:
    """Found terms with their coefficients, entered into the filter (and the open-loop
    simulation) as the model would have them: a state term is an added state rate,
    integrated with the model's dynamics over each interval (one RK4 step of f + g minus
    one of f, added to the model's prediction), a polynomial or lag term evaluated at the
    state inside the step; an output term is an offset. Entering them through a
    linearization instead (the ZOH of the band's frozen-schedule Jacobian, the signals of
    the previous run) left a residue the size of a few percent of a large effect, which
    the next round read as a smaller or larger coefficient."""

    def __init__(self, model, terms, t, dt, y):
        N, n, m = len(t), len(model.states), len(model.outputs)
        self.model, self.dt = model, dt
        self.p0 = np.ascontiguousarray(model.parameters(Hypothesis("nominal", "nominal"))[None])
        self.g_time = np.zeros((N, n))  # row k: the added rate over the interval before sample k
        self.dy = np.zeros((N, m))
        self.state_terms = []  # (theta * fvec, kind, spec)
        self.input_shift = []  # (input index, (N,) what the engine takes less than the reading, per interval)
        self.states = [c.name for c in model.states]
        self.inputs = [c.name for c in model.inputs]
        for c, theta in terms:
            if c.shape in (STEP, RAMP):
                a, cc = forcing_series(c.shape, c.tau, t, dt, np.zeros(N))
                self.g_time[1:] += theta * c.fvec[None, :] * a[:-1, None]
                self.dy += theta * c.hvec[None, :] * cc[:, None]
            elif c.kind == "scale":  # the model's reading (of the latest run) scaled, from its change time on
                on = (t >= c.tau) if c.shape == SIGSTEP else 1.0
                self.dy += theta * c.hvec[None, :] * (c.values["signal"] * on)[:, None]
            elif c.kind == "poly":  # (coefficient vector, [(is_state, index, centre, half, degree)])
                spec = [(name in self.states, self.states.index(name) if name in self.states
                         else self.inputs.index(name), *c.norm[name][:2], deg) for name, deg in c.poly]
                self.state_terms.append((theta * c.fvec, "poly", spec))
            elif c.kind == "spline":
                name, kn = c.spline
                where = (name in self.states, self.states.index(name) if name in self.states
                         else self.inputs.index(name), tuple(map(float, kn)))
                self.state_terms.append((theta * c.fvec, "spline", where))
            elif c.kind == "lag" and c.hvec.any():  # minus the rate of the reading, from the latest filter run
                self.dy += theta * c.hvec[None, :] * c.values["signal"][:, None]
            elif c.kind == "input_lag":  # the engine takes u_j - theta r (r from the latest filter run)
                r = c.values["rate"]
                r_int = np.zeros(N)  # over the interval before sample k, held as the bank holds u: the mean
                r_int[1:] = 0.5 * (r[:-1] + r[1:])
                self.input_shift.append((c.values["input"], theta * r_int))
                self.dy += theta * c.values["dy"]
            elif c.kind == "lag":
                self.state_terms.append((theta * c.fvec, "lag", (self.states.index(f"{c.equation}_sensed"),
                                                                 c.tau_model)))
            elif c.kind == "spool_lag":  # theta times the model's own rate of the spool
                self.state_terms.append((theta * c.fvec, "rate", int(np.flatnonzero(c.fvec)[0])))
            else:  # pragma: no cover - every candidate kind is one of the above
                raise ValueError(f"cannot enter a {c.kind} term")
        self.active = self.g_time.any(axis=1) | bool(self.state_terms) | bool(self.input_shift)

    def _rate(self, k, x, u, fx):
        g = self.g_time[k].copy()
        for coef, kind, spec in self.state_terms:
            if kind == "lag":  # y_true - x_s = tau times the model's rate of the sensed state
                sig = spec[1] * fx[0, spec[0]]
            elif kind == "rate":
                sig = fx[0, spec]
            elif kind == "spline":
                is_state, j, kn = spec
                sig = float(bspline3(kn)[0]((x if is_state else u)[0, j]))
            else:
                sig = 1.0
                for is_state, j, centre, half, deg in spec:
                    sig *= _legendre(((x if is_state else u)[0, j] - centre) / half, deg)
            g += coef * sig
        return g

    def increment(self, k, x, uh):
        """The terms' change of the state over the interval before sample k, from x (1, n)
        with the input uh (1, nu) held."""
        if not self.active[k]:
            return 0.0
        # one RK4 step over the interval each
        return (self.forced_step(k, x, uh) - rk4_predict(self.model.f, x, uh, self.p0, self.dt, self.dt))[0]

    def forced_step(self, k, x, uh):
        """One RK4 step of the model with the terms over the interval before sample k."""
        f = self.model.f
        if self.input_shift:
            uh = np.array(uh, float)
            for j, d in self.input_shift:
                uh[:, j] -= d[k]

        def forced(xx, uu, p):
            r = f(xx, uu, p)
            return r + self._rate(k, xx, uu, r)

        return rk4_predict(forced, x, uh, self.p0, self.dt, self.dt)


HOLDOUT_BLOCK_S = 5.0  # criterion "pse-holdout": every HOLDOUT_EVERY-th block of the fit segment is
HOLDOUT_EVERY = 4  # held out of the selection's fits and scores them


def _holdout_mask(t, dt):
    return (np.floor((t - t[0]) / HOLDOUT_BLOCK_S + 1e-9).astype(int) % HOLDOUT_EVERY) == HOLDOUT_EVERY - 1


def analyze(model, t, u, y, *, dt, grid_s: float = 10.0, alpha: float = 1e-6, criterion: str = "f",
            fit_fraction: float = 0.7, max_terms: int = 6, rounds: int = 3, max_swaps: int = 3, max_polish: int = 6,
            startup_s: float = STARTUP_S) -> GapReport:
    """Find the terms the model is missing (see ``_analyze`` and the module docstring).

    Several found terms can together mimic one (an LPT efficiency step with steps in T5
    and Fn fitted an independent stand's d(N1)/dt step as well as that step alone: sums
    of squares 71271.5 and 71274.8), and the exchanges, judged on linearized fits, do not
    see it when the effect is large. So when more than one term is found, the analysis
    runs again without the largest term's kind in its equation (the largest of a group of
    changes at about the same time where there is one, ``_suspects``: beside a sensor's
    scale error the mimics are not the largest term), and the result with the
    smaller sum of squares plus the criterion's F per term (both fitted exactly through
    the filter) is reported. The mirror case, one term mimicking several: a health
    direction moves every equation at once, and an independent stand's d(N1)/dt step of
    40 rpm/s at 83.5 s with a d(N2)/dt step of -50 rpm/s at 84.5 s was fitted by an LPT
    flow step of -0.34 % alone (sum of squares plus F per term 71666.6, against 71650.2 for
    the two steps), so where a health term is found the analysis also runs without any
    health term (``HEALTH_KINDS``) and the better of the two is kept. Where a channel's
    innovations stay coloured once the first found terms are entered and corrected (a
    sensor whose noise wanders: ``_material_colour``), the wander is fitted as a state of a
    second filter on the innovations (``_fit_colour``, ``_colour``), all of it runs again by
    GLS through that filter (and once more where the wander, fitted again on what the
    found terms leave, has moved: ``_wander_moved``), and ``selection["coloured_noise"]``
    gives each wandering sensor's wander (its sd in the sensor's units, its time
    constant). Where a
    change is found less than ``NEAR_END_S`` before the end of the fit segment and the
    found terms widen the gap on the validation segment (a channel's innovation rms
    ``WIDENED`` times the plain filter's: ``validation["widened"]``), the fit saw too
    little of the change to tell its shape, and all of it runs again with the fit segment on to halfway between that change
    and the end (``_near_fit_end``; ``validation["refit_for"]`` names the change and what
    the first analysis found)."""
    if off_grid(t, dt):
        raise KfbankError(f"t: the samples are not every dt = {dt:g} s (a gap or an interval off dt by half of "
                          "it or more); kfbank.msd.on_grid puts them on the grid")
    kw = dict(dt=dt, grid_s=grid_s, alpha=alpha, criterion=criterion, fit_fraction=fit_fraction,
              max_terms=max_terms, rounds=rounds, max_swaps=max_swaps, max_polish=max_polish, startup_s=startup_s)
    rep = _analyze_white_or_gls(model, t, u, y, kw)
    near = _near_fit_end(rep, float(np.asarray(t, float)[-1]))
    if near is None or not rep.validation.get("widened"):
        return rep
    # a change found near the fit segment's end, and the terms found widen the gap on the
    # validation segment: its shape rests on the few seconds of it the fit saw; again,
    # with the fit on to halfway between it and the end
    e, t_until = near
    again = _analyze_white_or_gls(model, t, u, y, {**kw, "fit_until": t_until})
    moved = {"term": e.term, "equation": e.equation, "t_change": e.t_change,
             "fit_s": round(rep.validation["t_start"] - e.t_change, 3),
             "first_found": [f"{x.equation}: {x.term}" for x in rep.effects], "widened": rep.validation["widened"]}
    return replace(again, validation={**again.validation, "refit_for": moved})


NEAR_END_S = 20.0  # s: a change found with less of the fit segment after it ... (analyze)
WIDENED = 1.1  # ... and the found terms' innovation rms over the plain filter's on a validation channel above this
REFIT_MIN_S = 10.0  # s: ... where the fit and the validation then have at least this much of it each


def _near_fit_end(rep, t_end: float):
    """The found change with the least of the fit segment after it where that is under
    ``NEAR_END_S``, and the time the fit segment then reaches: halfway between that change
    and the end of the recording, where that is further and leaves the fit and the
    validation at least ``REFIT_MIN_S`` of it each; else None. Its shape may not be
    settled there (``analyze`` fits again where the found terms also widen the gap on the
    validation segment): an N1 step of 30 rpm/s at 134.6 s at idle, 5.4 s before the fit
    segment's end at 140 s, was named a ramp from 131.8 s that widened the N1 innovation
    rms on the validation segment from 3.7 to 14.6 rpm."""
    t_fit = rep.validation.get("t_start")
    if t_fit is None:
        return None
    near = [e for e in rep.effects if e.t_change is not None and t_fit - NEAR_END_S < e.t_change < t_fit]
    if not near:
        return None
    e = min(near, key=lambda x: t_fit - x.t_change)
    t_until = 0.5 * (e.t_change + t_end)
    if t_until <= t_fit or t_until - e.t_change < REFIT_MIN_S:
        return None
    return e, t_until


def _analyze_white_or_gls(model, t, u, y, kw) -> GapReport:
    """``_analyze_best``, and again by GLS where the innovations the first found terms
    left are coloured (see ``analyze``)."""
    rep, wander = _analyze_best(model, t, u, y, None, kw)
    if wander is None and rep is not None:
        return rep
    # coloured noise: the F tests of the white run count every sample as news, and a slow
    # wander passes for steps and ramps; again, by GLS (every channel's innovations and
    # signatures through the filter that carries the wander the white run left as a state)
    rep, again = _analyze_best(model, t, u, y, wander, kw)
    if _wander_moved(wander, again):
        # what the white run's first terms left was coloured in part by effects found since
        # (an N2 step first, a Ps3 lag of 0.15 s found by GLS: a wander of 0.56 psia over
        # 1.2 s, then 0.15 psia over 0.10 s on what the two leave; the lag 0.1459 s,
        # 0.1420 .. 0.1499, then 0.1493 s, 0.1475 .. 0.1510): once more with the wander
        # fitted on what the found terms leave
        wander = again
        rep, _ = _analyze_best(model, t, u, y, wander, kw)
    outs = model.outputs
    sd, tc = wander.sigma(), wander.time_constant(kw["dt"])
    cn = {outs[j].name: {"sigma": float(sd[i]), "unit": outs[j].unit, "time_constant_s": float(tc[i]),
                         "phi": wander.phi[i]} for i, j in enumerate(wander.channels)}
    return replace(rep, selection={**rep.selection, "coloured_noise": cn})


COLOUR_MAX_ORDER = 5  # AR order of a channel's innovations, chosen by BIC up to this
COLOUR_SETTLE = 3  # corrections of the found terms' coefficients before their innovations' colour is judged
COLOUR_FACTOR = 2.0  # GLS where a channel's AR multiplies the variance of a slow term's estimate by more


def colour_factor(a) -> float:
    """1 / a(1)^2 for the AR polynomial a(L) = 1 - sum a_l L^l of coefficients ``a``: how
    much such noise multiplies the variance of a slowly varying term's estimate (the
    long-run variance of the noise over its white one; 1 for white noise)."""
    return 1.0 / max(1.0 - float(np.sum(a)), 1e-6) ** 2


def _colour_factors(colour) -> np.ndarray:
    """``colour_factor`` of each channel's AR."""
    return np.array([colour_factor(a) for a in colour])


WANDER_MOVED = 0.25  # a wander fitted again whose low-frequency sd moved by more is fitted on (``_wander_moved``)


def _wander_moved(before, after) -> bool:
    """Whether a wander fitted again (``after``, of the same channels) moved from
    ``before``: any channel's sd at low frequency, sqrt(q) / (1 - phi), the part that
    matters to a slow term's estimate, by more than WANDER_MOVED of it."""
    if after is None:
        return False
    lf = [np.sqrt(np.asarray(x.q)) / (1.0 - np.asarray(x.phi)) for x in (before, after)]
    return bool(np.any(np.abs(lf[1] - lf[0]) > WANDER_MOVED * lf[0]))


def _material_colour(colour) -> list[int]:
    """The channels whose colour matters (``_colour_factors`` above COLOUR_FACTOR), the
    most coloured first; none: the white analysis stands."""
    f = _colour_factors(colour)
    return [int(j) for j in np.argsort(-f, kind="stable") if f[j] > COLOUR_FACTOR]


def _colour(w, fit, cf, m) -> list[np.ndarray]:
    """The AR of each channel of the innovations (through ``cf``, a ``ColourFilter``, if
    not None) over the fit rows (only rows whose predecessors are fit rows too: not
    across a dropout or the start)."""
    wp = _whitened(w, cf)
    return [ar_fit(wp[:, j], COLOUR_MAX_ORDER, valid=fit) for j in range(m)]


def _whitened(w, cf):
    """The innovations through the colour filter ``cf``, or as they are (None)."""
    return w if cf is None else cf.series(w)


def _colour_filter(wander, run) -> ColourFilter | None:
    """The ``ColourFilter`` of ``wander`` (None: none) on a ``_run_filter`` run."""
    if wander is None:
        return None
    _, bidx, A, _, H, K, W, _, _, valid = run
    return ColourFilter(wander, bidx, A, K, H, W, valid)


def _fit_colour(colour, run, w, fit):
    """The wander of innovations ``w`` (of ``run``, or of a run with the same bands) whose
    colour matters (``_material_colour`` of their ``colour``), or None. The most coloured
    channel first, its wander fitted (``fit_wander``); then, while another channel's
    innovations through that filter are still coloured, the most coloured of those joins
    and all are fitted again. A sensor's
    wander colours the other channels through the filter's states: on an independent
    stand whose Ps3 wandered, N2's innovations had an AR(5) summing to 0.63, white once
    Ps3's wander was a state."""
    _, bidx, A, _, H, K, W, _, _, valid = run
    chans, wander = [], None
    while True:
        todo = [j for j in _material_colour(colour) if j not in chans]
        if not todo:
            return wander
        chans.append(todo[0])
        wander = fit_wander(chans, bidx, A, K, H, W, w, valid, fit, init=wander)
        if len(chans) == w.shape[1]:
            return wander  # every channel has its wander: nothing left to measure
        colour = _colour(w, fit, ColourFilter(wander, bidx, A, K, H, W, valid), w.shape[1])


def _analyze_best(model, t, u, y, wander, kw):
    """``_analyze``, and again without the largest term's kind when several are found,
    and without any health term when one is found (see ``analyze``); the one with the
    least sum of squares plus the criterion's F per term is kept. Returns (the report,
    ``_analyze``'s wander of what it leaves); without ``wander``
    the report is None when the innovations the first found terms left are coloured
    (``_analyze`` stops there: more terms would fit the colour)."""
    rep, score, largest, left = _analyze(model, t, u, y, wander=wander, **kw)
    if rep is None:
        return None, left
    alts = []
    if len(rep.effects) > 1 and largest is not None:
        alts.append(frozenset([largest]))  # several terms mimicking one
    if any(e.equation.startswith("health:") for e in rep.effects):
        alts.append(HEALTH_KINDS)  # one health term mimicking changes in several equations
    best = (rep, score, left)
    for exclude in alts:
        alt, alt_score, _, alt_left = _analyze(model, t, u, y, exclude=exclude, wander=wander, **kw)
        if alt is None and exclude is HEALTH_KINDS:
            continue  # what is left without any health term is coloured: no better
        if alt is None:
            return None, alt_left
        if alt_score < best[1]:
            best = (alt, alt_score, alt_left)
    if best[0] is not rep:
        found = [f"{e.equation}: {e.term}" for e in rep.effects]
        return replace(best[0], selection={**best[0].selection, "alternative_to": found}), best[2]
    return rep, left


def _analyze(model, t, u, y, *, dt, grid_s, alpha, criterion, fit_fraction, max_terms, rounds, max_swaps,
             max_polish, startup_s, exclude=frozenset(), wander=None, fit_until=None):
    """The gap workflow once; ``exclude``: (equation, kind) pairs left out of the library.
    ``wander`` (``_colour.Wander``) or None: the analysis by GLS, every channel's
    innovations and signatures through the filter that carries that wander as a state
    (``ColourFilter``, one per run of the nominal filter). Returns (the report, the final
    sum of squares over the fit segment plus ``f_crit`` per term, the (equation, kind) of
    the largest non-polynomial found term or None, and without ``wander`` the wander of
    what is left where its colour matters (``_fit_colour``) or None, with it that wander
    fitted again on what the found terms leave); without
    ``wander``, (None, inf, None, that wander) as soon as the first found terms leave
    coloured innovations (see the colour check below). The first
    ``startup_s`` seconds are not fitted: the filter starts from the first readings, which
    already carry any effect present from the start, and the signatures (which start from
    no effect) do not describe that transient. Each round runs the
    filter with the terms found so far entered as known effects, re-estimates their
    coefficients on what is left (a correction, so the linearization of a large effect
    does not leave a residue that looks like other terms) and adds new terms if any pass.
    Then, on the settled set: corrections until they are small, terms that no longer
    pass dropped, each found term tested against its look-alikes (``_swap``, at most
    ``max_swaps`` exchanges), and the final fit through the filter (``_exact_fit``).

    ``criterion`` (``CRITERIA``): what a term must do to enter and to stay: "f" (partial F
    test at level ``alpha``, the default; with "bic" the one that does not overfit at
    thousands of samples), "aic", "pse" (the seed's), "pse-holdout" (the selection's
    fits leave out every fourth 5 s block of the fit segment and its path is cut where
    the prediction error on those blocks is least; 2 as the F to stay, as AIC)."""
    if criterion not in CRITERIA:
        raise ValueError(f"criterion must be one of {', '.join(CRITERIA)}, got {criterion!r}")
    t, u, y = np.asarray(t, float), np.asarray(u, float), np.asarray(y, float)
    N, m = y.shape
    k_fit = int(N * fit_fraction)
    k_start = min(int(round(startup_s / dt)), k_fit // 2)
    known: list[tuple[_Cand, float]] = []
    library = sigs = None
    f_crit = None
    path: tuple = ()
    for _round in range(rounds):
        kx = None
        if known:
            kx = _Known(model, known, t, dt, y)
        run = _run_filter(model, t, u, y, dt, kx)
        bank, bidx, A, G, H, K, W, w, xs, valid = run
        if library is None:  # round 0: the plain filter; its innovations are the gap before
            knots = (_change_knots(t, w, valid, dt, float(t[0]) + startup_s, float(t[-1]) - grid_s / 2)
                     if wander is None else np.zeros(0))
            library, sigs = _candidates(model, bank, t, u, y, xs, grid_s, knots)
            # left out of the selection, still rivals: the report says what the found terms
            # were told apart from
            excluded = [c for c in library if (c.equation, c.kind) in exclude]
            library = [c for c in library if (c.equation, c.kind) not in exclude]
            w_before = w
            disagreement = _disagreement(model, t, u, xs, w, valid)
            k_fit, late = _fit_end(t, disagreement, k_fit)
            if fit_until is not None:  # a change found near the end of the fit segment (analyze)
                k_fit = max(k_fit, int(np.searchsorted(t, fit_until)))
        else:
            _refresh_signals(model, library + excluded, sigs, xs, u, dt, known)
        fit, val = _segments(valid, k_fit, k_start)
        if known and wander is None:  # what the first terms left: coloured? then GLS, not more terms
            colour = _colour(w, fit, None, m)
            factor = _colour_factors(colour)
            for _settle in range(COLOUR_SETTLE):
                if not _material_colour(colour):
                    break
                # the found terms' coefficients were linearized: a few percent of a large
                # effect left over is slow, not coloured noise; correct them first
                cs = [c for c, _ in known]
                X2, Xw2, _, _ = signatures(t, dt, bidx, A, G, H, K, W, None, *_pack(cs), sigs, w, fit)
                corr = np.linalg.solve(X2, Xw2)
                known = [(c, th + float(corr[i])) for i, (c, th) in enumerate(known)]
                run = _run_filter(model, t, u, y, dt, _Known(model, known, t, dt, y))
                bank, bidx, A, G, H, K, W, w, xs, valid = run
                _refresh_signals(model, library + excluded, sigs, xs, u, dt, known)
                fit, val = _segments(valid, k_fit, k_start)
                colour = _colour(w, fit, None, m)
                factor, before = _colour_factors(colour), factor
                if np.all((factor <= COLOUR_FACTOR) | (factor > 0.9 * before)):
                    break  # what is left does not move with the coefficients: colour
            if _material_colour(colour):
                return None, math.inf, None, _fit_colour(colour, run, w, fit)
        args = (t, dt, bidx, A, G, H, K, W, _colour_filter(wander, run))
        cands = [c for c, _ in known] + library
        sel_kw = dict(alpha=alpha, max_terms=max_terms, include=tuple(range(len(known))), criterion=criterion,
                      groups=_poly_families(cands, len(known)), required_by=_required_by(cands))
        if criterion == "pse-holdout":
            held = _holdout_mask(t, dt)
            tr, ho = signatures_split(*args, *_pack(cands), sigs, w, [fit & ~held, fit & held])
            XtX, Xtw, wtw, n_obs = (a + b for a, b in zip(tr, ho))
            res = stepwise(*tr, holdout=ho, **sel_kw)
        else:
            XtX, Xtw, wtw, n_obs = signatures(*args, *_pack(cands), sigs, w, fit)
            res = stepwise(XtX, Xtw, wtw, n_obs, **sel_kw)
        if _round == 0:
            path = res.path
        f_crit = entry_penalty(criterion, alpha, n_obs, max_terms)
        selected = _exhaustive_poly(cands, res.selected, len(known), XtX, Xtw, wtw, n_obs, f_crit)
        new = [cands[i] for i in selected if i >= len(known)]
        chosen = [c for c, _ in known] + new
        base = np.array([th for _, th in known] + [0.0] * len(new))

        def refit(cs):
            X2, Xw2, ww2, _ = signatures(*args, *_pack(cs), sigs, w, fit)
            beta = np.linalg.solve(X2, Xw2)
            return ww2 - float(beta @ Xw2), X2, Xw2

        for c in new:  # refine the change times of new steps and ramps around their knot
            _refine_tau(c, lambda: refit(chosen)[0], grid_s, sigs, _tau_max(t, fit),
                        dof=n_obs - len(chosen), step_s=2.0 * dt)
        # drop new terms that no longer pass after refinement (one at a time)
        while new:
            rss, X2, Xw2 = refit(chosen)
            beta = np.linalg.solve(X2, Xw2)
            s2 = rss / max(n_obs - len(chosen), 1)
            fpar = beta ** 2 / (s2 * np.diag(np.linalg.inv(X2)))
            i_new = [i for i in range(len(known), len(chosen))
                     if not any(_contains(o, chosen[i]) for o in chosen)]
            worst = _leading(chosen, beta, fpar, i_new)  # a lag that would lead goes first, whatever its F
            if worst is None:
                worst = min(i_new, key=lambda i: fpar[i])
                if fpar[worst] >= f_crit:
                    break
            new.remove(chosen[worst])
            chosen.pop(worst)
            base = np.delete(base, worst)
        if not chosen:
            break
        rss, X2, Xw2 = refit(chosen)
        beta = np.linalg.solve(X2, Xw2)
        known = [(c, float(base[i] + beta[i])) for i, c in enumerate(chosen)]
        if not new:
            break
    # final fit: the coefficients are corrected (Gauss-Newton through the filter, the
    # terms entered exactly) until the correction is a small part of its standard error
    # (the signatures leave out the found terms' own effect on the dynamics, so a large
    # lag change takes a few iterations); intervals and F from the last regression
    effects = []
    polish = max_polish
    exact_done = False
    swap_budget = max_swaps
    trial = None  # (found terms before an exchange, their filter's RSS + f_crit per term + the
    # own-state prior, the exchange, polish steps left)
    refused: set = set()
    retimed: set = set()  # the sets of found terms whose change times were refined together
    moved_back: list = []  # (candidate, change time) to restore if the trial on hand is refused
    states = tuple(c.name for c in model.states)

    def prior(kn):  # the own-state prior's cost of the found polynomials (OWN_STATE_PRIOR)
        return _poly_prior([c for c, _ in kn], states)
    while known:
        kx = _Known(model, known, t, dt, y)
        run = _run_filter(model, t, u, y, dt, kx)
        bank, bidx, A, G, H, K, W, w, xs, valid = run
        _refresh_signals(model, library, sigs, xs, u, dt, known)
        fit, val = _segments(valid, k_fit, k_start)
        cf = _colour_filter(wander, run)
        args = (t, dt, bidx, A, G, H, K, W, cf)
        cs = [c for c, _ in known]
        X2, Xw2, ww2, n2 = signatures(*args, *_pack(cs), sigs, w, fit)
        corr = np.linalg.solve(X2, Xw2)
        rss = ww2 - float(corr @ Xw2)
        s2 = rss / max(n2 - len(cs), 1)
        cov = s2 * np.linalg.inv(X2)
        coefs = np.array([th for _, th in known]) + corr
        if trial is not None:  # an exchange is kept only if the filter fits better with it
            prev_known, prev_score, key, tries = trial
            if ww2 + f_crit * len(cs) + prior(known) < prev_score:
                trial = None
                moved_back = []
            elif tries > 0:  # its coefficients once more first (they were linearized)
                trial = (prev_known, prev_score, key, tries - 1)
                known = [(c, float(coefs[i])) for i, c in enumerate(cs)]
                continue
            else:
                trial = None
                refused.add(key)
                known = prev_known
                for c, tau in moved_back:  # a change time a refused trial moved
                    c.tau = tau
                moved_back = []
                continue
        if polish > 0 and np.max(np.abs(corr) / np.sqrt(np.diag(cov))) > POLISH_TOL:
            polish -= 1
            known = [(c, float(coefs[i])) for i, c in enumerate(cs)]
            continue
        # a term that only absorbed another's linearization error goes (judged on the
        # signatures first, then on the exact fit); a polynomial's lower orders stay while
        # it does
        free = [i for i in range(len(cs)) if not any(_contains(o, cs[i]) for o in cs)]
        fs = coefs ** 2 / np.diag(cov)  # each term's whole coefficient against its standard error
        lead = _leading(cs, coefs, fs, free)
        if lead is not None:  # a lag that would lead goes, the rest refitted without it
            known.pop(lead)
            exact_done = False
            continue
        if not exact_done:
            worst = min(free, key=lambda i: fs[i])
            if fs[worst] < f_crit:
                known.pop(worst)
                continue
            if swap_budget > 0:
                XtXs, Xtws, wtws, _ = signatures(*args, *_pack(cs + library), sigs, w, fit)
                sw = _swap(known, library, XtXs, Xtws, wtws, args, sigs, w, fit, grid_s, refused)
                if sw is not None:
                    swap_budget -= 1
                    trial = (known, ww2 - float(corr @ Xw2) + f_crit * len(known) + prior(known), sw[1], 1)
                    known = sw[0]
                    polish = max(polish, 2)
                    continue
            if frozenset(map(id, cs)) not in retimed:  # the change times on the settled set
                retimed.add(frozenset(map(id, cs)))
                if _retime(model, known, library, t, u, y, dt, fit, sigs, grid_s, wander):
                    polish = max(polish, 2)
                continue  # the filter run again with all of them (their signals refreshed on it)
            if swap_budget > 0:  # a change that only patches another's change time: its drop, on trial
                dr = _drop_retimed(model, known, library, t, u, y, dt, fit, sigs, grid_s, wander, f_crit, refused)
                if dr is not None:
                    swap_budget -= 1
                    trial = (known, _rss(w, fit, cf) + f_crit * len(known) + prior(known), dr[1], 1)
                    moved_back = [dr[2]]
                    known = dr[0]
                    polish = max(polish, 2)
                    continue
                # its filter runs refreshed the signals on their states: back to this run's
                _refresh_signals(model, library, sigs, xs, u, dt, known)
            coefs, cov, w = _exact_fit(model, cs, np.array([th for _, th in known]), t, u, y, dt, fit, w,
                                       np.sqrt(np.diag(cov)), sigs=sigs, cf=cf)
            exact_done = True
            known = [(c, float(coefs[i])) for i, c in enumerate(cs)]
        fs = coefs ** 2 / np.diag(cov)  # the exact fit's (its coefficients can change sign)
        worst = _leading(cs, coefs, fs, free)  # a lag that would lead goes first, whatever its F
        if worst is None:
            worst = min(free, key=lambda i: fs[i])
            if not fs[worst] < f_crit:
                worst = None
        if worst is not None:
            known.pop(worst)
            exact_done = False
            continue
        looks, better, poly_swaps = _look_alikes(known, library + excluded, args, sigs, w, fit, grid_s, states)
        better = {i: v for i, v in better.items()
                  if (id(cs[i]), id(v[0])) not in refused and (v[0].equation, v[0].kind) not in exclude
                  and not _unphysical(v[0], float(v[2][-1]))}
        if better and swap_budget > 0:  # a rival that fits better once refined: the exchange, on trial
            i = min(better, key=lambda j: looks[j]["delta_chi2"])
            cj, shape, b = better[i]
            _set_shape(cj, shape, sigs)
            others = [kc for k, kc in enumerate(known) if k != i]
            swap_budget -= 1
            trial = (known, _rss(w, fit, cf) + f_crit * len(known) + prior(known), (id(cs[i]), id(cj)), 1)
            known = [(c, th_c + float(b[k])) for k, (c, th_c) in enumerate(others)] + [(cj, float(b[-1]))]
            exact_done = False
            polish = max(polish, 2)
            continue
        # a polynomial family that fits better, its number of terms counted (f_crit each):
        # the exchange, on trial (on an operating line N1 and N2 move together, and round
        # 0's choice between N1*Wf and N2*Wf is made on the nominal linearization)
        pswaps = {eq: v for eq, v in poly_swaps.items() if (eq, v[1]) not in refused
                  and v[0] + f_crit * (len(v[1]) - len(v[2])) < 0.0}
        if pswaps and swap_budget > 0:
            eq = min(pswaps, key=lambda q: pswaps[q][0] + f_crit * (len(pswaps[q][1]) - len(pswaps[q][2])))
            _, fam, I, b = pswaps[eq]
            others = [kc for k, kc in enumerate(known) if k not in I]
            swap_budget -= 1
            trial = (known, _rss(w, fit, cf) + f_crit * len(known) + prior(known), (eq, fam), 1)
            known = ([(c, th_c + float(b[k])) for k, (c, th_c) in enumerate(others)]
                     + [(library[j], float(b[len(others) + q])) for q, j in enumerate(fam)])
            exact_done = False
            polish = max(polish, 2)
            continue
        effects = _effects(cs, coefs, cov, looks)
        w_after = w
        break
    if not known:
        if kx is not None:  # the last run had effects entered that were all dropped since
            run = _run_filter(model, t, u, y, dt)
            bank, bidx, A, G, H, K, W, w, xs, valid = run
            _, val = _segments(valid, k_fit, k_start)
        w_after = w
    outs = [o.name for o in model.outputs]
    gap = {}
    wp = float("nan")
    cf = _colour_filter(wander, run)
    if val.any():
        for j, o in enumerate(outs):
            sd = 1.0 / W[bidx[val], j, j]
            gap[o] = {"before": float(np.sqrt(np.mean((w_before[val, j] * sd) ** 2))),
                      "after": float(np.sqrt(np.mean((w_after[val, j] * sd) ** 2)))}
        worst = max(range(m), key=lambda j: gap[outs[j]]["before"] / max(gap[outs[j]]["after"], 1e-12))
        # by GLS, whiteness under the noise model fitted: through the wander's filter (the
        # innovations themselves carry the wander: Ljung-Box p 0 on an independent stand
        # whose sensors all wandered, with the hidden N2 step found and nothing else)
        wp = _ljung_box(_whitened(w_after, cf)[val, worst])
    validation = {"t_start": float(t[k_fit]) if k_fit < N else None, "t_end": float(t[-1]), "whiteness_p": wp,
                  "late_disagreement": late, "late_fitted": late is not None and k_fit < N and float(t[k_fit]) > late,
                  "widened": [o for o, g in gap.items() if g["after"] > WIDENED * g["before"]]}
    # output error: the model simulated open loop with the measured inputs, before and
    # after the found terms are added, on the validation segment
    oe_before = _simulate(model, t, u, y, dt)
    oe_after = oe_before
    if known:  # the output-error maximum-likelihood fit of the found terms, beside the filter's
        cs = [c for c, _ in known]
        pem = [_shape(c) for c in cs]
        sd_y = np.sqrt(np.diag(np.atleast_2d(model.measurement_noise())))
        oe = _oe_fit(model, cs, coefs, t, u, y, dt, fit, sd_y, np.sqrt(np.diag(cov)))
        if oe is not None:
            coefs_oe, cov_oe, oe_after = oe
            oe_effects = _effects(cs, coefs_oe, cov_oe, {})
            effects = [replace(e, output_error={"coefficient": o.coefficient, "ci95": list(o.ci95),
                                                "t_change": o.t_change}) for e, o in zip(effects, oe_effects)]
        for c, shape in zip(cs, pem):
            _set_shape(c, shape, sigs)
    if val.any():
        for j, o in enumerate(outs):
            ok = val & np.isfinite(y[:, j])
            gap[o]["output_error_before"] = float(np.sqrt(np.mean((y[ok, j] - oe_before[ok, j]) ** 2)))
            gap[o]["output_error_after"] = float(np.sqrt(np.mean((y[ok, j] - oe_after[ok, j]) ** 2)))
    series = {"t": t, "before": w_before, "after": w_after, "channels": outs,
              "sd": 1.0 / np.array([W[bidx, j, j] for j in range(m)]).T}
    selection = {"criterion": criterion, "alpha": alpha if criterion == "f" else None, "entry_f": f_crit,
                 "change_knots": [round(float(k), 3) for k in knots]}
    score = _rss(w_after, fit, cf) + (f_crit or 0.0) * len(known)
    if wander is None:  # ``analyze`` runs again by GLS where the colour matters
        colour = _colour(w_after, fit, None, m)
        left = _fit_colour(colour, run, w_after, fit) if _material_colour(colour) else None
    else:  # the wander again, on what the found terms leave (some of its colour may have been theirs)
        left = fit_wander(wander.channels, bidx, A, K, H, W, w_after, valid, fit, init=wander)
    largest = None
    singles = _suspects([e for e in effects if e.kind != "poly"])
    if singles:
        e = max(singles, key=lambda e: e.f_ratio)
        if e.equation.startswith("health:"):
            largest = (e.equation, next((k for k, r in HEALTH_REPORT_KIND.items() if r == e.kind), e.kind))
        elif e.kind == "lag" and e.equation in [c.name for c in model.inputs]:
            largest = (e.equation, "input_lag")
        elif e.kind == "lag" and e.equation.startswith("d("):
            largest = (e.equation, "spool_lag")
        else:
            largest = (e.equation, e.kind)
    return (GapReport(tuple(effects), gap, validation, path, len(library), series, disagreement, selection), score,
            largest, left)


TOGETHER_S = 1.5  # s: found changes this close in time may be one change that the others mimic


def _suspects(singles: list[Effect]) -> list[Effect]:
    """The found terms among which the analysis without the largest one's kind looks for a
    single term that several mimic (``analyze``): the largest group of changes at about
    the same time (two or more within TOGETHER_S of the first; an LPT efficiency step with
    steps in T5 and Fn at a d(N1)/dt step's time), else all of them. A term found beside
    such a group (a sensor's scale error) is not what the group mimics."""
    timed = sorted((e for e in singles if e.t_change is not None), key=lambda e: e.t_change)
    best: list[Effect] = []
    for i, a in enumerate(timed):
        group = [b for b in timed[i:] if b.t_change - a.t_change <= TOGETHER_S]
        if len(group) > len(best):
            best = group
    return best if len(best) >= 2 else singles


def _effects(cs, coefs, cov, looks) -> list[Effect]:
    """The found terms as reported: one effect per term, polynomials as their highest-order
    raw monomials (``_poly_effects``), each with its look-alike."""
    fs = coefs ** 2 / np.diag(cov)
    out: list[Effect] = []
    polys: dict[str, list[int]] = {}
    for i, c in enumerate(cs):
        if c.kind == "poly":
            polys.setdefault(c.equation, []).append(i)
        else:
            e = _describe(c, float(coefs[i]), math.sqrt(cov[i, i]), float(fs[i]))
            out.append(replace(e, look_alike=looks.get(i)))
    for eq, idx in polys.items():
        la = next((looks[i] for i in idx if i in looks), None)
        out.extend(replace(e, look_alike=la) for e in _poly_effects([cs[i] for i in idx], coefs[idx],
                                                                     cov[np.ix_(idx, idx)]))
    return out


def _rss(w, fit, cf) -> float:
    """Sum of squares of the whitened innovations (through the ``ColourFilter`` ``cf`` if
    not None) over the fit rows."""
    return float(np.sum(_whitened(w, cf)[fit] ** 2))


def _timed(cs) -> list[int]:
    """The found terms whose change time the fits refine: the ramps (an offset or a rate
    continuous in the time) and the state-equation steps (a rate integrated over a
    sample); an output step's offset jumps at a sample and its sum of squares is a
    staircase in the time."""
    return [i for i, c in enumerate(cs) if c.shape == RAMP or (c.shape == STEP and not np.any(c.hvec))]


RETIME_MOVE_S = 0.05  # s: a change time moved less than this by ``_retime`` is left as it was


def _beside(model, others, c, library, t, u, y, dt, fit, sigs, wander):
    """The fit of c's signature beside the corrections of the found terms ``others``
    ((candidate, coefficient) pairs) on the filter run with those entered, the signals
    refreshed on its states (what ``_retime`` and ``_drop_retimed`` refine a change time
    on). Returns (solve, dof): ``solve()`` gives (the sum of squares with c at its current
    change time, the coefficients of the others' corrections and c's own), with
    ``var=True`` also c's variance over s2 (the last diagonal element of the inverse of
    the cross products); dof, the fit's degrees of freedom."""
    run = _run_filter(model, t, u, y, dt, _Known(model, others, t, dt, y) if others else None)
    _, bidx, A, G, H, K, W, w, xs, _ = run
    _refresh_signals(model, library, sigs, xs, u, dt, others)
    args = (t, dt, bidx, A, G, H, K, W, _colour_filter(wander, run))
    order = [o for o, _ in others] + [c]

    def solve(var: bool = False):
        X2, Xw2, ww2, _ = signatures(*args, *_pack(order), sigs, w, fit)
        b = np.linalg.solve(X2, Xw2)
        rss = ww2 - float(b @ Xw2)
        return (rss, b, float(np.linalg.inv(X2)[-1, -1])) if var else (rss, b)
    return solve, int(np.count_nonzero(fit)) * w.shape[1] - len(order)


def _retime(model, known, library, t, u, y, dt, fit, sigs, grid_s, wander) -> bool:
    """Each found step's, ramp's and timed scale's change time refined again (``_refine_tau``,
    +-grid_s) on the settled set of found terms: the filter run with the others entered, the
    term's own signature beside their corrections (``_beside``). The rounds refine a change
    time once, beside the terms found with it, and some of those go later (a sensor step that
    took the early part of a spool step, say); the fit through the filter (``_exact_fit``)
    moves it only locally, and the sum of squares of a change inside a transient has local
    minima. Returns whether a change time moved by ``RETIME_MOVE_S`` or more (the
    coefficients are then corrected before the exact fit)."""
    moved = False
    for i, c in enumerate([c for c, _ in known]):
        if c.shape not in TIMED:
            continue
        others = [kc for k, kc in enumerate(known) if k != i]
        solve, dof = _beside(model, others, c, library, t, u, y, dt, fit, sigs, wander)

        def profile():  # (sum of squares, c's coefficient, its variance / s2) at c's current time
            rss, b, v = solve(var=True)
            return rss, float(b[-1]), v
        before = c.tau
        _refine_tau(c, lambda: solve()[0], grid_s, sigs, _tau_max(t, fit), dof=dof, step_s=2.0 * dt,
                    profile=profile)
        if abs(c.tau - before) < RETIME_MOVE_S:
            c.tau = before  # its profile interval the settled set's
        else:
            moved = True
    return moved


def _drop_retimed(model, known, library, t, u, y, dt, fit, sigs, grid_s, wander, f_crit, refused):
    """A found change that only patches another's change time: for each found step, ramp
    or timed scale i and each other one j within ``grid_s`` of it, j's change time refined
    (``_refine_tau``, +-grid_s) without i, as ``_retime`` does it with i (``_beside``: the
    filter run with the terms but j entered, j's signature beside their corrections).
    Where the sum of squares rises by less than ``f_crit`` s2 without i, i adds less than a
    term must, once j's time may move too: the F tests of the rounds and the final drops hold the change
    times where they were found. An independent stand's HPT flow capacity degrading at
    -0.0285 %/s from 67.43 s, at idle until a slam at 72.7 s: the ramp was found from
    72.27 s and a step of -0.134 % at 70.07 s beside it (F 71); through the filter, the
    ramp alone from 67.47 s fits within 8.5 of the pair. Returns (the found terms without
    i, j at its new time, the others' coefficients corrected; the key for ``refused``;
    j's time before) for the least such rise, or None. The signals are left refreshed on
    the last of its filter runs (the caller's next run refreshes them, or the caller does)."""
    cs = [c for c, _ in known]
    if len(cs) < 2:
        return None
    best = None
    for i, ci in enumerate(cs):
        if ci.shape not in TIMED:
            continue
        for j, cj in enumerate(cs):
            key = ("drop", id(ci), id(cj))
            if j == i or cj.shape not in TIMED or abs(cj.tau - ci.tau) > grid_s or key in refused:
                continue
            before = cj.tau
            rss = {}  # keep_i -> the sum of squares: with i at j's time, without i at j's refined time
            for keep_i in (True, False):
                others = [kc for k, kc in enumerate(known) if k != j and (keep_i or k != i)]
                solve, dof_k = _beside(model, others, cj, library, t, u, y, dt, fit, sigs, wander)
                if keep_i:
                    dof = dof_k
                else:
                    _refine_tau(cj, lambda: solve()[0], grid_s, sigs, _tau_max(t, fit), step_s=2.0 * dt)
                rss[keep_i], b = solve()
            tau_new = cj.tau
            cj.tau = before
            rise = (rss[False] - rss[True]) / (rss[True] / max(dof, 1))
            if rise < f_crit and (best is None or rise < best[0]):
                rest = [kc for k, kc in enumerate(known) if k not in (i, j)]
                new_known = [(c, th + float(b[k])) for k, (c, th) in enumerate(rest)] + [(cj, float(b[-1]))]
                best = (rise, new_known, key, cj, tau_new, before)
    if best is None:
        return None
    _, new_known, key, cj, tau_new, before = best
    cj.tau = tau_new
    return new_known, key, (cj, before)


def _fd_steps(theta, se) -> np.ndarray:
    """Forward-difference steps of the coefficients: one standard error each (a tiny
    fraction of the coefficient where the error is unknown)."""
    return np.where(np.isfinite(se) & (se > 0), se, np.maximum(1e-6 * np.abs(theta), 1e-12))


def _fd_jacobian(f, par, f0, h) -> np.ndarray:
    """(len(f0), len(par)): the forward differences (f(par + h_i e_i) - f0) / h_i."""
    J = np.empty((f0.size, len(par)))
    for i in range(len(par)):
        pp = par.copy()
        pp[i] += h[i]
        J[:, i] = (f(pp) - f0) / h[i]
    return J


OE_HAC_S = 10.0  # s of lags in the output-error fit's covariance (its residual is coloured)
OE_MAX_NFEV = 4  # simulations of the residual in the output-error fit (besides the Jacobian's)


def _oe_fit(model, cs, theta, t, u, y, dt, fit, sd, se):
    """Output-error maximum likelihood of the found terms: their coefficients and the
    change times (``_timed``) minimizing the sum of squares of
    (measured - simulated) / sensor sigma over the fit segment, the model run open loop
    with the measured inputs and the terms entered exactly (scipy ``least_squares``
    through ``_simulate``, from the filter's fit; the Jacobian by forward differences of
    one standard error, two samples for a change time). The residual of a simulation
    carries the process noise's slow wander, so the covariance is the sandwich with
    Bartlett-weighted lags up to OE_HAC_S (Newey-West), not the white-noise one. Returns
    (coefficients, covariance, simulated outputs at them) with the candidates' change
    times at the output-error fit's, or None when the fit fails."""
    timed = _timed(cs)
    p = len(theta)
    rows = np.flatnonzero(fit)
    ok = np.isfinite(y[rows])
    last = {}

    def sim(par):
        for k, i in enumerate(timed):
            cs[i].tau = float(par[p + k])
        return _simulate(model, t, u, y, dt, _Known(model, list(zip(cs, par[:p])), t, dt, y))

    def resid(par):
        yh = sim(par)
        r = np.where(ok, (y[rows] - yh[rows]) / sd, 0.0).ravel()
        last["x"], last["yh"], last["r"] = par.copy(), yh, r
        return r

    se = _fd_steps(theta, se)
    h = np.concatenate([se, np.full(len(timed), 2.0 * dt)])

    def jac(par):
        r0 = last["r"] if np.array_equal(last.get("x"), par) else resid(par)
        return _fd_jacobian(resid, par, r0, h)

    x0 = np.concatenate([np.asarray(theta, float), [cs[i].tau for i in timed]])
    try:
        res = least_squares(resid, x0, jac=jac, x_scale=h, method="trf", max_nfev=OE_MAX_NFEV)
    except (np.linalg.LinAlgError, ValueError, FloatingPointError):
        return None
    if not np.all(np.isfinite(res.x)):
        return None
    J, r = res.jac, resid(res.x)
    # the sandwich: scores per sample, their autocovariances to OE_HAC_S with Bartlett weights
    m = y.shape[1]
    G = np.einsum("kjp,kj->kp", J.reshape(len(rows), m, -1), r.reshape(len(rows), m))
    omega = G.T @ G
    for lag in range(1, int(round(OE_HAC_S / dt)) + 1):
        wgt = 1.0 - lag / (OE_HAC_S / dt + 1.0)
        g = G[lag:].T @ G[:-lag]
        omega += wgt * (g + g.T)
    bread = np.linalg.pinv(J.T @ J)
    cov = bread @ omega @ bread
    return res.x[:p], cov[:p, :p], last["yh"]


def _exact_fit(model, cs, theta, t, u, y, dt, fit, w, se, *, sigs=None, iters: int = 2, cf=None):
    """The coefficients of the found terms, their change times (``_timed``), and the
    centre and width of each spline's knots, by Gauss-Newton through the filter itself
    (the terms entered exactly; ``cf``, a ``ColourFilter``: its innovations through it):
    the innovations' sensitivity to each parameter by a forward difference (one filter run
    each; a step of one standard error, of two samples for a change time, of 2 % of a
    spline's half-width for its knots), the step kept only where it lowers the sum of
    squares. The signatures' cross
    products leave out what a found term does to the dynamics it is in, and hold the
    change times and knots fixed; the intervals (the coefficients' block of the joint
    covariance) include their uncertainty. Returns
    (coefficients, their covariance, the innovations at them); the candidates' change times
    and knots (and their rows of ``sigs``) are updated."""
    timed = _timed(cs)
    splines = [i for i, c in enumerate(cs) if c.kind == "spline"]
    p = len(theta)

    def place(par):
        for k, i in enumerate(timed):
            cs[i].tau = float(par[p + k])
        for k, i in enumerate(splines):
            centre, half = par[p + len(timed) + 2 * k: p + len(timed) + 2 * k + 2]
            cs[i].spline = (cs[i].spline[0], tuple(float(v) for v in centre + abs(half) * KNOT_OFFSETS))

    def run(par):
        place(par)
        return _run_filter(model, t, u, y, dt, _Known(model, list(zip(cs, par[:p])), t, dt, y))[7]

    knots = [v for i in splines for v in (cs[i].spline[1][2], cs[i].spline[1][4] - cs[i].spline[1][2])]
    par = np.concatenate([np.asarray(theta, float), [cs[i].tau for i in timed], knots])
    se = _fd_steps(theta, se)
    h = np.concatenate([se, np.full(len(timed), 2.0 * dt), 0.02 * np.repeat(np.abs(knots[1::2]), 2)])

    def resid(ww):
        return _whitened(ww, cf)[fit].ravel()

    wf = resid(w)
    JtJ = None
    for _ in range(iters):
        J = _fd_jacobian(lambda pp: resid(run(pp)), par, wf, h)
        JtJ = J.T @ J
        try:
            step = -np.linalg.solve(JtJ, J.T @ wf)
        except np.linalg.LinAlgError:  # a parameter the fit segment does not see
            break
        w_new = run(par + step)
        wf_new = resid(w_new)
        if float(wf_new @ wf_new) >= float(wf @ wf):
            place(par)  # the change times and knots back where they were
            break
        par, w, wf = par + step, w_new, wf_new
        if np.max(np.abs(step) / h) < 0.1:
            break
    place(par)
    if sigs is not None:
        for i in splines:
            _set_knots(cs[i], cs[i].spline[1], sigs)
    s2 = float(wf @ wf) / max(wf.size - len(par), 1)
    cov = s2 * np.linalg.pinv(JtJ)
    for k, i in enumerate(timed):
        v = float(cov[p + k, p + k])
        cs[i].tau_se = math.sqrt(v) if np.isfinite(v) and v > 0.0 else None
    return par[:p], cov[:p, :p], w


def _tau_interval(c) -> tuple[float, float] | None:
    """A change time's 95 % interval, or None: the hull of the normal one from
    ``_exact_fit``'s joint covariance (the curvature at the final time) and the profile
    interval of its refinement (``_refine_tau``: where the sum of squares is rough or flat,
    the curvature says too little; a step of 40 rpm/s in d(N1)/dt at 120.4 s, inside a
    spool-up on the independent stand, came out at 119.99 s, 119.915 .. 120.072 from the
    curvature)."""
    parts = [p for p in (c.tau_profile,) if p is not None]
    if c.tau_se is not None:
        parts.append((c.tau - 1.96 * c.tau_se, c.tau + 1.96 * c.tau_se))
    if not parts:
        return None
    return (round(min(p[0] for p in parts), 3), round(max(p[1] for p in parts), 3))


def _best_rivals(known, library, XtX, Xtw, wtw, refused=frozenset()):
    """For each found term i (not a polynomial), the single candidate that would best take
    its place, on the run with the found terms entered: removing term i of coefficient
    theta_i makes the innovations, to first order, w + theta_i r_i; rival j is fitted to
    that with the other found terms (their corrections free). ``XtX``, ``Xtw``: cross
    products over the found terms followed by the library. Returns (the sum of squares
    keeping them all, {i: (the sum of squares with the best rival instead, rival)})."""
    nk = len(known)
    rss_keep = wtw - float(np.linalg.solve(XtX[:nk, :nk], Xtw[:nk]) @ Xtw[:nk])
    found = {id(c) for c, _ in known}
    out = {}
    for i, (ci, th) in enumerate(known):
        if ci.kind == "poly":
            continue
        y_c = Xtw + th * XtX[:, i]
        y_y = wtw + 2 * th * Xtw[i] + th * th * XtX[i, i]
        S = [k for k in range(nk) if k != i]
        C, c = _partialled(XtX, y_c, S)
        rss_s = y_y - (float(np.linalg.solve(XtX[np.ix_(S, S)], y_c[S]) @ y_c[S]) if S else 0.0)
        d = np.diag(C)
        for j in range(nk, len(XtX)):
            cj = library[j - nk]
            if id(cj) in found or cj.kind == "poly" or d[j] <= 1e-12 * max(XtX[j, j], 1e-300):
                continue
            if (cj.equation, cj.kind) == (ci.equation, ci.kind) and cj.shape in TIMED:
                continue  # the same term at another time: its change time is fitted, not a rival
            if cj.kind == ci.kind == "spline" and (cj.equation, cj.spline[0]) == (ci.equation, ci.spline[0]):
                continue  # the same variable's spline elsewhere: its knots are fitted
            if (id(ci), id(cj)) in refused:
                continue
            r = rss_s - c[j] ** 2 / d[j]
            if i not in out or r < out[i][0]:
                out[i] = (r, cj)
    return rss_keep, out


def _refine_rival(known, i, cj, args, sigs, w, fit, grid_s):
    """The rival cj in place of found term i, its change time refined (steps, ramps):
    (sum of squares, coefficients of the other found terms' corrections and of cj)."""
    ci, th = known[i]
    cs = [c for k, (c, _) in enumerate(known) if k != i] + [cj]

    def fit_swap():  # on w + theta_i r_i
        X2, Xw2, ww2, _ = signatures(*args, *_pack(cs + [ci]), sigs, w, fit)
        q = len(cs)
        y_c = Xw2[:q] + th * X2[:q, q]
        y_y = ww2 + 2 * th * Xw2[q] + th * th * X2[q, q]
        b = np.linalg.solve(X2[:q, :q], y_c)
        return y_y - float(b @ y_c), b

    _refine_tau(cj, lambda: fit_swap()[0], grid_s, sigs, _tau_max(args[0], fit))
    return fit_swap()


def _shape(c: _Cand):
    return c.tau, c.spline


def _set_shape(c: _Cand, shape, sigs) -> None:
    """Put back what ``_shape`` saved (a rival's change time or knots, after a trial)."""
    c.tau = shape[0]
    if c.kind == "spline" and shape[1] != c.spline:
        _set_knots(c, shape[1][1], sigs)


def _set_knots(c: _Cand, kn, sigs) -> None:
    c.spline = (c.spline[0], tuple(float(k) for k in kn))
    sigs[c.sig] = bspline3(c.spline[1])[0](c.values[c.spline[0]])


def _bounded_min(f, lo: float, hi: float, xatol: float):
    """scipy's bounded scalar minimization of f over [lo, hi] (``minimize_scalar``,
    "bounded"), where f may be inf (no fit there: a change time at which the cross products
    are singular, a spline with no sample under it). Its parabolic step through two such
    points is NaN, and it takes a golden-section step instead; numpy's invalid-value warning
    on the way is off (it printed on the terminal, and raised in a test)."""
    with np.errstate(invalid="ignore"):
        return minimize_scalar(f, bounds=(lo, hi), method="bounded", options={"xatol": xatol})


def _refine_knots(c: _Cand, rss, sigs) -> None:
    """A spline candidate's knots refined like a change time (the seed's Example 3: coarse
    knots, then a continuous search): its centre within one knot interval, then its width
    within 0.4..1.6 of the coarse one, then the centre again (bounded scalar minimizations
    of ``rss()``; the five knots stay equally spaced)."""
    kn = np.array(c.spline[1])
    centre, half = float(kn[2]), float(kn[4] - kn[2])

    def at(cc, hh):
        _set_knots(c, cc + hh * KNOT_OFFSETS, sigs)
        if not np.any(sigs[c.sig] > 1e-3):  # no sample under it: nothing to fit
            return math.inf
        try:
            return rss()
        except np.linalg.LinAlgError:
            return math.inf

    step = half / 2
    for what in ("centre", "width", "centre"):
        if what == "centre":
            r = _bounded_min(lambda cc: at(cc, half), centre - step, centre + step, 1e-3 * step)
            centre = float(r.x)
        else:
            r = _bounded_min(lambda hh: at(centre, hh), 0.4 * half, 1.6 * half, 1e-3 * half)
            half = float(r.x)
    at(centre, half)


TAU_MARGIN_S = 1.0  # a refined change time leaves at least this much of the fit segment after it


def _tau_max(t, fit) -> float:
    """The latest change time a refinement may reach: TAU_MARGIN_S before the fit
    segment's last sample (a step after it has no signature there, and its fit is
    singular)."""
    rows = np.flatnonzero(fit)
    return float(t[rows[-1]]) - TAU_MARGIN_S if rows.size else math.inf


TAU_SCAN = 80  # intervals of the coarse scan of a change time's window (``_refine_tau``)
TAU_PROFILE_BEYOND_S = 0.3  # the profile walk stops this far past the last time under the level
TAU_PROFILE_FINE_S = 1.0  # ... in steps of step_s this far from the least, then on the coarse scan


def _refine_tau(c: _Cand, rss, grid_s: float, sigs=None, t_max: float = math.inf, *,
                dof: int | None = None, step_s: float = 0.03, profile=None) -> None:
    """The change time of a step, ramp or timed scale candidate refined continuously: ``c.tau`` set to
    the minimizer of ``rss()`` (the sum of squares with c at its current tau) within
    +-grid_s of the coarse knot and at most ``t_max``: a scan of the window in ``TAU_SCAN``
    intervals, a finer one in steps of ``step_s`` over the best point's two neighbours each
    side, then a bounded scalar minimization between the best fine point's neighbours (the
    sum of squares of a change inside a transient is rough, its local minima a tenth of a
    second or so apart: a bounded search over the whole window found one 0.2 s from the
    least); a spline's knots by ``_refine_knots`` (``sigs``: the signal rows, its own
    rewritten). With ``dof`` (the fit's degrees of freedom), also the change time's
    profile interval, ``c.tau_profile``: the times around the minimum whose sum of squares
    is within 3.84 s2 of it (s2 = the minimum / dof; chi-square, one degree of freedom, 95 %),
    walked out from it in steps of ``step_s`` to ``TAU_PROFILE_FINE_S``, then on the coarse
    scan's points, until ``TAU_PROFILE_BEYOND_S`` (or a coarse step, where wider) past the
    last such time; each end is the first time walked past that one (or the window's end).
    With ``profile`` too (at c's current tau: the sum of squares, c's coefficient refitted,
    its variance over s2), ``c.coef_profile``: the coefficient's profile interval less its
    value at the minimum, the union over ``COEF_PROFILE_POINTS`` times across the change
    time's interval of the coefficients within the same level there (coef +-
    sqrt((level - rss) var)). Where the change time is loose, so is a coefficient that
    trades against it, as a ramp's slope does against its start.
    Other shapes: unchanged."""
    if c.kind == "spline":
        _refine_knots(c, rss, sigs)
        return
    if c.shape not in TIMED:
        return

    def rss_at(tau):
        c.tau = float(tau)
        try:
            return rss()
        except np.linalg.LinAlgError:  # no signature there (before the data, say)
            return math.inf

    hi = min(c.tau + grid_s, t_max)
    lo = min(c.tau - grid_s, hi)
    if hi <= lo:
        c.tau = float(hi)
        return
    coarse = np.linspace(lo, hi, TAU_SCAN + 1)
    spacing = (hi - lo) / TAU_SCAN  # of the coarse scan
    cvals = np.array([rss_at(g) for g in coarse])
    i = int(np.argmin(cvals))
    wide = 2.0 * spacing
    grid = np.arange(max(coarse[i] - wide, lo), min(coarse[i] + wide, hi) + 0.5 * step_s, step_s)
    grid = np.minimum(grid, hi)
    vals = np.array([rss_at(g) for g in grid])
    i = int(np.argmin(vals))
    r = _bounded_min(rss_at, grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)], 1e-3)
    best, fun = (float(r.x), float(r.fun)) if r.fun <= vals[i] else (float(grid[i]), float(vals[i]))
    if dof is not None and dof > 0 and math.isfinite(fun):
        level = fun + 3.84 * fun / dof
        # past the last time under the level, the walk goes on at least to the next coarse
        # point (0.5 s apart at grid_s = 20: a fixed 0.3 s stopped it at the window's end)
        beyond = max(TAU_PROFILE_BEYOND_S, spacing + step_s)
        ends = []
        for sign, bound in ((-1.0, lo), (1.0, hi)):
            # fine steps out to TAU_PROFILE_FINE_S, then the coarse scan's points
            fine = best + sign * step_s * np.arange(1, int(TAU_PROFILE_FINE_S / step_s) + 1)
            far = coarse[sign * (coarse - best) > TAU_PROFILE_FINE_S]
            far_v = cvals[sign * (coarse - best) > TAU_PROFILE_FINE_S]
            if sign < 0:
                far, far_v = far[::-1], far_v[::-1]
            end, nxt = best, best + sign * step_s
            for tau, v in [(x, None) for x in fine] + list(zip(far, far_v)):
                if sign * (tau - bound) > 0 or abs(tau - end) > beyond:
                    break
                if (rss_at(tau) if v is None else v) <= level:
                    end = tau
                    nxt = None
                elif nxt is None:
                    nxt = tau  # the first time past the last one under the level
            if nxt is None:  # under the level up to the window's end
                nxt = bound
            ends.append(float(min(max(nxt, lo), hi)))
        c.tau_profile = (ends[0], ends[1])
        if profile is not None:
            c.coef_profile = _coef_profile(c, profile, best, ends, level)
    c.tau = best


COEF_PROFILE_POINTS = 41  # change times across the profile interval where ``_coef_profile`` refits


def _coef_profile(c: _Cand, profile, best: float, ends, level: float) -> tuple | None:
    """(lo, hi) about the coefficient at ``best``: over change times across ``ends`` (and
    ``best``) whose sum of squares is under ``level``, the least and the greatest
    coefficient whose sum of squares there is under it too, or None where a refit fails."""
    try:
        c.tau = best
        _, at, _ = profile()
        lo = hi = at
        for tau in np.append(np.linspace(ends[0], ends[1], COEF_PROFILE_POINTS), best):
            c.tau = float(tau)
            r, b, v = profile()
            if r <= level and v >= 0.0:
                half = math.sqrt((level - r) * v)
                lo, hi = min(lo, b - half), max(hi, b + half)
    except np.linalg.LinAlgError:  # no signature at a time (before the data, say)
        return None
    return (lo - at, hi - at) if math.isfinite(lo) and math.isfinite(hi) else None


def _look_alikes(known, library, args, sigs, w, fit, grid_s, states=()):
    """For each found term, the single candidate that would best take its place (its
    change time or knots refined; for a polynomial, the best other polynomial family,
    ``_poly_look_alikes``; of the best-ranked rival and, for a step or a ramp, the same
    equation's other shape, the one that fits better once refined) and how much worse the
    data say it fits:
    ``delta_chi2``, the rise of the whitened innovations' sum of squares (twice the
    log-likelihood ratio), on the final run. Small (a few units) means the data hardly
    tell the two apart. Returns (that per term index, and for the rivals that fit better
    once refined (``delta_chi2 < 0``: the exchange test's rivals are ranked before their
    refinement) {term index: (rival, its refined shape, the coefficients of the others'
    corrections and its own)}, and the polynomial exchanges of ``_poly_look_alikes``)."""
    cs = [c for c, _ in known]
    # re-grid for the ranking: each timed family's candidate nearest a found change moved
    # to that change's time (at the coarse times an N1 step at 134.6 s, 4.6 s from its
    # nearest knot, ranked below an N1 ramp, and a fan efficiency step fitted in its place);
    # a candidate moved for one found change is not moved again, so two changes near one
    # knot each get a candidate of every family
    moved: dict[int, tuple[_Cand, float]] = {}  # id: (candidate, its coarse change time)
    nearest: dict[int, list[_Cand]] = {}  # found term index: the candidates moved to its time
    for i, ci in enumerate(cs):
        if ci.shape not in TIMED:
            continue
        fams: dict = {}
        for c in library:
            if c.shape in TIMED and id(c) not in moved and all(c is not k for k in cs):
                key = (c.equation, c.kind)
                if key not in fams or abs(c.tau - ci.tau) < abs(fams[key].tau - ci.tau):
                    fams[key] = c
        nearest[i] = list(fams.values())
        for c in nearest[i]:
            moved[id(c)] = (c, c.tau)
            c.tau = ci.tau
    XtX, Xtw, wtw, _ = signatures(*args, *_pack(cs + library), sigs, w, fit)
    rss_keep, rivals = _best_rivals(known, library, XtX, Xtw, wtw)
    out, better = {}, {}
    polys, poly_swaps = _poly_look_alikes(known, library, XtX, Xtw, wtw, states)
    for i, (c, _) in enumerate(known):
        if c.kind == "poly" and c.equation in polys:
            out[i] = polys[c.equation]
    # beside the best-ranked rival, the same equation's other shape (a step for a ramp, a
    # ramp for a step), moved to the found change's time above: the rivals were ranked
    # at their coarse times before the re-grid, where a step between two knots lost to a ramp
    # from the knot before it (an N1 step of 25 rpm/s at 133.3 s and an N2 step of -60 rpm/s
    # at 134.1 s were named ramps from 129.6 and 130.7 s, their steps never refined)
    todo = list(rivals.items())
    for i, ci in enumerate(cs):
        for cj in nearest.get(i, ()):
            if (cj.equation, cj.shape) == (ci.equation, TWIN_SHAPE.get(ci.shape)) and (
                    i not in rivals or cj is not rivals[i][1]):
                todo.append((i, (None, cj)))
    for i, (_, cj) in todo:
        shape = _shape(cj)
        r, b = _refine_rival(known, i, cj, args, sigs, w, fit, grid_s)
        if i not in out or r - rss_keep < out[i]["delta_chi2"]:
            e = _describe(cj, float(b[-1]), 0.0, 0.0)
            out[i] = {"equation": e.equation, "kind": e.kind, "term": e.term, "coefficient": e.coefficient,
                      "unit": e.unit, "t_change": e.t_change, "delta_chi2": float(r - rss_keep)}
            better.pop(i, None)
            if r < rss_keep:
                better[i] = (cj, _shape(cj), b)
        _set_shape(cj, shape, sigs)
    for c, tau in moved.values():
        c.tau = tau
    return out, better, poly_swaps


TWIN_SHAPE = {STEP: RAMP, RAMP: STEP}  # a change's other shape, a look-alike always tried (``_look_alikes``)
TIMED = (STEP, RAMP, SIGSTEP)  # the shapes with a change time (steps, ramps, timed scale errors)


def _poly_look_alikes(known, library, XtX, Xtw, wtw, states=()):
    """For each equation's found polynomial, the other polynomial family of the library in
    that equation (a term with its lower orders, ``_poly_families``) that would best take
    its place on the final run, and ``delta_chi2``, how much worse it fits: removing the
    found polynomial (coefficients theta_I) is, to first order, w + R_I theta_I; the rival
    family is fitted to that with the other found terms. ``XtX``, ``Xtw``: cross products
    over the found terms followed by the library. An N1^3 and an N2^2 move together on an
    operating line: a few units of chi-square say the data hardly tell them apart.
    The exchange offered is the family best by delta_chi2 plus its own-state prior
    (``OWN_STATE_PRIOR``, ``_poly_prior``; the look-alike reported is the best fitting one).
    Returns ({equation: look-alike}, {equation: (delta_chi2 plus the change of the prior,
    the rival family as library indices, the found polynomial's term indices, the others'
    corrections and the rival's coefficients)})."""
    nk = len(known)
    theta = np.array([th for _, th in known])
    rss_keep = wtw - float(np.linalg.solve(XtX[:nk, :nk], Xtw[:nk]) @ Xtw[:nk])
    fams = [tuple(nk + j for j in f) for f in _poly_families(library, 0)]
    out, swaps = {}, {}
    for eq in sorted({c.equation for c, _ in known if c.kind == "poly"}):
        I = [i for i, (c, _) in enumerate(known) if c.kind == "poly" and c.equation == eq]
        found = {tuple(sorted(known[i][0].poly)) for i in I}
        S = [k for k in range(nk) if k not in I]
        y_c = Xtw + XtX[:, I] @ theta[I]
        y_y = wtw + 2.0 * float(theta[I] @ Xtw[I]) + float(theta[I] @ XtX[np.ix_(I, I)] @ theta[I])
        best = swap = None
        cost = _poly_prior([known[i][0] for i in I], states)
        for fam in fams:
            if library[fam[0] - nk].equation != eq or found <= {tuple(sorted(library[j - nk].poly)) for j in fam}:
                continue  # another equation's, or the found polynomial itself or one containing it
            idx = S + list(fam)
            try:
                b = np.linalg.solve(XtX[np.ix_(idx, idx)], y_c[idx])
            except np.linalg.LinAlgError:
                continue
            r = y_y - float(b @ y_c[idx])
            if best is None or r < best[0]:
                best = (r, fam, b)
            rp = r + _poly_prior([library[j - nk] for j in fam], states) - cost
            if swap is None or rp < swap[0]:
                swap = (rp, fam, b)
        if best is not None:
            rp, fam, b = swap
            swaps[eq] = (float(rp - rss_keep), tuple(j - nk for j in fam), I, b)
            r, fam, b = best
            cs = [library[j - nk] for j in fam]
            top = _poly_effects(cs, b[len(S):], np.zeros((len(cs), len(cs))))
            out[eq] = {"equation": eq, "kind": "poly", "term": " + ".join(e.term for e in top),
                       "coefficient": top[0].coefficient, "unit": top[0].unit, "t_change": None,
                       "expression": top[0].expression, "delta_chi2": float(r - rss_keep)}
            if r < rss_keep and cost == 0.0 and _poly_prior(cs, states) > 0.0:
                out[eq]["own_state_prior"] = OWN_STATE_PRIOR  # it fits better, by less than the prior
    return out, swaps


def _swap(known, library, XtX, Xtw, wtw, args, sigs, w, fit, grid_s, refused):
    """The best exchange of one found term (not a polynomial) for another single candidate,
    judged on the filter run with the found terms entered, where the linearization is
    taken near the true trajectory (round 0's is taken on the nominal one, and for a large
    effect it can prefer a look-alike: a fan efficiency ramp read as a plain ramp in
    d(N1)/dt). Returns (new known list, key) if a rival fits better than keeping the term
    (``_best_rivals``; the caller confirms it on the next filter run), else None. A rival
    whose refined coefficient is a lag that leads (``_unphysical``) is passed over."""
    rss_keep, rivals = _best_rivals(known, library, XtX, Xtw, wtw, refused)
    better = sorted(((r, i, cj) for i, (r, cj) in rivals.items() if r < rss_keep), key=lambda b: b[0])
    for _, i, cj in better:
        others = [kc for k, kc in enumerate(known) if k != i]
        _, b = _refine_rival(known, i, cj, args, sigs, w, fit, grid_s)
        if _unphysical(cj, float(b[-1])):
            continue
        new_known = [(c, th_c + float(b[k])) for k, (c, th_c) in enumerate(others)] + [(cj, float(b[-1]))]
        return new_known, (id(known[i][0]), id(cj))
    return None


