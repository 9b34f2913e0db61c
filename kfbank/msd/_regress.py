"""Stepwise regression on the cross-product matrix (the seed's equation F-ratio and
parameter F-ratio, AIC, BIC), forward with backward checks. A step reads the matrix's
diagonal and the rows of the terms in the model, so its cost is independent of the number
of observations N: given X'X, after the one pass that formed it; given the data
(``select``), the rows are formed as terms enter, one pass over the data each."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats
from scipy.linalg import solve_triangular


__all__ = ["CRITERIA", "Gram", "StepwiseResult", "best_subset", "entry_penalty", "select", "stepwise"]

# selection criteria: "f" (a partial F test at level alpha, the default), "bic", "aic",
# "pse" (the seed's prediction error, sigma^2 known) and "pse-holdout" (the prediction
# error on rows held out of the fit: the path is taken as far as AIC would, then cut
# where the held-out error is least)
CRITERIA = ("f", "bic", "aic", "pse", "pse-holdout")


def entry_penalty(criterion: str, alpha: float, n_obs: int, max_terms: int, q: int = 1) -> float:
    """The partial F (per degree of freedom, q terms entered at once) a move must reach to
    lower the criterion: F's critical value at ``alpha``; ln n for BIC (a term lowers
    n ln(RSS/n) + k ln n when RSS falls by more than ln n residual variances); 2 for AIC and
    PSE (and for the path of the held-out PSE, which is then cut)."""
    if criterion == "f":
        return float(stats.f.isf(alpha, q, max(n_obs - max_terms - 1, 1)))
    if criterion == "bic":
        return math.log(n_obs)
    if criterion in ("aic", "pse", "pse-holdout"):
        return 2.0
    raise ValueError(f"criterion must be one of {', '.join(CRITERIA)}, got {criterion!r}")


@dataclass(frozen=True)
class StepwiseResult:
    """selected: candidate indices in order of entry; coef, se: of the final fit; f_ratio:
    parameter F-ratio of each selected term in the final fit; path: per step (added
    index or indices, terms k, RSS, AIC, BIC, PSE, equation F-ratio)."""

    selected: tuple[int, ...]
    coef: np.ndarray
    se: np.ndarray
    f_ratio: np.ndarray
    rss: float
    n_obs: int
    path: tuple[dict, ...]
    success: bool
    message: str


def log_tail(f: float, q: int, dof: int) -> float:
    """log P(F(q, dof) > f), finite where scipy's underflows to -inf: then the chi-square
    tail of q f (dof is large there), log of x^(q/2 - 1) e^(-x/2) / (2^(q/2 - 1) Gamma(q/2))
    at x = q f, its leading term."""
    v = float(stats.f.logsf(f, q, dof))
    if math.isfinite(v):
        return v
    x = q * f
    return -x / 2 + (q / 2 - 1) * math.log(x / 2) - math.lgamma(q / 2)


def _partialled(XtX, Xty, sel):
    """(C, c): the cross products with the terms ``sel`` partialled out,
    C = X'X - X'X_S (X_S'X_S)^-1 X_S'X, c = X'y - X'X_S beta_S."""
    if not sel:
        return XtX, Xty
    Z, z = _whitened_rows(XtX[np.ix_(sel, sel)], XtX[sel, :], Xty[sel])
    return XtX - Z.T @ Z, Xty - Z.T @ z


def _whitened_rows(block, rows, Xty_sel):
    """(Z, z) = (L^-1 rows, L^-1 Xty_sel) with L the Cholesky factor of ``block``
    (X_S'X_S): Z'Z is what partialling out the terms S takes from X'X, Z'z from X'y."""
    L = np.linalg.cholesky(block)
    return (solve_triangular(L, rows, lower=True), solve_triangular(L, Xty_sel, lower=True))


def _fit(XtX, Xty, idx):
    A = XtX.block(idx) if isinstance(XtX, Gram) else XtX[np.ix_(idx, idx)]
    L = np.linalg.cholesky(A)
    beta = np.linalg.solve(L.T, np.linalg.solve(L, Xty[idx]))
    return beta, L


class Gram:
    """The cross products X'X as ``stepwise`` reads them: the diagonal, the rows of the
    terms in the model and the blocks among them. ``Gram(XtX)`` reads a formed matrix;
    ``Gram.of_data(X)`` forms only what is read: the diagonal (the columns' squared
    norms), and a term's row, ``X' x_j``, when it is first read (one pass over the data;
    kept). Forward selection of k of p candidates then costs O(N p k), not the O(N p^2) of
    the whole matrix, the same to rounding (a test holds the selections equal)."""

    def __init__(self, XtX: np.ndarray | None = None, *, X: np.ndarray | None = None) -> None:
        self._M, self._X = XtX, X
        self._rows: dict[int, np.ndarray] = {}
        self.diag = (np.diag(XtX).copy() if XtX is not None
                     else np.einsum("ij,ij->j", X, X))

    @classmethod
    def of_data(cls, X: np.ndarray) -> Gram:
        return cls(X=X)

    def rows(self, idx) -> np.ndarray:
        """X'X[idx, :]."""
        idx = list(idx)
        if self._M is not None:
            return self._M[idx, :]
        new = [j for j in dict.fromkeys(idx) if j not in self._rows]
        if new:
            R = self._X[:, new].T @ self._X
            for j, r in zip(new, R):
                self._rows[j] = r
        return np.stack([self._rows[j] for j in idx]) if idx else np.zeros((0, self.diag.size))

    def block(self, idx) -> np.ndarray:
        """X'X[idx, idx] (symmetric)."""
        idx = list(idx)
        if self._M is not None:
            return self._M[np.ix_(idx, idx)]
        B = self.rows(idx)[:, idx]
        return 0.5 * (B + B.T)


def _partialled_diag(G: Gram, Xty, sel):
    """(d, c): the diagonal of ``_partialled``'s C and its c, from the rows of ``sel`` only
    (what a forward step reads)."""
    if not sel:
        return G.diag.copy(), Xty
    Z, z = _whitened_rows(G.block(sel), G.rows(sel), Xty[sel])
    return G.diag - np.einsum("ij,ij->j", Z, Z), Xty - Z.T @ z


def stepwise(XtX: np.ndarray | Gram, Xty: np.ndarray, yty: float, n_obs: int, *, alpha: float = 1e-6,
             max_terms: int = 12, sigma2: float | None = None, include: tuple[int, ...] = (),
             groups: tuple[tuple[int, ...], ...] = (), required_by: dict | None = None, criterion: str = "f",
             holdout: tuple | None = None) -> StepwiseResult:
    """Forward stepwise selection by partial F (ranked by F, not p-value), each entry
    tested against the ``criterion``'s penalty (``entry_penalty``: at level ``alpha`` for
    the F test), with a backward removal check after every entry.

    ``sigma2``: known noise variance (1 for whitened innovations); else estimated.
    ``include``: terms kept in the model from the start (never removed).
    ``groups``: moves of several terms at once besides the single terms (a polynomial
    term with its lower orders), entered together by their partial F on q degrees of
    freedom; single terms and groups are then ranked by the log of the F tail
    probability (``scipy.stats.f.logsf``: no underflow), which orders single terms by F.
    ``required_by``: term -> the terms that need it (a polynomial's lower orders): the
    backward check does not drop a term while one that needs it is in.
    ``holdout``: (X'X, X'y, y'y, n) of rows held out of the fit; each path step then
    carries its held-out prediction error ``pse_holdout`` (RSS on those rows of the
    step's fit, over n), and ``criterion="pse-holdout"`` (which needs it) keeps the path's
    terms up to its least held-out error. ``XtX``: the matrix or a ``Gram``."""
    if criterion == "pse-holdout" and holdout is None:
        raise ValueError("criterion 'pse-holdout' needs the held-out cross products (holdout=...)")
    if not isinstance(XtX, Gram):
        XtX = Gram(np.asarray(XtX, float))
    sel: list[int] = list(include)
    rss = yty
    if sel:
        beta, _ = _fit(XtX, Xty, sel)
        rss = yty - float(beta @ Xty[sel])
    path = []
    f_crit = entry_penalty(criterion, alpha, n_obs, max_terms)
    diag = XtX.diag
    moves = [tuple(g) for g in groups]
    for _ in range(max_terms - len(sel)):
        best, best_score, best_f, best_rss = None, math.inf, 0.0, rss
        # single terms, all at once: with C, c the cross products left after the selected
        # terms are partialled out, adding j lowers the RSS by c_j^2 / C_jj
        d, c = _partialled_diag(XtX, Xty, sel)
        ok = d > 1e-12 * np.maximum(diag, 1e-300)
        ok[sel] = False
        cand = np.flatnonzero(ok)
        if cand.size:
            drss = c[cand] ** 2 / d[cand]
            dof = n_obs - len(sel) - 1
            r = rss - drss
            s2 = sigma2 if sigma2 is not None else np.maximum(r / dof, 1e-300)
            f = drss / s2
            i = int(np.argmax(f))
            best, best_f, best_rss = [int(cand[i])], float(f[i]), float(r[i])
            best_score = -best_f if not groups else log_tail(best_f, 1, dof)
        for mv in moves:  # groups: a small solve each
            add = [j for j in mv if j not in sel]
            if len(add) < 2 or any(diag[j] <= 0 for j in add) or len(sel) + len(add) > max_terms:
                continue
            idx = sel + add
            try:
                beta, _ = _fit(XtX, Xty, idx)
            except np.linalg.LinAlgError:
                continue
            r = yty - float(beta @ Xty[idx])
            dof = n_obs - len(idx)
            s2 = sigma2 if sigma2 is not None else max(r / dof, 1e-300)
            q = len(add)
            f = (rss - r) / (q * s2)
            if f < entry_penalty(criterion, alpha, n_obs, max_terms, q):
                continue
            score = log_tail(f, q, dof)
            if score < best_score:
                best, best_score, best_f, best_rss = add, score, f, r
        if best is None or (len(best) == 1 and best_f < f_crit):
            break
        sel.extend(best)
        rss = best_rss
        k = len(sel)
        path.append({"added": best[0] if len(best) == 1 else list(best), "k": k, "rss": rss, "f_enter": best_f,
                     "aic": n_obs * math.log(rss / n_obs) + 2 * k,
                     "bic": n_obs * math.log(rss / n_obs) + k * math.log(n_obs)})
        # backward check: drop a term whose partial F fell below the level
        while len(sel) > 1:
            beta, L = _fit(XtX, Xty, sel)
            s2 = sigma2 if sigma2 is not None else rss / (n_obs - len(sel))
            inv_diag = np.sum(np.linalg.solve(L, np.eye(len(sel))) ** 2, axis=0)
            fpar = beta ** 2 / (s2 * inv_diag)
            chosen = set(sel)
            free = [i for i in range(len(sel)) if sel[i] not in include
                    and not (required_by and required_by.get(sel[i], frozenset()) & chosen)]
            if not free:
                break
            worst = min(free, key=lambda i: fpar[i])
            if fpar[worst] >= f_crit:
                break
            sel.pop(worst)
            beta, _ = _fit(XtX, Xty, sel)
            rss = yty - float(beta @ Xty[sel])
        path[-1]["selected"] = list(sel)
    # the seed's prediction error PSE = (RSS + 2 sigma^2 k) / n along the path, sigma^2
    # known or the residual variance of the largest model on it
    if path:
        s2p = sigma2 if sigma2 is not None else path[-1]["rss"] / max(n_obs - path[-1]["k"], 1)
        for r in path:
            r["pse"] = (r["rss"] + 2.0 * s2p * r["k"]) / n_obs
            r["n"] = n_obs
    if holdout is not None:
        Xh, yh, yyh, nh = holdout

        def pse_h(idx):
            if not idx:
                return yyh / nh
            beta, _ = _fit(XtX, Xty, idx)
            return float(yyh - 2.0 * beta @ yh[idx] + beta @ Xh[np.ix_(idx, idx)] @ beta) / nh

        for r in path:
            r["pse_holdout"] = pse_h(r["selected"])
        if criterion == "pse-holdout":
            best = min([(pse_h(list(include)), list(include))] + [(r["pse_holdout"], r["selected"]) for r in path],
                       key=lambda c: c[0])[1]
            sel = list(best)
    if not sel:
        return StepwiseResult((), np.zeros(0), np.zeros(0), np.zeros(0), yty, n_obs, tuple(path), True,
                              "no candidate enters")
    beta, L = _fit(XtX, Xty, sel)
    rss = yty - float(beta @ Xty[sel])
    s2 = sigma2 if sigma2 is not None else rss / (n_obs - len(sel))
    inv_diag = np.sum(np.linalg.solve(L, np.eye(len(sel))) ** 2, axis=0)
    se = np.sqrt(s2 * inv_diag)
    return StepwiseResult(tuple(sel), beta, se, beta ** 2 / se ** 2, rss, n_obs, tuple(path), True,
                          f"{len(sel)} terms")


def _rss(XtX, Xty, yty, idx):
    if not idx:
        return yty
    try:
        beta, _ = _fit(XtX, Xty, list(idx))
    except np.linalg.LinAlgError:
        return math.inf
    return yty - float(beta @ Xty[list(idx)])


def best_subset(XtX: np.ndarray, Xty: np.ndarray, yty: float, n_obs: int, pool, *, forced=(),
                max_size: int | None = None, penalty: float | None = None,
                admissible=None) -> tuple[tuple[int, ...], float, int]:
    """Exhaustive best subset of ``pool`` (candidate indices), ``forced`` always in, by the
    criterion ``n log(RSS / n) + k * penalty`` (``penalty`` = ln n: BIC, the default; the
    F test's critical value makes it the subset an F test at that level would keep), by
    branch and bound: a branch (chosen set S, candidates still open R) is cut when the
    best it could reach, ``n log(RSS(S + R) / n) + (|forced| + |S| + 1) penalty``, is no
    better than the best found (RSS only falls as terms are added). Exact; practical up to
    about 30 candidates. ``admissible``: a test of a subset (tuple of pool members); only
    subsets that pass it can be chosen (the bound stays valid: it only looks at RSS).
    Returns (selected pool members, their criterion, nodes visited)."""
    pool = list(pool)
    forced = list(forced)
    p = len(pool)
    max_size = p if max_size is None else min(max_size, p)
    logn = math.log(n_obs) if penalty is None else float(penalty)

    def bic(rss, k):
        return n_obs * math.log(max(rss, 1e-300) / n_obs) + k * logn

    best = [bic(_rss(XtX, Xty, yty, forced), len(forced)), ()]
    visited = 0

    def visit(chosen: list[int], start: int) -> None:
        nonlocal visited
        visited += 1
        if len(chosen) == max_size:
            return
        for i in range(start, p):
            # bound: everything from i on added (valid under a size limit too, only looser)
            rss_all = _rss(XtX, Xty, yty, forced + chosen + pool[i:])
            if bic(rss_all, len(forced) + len(chosen) + 1) >= best[0]:
                return  # no subset of chosen + pool[i:] with one more term beats the best
            cand = chosen + [pool[i]]
            b = bic(_rss(XtX, Xty, yty, forced + cand), len(forced) + len(cand))
            if b < best[0] and (admissible is None or admissible(tuple(cand))):
                best[0], best[1] = b, tuple(cand)
            visit(cand, i + 1)

    visit([], 0)
    return best[1], best[0], visited


def prewhiten(w: np.ndarray, ar: np.ndarray | None) -> np.ndarray:
    """(N, m): each channel j of ``w`` filtered by its AR polynomial,
    w_j(k) - sum_l ar[j, l - 1] w_j(k - l) (zero before the first sample): the GLS
    transform of a channel whose noise is that AR process. ``ar`` (m, P) or None (w as is)."""
    if ar is None:
        return w
    out = np.array(w, float, copy=True)
    for lag in range(1, ar.shape[1] + 1):
        out[lag:] -= ar[:, lag - 1][None, :] * w[:-lag]
    return out


def ar_fit(e: np.ndarray, max_order: int = 10, valid: np.ndarray | None = None) -> np.ndarray:
    """The AR(p) of a residual series e: coefficients a_1..a_p (e_t = sum a_i e_(t-i) +
    white) by least squares, p chosen by BIC up to ``max_order`` (0 coefficients: white).
    ``valid`` (bool, like e): the samples of the series; a row of the order-p fit needs
    its sample and the p before it valid, so samples either side of a gap (a dropout, a
    left-out stretch) are never taken for neighbours.

    Each order's least squares is solved from the cross products of its rows' lags (a
    (p+1)^2 matrix; the 11 lags of an AR(0.99) are conditioned to about 2e3, far from what
    the normal equations would lose in double precision; a test holds the answer to a
    direct least squares)."""
    e = np.asarray(e, float)
    N = e.size
    ok = np.ones(N, bool) if valid is None else np.asarray(valid, bool)
    n0 = int(ok.sum())
    if n0 == 0:
        return np.zeros(0)
    best_bic, best = 0.0, np.zeros(0)
    idx = np.arange(N)
    run = idx - np.maximum.accumulate(np.where(ok, -1, idx))  # valid samples up to each, itself included
    # row t of lags: e_t, e_(t-1), ..., e_(t-max_order) (zeros before the start, never read:
    # a row of order q has its q samples before it valid)
    lags = np.lib.stride_tricks.sliding_window_view(np.concatenate([np.zeros(max_order), e]),
                                                    max_order + 1)[:, ::-1]
    for q in range(1, max_order + 1):
        rows = np.flatnonzero(run > q)
        nq = rows.size
        if nq <= q:
            break
        W = lags[rows, :q + 1]
        G = W.T @ W
        white = float(G[0, 0])
        try:
            a = np.linalg.solve(G[1:, 1:], G[1:, 0])
        except np.linalg.LinAlgError:
            continue
        rss = white - float(a @ G[1:, 0])
        # BIC against white noise on the same rows (the q dropped ones would tilt it by
        # their own size), scaled to the whole series so that orders compare
        bic = (nq * math.log(max(rss, 1e-300) / max(white, 1e-300)) + q * math.log(nq)) * n0 / nq
        if bic < best_bic:
            best_bic, best = bic, a
    return best


def select(X: np.ndarray, y: np.ndarray, *, max_order: int = 10, **kw) -> tuple[StepwiseResult, np.ndarray]:
    """``stepwise`` (``kw``: its options) on data whose noise may be coloured: feasible GLS
    after Cochrane-Orcutt. Stepwise on the data's cross products (``Gram.of_data``: the
    rows of the terms that enter, formed as they do); the AR(p) of that selection's residuals (``ar_fit``: least squares, p by BIC up
    to ``max_order``). White (p = 0): that selection. Coloured: X and y
    filtered by the AR polynomial (the first p rows dropped) and stepwise on the
    prewhitened data's. Returns (the selection, ar: a_1..a_p with e_t = sum a_i
    e_(t-i) + white).

    The residuals are those of the selection, not of the fit on every candidate: with
    many smooth candidates (1035 at N = 20,000) that fit takes the noise's own slow part
    with it and leaves white noise looking coloured."""
    X = np.asarray(X, float)
    y = np.asarray(y, float)
    N, p = X.shape
    if N <= max_order + 1:
        raise ValueError(f"selection under coloured noise needs more than {max_order + 1} rows, got {N}")
    res = stepwise(Gram.of_data(X), X.T @ y, float(y @ y), N, **kw)
    e = y - X[:, list(res.selected)] @ res.coef if res.selected else y
    a = ar_fit(e, max_order)
    if a.size == 0:
        return res, a
    q = a.size  # every column through the same AR polynomial; the first q rows have no past
    Xw = prewhiten(X, np.tile(a, (p, 1)))[q:]
    yw = prewhiten(y[:, None], a[None, :])[q:, 0]
    return stepwise(Gram.of_data(Xw), Xw.T @ yw, float(yw @ yw), yw.size, **kw), a
