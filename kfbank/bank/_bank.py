"""The filter bank: one filter per hypothesis, stacked on the leading axis M.

Two modes behind one interface (``BankConfig.mode``):

- ``"constant-gain"`` (the seed's engine method): nonlinear prediction through the model;
  the gain K and innovation covariance S of each hypothesis come from the discrete Riccati
  equation of its linearization at the centre of the operating-point band it is in
  (``scipy.linalg.solve_discrete_are``), held while the operating point stays in the band
  and switched with hysteresis when it leaves; computed once per (band, dropout pattern)
  and cached.
- ``"ekf"``: extended Kalman filter, covariance propagated each step through the ZOH of
  the model's Jacobians, Joseph-form update, symmetrized.

Per sample, :meth:`Bank.step` returns the log-likelihood of the sample under every
hypothesis (``logpdf_whitened``, the one Gaussian log-density of kfbank). A sample with
missing channels updates with the channels present; a gap predicts across it.
"""
from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np
from scipy.linalg import solve_discrete_are

from .._errors import ConfigError, NumericalError
from .._linalg import chol, chol_logdet, chol_solve, logpdf_whitened, symmetrize, tri_inverse, whiten
from ..models._discretize import check_dt, zoh
from ..models._hypotheses import Hypothesis
from ._kernels import CG_BAND, CG_DONE, cg_predict, cg_step, cg_update, hold, inputs, next_band

__all__ = ["Bank", "BankConfig", "BankState", "GainTable", "StepOutput"]

MODES = ("constant-gain", "ekf")
INPUT_HOLDS = ("mean", "previous")


_DARE_CACHE: OrderedDict[bytes, np.ndarray] = OrderedDict()
DARE_CACHE_SIZE = 4096  # solutions kept (a 5-state solution is 200 bytes)
_DARE_LOCK = threading.Lock()  # pipelines may run in threads of one process


def _dare_key(Ad, H, Q, R) -> bytes:
    return b"".join(np.ascontiguousarray(a, float).tobytes() + repr(a.shape).encode() for a in (Ad, H, Q, R))


def _dare(Ad: np.ndarray, H: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The steady-state prior covariance of the filter of (Ad, H, Q, R): ``_dare_many`` of
    one problem, the (read-only) array the process-wide cache holds."""
    key = _dare_key(Ad, H, Q, R)
    with _DARE_LOCK:
        P = _DARE_CACHE.get(key)
    if P is None:
        P = _dare_many(Ad[None], H[None], Q[None], R[None])[0]
        with _DARE_LOCK:
            P = _DARE_CACHE.get(key, P)
    return P


def _dare_many(Ad: np.ndarray, H: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The steady-state prior covariances (B, n, n) of the filters of (Ad, H, Q, R)
    (B, ...): the stabilizing solutions of the discrete Riccati equations
    ``P = Ad P Ad^T - Ad P H^T (H P H^T + R)^-1 H P Ad^T + Q``, symmetrized.

    Solved together by the structure-preserving doubling algorithm (Chu, Fan, Lin and
    Wang 2004; ``_sda``), each problem iterated until its own update is 1e-12 of its
    solution (it converges quadratically: the next update would be at rounding level),
    so a problem's answer does not depend on the others solved with it; a problem that
    does not converge in ``SDA_MAX_ITER`` goes to ``scipy.linalg.solve_discrete_are``. On
    the reference engine's 36 bands: 4.2 ms for all beside scipy's 48.5 ms, 10 iterations
    at 67 Hz (14 at 1 kHz), within 5e-14 of scipy's, the Riccati residual 7e-16 of P
    beside scipy's 4e-15 (a test holds the agreement).

    Solutions are kept process-wide, keyed by the exact bytes of the four matrices: the
    same linearization (another hypothesis, another pipeline of the same model, the next
    recording replayed) is solved once; a key is the problem itself, so a hit is always
    the right answer."""
    keys = [_dare_key(*args) for args in zip(Ad, H, Q, R)]
    out = np.empty((len(keys),) + Ad.shape[1:])
    todo = []
    with _DARE_LOCK:
        for j, key in enumerate(keys):
            P = _DARE_CACHE.get(key)
            if P is None:
                todo.append(j)
            else:
                _DARE_CACHE.move_to_end(key)
                out[j] = P
    if todo:
        t = np.array(todo)
        X, stuck = _sda(Ad[t], H[t], Q[t], R[t])
        for q in stuck:
            j = todo[q]
            X[q] = symmetrize(solve_discrete_are(Ad[j].T, H[j].T, Q[j], R[j]))
        out[t] = X
        with _DARE_LOCK:
            for q, j in enumerate(todo):
                P = X[q].copy()
                P.setflags(write=False)
                _DARE_CACHE[keys[j]] = P
            while len(_DARE_CACHE) > DARE_CACHE_SIZE:
                _DARE_CACHE.popitem(last=False)
    return out


SDA_TOL = 1e-12  # an update this small relative to the solution ends a problem's iteration
SDA_MAX_ITER = 64


def _sda(Ad, H, Q, R):
    """The doubling iteration of ``_dare_many`` for the control-form equation
    ``X = a^T X a - a^T X b (R + b^T X b)^-1 b^T X a + Q`` with a = Ad^T, b = H^T:
    ``A0 = a, G0 = b R^-1 b^T, X0 = Q``; with ``W = I + G X``:
    ``A <- A W^-1 A``, ``G <- G + A W^-1 G A^T``, ``X <- X + A^T X W^-1 A`` (X -> the
    solution). Returns (X (B, n, n), indices of the problems not converged)."""
    n = Ad.shape[-1]
    A = np.ascontiguousarray(np.swapaxes(Ad, 1, 2), float)
    G = symmetrize(np.swapaxes(H, 1, 2) @ chol_solve(chol(R, "measurement noise R"), H))
    X = np.array(Q, float)
    eye = np.eye(n)
    live = np.arange(len(A))
    for _ in range(SDA_MAX_ITER):
        if not live.size:
            break
        a, g, x = A[live], G[live], X[live]
        W = eye + g @ x
        WA = np.linalg.solve(W, a)
        WG = np.linalg.solve(W, g)
        xn = symmetrize(x + np.swapaxes(a, 1, 2) @ x @ WA)
        G[live] = symmetrize(g + a @ WG @ np.swapaxes(a, 1, 2))
        A[live] = a @ WA
        X[live] = xn
        step = np.max(np.abs(xn - x), axis=(1, 2))
        live = live[~(step <= SDA_TOL * np.max(np.abs(xn), axis=(1, 2)))]  # NaN stays live
    return X, live


def _distinct_rows(*arrays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows (leading axis) of the arrays taken together: (index of the first of each
    distinct row, the distinct row of every row). The bank's hypotheses mostly share
    their linearization: one comparison finds that; otherwise rows are told apart by
    their bytes."""
    key = np.concatenate([np.ascontiguousarray(a, float).reshape(a.shape[0], -1) for a in arrays], axis=1)
    if (key == key[0]).all():
        return np.zeros(1, np.int64), np.zeros(key.shape[0], np.int64)
    seen: dict[bytes, int] = {}
    back = np.array([seen.setdefault(r.tobytes(), len(seen)) for r in key], np.int64)
    first = np.array([int(np.flatnonzero(back == q)[0]) for q in range(len(seen))], np.int64)
    return first, back


@dataclass(frozen=True, kw_only=True)
class BankConfig:
    """How the bank filters.

    mode: ``constant-gain`` or ``ekf``. band_width: width of the gain-schedule bands in
    the model's operating-point unit (percent corrected fan speed for the turbofan).
    hysteresis: how far past its band edge the operating point must go before the gain
    switches. input_hold: the input over a sample interval, ``mean`` of the inputs at its
    two ends (default; the flowmeter reads a moving valve) or ``previous`` (textbook ZOH).
    """

    mode: str = "constant-gain"
    band_width: float = 2.0
    hysteresis: float = 0.25
    input_hold: str = "mean"

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"bank mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.input_hold not in INPUT_HOLDS:
            raise ConfigError(f"input_hold must be one of {', '.join(INPUT_HOLDS)}, got {self.input_hold!r}")
        if not (self.band_width > 0 and np.isfinite(self.band_width)):
            raise ConfigError(f"band_width must be > 0, got {self.band_width!r}")
        if not (0 <= self.hysteresis < self.band_width):
            raise ConfigError(f"hysteresis must be in [0, band_width), got {self.hysteresis!r}")


class BankState(NamedTuple):
    """x (M, n) filtered states; P (M, n, n) their covariance (EKF) or the band's prior
    covariance (constant gain); band (M,) gain-schedule band; u (nu,) last input."""

    x: np.ndarray
    P: np.ndarray
    band: np.ndarray
    u: np.ndarray
    gains: object = None  # the gains of the last full-channel update (reused while the band holds)


class StepOutput(NamedTuple):
    """ll (M,) log-likelihood of the sample; nis (M,) normalized innovation squared;
    z (M, m) innovation over its standard deviation (NaN where a channel was missing);
    w (M, ms) whitened innovation L^-1 nu over the channels present; logdet (M,) log det S."""

    ll: np.ndarray
    nis: np.ndarray
    z: np.ndarray
    w: np.ndarray
    logdet: np.ndarray


class _Gains(NamedTuple):
    K: np.ndarray  # (M, n, ms)
    W: np.ndarray  # (M, ms, ms) inverse Cholesky factor of S
    logdet: np.ndarray  # (M,)
    sd: np.ndarray  # (M, ms) sqrt(diag S)
    idx: np.ndarray  # (ms,) channels used


def _gains_of(P, H, Rr, idx, rows) -> _Gains:
    """The constant gains of filters with prior covariances P (F, n, n), output matrices H
    (F, ms, n) and noise Rr (F, ms, ms) over the channels ``idx``, for the hypotheses whose
    filter is ``rows`` (each an index into F): K = P H' S^-1, the inverse Cholesky factor of
    S = H P H' + Rr, log det S, sqrt(diag S)."""
    S = symmetrize(H @ P @ np.swapaxes(H, 1, 2) + Rr)
    L = chol(S, "innovation covariance S")
    K = np.swapaxes(chol_solve(L, H @ P), 1, 2)  # P H^T S^-1
    return _Gains(np.ascontiguousarray(K[rows]), np.ascontiguousarray(np.tril(tri_inverse(L))[rows]),
                  chol_logdet(L)[rows], np.ascontiguousarray(np.sqrt(np.diagonal(S, axis1=1, axis2=2))[rows]),
                  idx.astype(np.int64))


class Bank:
    """A bank of filters over ``hypotheses`` of ``model`` at sample time ``dt``.

    Holds sizes, the parameter matrix and the gain cache; the filter state lives in
    :class:`BankState`, advanced by :meth:`step`.
    """

    def __init__(self, model, hypotheses: Sequence[Hypothesis], dt: float,
                 config: BankConfig | None = None, *, compiled: bool | None = None) -> None:
        self.model = model
        self.hypotheses = tuple(hypotheses)
        if not self.hypotheses:
            raise ConfigError("a bank needs at least one hypothesis")
        self.names = tuple(h.name for h in self.hypotheses)
        self.dt = check_dt(dt)
        self.config = config or BankConfig()
        self.params = np.stack([model.parameters(h) for h in self.hypotheses])  # (M, n_p)
        self.M = len(self.hypotheses)
        self.n = len(model.states)
        self.nu = len(model.inputs)
        self.m = len(model.outputs)
        self.Qd = np.asarray(model.process_noise(self.dt), float)
        self.R = np.asarray(model.measurement_noise(), float)
        self.Ru = np.asarray(model.input_noise(), float) if hasattr(model, "input_noise") else np.zeros((self.nu, self.nu))
        self._band_P: dict[int, np.ndarray] = {}
        self._band_lin: dict[int, tuple] = {}
        self._gains: dict[tuple, _Gains] = {}
        self._mean_hold = self.config.input_hold == "mean"
        self._scheduled = bool(getattr(model, "scheduled", True))
        # the model's compiled kernels (``models._compiled``), where it has them (compiled
        # None; True requires them, False steps through the model's Python interface): the
        # constant-gain step in one compiled call, the same bits
        tables = getattr(model, "compiled", None) if self.config.mode != "ekf" else None
        if compiled and tables is None:
            raise ConfigError("a compiled step needs the constant-gain bank and a model with compiled kernels")
        self._tb = tables(self.dt) if tables is not None and compiled is not False else None

    # ---- gain schedule ---------------------------------------------------------
    def band_of(self, sigma: np.ndarray) -> np.ndarray:
        return np.floor(np.asarray(sigma) / self.config.band_width).astype(np.int64)

    def _linearization(self, band: int):
        """(Ad, Bd, H, Dm, Q, R) of every hypothesis at the centre of ``band``."""
        first, back, lin = self._compact_linearization(band)
        return tuple(a[back] for a in lin)

    def _compact_linearization(self, band: int):
        """(first, back, (Ad, Bd, H, Dm, Q, R) of the distinct linearizations): the
        hypotheses mostly share theirs (a sensor bias or a health change moves the model,
        not its slopes), so each distinct one is discretized, solved and inverted once;
        back (M,) maps every hypothesis to its own."""
        if band not in self._band_lin:
            self._linearize_bands([band])
        return self._band_lin[band]

    def _linearize_bands(self, bands) -> None:
        """The linearizations of many bands at once (the bands not cached yet; one band is
        ``_compact_linearization``'s): the model's Jacobians of every (band, hypothesis) in
        one call and one ZOH of all their distinct linearizations, per band the same arrays
        as one band alone (row by row the same arithmetic; a test holds them equal)."""
        todo = [int(b) for b in bands if int(b) not in self._band_lin]
        if not todo:
            return
        B, M = len(todo), self.M
        pts = [self.model.schedule_point((b + 0.5) * self.config.band_width) for b in todo]
        X = np.repeat(np.stack([np.asarray(x0, float) for x0, _ in pts]), M, axis=0)
        U = np.repeat(np.stack([np.asarray(u0, float) for _, u0 in pts]), M, axis=0)
        P = np.tile(self.params, (B, 1))
        Fx, Fu, Hx, Hu = self.model.jacobians(X, U, P)
        own = getattr(self.model, "transition_jacobians", None)
        if own is not None:
            Ad_all, Bd_all = own(X, U, P, self.dt)
        firsts, backs = [], []
        for i in range(B):
            r = slice(i * M, (i + 1) * M)
            f, bk = (_distinct_rows(Ad_all[r], Bd_all[r], Hx[r], Hu[r]) if own is not None
                     else _distinct_rows(Fx[r], Fu[r], Hx[r], Hu[r]))
            firsts.append(f)
            backs.append(bk)
        sel = np.concatenate([i * M + f for i, f in enumerate(firsts)])
        Ad, Bd = (Ad_all[sel], Bd_all[sel]) if own is not None else zoh(Fx[sel], Fu[sel], self.dt)
        Hs, Hus = Hx[sel], Hu[sel]
        Q = symmetrize(self.Qd + Bd @ self.Ru @ np.swapaxes(Bd, 1, 2))
        Rr = symmetrize(self.R + Hus @ self.Ru @ np.swapaxes(Hus, 1, 2))
        at = 0
        for b, f, bk in zip(todo, firsts, backs):
            q = slice(at, at + len(f))
            at += len(f)
            self._band_lin[b] = (f, bk, (Ad[q], Bd[q], Hs[q], Hus[q], Q[q], Rr[q]))

    def prefill(self, bands, mask) -> None:
        """The gains of every hypothesis in each of ``bands`` (all of them in that band) for
        the channels ``mask``, as ``_gains_for`` computes them band by band, computed
        together (``_linearize_bands``; one innovation covariance, Cholesky factor and gain
        of all the bands' distinct filters): the pipeline fills its table with the whole
        operating range before the first sample, so no band is computed while samples
        wait."""
        mask = np.asarray(mask, bool)
        key = lambda b: (np.full(self.M, b, np.int64).tobytes(), mask.tobytes())  # noqa: E731 (_gains_for's)
        todo = [int(b) for b in bands if key(int(b)) not in self._gains]
        if not todo:
            return
        self._linearize_bands(todo)
        need = [b for b in todo if b not in self._band_P]
        if need:  # the DAREs of all the bands' distinct linearizations in one call
            lins = [self._compact_linearization(b)[2] for b in need]
            try:
                P_all = _dare_many(*(np.concatenate([lin[i] for lin in lins]) for i in (0, 2, 4, 5)))
            except (ValueError, np.linalg.LinAlgError, NumericalError) as exc:
                raise NumericalError(f"no steady-state gain in bands {need[0]} .. {need[-1]}: {exc}") from None
            at = 0
            for b, lin in zip(need, lins):
                self._band_P[b] = P_all[at:at + len(lin[0])]
                at += len(lin[0])
        idx = np.flatnonzero(mask)
        Ps, Hs, Rs, sizes = [], [], [], []
        for b in todo:
            _, _, (_, _, Hb, _, _, Rb) = self._compact_linearization(b)
            Ps.append(self._compact_covariance(b))
            Hs.append(Hb[:, idx])
            Rs.append(Rb[:, idx][:, :, idx])
            sizes.append(len(Hb))
        P, H, Rr = (np.concatenate(a) for a in (Ps, Hs, Rs))
        starts = np.cumsum([0] + sizes[:-1])  # every band's hypotheses: their rows of the distinct filters
        rows = np.concatenate([at + self._compact_linearization(b)[1] for b, at in zip(todo, starts)])
        g = _gains_of(P, H, Rr, idx, rows)
        for i, b in enumerate(todo):
            q = slice(i * self.M, (i + 1) * self.M)
            self._gains[key(b)] = _Gains(*(np.ascontiguousarray(a[q]) for a in g[:4]), g.idx)

    def band_covariance(self, band: int) -> np.ndarray:
        """Steady-state prior covariance (M, n, n) of each hypothesis' filter in ``band``
        (DARE), solved once per distinct linearization."""
        return self._compact_covariance(band)[self._compact_linearization(band)[1]]

    def _compact_covariance(self, band: int) -> np.ndarray:
        """The DARE solutions of the distinct linearizations of ``band``."""
        P = self._band_P.get(band)
        if P is None:
            first, _, (Ad, _, H, _, Q, Rr) = self._compact_linearization(band)
            try:
                P = _dare_many(Ad, H, Q, Rr)
            except (ValueError, np.linalg.LinAlgError, NumericalError) as exc:
                raise NumericalError(f"no steady-state gain in band {band}: {exc}") from None
            self._band_P[band] = P
        return P

    def _gains_for(self, bands: np.ndarray, mask: np.ndarray) -> _Gains:
        key = (bands.tobytes(), mask.tobytes())
        g = self._gains.get(key)
        if g is None:
            idx = np.flatnonzero(mask)
            ub = np.unique(bands)
            # the distinct filters: (band, distinct linearization of that band)
            Ps, Hs, Rs = [], [], []
            back = np.empty(self.M, np.int64)
            for b in ub:  # once per cache entry
                sel = np.flatnonzero(bands == b)
                first, bk, (_, _, Hb, _, _, Rb) = self._compact_linearization(int(b))
                Pb = self._compact_covariance(int(b))
                used = np.unique(bk[sel])
                back[sel] = sum(len(a) for a in Ps) + np.searchsorted(used, bk[sel])
                Ps.append(Pb[used])
                Hs.append(Hb[used][:, idx])
                Rs.append(Rb[used][:, idx][:, :, idx])
            P, H, Rr = (np.concatenate(a) if len(a) > 1 else a[0] for a in (Ps, Hs, Rs))
            g = _gains_of(P, H, Rr, idx, back)
            self._gains[key] = g
        return g

    # ---- filtering -------------------------------------------------------------
    def init(self, u: np.ndarray, y: np.ndarray) -> BankState:
        """Start every filter from the model's initial state for the first sample."""
        x0 = np.asarray(self.model.initial_state(np.asarray(u, float), np.asarray(y, float)), float)
        X = np.broadcast_to(x0, (self.M, self.n)).copy()
        sigma = self.model.operating_point(X, np.broadcast_to(u, (self.M, self.nu)))
        band = self.band_of(sigma)
        P = np.empty((self.M, self.n, self.n))
        for b in np.unique(band):
            P[band == b] = self.band_covariance(int(b))[band == b]
        return BankState(X, P, band, np.asarray(u, float).copy())

    def _hold(self, state: BankState, u: np.ndarray) -> np.ndarray:
        return hold(state.u, u, self.M, self._mean_hold)

    def predict(self, state: BankState, u: np.ndarray) -> BankState:
        """Advance one sample interval without a measurement (a gap in ``seq``)."""
        u = np.asarray(u, float)
        uh = self._hold(state, u)
        x = self.model.predict(state.x, uh, self.params, self.dt)
        if self.config.mode == "ekf":
            Ad, Bd = self._transition(state.x, uh)
            P = symmetrize(Ad @ state.P @ np.swapaxes(Ad, 1, 2) + self.Qd + Bd @ self.Ru @ np.swapaxes(Bd, 1, 2))
        else:
            P = state.P
        return BankState(x, P, state.band, u.copy())

    def _transition(self, x, uh):
        """Discrete transition Jacobians (M, n, n), (M, n, nu): the model's own where it has
        them (``transition_jacobians``), else the ZOH of its continuous Jacobians."""
        own = getattr(self.model, "transition_jacobians", None)
        if own is not None:
            return own(x, uh, self.params, self.dt)
        Fx, Fu, _, _ = self.model.jacobians(x, uh, self.params)
        return zoh(Fx, Fu, self.dt)

    def step(self, state: BankState, u: np.ndarray, y: np.ndarray,
             mask: np.ndarray | None = None, *, known: tuple[np.ndarray, np.ndarray] | None = None,
             follow: tuple[int, int] | None = None) -> tuple[BankState, StepOutput]:
        """One sample: predict over the interval, update with the channels present.

        ``u`` (nu,), ``y`` (m,) as measured; ``mask`` (m,) True where y is present
        (default: where y is finite). ``known``: (dx (n,), dy (m,)) effects known to be in
        the data and not in the model (the gap workflow's found terms), added to every
        filter's predicted state over this interval and predicted outputs. ``follow``:
        (row, leader): in constant-gain mode row takes leader's gain-schedule band instead
        of its own (the pipeline's base filter while another model is in force: the
        detector sizes that model by the difference of the two filters' innovations, which
        is linear in the size only while their gains are the same)."""
        u = np.array(u, float)
        y = np.asarray(y, float)
        if mask is not None:
            mask = np.asarray(mask, bool)
        g = state.gains
        if self._tb is not None:  # constant gain with the model's compiled kernels
            dx, dy = (None, None) if known is None else self._known(known)
            frow, flead = (-1, -1) if follow is None else (int(follow[0]), int(follow[1]))
            cfg = self.config
            predicted = None  # (xp, yhat, band, changed) once the compiled step has them
            if g is not None and (mask is None or mask.all()):  # the common sample: one call
                M, m = self.M, self.m
                band = np.empty(M, np.int64) if self._scheduled else state.band
                x, ll, nis, w, z = np.empty((M, self.n)), np.empty(M), np.empty(M), np.empty((M, m)), np.empty((M, m))
                done = cg_step(self._tb, self._scheduled, state.x, state.u, u, y, self.params, self.dt,
                               self._mean_hold, state.band, cfg.band_width, cfg.hysteresis, frow, flead, dx, dy,
                               g.idx, g.K, g.W, g.logdet, g.sd, band, x, ll, nis, w, z, mask is None)
                if done == CG_DONE:
                    return BankState(x, state.P, band, u, g), StepOutput(ll, nis, z, w, g.logdet)
                if done == CG_BAND:  # the prediction is made: x holds xp, w yhat
                    predicted = (x, w, band, True)
        mask = np.isfinite(y) if mask is None else mask
        present = np.count_nonzero(mask)
        if self.config.mode == "ekf" or present == 0:
            return self._step_general(state, u, y, mask, known)
        full = present == self.m
        if self._tb is not None:  # a dropout, or a band changed: the prediction, then its bands' gains
            xp, yhat, band, changed = predicted or cg_predict(
                self._tb, self._scheduled, state.x, state.u, u, self.params, self.dt, self._mean_hold,
                state.band, cfg.band_width, cfg.hysteresis, frow, flead, dx, dy, self.m)
        else:  # through the model's Python interface: a handful of calls per sample
            uh, U = inputs(state.u, u, self.M, self._mean_hold)
            xp = self.model.predict(state.x, uh, self.params, self.dt)
            if known is not None:
                xp = xp + known[0]
            yhat = self.model.h(xp, U, self.params)
            if known is not None:
                yhat = yhat + known[1]
            if self._scheduled:
                band, changed = next_band(state.band, self.model.operating_point(xp, U),
                                          self.config.band_width, self.config.hysteresis)
                if follow is not None:
                    band[follow[0]] = band[follow[1]]
                    changed = changed or band[follow[0]] != state.band[follow[0]]
            else:  # a model without a schedule has one band
                band, changed = state.band, False
        g = state.gains if (full and not changed and state.gains is not None) else self._gains_for(band, mask)
        x, ll, nis, w, z = cg_update(xp, yhat, y, g.idx, g.K, g.W, g.logdet, g.sd, self.m)
        P = self._band_prior(band) if changed else state.P
        return BankState(x, P, band, u, g if full else None), StepOutput(ll, nis, z, w, g.logdet)

    def _known(self, known):
        """(dx (M, n), dy (M, m)): ``step``'s known effects as the compiled step takes them."""
        return tuple(np.ascontiguousarray(np.broadcast_to(np.asarray(a, float), (self.M, k)))
                     for a, k in zip(known, (self.n, self.m)))

    def _step_general(self, state: BankState, u: np.ndarray, y: np.ndarray, mask: np.ndarray, known=None):
        """EKF mode, and samples with nothing measured."""
        pred = self.predict(state, u)
        if known is not None:
            pred = pred._replace(x=pred.x + known[0])
        U = np.broadcast_to(u, (self.M, self.nu)).copy()
        z_full = np.full((self.M, self.m), np.nan)
        if not mask.any():  # nothing measured: the prediction stands
            return pred, StepOutput(np.zeros(self.M), np.zeros(self.M), z_full,
                                    np.zeros((self.M, 0)), np.zeros(self.M))
        yhat = self.model.h(pred.x, U, self.params)
        if known is not None:
            yhat = yhat + known[1]
        return self._ekf_update(pred, U, y, yhat, mask, z_full)

    def _band_prior(self, band: np.ndarray) -> np.ndarray:
        P = np.empty((self.M, self.n, self.n))
        for b in np.unique(band):
            P[band == b] = self.band_covariance(int(b))[band == b]
        return P

    def _ekf_update(self, pred: BankState, U, y, yhat, mask, z_full):
        idx = np.flatnonzero(mask)
        _, _, Hx, Hu = self.model.jacobians(pred.x, U, self.params)
        H = Hx[:, idx]
        Rr = (self.R + Hu @ self.Ru @ np.swapaxes(Hu, 1, 2))[:, idx][:, :, idx]
        P = pred.P
        S = symmetrize(H @ P @ np.swapaxes(H, 1, 2) + Rr)
        L = chol(S, "innovation covariance S")
        K = np.swapaxes(chol_solve(L, H @ P), 1, 2)
        nu = y[idx] - yhat[:, idx]
        w = whiten(L, nu)
        logdet = chol_logdet(L)
        ll = logpdf_whitened(w, logdet)
        x = pred.x + np.einsum("mij,mj->mi", K, nu)
        IKH = np.eye(self.n) - K @ H
        Pn = symmetrize(IKH @ P @ np.swapaxes(IKH, 1, 2) + K @ Rr @ np.swapaxes(K, 1, 2))
        z_full[:, idx] = nu / np.sqrt(np.diagonal(S, axis1=1, axis2=2))
        return BankState(x, Pn, pred.band, pred.u), StepOutput(ll, np.einsum("mi,mi->m", w, w), z_full, w, logdet)


class GainTable:
    """The gains of every (band, dropout pattern) met so far, in dense arrays for the
    pipeline's compiled loop: ``slot_of[band - b_lo, pattern]`` is the slot of K, W,
    logdet, sd (-1: not computed yet). A pattern is the bit set of the channels present
    (bit j: output j); ``pidx[pattern, :pms[pattern]]`` are their indices. Entries come
    from :meth:`Bank._gains_for` (the one DARE/gain computation), once each."""

    MAX_OUTPUTS = 12  # 2^m patterns are indexed directly

    def __init__(self, bank: Bank) -> None:
        if bank.m > self.MAX_OUTPUTS:
            raise ConfigError(f"a gain table indexes 2^m dropout patterns; m = {bank.m} > {self.MAX_OUTPUTS}")
        self.bank = bank
        M, n, m = bank.M, bank.n, bank.m
        P = 1 << m
        self.pidx = np.zeros((P, m), np.int64)
        self.pms = np.zeros(P, np.int64)
        for pat in range(P):
            idx = [j for j in range(m) if pat >> j & 1]
            self.pidx[pat, :len(idx)] = idx
            self.pms[pat] = len(idx)
        self.b_lo = 0
        self.slot_of = np.full((0, P), -1, np.int64)
        self.used = 0
        self.K = np.zeros((4, M, n, m))
        self.W = np.zeros((4, M, m, m))
        self.logdet = np.zeros((4, M))
        self.sd = np.ones((4, M, m))

    def prefill_range(self, operating_range) -> None:
        """Every band of ``operating_range`` (the model's range of the operating point),
        every channel present, in the table before the first sample: ``Bank.prefill``
        computes them together (the same entries as band by band), then one ``ensure``."""
        bank = self.bank
        lo, hi = bank.band_of(np.asarray(operating_range, float))
        bands = np.arange(int(lo), int(hi) + 1)
        bank.prefill(bands, np.ones(bank.m, bool))
        self.ensure(bands, (1 << bank.m) - 1)

    def ensure(self, bands: np.ndarray, pattern: int) -> None:
        """Compute the entries of ``pattern`` for every band in ``bands`` not in the table
        (in ascending band order; the table grows once for all of them)."""
        rows = self.slot_of.shape[0]
        todo = [int(b) for b in np.unique(np.asarray(bands, np.int64))
                if not (0 <= int(b) - self.b_lo < rows and self.slot_of[int(b) - self.b_lo, pattern] >= 0)]
        if not todo:
            return
        bank = self.bank
        mask = np.array([bool(pattern >> j & 1) for j in range(bank.m)])
        gains = [bank._gains_for(np.full(bank.M, b, np.int64), mask) for b in todo]
        lo, hi = todo[0], todo[-1] + 1
        if rows:
            lo, hi = min(lo, self.b_lo), max(hi, self.b_lo + rows)
        if rows == 0 or lo < self.b_lo or hi > self.b_lo + rows:  # widen the band range
            table = np.full((hi - lo, self.slot_of.shape[1]), -1, np.int64)
            if rows:
                table[self.b_lo - lo:self.b_lo - lo + rows] = self.slot_of
            self.slot_of, self.b_lo = table, lo
        if self.used + len(todo) > self.K.shape[0]:  # grow the slots: to what is needed, at least double
            cap = max(self.used + len(todo), 2 * self.K.shape[0])
            self.K, self.W, self.logdet, self.sd = (self._grown(a, cap, fill) for a, fill in
                                                    ((self.K, 0.0), (self.W, 0.0), (self.logdet, 0.0), (self.sd, 1.0)))
        for b, g in zip(todo, gains):
            s, ms = self.used, g.idx.size
            self.K[s, :, :, :ms] = g.K
            self.W[s, :, :ms, :ms] = g.W
            self.logdet[s] = g.logdet
            self.sd[s, :, :ms] = g.sd
            self.slot_of[b - self.b_lo, pattern] = s
            self.used += 1

    def _grown(self, a: np.ndarray, cap: int, fill: float) -> np.ndarray:
        out = np.empty((cap,) + a.shape[1:])
        out[:self.used] = a[:self.used]
        out[self.used:] = fill
        return out
