"""Multi-hypothesis CUSUM on the log-likelihood ratios of the bank.

With the model in force c, every sample gives each other hypothesis j the increment
``s_j = ll_j - ll_c`` (the log-likelihood ratio of the sample, from the bank's filters).
``g_j = max(0, g_j + s_j)``; a j with ``g_j >= h`` is declared once it is also isolated
(below), its onset estimate is the last sample at which ``g_j`` was 0.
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

Isolation (Nikiforov's multi-hypothesis rule with pairwise statistics): alongside
``g_j`` the detector keeps ``G[j, i] = max(0, G[j, i] + ll_j - ll_i)`` for every pair.
A change is detected when some ``g_j >= h``; j is declared when it also beats every other
alternative i by ``G[j, i] >= h_iso`` (default ``ln(100 (M - 2))``, about 1 %
misisolation by the union bound). A health change first looks like a sensor bias (its
instant output effect) and shows its dynamics only later: this waits for them. If no j
isolates within ``isolation_wait_s`` (1 s) of the alarm, the best separated j is declared.

Warm-up: the filters start from a single sample and need a moment to converge; for
``warmup_s`` (2 s) after the first sample all statistics are held at zero, so every
alternative restarts from the model in force.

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
from ._kernels import detector_step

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
    G: np.ndarray | None = None
    alarm_since: float = math.inf
    armed_at: float = -math.inf


class Detector:
    """The CUSUM bank detector over ``names`` (hypothesis names, bank order)."""

    def __init__(self, names, dt: float, *, false_alarms_per_hour: float = 0.1,
                 initial: str | None = None, stand: str = "", settle_s: float = 1.0,
                 isolation_nats: float | None = None, isolation_wait_s: float = 1.0,
                 warmup_s: float = 2.0) -> None:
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
        # isolation: the declared j must also beat every other alternative i by this many
        # nats (pairwise CUSUM); default ln(100 (M - 2)): a misisolation probability of
        # about 1 % by the union bound
        self.h_iso = float(isolation_nats) if isolation_nats is not None else (
            math.log(100.0 * (self.M - 2)) if self.M > 2 else 0.0)
        if not (isolation_wait_s >= 0 and math.isfinite(isolation_wait_s)):
            raise ConfigError(f"isolation_wait_s must be >= 0 s, got {isolation_wait_s!r}")
        self.iso_wait = float(isolation_wait_s)
        if not (warmup_s >= 0 and math.isfinite(warmup_s)):
            raise ConfigError(f"warmup_s must be >= 0 s, got {warmup_s!r}")
        self.warmup_s = float(warmup_s)

    def init(self, t: float) -> DetectorState:
        lp = np.full(self.M, -math.log(self.M))
        # warm-up: the filters start from one sample and converge first; statistics are
        # held at zero (so every alternative is restarted from the model in force)
        return DetectorState(self.initial, np.zeros(self.M), np.full(self.M, t), lp,
                             G=np.zeros((self.M, self.M)), armed_at=t + self.warmup_s)

    def step(self, state: DetectorState, ll: np.ndarray, t: float, seq: int, *,
             w: np.ndarray | None = None, logdet: np.ndarray | None = None) -> tuple[DetectorState, Detection | None]:
        """One sample: ``ll`` (M,) from the bank; ``w`` (M, ms) and ``logdet`` (M,) (the
        bank's whitened innovations) size the model in force; without them the
        hypothesis in force is taken at its own size."""
        c = state.active
        b = self.initial
        if w is None:
            w, logdet = _NO_W, np.zeros(self.M)
        G0 = state.G if state.G is not None else np.zeros((self.M, self.M))
        G, g, onset, post, j, since, dd, bd, scale = detector_step(
            G0, state.onset_t, state.log_post, np.asarray(ll, float), w, logdet, c, b, float(t), self.h,
            self.h_iso, t >= state.armed_at, t < state.quiet_until, state.alarm_since, self.iso_wait,
            state.fit_dd, state.fit_bd, state.scale, SCALE_RANGE[0], SCALE_RANGE[1],
            math.exp(SWITCH_LOGPROB), LOG_POST_FLOOR)
        if j < 0:
            return DetectorState(c, g, onset, post, state.quiet_until, dd, bd, scale, G, since,
                                 state.armed_at), None
        det = Detection(self.stand, int(seq), float(t), float(onset[j]), self.names[c], self.names[j],
                        float(g[j]), float(self.h), self.rate, float(t - onset[j]))
        dd0 = 0.0
        if w is not None and w.shape[1] > 0 and j != b:
            d = w[j] - w[b]
            dd0 = PRIOR_SAMPLES * max(float(d @ d), 1e-12)
        # prior: PRIOR_SAMPLES samples' worth of evidence at scale 1 (bd = -dd)
        return DetectorState(j, np.zeros(self.M), np.full(self.M, t), post, t + self.settle_s,
                             dd0, -dd0, 1.0, np.zeros((self.M, self.M))), det


_NO_W = np.zeros((1, 0))
