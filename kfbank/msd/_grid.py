"""Samples on the uniform time grid the gap workflow's filter steps on.

The nominal filter of the gap workflow advances one sample interval per row, so a
recording with a gap (messages lost on the network, a logger that stalled) would join
the samples either side of it as if they were ``dt`` apart. ``on_grid`` puts each
sample at its nearest grid time ``t0 + k dt`` and fills the grid times without one: no
outputs there (NaN: the filter predicts across them, as the bank does across a gap in
``seq``) and the inputs interpolated linearly between the samples either side (the
filter must have an input over every interval).
"""
from __future__ import annotations

import numpy as np

from .._errors import KfbankError

ON_GRID = 0.5  # an interval between samples off dt by this many dt or more: the times are off the grid


def off_grid(t, dt: float) -> bool:
    """Whether the times t are not every dt: an interval off dt by ``ON_GRID`` dt or more."""
    d = np.diff(np.asarray(t, float))
    return bool(d.size and np.any(np.abs(d - dt) >= ON_GRID * dt))


def on_grid(t, u, y, dt: float):
    """(t, u, y, filled) with the samples at the grid times t0 + k dt (t0 the first
    sample's time, k = round((t - t0) / dt)) and every grid time to the last sample's:
    where there was no sample, y NaN and u interpolated linearly in time between the
    samples either side. filled: {"missing": the grid times filled, "gaps": [(t_start,
    t_end), ...] the first and last time of each run of them, "duplicates": the samples
    left out because an earlier one took their grid time}. Times that do not increase
    raise a KfbankError naming the first, and so do samples that fill less than half of
    the grid times they span."""
    t = np.asarray(t, float)
    u = np.asarray(u, float)
    y = np.asarray(y, float)
    if not (dt > 0 and np.isfinite(dt)):
        raise KfbankError(f"sample time dt must be a positive number of seconds, got {dt!r}")
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        k = int(back[0]) + 1
        raise KfbankError(f"sample times must increase: sample {k} at {t[k]:.6g} s comes after one at "
                          f"{t[k - 1]:.6g} s")
    k = np.rint((t - t[0]) / dt).astype(np.int64)
    first = np.concatenate([[True], np.diff(k) > 0])  # an earlier sample took the grid time otherwise
    k, t_kept, u, y = k[first], t[first], u[first], y[first]
    K = int(k[-1]) + 1
    if K > 2 * k.size:
        raise KfbankError(f"the {k.size} samples span {K} sample times of {dt:g} s: more of it is gap than "
                          "samples; analyse the runs of samples one by one")
    grid = t[0] + dt * np.arange(K)
    U = np.empty((K, u.shape[1]))
    for j in range(u.shape[1]):
        U[:, j] = np.interp(grid, t_kept, u[:, j])
    U[k] = u  # the samples' own inputs as they were (NaN included)
    Y = np.full((K, y.shape[1]), np.nan)
    Y[k] = y
    have = np.zeros(K, bool)
    have[k] = True
    miss = np.flatnonzero(~have)
    gaps = []
    if miss.size:
        cuts = np.flatnonzero(np.diff(miss) > 1)
        for a, b in zip(np.concatenate([[0], cuts + 1]), np.concatenate([cuts, [miss.size - 1]])):
            gaps.append((float(grid[miss[a]]), float(grid[miss[b]])))
    filled = {"missing": int(miss.size), "gaps": gaps, "duplicates": int(np.count_nonzero(~first))}
    return grid, U, Y, filled
