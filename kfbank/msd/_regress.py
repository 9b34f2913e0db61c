"""Stepwise regression on the cross-product matrix (the seed's equation F-ratio and
parameter F-ratio, AIC, BIC), forward with backward checks. The cost after one pass over
the data is independent of the number of observations N."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats

__all__ = ["StepwiseResult", "stepwise"]


@dataclass(frozen=True)
class StepwiseResult:
    """selected: candidate indices in order of entry; coef, se: of the final fit; f_ratio:
    parameter F-ratio of each selected term in the final fit; path: per step
    (added index, RSS, AIC, BIC, equation F-ratio)."""

    selected: tuple[int, ...]
    coef: np.ndarray
    se: np.ndarray
    f_ratio: np.ndarray
    rss: float
    n_obs: int
    path: tuple[dict, ...]
    success: bool
    message: str


def _fit(XtX, Xty, idx):
    A = XtX[np.ix_(idx, idx)]
    L = np.linalg.cholesky(A)
    beta = np.linalg.solve(L.T, np.linalg.solve(L, Xty[idx]))
    return beta, L


def stepwise(XtX: np.ndarray, Xty: np.ndarray, yty: float, n_obs: int, *, alpha: float = 1e-6,
             max_terms: int = 12, sigma2: float | None = None, include: tuple[int, ...] = ()) -> StepwiseResult:
    """Forward stepwise selection by partial F (ranked by F, not p-value), each entry
    tested at level ``alpha``, with a backward removal check after every entry.

    ``sigma2``: known noise variance (1 for whitened innovations); else estimated.
    ``include``: terms kept in the model from the start (never removed)."""
    p = XtX.shape[0]
    sel: list[int] = list(include)
    rss = yty
    if sel:
        beta, _ = _fit(XtX, Xty, sel)
        rss = yty - float(beta @ Xty[sel])
    path = []
    f_crit = stats.f.isf(alpha, 1, max(n_obs - max_terms - 1, 1))
    diag = np.diag(XtX).copy()
    for _ in range(max_terms - len(sel)):
        best, best_f, best_rss = -1, 0.0, rss
        for j in range(p):
            if j in sel or diag[j] <= 0:
                continue
            idx = sel + [j]
            try:
                beta, _ = _fit(XtX, Xty, idx)
            except np.linalg.LinAlgError:
                continue
            r = yty - float(beta @ Xty[idx])
            dof = n_obs - len(idx)
            s2 = sigma2 if sigma2 is not None else max(r / dof, 1e-300)
            f = (rss - r) / s2
            if f > best_f:
                best, best_f, best_rss = j, f, r
        if best < 0 or best_f < f_crit:
            break
        sel.append(best)
        rss = best_rss
        k = len(sel)
        path.append({"added": best, "rss": rss, "f_enter": best_f,
                     "aic": n_obs * math.log(rss / n_obs) + 2 * k,
                     "bic": n_obs * math.log(rss / n_obs) + k * math.log(n_obs)})
        # backward check: drop a term whose partial F fell below the level
        while len(sel) > 1:
            beta, L = _fit(XtX, Xty, sel)
            s2 = sigma2 if sigma2 is not None else rss / (n_obs - len(sel))
            inv_diag = np.sum(np.linalg.solve(L, np.eye(len(sel))) ** 2, axis=0)
            fpar = beta ** 2 / (s2 * inv_diag)
            free = [i for i in range(len(sel)) if sel[i] not in include]
            if not free:
                break
            worst = min(free, key=lambda i: fpar[i])
            if fpar[worst] >= f_crit:
                break
            sel.pop(worst)
            beta, _ = _fit(XtX, Xty, sel)
            rss = yty - float(beta @ Xty[sel])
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
