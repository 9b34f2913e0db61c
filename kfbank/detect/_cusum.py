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

Sensor biases of any size: while the base model is in force, each alternative marked
``sizable`` (the pipeline marks sensor biases, and health changes within a narrower
range) enters its CUSUM and the pairwise statistics at its own size a, within its range,
estimated from the samples before the current one since its restart (exponential memory
``SIZE_MEMORY_S``, a prior of one sample at a = 1, or at the size the samples before put it
at, restarts or not, where they do so significantly: a change less than half the
hypothesis' size is then detected too): the
sample's log-likelihood ratio of innovations ``v + a (w_j - v)``. A predictable estimate
keeps each increment a likelihood ratio, so the threshold below keeps its false-alarm rate
(Lorden and Pollak 2005). A +2 sigma bias where the bank holds +5 sigma is detected as
that sensor and sign (at a = 1 its CUSUM would drift down).

Isolation (Nikiforov's multi-hypothesis rule with pairwise statistics): alongside
``g_j`` the detector keeps ``G[j, i] = max(0, G[j, i] + ll_j - ll_i)`` for every pair.
A change is detected when some ``g_j >= h``; j is declared when it also beats every other
alternative i by ``G[j, i] >= h_iso`` (default ``ln(100 (M - 2))``, about 1 %
misisolation by the union bound), a sized alternative i entering ``G[j, i]`` at its size
estimated with the current sample too (j must beat it at its best size; ``g_j`` does not
change). A health change first looks like a sensor bias (its
instant output effect) and shows its dynamics only later: this waits for them. If no j
isolates within ``isolation_wait_s`` (3 s) of the alarm, the alarming j with the largest ``g_j``
is declared.

Warm-up: the filters start from a single sample and need a moment to converge; for
``warmup_s`` (2 s) after the first sample all statistics are held at zero, so every
alternative restarts from the model in force.

Settling: right after a change every filter whose model is wrong is in a transient, and
for a few tenths of a second another wrong model can fit better than the right one. For
``settle_s`` after a declaration the statistics keep accumulating but nothing is declared;
at its end a statistic still above h is declared (with its own onset). A change that
persists gives one event; a second real change within the settling time is declared
``settle_s`` late at most.

A change in no hypothesis: the innovations of the model in force are tested against a
covariance inflated ``INFLATION`` times (a CUSUM ``v`` of that log-likelihood ratio). When
``v >= h`` for ``unexplained_wait_s`` (1 s) with no hypothesis alarming, or when a hypothesis
would replace one declared less than ``CHATTER_S`` ago while ``v >= h``, the detector
declares ``UNEXPLAINED`` once and then declares nothing until some hypothesis fits again
(the same test with the evidence turned round reaches ``2 h``). docs/method.md.

Sentinels (``sentinel``): hypotheses of changes outside the bank (the pipeline adds the
model's, for the turbofan a step in either spool's acceleration), sized like the others
while the base model is in force and left out while another is. They alarm and isolate
as the others do, but one must beat every other alternative by ``SENTINEL_ISO`` times the
isolation margin (a catalogued change comes first where the data cannot yet tell the two
apart), and when one is declared the change is ``UNEXPLAINED`` (onset and llr the
sentinel's) and the sentinel, sized, is the model in force while it lasts, so its end is
an ordinary detection against it. A health direction sized down would otherwise absorb
such a change.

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
from . import _kernels as _k
from ._kernels import UNEXPLAINED as UNEXPLAINED_CODE

__all__ = ["UNEXPLAINED", "Detection", "Detector", "DetectorState", "threshold_for_rate"]

LOG_POST_FLOOR = math.log(1e-12)
SWITCH_LOGPROB = math.log(1e-6)  # per-sample prior probability of a model switch
PRIOR_SAMPLES = 2.0
SCALE_RANGE = (0.05, 20.0)
INFLATION = 2.0  # the consistency test's alternative: innovation covariance INFLATION x S
CHATTER_S = 10.0
SIZE_MEMORY_S = 1.0  # memory of each alternative's size estimate (exponential forgetting)
# how long an alarm may wait for one alternative to beat every other by the isolation
# margin; then the one with the most evidence is declared (docs/method.md, "Isolation": at
# control-grade noise a fan efficiency change, an LPT efficiency change and an N1 step
# sentinel fit alike for 1.2 s and are told apart by 3)
ISOLATION_WAIT_S = 3.0
# how long the model in force may fit nowhere, with no hypothesis alarming, before the
# change is declared unexplained
UNEXPLAINED_WAIT_S = 1.0
UNEXPLAINED = "unexplained"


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
    unexplained: bool = False  # no hypothesis explains the data (declared as UNEXPLAINED)
    v: float = 0.0  # consistency CUSUM of the model in force (evidence it does not fit)
    v_on: float = -math.inf  # its last restart
    v_since: float = math.inf  # since when v >= h
    e: np.ndarray | None = None  # (M,) evidence that each hypothesis fits, capped at 2 h
    e_on: np.ndarray | None = None  # (M,) their last restarts
    declared_at: float = -math.inf
    sz: np.ndarray | None = None  # (4, M) each alternative's size sums (memory SIZE_MEMORY_S; _kernels)
    v_sums: tuple = (0.0, 0.0, 0.0, 0.0)  # v's sums since v_on: |w_b|^2, w_b.d, |d|^2, k0 (see _kernels)


class Detector:
    """The CUSUM bank detector over ``names`` (hypothesis names, bank order)."""

    def __init__(self, names, dt: float, *, false_alarms_per_hour: float = 0.1,
                 initial: str | None = None, stand: str = "", settle_s: float = 1.0,
                 isolation_nats: float | None = None, isolation_wait_s: float = ISOLATION_WAIT_S,
                 unexplained_wait_s: float = UNEXPLAINED_WAIT_S, warmup_s: float = 2.0,
                 sizable=None, sentinel=None) -> None:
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
        if not (unexplained_wait_s >= 0 and math.isfinite(unexplained_wait_s)):
            raise ConfigError(f"unexplained_wait_s must be >= 0 s, got {unexplained_wait_s!r}")
        self.unexpl_wait = float(unexplained_wait_s)
        if not (warmup_s >= 0 and math.isfinite(warmup_s)):
            raise ConfigError(f"warmup_s must be >= 0 s, got {warmup_s!r}")
        self.warmup_s = float(warmup_s)
        self.chatter_s = CHATTER_S
        # the alternatives sized while the base model is in force, each within its range
        # (lo, hi) in its hypothesis' size (None or False: not sized; True: SCALE_RANGE)
        rng = []
        for j, r in enumerate([None] * self.M if sizable is None else sizable):
            r = SCALE_RANGE if r is True else (0.0, 0.0) if r is None or r is False else tuple(map(float, r))
            if r != (0.0, 0.0) and not (len(r) == 2 and 0.0 < r[0] <= 1.0 <= r[1] < math.inf):
                raise ConfigError(f"sizable[{j}]: a size range (lo, hi) with 0 < lo <= 1 <= hi, got {r!r}")
            rng.append(r)
        if len(rng) != self.M:
            raise ConfigError(f"sizable: one entry per hypothesis ({self.M}), got {len(rng)}")
        self.sizable = np.array(rng, float).reshape(self.M, 2)
        # sentinels: hypotheses of a change outside the bank (``Pipeline`` adds the model's):
        # filtered and tested like the others, but when one fits best the change is
        # declared UNEXPLAINED, and one must beat the bank's by twice the isolation margin
        sen = [False] * self.M if sentinel is None else [bool(x) for x in sentinel]
        if len(sen) != self.M:
            raise ConfigError(f"sentinel: one entry per hypothesis ({self.M}), got {len(sen)}")
        if sen[self.initial]:
            raise ConfigError(f"the initial model {self.names[self.initial]!r} cannot be a sentinel")
        self.sentinel = np.array(sen, bool)

    def init(self, t: float) -> DetectorState:
        lp = np.full(self.M, -math.log(self.M))
        # warm-up: the filters start from one sample and converge first; statistics are
        # held at zero (so every alternative is restarted from the model in force)
        return DetectorState(self.initial, np.zeros(self.M), np.full(self.M, t), lp,
                             G=np.zeros((self.M, self.M)), armed_at=t + self.warmup_s, v_on=t,
                             e=np.zeros(self.M), e_on=np.full(self.M, t), sz=np.zeros((4, self.M)))

    def params(self) -> np.ndarray:
        """The kernel's parameter vector (``_kernels.P_*``)."""
        M = self.M
        prm = np.empty(_k.N_PRM + 3 * M)
        prm[_k.N_PRM:_k.N_PRM + M] = self.sizable[:, 1]
        prm[_k.N_PRM + M:_k.N_PRM + 2 * M] = self.sizable[:, 0]
        prm[_k.N_PRM + 2 * M:] = self.sentinel
        prm[_k.P_H], prm[_k.P_H_ISO], prm[_k.P_ISO_WAIT] = self.h, self.h_iso, self.iso_wait
        prm[_k.P_SCALE_LO], prm[_k.P_SCALE_HI] = SCALE_RANGE
        prm[_k.P_SWITCH_P], prm[_k.P_FLOOR] = math.exp(SWITCH_LOGPROB), math.exp(LOG_POST_FLOOR)
        prm[_k.P_LAM], prm[_k.P_SETTLE], prm[_k.P_CHATTER] = INFLATION, self.settle_s, self.chatter_s
        prm[_k.P_PRIOR], prm[_k.P_BASE] = PRIOR_SAMPLES, self.initial
        prm[_k.P_UNEXPL_WAIT] = self.unexpl_wait
        prm[_k.P_FORGET] = math.exp(-self.dt / SIZE_MEMORY_S)
        return prm

    def pack(self, state: DetectorState) -> tuple:
        """The state as the kernel's arrays (copies): (di, df, g, onset, post, G, e, e_on,
        sz), post = exp(log_post)."""
        di = np.array([state.active, int(state.unexplained)], np.int64)
        df = np.empty(_k.N_DF)
        df[_k.Q_UNTIL], df[_k.FIT_DD], df[_k.FIT_BD], df[_k.SCALE] = (state.quiet_until, state.fit_dd,
                                                                      state.fit_bd, state.scale)
        df[_k.ALARM_SINCE], df[_k.ARMED_AT], df[_k.V] = state.alarm_since, state.armed_at, state.v
        df[_k.V_ON], df[_k.V_SINCE], df[_k.DECLARED_AT] = state.v_on, state.v_since, state.declared_at
        df[_k.V_BB], df[_k.V_BD], df[_k.V_DD], df[_k.V_K0] = state.v_sums
        M = self.M
        G = state.G if state.G is not None else np.zeros((M, M))
        e = state.e if state.e is not None else np.zeros(M)
        e_on = state.e_on if state.e_on is not None else np.full(M, state.v_on)
        sz = state.sz if state.sz is not None else np.zeros((4, M))
        return (di, df, np.array(state.g, float), np.array(state.onset_t, float), np.exp(np.asarray(state.log_post, float)),
                np.array(G, float), np.array(e, float), np.array(e_on, float), np.array(sz, float))

    def unpack(self, packed: tuple) -> DetectorState:
        di, df, g, onset, post, G, e, e_on, sz = packed
        return DetectorState(int(di[_k.ACTIVE]), g, onset, np.log(post), quiet_until=float(df[_k.Q_UNTIL]),
                             fit_dd=float(df[_k.FIT_DD]), fit_bd=float(df[_k.FIT_BD]), scale=float(df[_k.SCALE]),
                             G=G, alarm_since=float(df[_k.ALARM_SINCE]), armed_at=float(df[_k.ARMED_AT]),
                             unexplained=bool(di[_k.UNEXPL]), v=float(df[_k.V]), v_on=float(df[_k.V_ON]),
                             v_since=float(df[_k.V_SINCE]), e=e, e_on=e_on, declared_at=float(df[_k.DECLARED_AT]),
                             sz=sz, v_sums=tuple(float(x) for x in df[_k.V_BB:_k.V_K0 + 1]))

    def event(self, seq: int, t: float, code: int, ev: np.ndarray) -> Detection:
        """The Detection of a declaration the kernel returned (``code``, ``ev``)."""
        src = int(ev[0])
        from_ = UNEXPLAINED if src == UNEXPLAINED_CODE else self.names[src]
        to = UNEXPLAINED if code == UNEXPLAINED_CODE else self.names[code]
        onset = float(ev[1])
        return Detection(self.stand, int(seq), float(t), onset, from_, to, float(ev[2]), float(self.h), self.rate,
                         float(t) - onset)

    def step(self, state: DetectorState, ll: np.ndarray, t: float, seq: int, *,
             w: np.ndarray | None = None, logdet: np.ndarray | None = None) -> tuple[DetectorState, Detection | None]:
        """One sample: ``ll`` (M,) from the bank; ``w`` (M, ms) and ``logdet`` (M,) (the
        bank's whitened innovations) size the model in force; without them the
        hypothesis in force is taken at its own size."""
        if w is None:
            w, logdet = np.zeros((self.M, 0)), np.zeros(self.M)
        packed = self.pack(state)
        ev = np.zeros(3)
        code = _k.detector_advance(*packed, np.asarray(ll, float), np.ascontiguousarray(w, dtype=float),
                                   np.asarray(logdet, float), float(t), self.params(), ev, np.zeros((3, self.M)))
        new = self.unpack(packed)
        if code == _k.NONE:
            return new, None
        return new, self.event(seq, t, code, ev)


