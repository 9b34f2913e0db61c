"""Term selection: speed and exact recovery, beside SysIdentPy FROLS, abess and statsmodels.

The problem: N = 20,000 samples of smooth inputs (unit-variance Gaussian noise through a
first-order low-pass, pole 0.9, like a test stand's signals), the candidate library all
monomials of degree <= 2 in v of them with the constant (v = 9, 27, 44: 55, 406 and 1035
candidates), y = four of them (unit coefficients) + noise at a signal-to-noise ratio in dB.

- speed: kfbank's selection (``select``: forward stepwise at alpha = 1e-6 on the data's
  cross products, of which it forms the diagonal and the rows of the terms that enter;
  the AR of that selection's residuals, and only where the noise is coloured stepwise
  again on the prewhitened data) beside
  SysIdentPy FROLS (its error-reduction ratio with its own order selection by AIC, on
  the same candidate matrix), abess
  (``abess.linear.LinearRegression``, support size by its default GIC) and a forward
  selection by statsmodels OLS p-values (alpha 0.05, the common recipe), same data, same
  run; medians of repeated runs.
- the residuals' AR (``ar_fit``, orders 1 to 10 by BIC) on 20,000 samples of AR(0.99)
  noise, beside statsmodels ``ar_select_order`` (BIC, no trend), and the orders each chose.
- exact recovery: the share of seeds in which the selected set is exactly the true one,
  against SNR (+5 to -20 dB, white noise) and under AR(0.99) noise (0 dB), 55 candidates.

Targets (issue 5): 1000 candidates in at most 0.3 s; exact recovery >= 95 % at -14 dB and
>= 90 % under AR(0.99) noise. Ends with one JSON line.
"""
import itertools
import math
import time
import warnings

import numpy as np
from scipy.signal import lfilter

from _common import args, emit, median_time, row, verdict

from kfbank.msd._regress import ar_fit, select, stepwise

N = 20_000
TRUE = (3, 10, 20, 40)  # x3, x1 x1 ... : indices into the library (all < 55)


def library(v: int, rng) -> np.ndarray:
    Z = lfilter([1.0], [1.0, -0.9], rng.normal(size=(N, v)), axis=0)
    Z = (Z - Z.mean(0)) / Z.std(0)
    cols = [np.ones(N)] + [Z[:, i] for i in range(v)]
    cols += [Z[:, i] * Z[:, j] for i, j in itertools.combinations_with_replacement(range(v), 2)]
    return np.column_stack(cols)


def problem(v: int, snr_db: float, seed: int, ar: float = 0.0):
    rng = np.random.default_rng([seed, v, int(round(snr_db * 10)) + 1000, int(ar * 100)])
    X = library(v, rng)
    b = np.zeros(X.shape[1])
    b[list(TRUE)] = 1.0
    s = X @ b
    e = rng.normal(size=N)
    if ar:
        e = lfilter([1.0], [1.0, -ar], e)
    e = (e - e.mean()) * math.sqrt(s.var() / e.var() / 10 ** (snr_db / 10))
    return X, s + e


def ours(X, y):
    return set(select(X, y, alpha=1e-6)[0].selected)


def frols(X, y):
    from sysidentpy.model_structure_selection import FROLS

    m = FROLS(order_selection=True, info_criteria="aic", n_info_values=min(15, X.shape[1]), xlag=1, ylag=1)
    m.max_lag = 0  # the candidate matrix is given: no lags of its own
    Y = y[:, None]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        iv = m.information_criterion(X, Y)
    n = int(np.nanargmin(iv)) + 1
    _, piv, _ = m.error_reduction_ratio(X, Y, n)
    return set(int(i) for i in np.asarray(piv)[:n])


def abess_select(X, y):
    from abess.linear import LinearRegression

    m = LinearRegression()  # fits its own intercept and refuses a constant column
    m.fit(X[:, 1:], y)
    return set(int(i) + 1 for i in np.flatnonzero(m.coef_))


def sm_forward(X, y, alpha=0.05, max_terms=15):
    import statsmodels.api as sm

    sel: list[int] = []
    while len(sel) < max_terms:
        best, best_p = -1, alpha
        for j in range(X.shape[1]):
            if j in sel:
                continue
            r = sm.OLS(y, X[:, sel + [j]]).fit()
            p = float(r.pvalues[-1])
            if p < best_p:
                best, best_p = j, p
        if best < 0:
            break
        sel.append(best)
    return set(sel)


# largest library each peer is timed on (full, quick): measured on this machine, abess
# took 366 s at 406 candidates and SysIdentPy FROLS 33 s, statsmodels' forward OLS grows
# as candidates x steps OLS fits; beyond these they would dominate the run
PEER_MAX = {"SysIdentPy FROLS": {False: 1035, True: 55}, "abess": {False: 55, True: 55},
            "statsmodels forward OLS": {False: 406, True: 55}}
PEERS = {"kfbank": ours, "SysIdentPy FROLS": frols, "abess": abess_select, "statsmodels forward OLS": sm_forward}


def sm_ar(e, max_order=10):
    """statsmodels' order choice for the same AR (BIC, no trend): the order."""
    from statsmodels.tsa.ar_model import ar_select_order

    lags = ar_select_order(e, maxlag=max_order, ic="bic", trend="n").ar_lags
    return max(lags) if lags else 0


def main():
    a = args(__doc__)
    print("term-selection benchmark" + (" (quick)" if a.quick else ""))
    t0 = time.time()
    reps = 1 if a.quick else 3
    speed: dict[str, dict[int, float]] = {k: {} for k in PEERS}
    split = {}
    for v in (9, 27, 44):
        X, y = problem(v, 0.0, 0)
        p = X.shape[1]
        for name, fn in PEERS.items():
            if name != "kfbank" and p > PEER_MAX[name][a.quick]:
                continue  # see PEER_MAX
            speed[name][p] = median_time(lambda fn=fn: fn(X, y), reps if name == "kfbank" else 1)
        # ours in parts: the whole X'X in one pass (for reference: select forms only the
        # rows it reads), stepwise on it, the number of selections (2: coloured noise)
        t_pass = median_time(lambda: (X.T @ X, X.T @ y), reps)
        XtX, Xty, yty = X.T @ X, X.T @ y, float(y @ y)
        t_sel = median_time(lambda: stepwise(XtX, Xty, yty, N, alpha=1e-6), reps)
        split[p] = (t_pass, t_sel, 1 + (select(X, y, alpha=1e-6)[1].size > 0))
    print(f"  {'figure':<44} {'kfbank':>22}   {'peer / target':<26} verdict")
    for p in sorted(split):
        peers = ", ".join(f"{n} {speed[n][p]:.2f} s" for n in PEERS if n != "kfbank" and p in speed[n])
        row(f"{p} candidates, N = {N}: whole selection", f"{speed['kfbank'][p]:8.3f} s", peers, "")
        t_pass, t_sel, passes = split[p]
        row(f"  the whole X'X (not formed) / stepwise on it ({passes} selection{'s' if passes > 1 else ''})",
            f"{t_pass:.3f} / {t_sel:.3f} s", "", "")
    p_big = max(split)
    row(f"stepwise on the cross products, {p_big} candidates", f"{split[p_big][1]:8.3f} s", "target <= 0.3 s",
        verdict(split[p_big][1], 0.3, False))
    row(f"whole selection, {p_big} candidates", f"{speed['kfbank'][p_big]:8.3f} s", "target <= 0.3 s",
        verdict(speed["kfbank"][p_big], 0.3, False))

    # the noise AR that select fits to its residuals: the AR(0.99) of the recovery rows
    e = lfilter([1.0], [1.0, -0.99], np.random.default_rng(7).standard_normal(N))
    orders = {}  # the orders chosen in the timed runs themselves
    t_ar = median_time(lambda: orders.__setitem__("kfbank", ar_fit(e).size), reps)
    t_sm = median_time(lambda: orders.__setitem__("statsmodels", sm_ar(e)), 1)  # once: 2 to 14 s here
    q_ours, q_sm = orders["kfbank"], orders["statsmodels"]
    row(f"the residuals' AR (orders 1..10 by BIC), N = {N}", f"{t_ar:8.3f} s",
        f"statsmodels ar_select_order {t_sm:.3f} s", f"AR({q_ours}) / its AR({q_sm})")

    seeds = 5 if a.quick else 20
    peer_seeds = 2 if a.quick else 10  # peers take 2 to 20 s a fit (FROLS the slowest)
    levels = [5.0, 0.0, -5.0, -10.0, -14.0, -20.0]
    recovery: dict[str, dict[str, float]] = {k: {} for k in PEERS}
    cases = [(f"{snr:+.0f} dB", snr, 0.0) for snr in levels] + [("AR(0.99) 0 dB", 0.0, 0.99)]
    truth = set(TRUE)
    for label, snr, ar in cases:
        hits = {k: 0 for k in PEERS}
        runs = {k: 0 for k in PEERS}
        peers_here = not a.quick or label in ("-14 dB", "AR(0.99) 0 dB")
        for s in range(seeds):
            X, y = problem(9, snr, 100 + s, ar)
            for name, fn in PEERS.items():
                if name != "kfbank" and (not peers_here or s >= peer_seeds):
                    continue
                hits[name] += fn(X, y) == truth
                runs[name] += 1
        for name in PEERS:
            recovery[name][label] = 100.0 * hits[name] / runs[name] if runs[name] else float("nan")
    print(f"  exact recovery, 55 candidates, {seeds} seeds per row, peers {peer_seeds} (kfbank | "
          + " | ".join(n for n in PEERS if n != "kfbank") + ")")
    for label, _, _ in cases:
        others = " | ".join("   -- " if math.isnan(recovery[n][label]) else f"{recovery[n][label]:5.0f} %"
                            for n in PEERS if n != "kfbank")
        target = {"-14 dB": ("target >= 95 %", 95.0), "AR(0.99) 0 dB": ("target >= 90 %", 90.0)}.get(label)
        row(f"  {label}", f"{recovery['kfbank'][label]:6.0f} %", others,
            "" if target is None else f"{target[0]}: {verdict(recovery['kfbank'][label], target[1])}")
    print(f"  ({time.time() - t0:.0f} s)")
    emit("msd", {"quick": a.quick, "N": N,
                 "seconds": {n: {str(p): t for p, t in d.items()} for n, d in speed.items()},
                 "kfbank_split_s": {str(p): {"whole_xtx": v[0], "stepwise": v[1], "selections": v[2]}
                                    for p, v in split.items()},
                 "exact_recovery_pct": {n: {k: (None if math.isnan(v) else v) for k, v in d.items()}
                                        for n, d in recovery.items()},
                 "ar_fit_s": {"kfbank": t_ar, "statsmodels": t_sm, "orders": [q_ours, q_sm]},
                 "seeds": seeds, "peer_seeds": peer_seeds})


if __name__ == "__main__":
    main()
