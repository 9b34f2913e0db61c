"""A sensor whose noise wanders, carried as a state of a second filter on the innovations.

The nominal filter's model has each sensor's noise white. Where a reading's noise also
wanders, b(k+1) = phi b(k) + eta(k), eta ~ N(0, q) (the sensor's units), the filter's
innovations are its white innovations plus the wander's innovation signature, the same
recursion as a candidate term's offset (``_sensitivity``):

    r_b(k) = H_k e(k) + E b(k),   e(k+1) = A_k (e(k) - K_k r_b(k))

(E picks the wandering channels). So the whitened innovations w = W r are the output of a
linear system with the state z = (e, b), driven by eta, plus white unit noise:

    z(k+1) = F_k z(k) + (0, eta),   F_k = [[A - A K H, -A K E], [0, diag(phi)]],
    w(k) = W_k [H_k, E] z(k) + v(k),   v ~ N(0, I).

Its constant-gain Kalman filter (one discrete Riccati solution per band of the nominal
filter) turns w into white innovations, and the same filter run on each candidate's
signature is GLS: the regression of the filtered innovations on the filtered signatures
(the regressors through the filter that whitens the noise). The wander's phi and q are
fitted by maximum likelihood of that filter (``fit_wander``).

A per-channel AR of the innovations does not do this: the nominal filter takes the wander
into its states, and so into the other channels' innovations, through dynamics whose
zeros lie near the unit circle. On an independent stand's recording whose Ps3 reading
carries AR(0.95) noise twice its white noise, and nothing else, a Ps3 scale step at a
random time had a mean F of 20 under each channel's AR(5), 9 under each channel's
AR(150), 3.4 under an AR(20) of all channels together, 2.2 through this filter, and 0.4
on the same recording without the wander (session 37's notes, benchmarks.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.linalg import solve_discrete_are
from scipy.optimize import minimize

from ..bank._bank import _sda

__all__ = ["ColourFilter", "Wander", "fit_wander"]


@dataclass(frozen=True)
class Wander:
    """The wander of the readings of ``channels`` (output indices): per sample,
    b(k+1) = phi b(k) + eta(k), eta ~ N(0, q), in the sensor's units."""
    channels: tuple[int, ...]
    phi: tuple[float, ...]
    q: tuple[float, ...]

    def sigma(self) -> np.ndarray:
        """Each wander's standard deviation (the sensor's units)."""
        return np.sqrt(np.asarray(self.q) / (1.0 - np.asarray(self.phi) ** 2))

    def time_constant(self, dt: float) -> np.ndarray:
        """Each wander's correlation time (s): -dt / ln(phi)."""
        return -dt / np.log(np.asarray(self.phi))


class ColourFilter:
    """The second filter of the module docstring for one run of the nominal filter: its
    bands' matrices (``band`` (N,) into A, K, H, W as ``_gap._run_filter`` gives them) and
    ``valid`` (N,), the samples whose innovations exist (at the others the filter
    predicts only and its output is zero)."""

    def __init__(self, wander: Wander, band, A, K, H, W, valid):
        nb, n, _ = A.shape
        m = H.shape[1]
        nc = len(wander.channels)
        n2 = n + nc
        self.wander, self.band, self.valid = wander, np.asarray(band, np.int64), np.asarray(valid, bool)
        E = np.zeros((m, nc))
        E[list(wander.channels), range(nc)] = 1.0
        Q = np.zeros((n2, n2))
        Q[n:, n:] = np.diag(wander.q)
        self.F = np.zeros((nb, n2, n2))
        self.H2 = np.zeros((nb, m, n2))
        self.K2 = np.zeros((nb, n2, m))
        self.L = np.zeros((nb, m, m))  # S2^-1/2 (the inverse of its Cholesky factor)
        self.logdet = np.zeros(nb)
        used = np.unique(self.band)
        for b in used:
            F = self.F[b]
            F[:n, :n] = A[b] - A[b] @ K[b] @ H[b]
            F[:n, n:] = -A[b] @ K[b] @ E
            F[n:, n:] = np.diag(wander.phi)
            self.H2[b] = W[b] @ np.hstack([H[b], E])
        # the error block has no drive of its own (the nominal filter's innovations are
        # white under its model): a zero block, which the Riccati solvers take. All bands
        # at once by the bank's doubling iteration (a tenth of scipy's time on the 18
        # bands of a 200 s recording; fit_wander solves them at every step), scipy's
        # solver for any that does not converge
        I = np.eye(m)
        P, stuck = _sda(self.F[used], self.H2[used], np.broadcast_to(Q, (len(used), n2, n2)),
                        np.broadcast_to(I, (len(used), m, m)))
        for q in stuck:
            b = used[q]
            P[q] = solve_discrete_are(self.F[b].T, self.H2[b].T, Q, I)
        for q, b in enumerate(used):
            Hb = self.H2[b]
            S = Hb @ P[q] @ Hb.T + I
            C = np.linalg.cholesky(S)
            self.K2[b] = np.linalg.solve(S, Hb @ P[q]).T  # P Hb' S^-1
            self.L[b] = np.linalg.inv(C)
            self.logdet[b] = 2.0 * float(np.sum(np.log(np.diag(C))))

    def state(self, p: int) -> np.ndarray:
        """The filter's state for p series from the first sample: zeros (n2, p)."""
        return np.zeros((self.F.shape[1], p))

    def rows(self, X: np.ndarray, k0: int, Z: np.ndarray) -> None:
        """X (L, m, p): the rows k0..k0+L-1 of p series, filtered in place; Z (n2, p) their
        state, carried to the next rows."""
        _filter_rows(X, k0, self.band, self.valid, self.F, self.H2, self.K2, self.L, Z)

    def series(self, w: np.ndarray) -> np.ndarray:
        """(N, m): ``w`` filtered (zero at samples not ``valid``)."""
        X = np.where(self.valid[:, None], np.asarray(w, float), 0.0)[:, :, None].copy()
        self.rows(X, 0, self.state(1))
        return X[:, :, 0]

    def neg_log_likelihood(self, w: np.ndarray, rows: np.ndarray) -> float:
        """Minus the log-likelihood of ``w`` over ``rows`` (bool, a subset of ``valid``)
        under this noise model, constants dropped."""
        e = self.series(w)[rows]
        return 0.5 * (float(np.sum(e ** 2)) + float(np.sum(self.logdet[self.band[rows]])))


@njit(cache=True)
def _filter_rows(X, k0, band, valid, F, H2, K2, L, Z):
    """ColourFilter.rows: each operation over the p series at once (the innermost loops)."""
    nr, m, p = X.shape
    n2 = Z.shape[0]
    eps = np.empty((m, p))
    T = np.empty((n2, p))
    for kk in range(nr):
        k = k0 + kk
        b = band[k]
        if valid[k]:
            for i in range(m):  # eps = x - H2 z
                Ei = eps[i]
                for c in range(p):
                    Ei[c] = X[kk, i, c]
                for j in range(n2):
                    h = H2[b, i, j]
                    Zj = Z[j]
                    for c in range(p):
                        Ei[c] -= h * Zj[c]
            for i in range(m):  # out = S^-1/2 eps (lower triangular)
                for c in range(p):
                    X[kk, i, c] = 0.0
                for j in range(i + 1):
                    lij = L[b, i, j]
                    Ej = eps[j]
                    for c in range(p):
                        X[kk, i, c] += lij * Ej[c]
            for j in range(n2):  # T = z + K2 eps
                Tj = T[j]
                Zj = Z[j]
                for c in range(p):
                    Tj[c] = Zj[c]
                for i in range(m):
                    g = K2[b, j, i]
                    Ei = eps[i]
                    for c in range(p):
                        Tj[c] += g * Ei[c]
        else:
            for i in range(m):
                for c in range(p):
                    X[kk, i, c] = 0.0
            for j in range(n2):
                for c in range(p):
                    T[j, c] = Z[j, c]
        for j in range(n2):  # z = F T
            Zj = Z[j]
            for c in range(p):
                Zj[c] = 0.0
            for l in range(n2):
                f = F[b, j, l]
                Tl = T[l]
                for c in range(p):
                    Zj[c] += f * Tl[c]


PHI_MAX = 0.9999  # a wander's phi is fitted in (0, PHI_MAX): at 1 it would be a random walk


def fit_wander(channels, band, A, K, H, W, w, valid, rows, init: Wander | None = None) -> Wander:
    """The wander of ``channels`` by maximum likelihood of the ``ColourFilter`` over
    ``rows`` (L-BFGS-B, or Nelder-Mead where it fails, on each channel's
    logit(phi / PHI_MAX) and log q). ``init``: a
    wander of some of these channels fitted before (its values start the search; the
    others start at phi 0.9 and q of a hundredth of the channel's innovation variance)."""
    channels = tuple(int(j) for j in channels)
    nc = len(channels)
    wv = np.where(np.asarray(valid, bool)[:, None], np.asarray(w, float), 0.0)
    start = []
    for j in channels:
        sd = 1.0 / np.median(W[band[rows], j, j])  # the innovation sd in the sensor's units
        phi, q = 0.9, 0.01 * sd ** 2 * float(np.mean(wv[rows, j] ** 2))
        if init is not None and j in init.channels:
            i = init.channels.index(j)
            phi, q = init.phi[i], init.q[i]
        start.append((phi, q))
    scale = np.array([q for _, q in start])

    def unpack(x):
        phi = PHI_MAX / (1.0 + np.exp(-x[:nc]))
        return Wander(channels, tuple(float(v) for v in phi), tuple(float(v) for v in scale * np.exp(x[nc:])))

    def nll(x):
        try:
            return ColourFilter(unpack(x), band, A, K, H, W, valid).neg_log_likelihood(w, rows)
        except (np.linalg.LinAlgError, ValueError):  # a Riccati equation without a solution
            return math.inf

    phi0 = np.array([min(phi, 0.999 * PHI_MAX) for phi, _ in start])
    x0 = np.concatenate([np.log(phi0 / (PHI_MAX - phi0)), np.zeros(nc)])
    # L-BFGS-B on finite differences: on all 8 channels of an independent stand whose
    # every sensor wandered, 306 likelihoods and 7 s to a minimum 11.5 below the one
    # Nelder-Mead stopped at after 107 s
    # a trial step far out (exp overflowing, a likelihood of inf, its finite difference nan)
    # is one the minimizers step back from, not news for the user's terminal
    with np.errstate(over="ignore", invalid="ignore"):
        res = minimize(nll, x0, method="L-BFGS-B")
        if not np.isfinite(res.fun):  # a step into a Riccati equation without a solution
            # the simplex spans a unit in each (logit phi, log q): Nelder-Mead's default, 5 %
            # of each start value, is no step at all in a log q of 0
            simplex = np.vstack([x0, x0 + np.eye(2 * nc)])
            res = minimize(nll, x0, method="Nelder-Mead",
                           options=dict(initial_simplex=simplex, xatol=1e-3, fatol=0.01, maxiter=400 * nc))
    return unpack(res.x)
