"""Multi-hypothesis CUSUM on the log-likelihood ratios of the bank.

With the model in force c, every sample gives each other hypothesis j the increment
``s_j = ll_j - ll_c`` (the log-likelihood ratio of the sample, from the bank's filters).
``g_j = max(0, g_j + s_j)``; the first j with ``g_j >= h`` is declared (Nikiforov's
multi-hypothesis rule), its onset estimate is the last sample at which ``g_j`` was 0.
Then j is in force and all statistics restart: the detector re-arms and can detect the
next change, the return to nominal included.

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

__all__ = ["Detection", "Detector", "DetectorState", "threshold_for_rate"]

LOG_POST_FLOOR = math.log(1e-12)
SWITCH_LOGPROB = math.log(1e-6)  # per-sample prior probability of a model switch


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


class Detector:
    """The CUSUM bank detector over ``names`` (hypothesis names, bank order)."""

    def __init__(self, names, dt: float, *, false_alarms_per_hour: float = 0.1,
                 initial: str | None = None, stand: str = "") -> None:
        self.names = tuple(names)
        self.M = len(self.names)
        self.dt = dt
        self.rate = float(false_alarms_per_hour)
        self.h = threshold_for_rate(self.rate, dt, self.M)
        if initial is not None and initial not in self.names:
            raise ConfigError(f"initial model {initial!r} is not in the hypothesis set")
        self.initial = self.names.index(initial) if initial is not None else 0
        self.stand = stand

    def init(self, t: float) -> DetectorState:
        lp = np.full(self.M, -math.log(self.M))
        return DetectorState(self.initial, np.zeros(self.M), np.full(self.M, t), lp)

    def step(self, state: DetectorState, ll: np.ndarray, t: float, seq: int) -> tuple[DetectorState, Detection | None]:
        c = state.active
        g = np.maximum(0.0, state.g + (ll - ll[c]))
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
        if hit.size == 0:
            return DetectorState(c, g, onset, post), None
        j = int(hit[np.argmax(g[hit])])
        det = Detection(self.stand, int(seq), float(t), float(onset[j]), self.names[c], self.names[j],
                        float(g[j]), float(self.h), self.rate, float(t - onset[j]))
        return DetectorState(j, np.zeros(self.M), np.full(self.M, t), post), det


def _logsumexp(a: np.ndarray) -> float:
    mx = float(a.max())
    return mx + math.log(float(np.exp(a - mx).sum()))
