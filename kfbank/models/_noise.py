"""The sensor noise of a recording, measured from the data alone, against a model's profiles.

A filter bank built for the wrong sensor noise fails at once: at ENGINE.md's control-grade
profile (speeds 0.25 %, pressures 0.5 %, temperatures 0.75 % of take-off) the readings are
3 to 5 times as noisy as at the test-stand profile, and a bank built for the test stand
raises an alarm within seconds of nominal running and then declares everything
"unexplained". Which profile a recording has can be told without any model: the second
difference of a white noise of standard deviation sigma has variance 6 sigma^2, and over
consecutive samples the engine's own motion adds almost nothing to it (a lagged
temperature, a spool under its process noise: 0.3 % of the N2 test-stand figure at
0.015 s); the median absolute deviation keeps a slam or a step out of it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["MIN_TRIPLES", "NoiseCheck", "TOLERANCE", "check_noise", "measure_noise"]

MIN_TRIPLES = 50  # a channel's figure needs this many triples of consecutive readings
TOLERANCE = 1.5  # a measured sigma more than 1.5 times (or less than 1/1.5) the profile's is a mismatch
_MAD = 1.482602218505602  # sigma of a Gaussian over its median absolute deviation


def measure_noise(t: np.ndarray, Y: np.ndarray, dt: float | None = None) -> np.ndarray:
    """Each column's white-noise standard deviation from its second differences over
    consecutive samples (spacing within a quarter of ``dt``, the median spacing by
    default; NaN readings skipped): ``1.4826 median|d2 - median d2| / sqrt(6)``. NaN for a
    column with fewer than ``MIN_TRIPLES`` triples."""
    t = np.asarray(t, float)
    Y = np.asarray(Y, float)
    if Y.ndim != 2 or Y.shape[0] != t.size:
        raise ValueError(f"Y must be (samples, channels) beside t of {t.size} samples, got shape {Y.shape}")
    out = np.full(Y.shape[1], np.nan)
    if t.size < 3:
        return out
    gaps = np.diff(t)
    if dt is None:
        dt = float(np.median(gaps))
    even = np.abs(gaps - dt) <= 0.25 * dt
    ok_t = even[:-1] & even[1:]  # triples k-1, k, k+1 evenly spaced
    for j in range(Y.shape[1]):
        y = Y[:, j]
        d2 = y[2:] - 2.0 * y[1:-1] + y[:-2]
        d2 = d2[ok_t & np.isfinite(d2)]
        if d2.size >= MIN_TRIPLES:
            out[j] = _MAD * float(np.median(np.abs(d2 - np.median(d2)))) / math.sqrt(6.0)
    return out


@dataclass(frozen=True)
class NoiseCheck:
    """A recording's measured sensor noise against each noise profile of a model.

    ``measured``: channel -> sigma (NaN: too few readings); ``ratios``: profile -> channel
    -> measured over the profile's sigma; ``best``: the profile closest in the mean square
    of the log ratios over the channels measured; ``samples``: the samples it was measured on."""

    measured: dict
    ratios: dict
    best: str | None
    samples: int

    def mismatched(self, profile: str) -> dict:
        """The channels whose measured noise is more than ``TOLERANCE`` times off the
        profile's, with their ratios."""
        return {ch: r for ch, r in self.ratios.get(profile, {}).items()
                if math.isfinite(r) and not (1.0 / TOLERANCE <= r <= TOLERANCE)}

    def to_dict(self, profile: str | None = None) -> dict:
        """JSON-ready; with ``profile`` (the one in use) its ratios, mismatches and warning."""
        d = {"samples": self.samples, "best": self.best,
             "measured": {ch: _num(v) for ch, v in self.measured.items()}}
        if profile is not None:
            d.update(profile=profile, ratio={ch: _num(r) for ch, r in self.ratios.get(profile, {}).items()},
                     mismatched=sorted(self.mismatched(profile)), warning=self.warning(profile))
        return d

    def warning(self, profile: str) -> str | None:
        """One line for the user when the profile in use does not fit the data, else None."""
        off = self.mismatched(profile)
        if not off:
            return None
        worst = ", ".join(f"{ch} {r:.2g}x" for ch, r in sorted(off.items(), key=lambda kv: -abs(math.log(kv[1]))))
        if self.best not in (None, profile) and not self.mismatched(self.best):
            hint = f"; the {self.best} profile fits it (--noise {self.best})"
        else:
            own = ", ".join(f"{ch} {v:.3g}" for ch, v in self.measured.items() if math.isfinite(v))
            hint = (f"; no profile fits it. The sigmas measured: {own} (replay and msd: --noise measured; "
                    f"the node: a [noise] table of them)")
        return (f"the sensor noise measured on {self.samples} samples is not the {profile} profile's "
                f"(measured over the profile's sigma): {worst}{hint}")


def check_noise(t: np.ndarray, Y: np.ndarray, outputs, profiles: dict, dt: float | None = None) -> NoiseCheck:
    """Measure the noise of ``Y`` (columns ``outputs``) and hold it against ``profiles``,
    profile name -> the sensor sigmas of ``outputs`` in that profile."""
    outputs = tuple(outputs)
    meas = measure_noise(t, Y, dt)
    ratios, score = {}, {}
    for name, sig in profiles.items():
        sig = np.asarray(sig, float)
        if sig.shape != (len(outputs),):
            raise ValueError(f"profile {name!r}: {sig.size} sigmas for {len(outputs)} outputs")
        r = meas / sig
        ratios[name] = dict(zip(outputs, (float(v) for v in r)))
        fin = np.isfinite(r) & (r > 0)
        score[name] = float(np.mean(np.log(r[fin]) ** 2)) if fin.any() else math.inf
    best = min(score, key=score.get) if score and math.isfinite(min(score.values())) else None
    return NoiseCheck(dict(zip(outputs, (float(v) for v in meas))), ratios, best, int(np.asarray(t).size))


def _num(v: float):
    return round(float(v), 6) if math.isfinite(v) else None
