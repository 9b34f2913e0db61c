"""Multi-hypothesis CUSUM on the log-likelihood ratios of the bank.

With the model in force c, every sample gives each other hypothesis j the increment
``s_j = ll_j - ll_c`` (the log-likelihood ratio of the sample, from the bank's filters).
``g_j = max(0, g_j + s_j)``; the first j with ``g_j >= h`` is declared (Nikiforov's
multi-hypothesis rule), its onset estimate is the last sample at which ``g_j`` was 0.
Then j is in force and all statistics restart: the detector re-arms and can detect the
next change, the return to nominal included.

The model in force, sized from the data: a change of another size than its hypothesis'
(a bias of -3 sigma where the bank holds -5 sigma) fits neither that hypothesis nor the
base model, and the two would trade places by chance. While a hypothesis j other than the
base (the initial model, index ``base``) is in force, its size is re-estimated by maximum
likelihood along its direction: for additive changes the innovations of a filter of size
a * size_j are ``nu_base + a (nu_j - nu_base)`` (exact for a linear filter with shared
gains), so with whitened innovations ``w`` the estimate is
``a = -sum(w_base . d) / sum(d . d)``, ``d = w_j - w_base``, accumulated from the switch
(with a prior of ``PRIOR_SAMPLES`` samples at a = 1), clipped to [0.05, 20]. The reference
log-likelihood is that of the sized model; the scale is reported in the state.

Settling: right after a change every filter whose model is wrong is in a transient, and
for a few tenths of a second another wrong model can fit better than the right one. For
``settle_s`` after a declaration the statistics keep accumulating but nothing is declared;
at its end a statistic still above h is declared (with its own onset). A change that
persists gives one event; a second real change within the settling time is declared
``settle_s`` late at most.

Threshold from a false-alarm rate (alarms per hour) at sample time dt::

    gamma = 3600 / (rate_per_hour * dt)      mean samples between false alarms
    h     = ln(gamma) + ln(M - 1)            M hypotheses: M - 1 CUSUMs run at once

(Lorden: CUSUM with h = ln(gamma) has an average run length to false alarm of at least
gamma and attains the optimal worst-case delay ln(gamma)/I asymptotically; the ln(M-1)
term keeps the rate of the bank as a whole.)
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .._errors import ConfigError
from .._linalg import logpdf_whitened

__all__ = ["Detection", "Detector", "DetectorState", "threshold_for_rate"]

LOG_POST_FLOOR = math.log(1e-12)
SWITCH_LOGPROB = math.log(1e-6)  # per-sample prior probability of a model switch
PRIOR_SAMPLES = 10.0
SCALE_RANGE = (0.05, 20.0)


def threshold_for_rate(rate_per_hour: float, dt: float, n_hypotheses: int) -> float:
    """CUSUM threshold h (nats) for a bank-wide false-alarm rate in alarms per hour."""
    if not (isinstance(rate_per_hour, (int, float)) and math.isfinite(rate_per_hour) and rate_per_hour > 0):
        raise ConfigError(f"false-alarm rate must be a positive number of alarms per hour, got {rate_per_hour!r}")
    gamma = 3600.0 / (rate_per_hour * dt)
    if gamma <= 1:
        raise ConfigError(f"false-alarm rate {rate_per_hour}/h is more than one per sample at dt = {dt} s")
    return math.log(gamma) + math.log(max(n_hypotheses - 1, 1))


@dataclass(frozen=True)
class Detection:
    """A model-change event."""

    stand: str
    seq: int
    t_detect: float
    t_onset: float
    from_: str
    to: str
    llr: float
    threshold: float
    false_alarm_rate_per_hour: float
    delay_s: float

    def to_dict(self) -> dict:
        return {"stand": self.stand, "seq": self.seq, "t_detect": self.t_detect, "t_onset": self.t_onset,
                "from": self.from_, "to": self.to, "llr": self.llr, "threshold": self.threshold,
                "false_alarm_rate_per_hour": self.false_alarm_rate_per_hour, "delay_s": self.delay_s}


class DetectorState(NamedTuple):
    """active: index of the model in force; g (M,) CUSUM statistics against it (0 for the
    active one); onset_t (M,) stand time of each statistic's last restart; log_post (M,)
    log posterior probabilities."""

    active: int
    g: np.ndarray
    onset_t: np.ndarray
    log_post: np.ndarray
    quiet_until: float = -math.inf
    fit_dd: float = 0.0
    fit_bd: float = 0.0
    scale: float = 1.0


class Detector:
    """The CUSUM bank detector over ``names`` (hypothesis names, bank order)."""

    def __init__(self, names, dt: float, *, false_alarms_per_hour: float = 0.1,
                 initial: str | None = None, stand: str = "", settle_s: float = 1.0) -> None:
        self.names = tuple(names)
        self.M = len(self.names)
        self.dt = dt
        self.rate = float(false_alarms_per_hour)
        self.h = threshold_for_rate(self.rate, dt, self.M)
        if initial is not None and initial not in self.names:
            raise ConfigError(f"initial model {initial!r} is not in the hypothesis set")
        self.initial = self.names.index(initial) if initial is not None else 0
        self.stand = stand
        if not (settle_s >= 0 and math.isfinite(settle_s)):
            raise ConfigError(f"settle_s must be >= 0 s, got {settle_s!r}")
        self.settle_s = float(settle_s)

    def init(self, t: float) -> DetectorState:
        lp = np.full(self.M, -math.log(self.M))
        return DetectorState(self.initial, np.zeros(self.M), np.full(self.M, t), lp)

    def step(self, state: DetectorState, ll: np.ndarray, t: float, seq: int, *,
             w: np.ndarray | None = None, logdet: np.ndarray | None = None) -> tuple[DetectorState, Detection | None]:
        """One sample: ``ll`` (M,) from the bank; ``w`` (M, ms) and ``logdet`` (M,) (the
        bank's whitened innovations) size the model in force; without them the
        hypothesis in force is taken at its own size."""
        c = state.active
        b = self.initial
        ref = ll[c]
        dd, bd, scale = state.fit_dd, state.fit_bd, state.scale
        if c != b and w is not None and w.shape[1] > 0:
            d = w[c] - w[b]
            dd += float(d @ d)
            bd += float(w[b] @ d)
            scale = min(max(-bd / dd, SCALE_RANGE[0]), SCALE_RANGE[1]) if dd > 0 else 1.0
            ref = float(logpdf_whitened(w[b] + scale * d, logdet[c]))
        g = np.maximum(0.0, state.g + (ll - ref))
        g[c] = 0.0
        # onset: the last time g was zero (the sample before it started to climb)
        onset = np.where(g == 0.0, t, state.onset_t)
        # log posterior: a Markov switching prior keeps every model reachable
        lp = state.log_post
        mx = lp.max()
        prior = mx + np.log(np.exp(lp - mx) * (1 - (self.M - 1) * math.exp(SWITCH_LOGPROB))
                            + math.exp(SWITCH_LOGPROB) * np.exp(lp - mx).sum())
        post = prior + ll
        post = post - _logsumexp(post)
        post = np.maximum(post, LOG_POST_FLOOR)
        post = post - _logsumexp(post)
        hit = np.flatnonzero(g >= self.h)
        if hit.size == 0 or t < state.quiet_until:
            return DetectorState(c, g, onset, post, state.quiet_until, dd, bd, scale), None
        j = int(hit[np.argmax(g[hit])])
        det = Detection(self.stand, int(seq), float(t), float(onset[j]), self.names[c], self.names[j],
                        float(g[j]), float(self.h), self.rate, float(t - onset[j]))
        dd0 = 0.0
        if w is not None and w.shape[1] > 0 and j != b:
            d = w[j] - w[b]
            dd0 = PRIOR_SAMPLES * max(float(d @ d), 1e-12)
        # prior: PRIOR_SAMPLES samples' worth of evidence at scale 1 (bd = -dd)
        return DetectorState(j, np.zeros(self.M), np.full(self.M, t), post, t + self.settle_s,
                             dd0, -dd0, 1.0), det


def _logsumexp(a: np.ndarray) -> float:
    mx = float(a.max())
    return mx + math.log(float(np.exp(a - mx).sum()))
