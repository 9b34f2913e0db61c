"""The one pipeline of live and replay: validated samples -> bank step -> detector.

``Pipeline.run(seq, t, U, Y)`` processes a block of samples (arrays; NaN where a channel
is missing) and returns each sample's status, the detection events and, if asked, what
the ``/bank`` records are made of; ``Pipeline.process(sample)`` is a block of one and
returns the record (per-hypothesis log-likelihood increments, innovation norms, CUSUM
statistics, model in force, whether no hypothesis explains the data and the consistency
statistic behind it) and a detection event or None. The streaming node calls
``process``, replay calls ``run`` on the whole recording: the same code. The pipeline never
knows its source.

Duplicates and out-of-order samples (``seq`` not above the last processed) are counted
and skipped; a gap in ``seq`` is predicted across; a sample without an input holds the last
one. For the constant-gain bank of a model with compiled kernels the block runs in one
compiled loop (``_fused``), otherwise sample by sample through ``Bank.step`` and the
detector kernel; a test holds the two equal.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import NamedTuple, Sequence

import numpy as np

from . import _fused as F
from ._errors import ConfigError
from ._samples import Sample
from .bank import Bank, BankConfig, BankState, GainTable
from .detect import Detection, Detector
from .detect import _kernels as DK
from .models._hypotheses import Hypothesis

__all__ = ["Block", "Pipeline", "PipelineConfig", "PipelineResult"]

# hypothesis kinds the detector sizes as alternatives, each within (lo, hi) times its
# hypothesis' size: a sensor bias of any size is that fault; a health change from a quarter
# to five times the bank's (-0.5 % to -10 % where it holds -2 %; from half, with the size
# estimate that could not leave its prior, 14 of 20 changes of -0.5 and -0.7 % on the
# independent stand were wrong, 2 from a quarter with it mended; at its own size a -3.2 % HPC
# efficiency change was isolated as the HPT's; from 0.9 up, 6 of 10 changes of -1 % were
# isolated wrong; up to 2 times, 5 of 10 changes of -6 % were, as the sensor they move at
# once or as a spool step); a flowmeter bias from 0.2 to 5 times (0.4 % to 10 % of take-off
# fuel flow; at 2 % fixed, biases below about 0.65 % were taken for a T5 bias). Ranges this low need
# the sentinels: a direction sized down absorbs changes outside the bank (with health from
# 0.5 and no sentinels, the hidden spool power extraction was declared an HPC efficiency
# change, then unexplained). docs/method.md, "Sizing the alternatives" and "Sentinels".
SIZABLE = {"sensor_bias": (0.05, 20.0), "health": (0.25, 5.0), "input_bias": (0.2, 5.0)}
SENTINEL_RANGE = (1.0, 20.0)  # the model's sentinels (changes outside the bank): from their own size up
MAX_GAP = 10_000  # samples predicted across at most; a longer gap restarts the filters
# an alternative is restarted from the model in force once it has been quiet for this many
# samples in a row (see Pipeline._resync; at 1, a restart by noise one sample after an HPC
# efficiency change misaligned its filter, and 2 of 30 such changes at 1.25 lbm/s were
# isolated as the HPT's; at 2: 0 of 30). Quiet: its CUSUM at 0, or below RESYNC_BELOW nats
# while its signature (the squared norm of the difference of its whitened innovations and
# the model in force's) is at least RESYNC_SIGNATURE: noise that kept a CUSUM a few tenths
# above 0 just before a change left its filter carrying its change from a few samples too
# early, and for a large change (fan efficiency -4 to -8 %, 400 to 850 rpm/s on N1) that
# cost more evidence than the look-alike's misfit: the LPT's efficiency was declared at
# 0.2 s, then "unexplained" (6 of 12 such changes on the independent stand; docs/method.md)
RESYNC_AFTER = 2
RESYNC_BELOW = 1.0
RESYNC_SIGNATURE = 4.0
STATUS = {F.S_PROCESSED: "processed", F.S_DUPLICATE: "duplicate", F.S_LATE: "late", F.S_STARTED: "processed"}


@dataclass(frozen=True, kw_only=True)
class PipelineConfig:
    dt: float = 0.015
    false_alarms_per_hour: float = 0.1
    settle_s: float = 1.0
    initial: str | None = None
    resync: bool = True
    sentinels: bool = True  # run the model's sentinel hypotheses beside the bank (see Pipeline)
    bank: BankConfig = field(default_factory=BankConfig)


def _with_sentinels(model, hypotheses: tuple[Hypothesis, ...]) -> tuple[tuple[Hypothesis, ...], list[bool]]:
    """The bank's hypotheses followed by the model's sentinels it does not hold, and which
    of them run as sentinels: each sentinel the bank holds by name (it runs as one), and
    each one of a kind, target and sign the bank does not hold (a change the user has
    modelled, e.g. the step `kfbank msd` found given as --hypotheses, is declared as that
    hypothesis, not as unexplained)."""
    names = {h.name for h in hypotheses}
    held = {(h.kind, h.target, np.sign(h.size)) for h in hypotheses}
    sent = [h for h in getattr(model, "sentinel_hypotheses", tuple)()
            if h.name in names or (h.kind, h.target, np.sign(h.size)) not in held]
    is_sent = {h.name for h in sent}
    out = hypotheses + tuple(h for h in sent if h.name not in names)
    return out, [h.name in is_sent for h in out]


class PipelineResult(NamedTuple):
    """record: the /bank record; detection: an event or None; status: "processed",
    "duplicate" or "late"; z: (m,) normalized innovations of the model in force."""

    record: dict | None
    detection: Detection | None
    status: str
    z: np.ndarray | None = None


class Block(NamedTuple):
    """What ``Pipeline.run`` returns for N samples: the samples (seq, t, U, Y);
    status (N,) (``_fused.S_*``);
    detections [(sample index, event)]; with ``keep``, per sample: ll (N, M) log-likelihoods,
    nis (N, M), z (N, m) normalized innovations of the model in force, g (N, M) CUSUMs,
    post (N, M) posterior probabilities, f (N, 2) [scale, consistency], act (N, 2) [model in
    force, unexplained]."""

    seq: np.ndarray
    t: np.ndarray
    U: np.ndarray
    Y: np.ndarray
    status: np.ndarray
    detections: list
    ll: np.ndarray
    nis: np.ndarray
    z: np.ndarray
    g: np.ndarray
    post: np.ndarray
    f: np.ndarray
    act: np.ndarray


class Pipeline:
    def __init__(self, model, hypotheses: Sequence[Hypothesis], config: PipelineConfig | None = None,
                 *, stand: str = "", fused: bool | None = None) -> None:
        self.config = config or PipelineConfig()
        self.model = model
        # the model's sentinels (``sentinel_hypotheses``: changes outside any bank, e.g. a
        # step in a spool's acceleration) run as the last filters of the bank, sized; when
        # one fits best the change is declared unexplained
        hypotheses = tuple(hypotheses)
        if self.config.sentinels:
            hypotheses, is_sent = _with_sentinels(model, hypotheses)
        else:
            is_sent = [False] * len(hypotheses)
        self.bank = Bank(model, hypotheses, self.config.dt, self.config.bank)
        self.detector = Detector(self.bank.names, self.config.dt,
                                 false_alarms_per_hour=self.config.false_alarms_per_hour,
                                 initial=self.config.initial, stand=stand, settle_s=self.config.settle_s,
                                 sizable=[SENTINEL_RANGE if x else SIZABLE.get(h.kind)
                                          for h, x in zip(self.bank.hypotheses, is_sent)],
                                 sentinel=is_sent)
        self.outputs = tuple(c.name for c in model.outputs)
        self.inputs = tuple(c.name for c in model.inputs)
        self.stand = stand
        can_fuse = (self.config.bank.mode == "constant-gain" and hasattr(model, "compiled")
                    and self.bank.m <= GainTable.MAX_OUTPUTS)
        if fused and not can_fuse:
            raise ConfigError("the compiled loop needs the constant-gain bank and a model with compiled kernels")
        self.fused = can_fuse if fused is None else bool(fused)
        self._tb = model.compiled(self.config.dt) if self.fused else None
        self._table = GainTable(self.bank) if self.fused else None
        classes = getattr(model, "dynamics_classes", None)
        self._dyn = (np.asarray(classes(self.bank.params), np.int64) if classes is not None
                     else np.arange(self.bank.M, dtype=np.int64))
        self._prm = self.detector.params()
        self._bs: BankState | None = None
        self._det: tuple | None = None  # the detector state, packed (detect._kernels)
        self._ctr = np.zeros(1 + len(F.COUNTS), np.int64)
        self._ctr[F.C_LAST] = -1
        self._ev = np.zeros(4)
        self._need = np.zeros(1 + self.bank.M, np.int64)
        self._zrun = np.full(self.bank.M, RESYNC_AFTER, np.int64)  # samples each row has been quiet (resync_rows)
        self._lle = np.zeros((3, self.bank.M))  # the detector's work space (its signatures: _resync)
        self._sel = np.zeros(self.bank.M, bool)  # the rows the step path restarts (``_resync``)
        self._solved_in_stream = 0  # gain-table entries the compiled loop stopped for (see ``gains``)
        # re-centring the model in force at its size estimate (``_recentre``): the rows that
        # may be (the sized kinds, whose change is an offset proportional to their size; their
        # gains stay looked up by operating point, not re-solved at the new size; not the base
        # model, not a sentinel), each row's size as a multiple of its hypothesis' (1: as
        # given) and the parameters as given
        base = int(self._prm[DK.P_BASE])
        self._rok = np.array([h.kind in SIZABLE and not x and j != base
                              for j, (h, x) in enumerate(zip(self.bank.hypotheses, is_sent))], np.bool_)
        self._mult = np.ones(self.bank.M)
        self._params0 = self.bank.params.copy()

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) every kernel the pipeline runs, on a
        throwaway pipeline of the same model, hypotheses and settings fed a few samples at
        an operating point of the model: a daemon calls this before it takes samples, so
        the first sample of a run does not wait for the compiler (tens of seconds on a
        fresh install, then cached on disk), nor the first re-centring of the model in force
        (the loop hands that back to Python, whose kernel would otherwise compile or load
        then: 113 ms on a fresh install, measured)."""
        tmp = Pipeline(self.model, self.bank.hypotheses, self.config, stand=self.stand, fused=self.fused)
        x0, u0 = self.model.schedule_point(50.0 if self.bank._scheduled else 0.0)
        p0 = self.bank.params[:1]
        y0 = np.asarray(self.model.h(np.asarray(x0, float)[None], np.asarray(u0, float)[None], p0), float)[0]
        n = 6
        Y = np.tile(y0, (n, 1))
        Y[3, 0] = np.nan  # a dropout
        seq = np.array([0, 1, 2, 2, 4, 5], np.int64)  # a duplicate and a gap
        U = np.tile(np.asarray(u0, float), (n, 1))
        tmp.run(seq, seq * self.config.dt, U, Y, keep=True)
        tmp._recentre(1.0, float(seq[-1] * self.config.dt))  # by 1: the throwaway's filters stay as they are

    def prefill_gains(self) -> None:
        """Put every band of the model's operating range (its ``operating_range`` of the
        operating point) in the gain table, for samples with every channel present, before
        the first sample: computed together (``Bank.prefill``: one call of the model's
        Jacobians, one ZOH, one Cholesky factor of all), the same entries as band by band
        when a sample first needs them (a test holds them equal), and no sample waits for
        one. Dropout patterns are still computed when first met. A model without a range
        or a schedule, or a pipeline without the compiled loop: nothing to do."""
        rng = getattr(self.model, "operating_range", None)
        if self._table is None or not self.bank._scheduled or rng is None:
            return
        self._table.prefill_range(rng)

    # ---- state -----------------------------------------------------------------
    @property
    def gains(self) -> dict | None:
        """The compiled loop's gain table: ``entries`` (a band and dropout pattern each) and
        ``solved_in_stream``, those solved while a sample waited for them. After
        ``prefill_gains`` that is none for samples with every channel present and the
        operating point in the model's range. None without the compiled loop."""
        if self._table is None:
            return None
        return {"entries": int(self._table.used), "solved_in_stream": int(self._solved_in_stream)}

    @property
    def counts(self) -> dict:
        return {k: int(v) for k, v in zip(F.COUNTS, self._ctr[1:])}

    @property
    def last_seq(self) -> int | None:
        return None if self._bs is None else int(self._ctr[F.C_LAST])

    @property
    def dstate(self):
        """The detector state (a copy), or None before the first sample."""
        return None if self._det is None else self.detector.unpack(tuple(a.copy() for a in self._det))

    @property
    def bstate(self) -> BankState | None:
        """The bank state (a copy), or None before the first sample."""
        if self._bs is None:
            return None
        bs = self._bs
        P = self.bank._band_prior(bs.band) if self.fused else bs.P
        return BankState(bs.x.copy(), P, bs.band.copy(), bs.u.copy())

    @property
    def active(self) -> str | None:
        return None if self._det is None else self.bank.names[int(self._det[0][DK.ACTIVE])]

    @property
    def unexplained(self) -> bool:
        """True while no hypothesis explains the data (the detector declared
        ``unexplained``; the model in force stays the bank's reference)."""
        return self._det is not None and bool(self._det[0][DK.UNEXPL])

    # ---- processing --------------------------------------------------------------
    def _vectors(self, s: Sample) -> tuple[np.ndarray, np.ndarray]:
        u = np.array([np.nan if s.u.get(n) is None else s.u[n] for n in self.inputs], float)
        y = np.array([np.nan if s.y.get(n) is None else s.y[n] for n in self.outputs], float)
        return u, y

    def process(self, s: Sample) -> PipelineResult:
        u, y = self._vectors(s)
        b = self.run(np.array([s.seq], np.int64), np.array([s.t], float), u[None], y[None], keep=True)
        st = int(b.status[0])
        if st in (F.S_DUPLICATE, F.S_LATE):
            return PipelineResult(None, None, STATUS[st])
        det = b.detections[0][1] if b.detections else None
        z = None if st == F.S_STARTED else b.z[0].copy()
        return PipelineResult(self.record(b, 0), det, "processed", z)

    def run(self, seq, t, U, Y, *, keep: bool = False) -> Block:
        """Process samples ``seq`` (N,) int, ``t`` (N,) s, ``U`` (N, nu), ``Y`` (N, m)
        (NaN: missing) in order. Raises :class:`ConfigError` if the very first sample lacks
        an input (there is nothing to hold)."""
        seq = np.ascontiguousarray(seq, np.int64)
        t = np.ascontiguousarray(t, float)
        U = np.ascontiguousarray(U, float)
        Y = np.ascontiguousarray(Y, float)
        N, M, m = seq.shape[0], self.bank.M, self.bank.m
        if U.shape != (N, self.bank.nu) or Y.shape != (N, m) or t.shape != (N,):
            raise ConfigError(f"a block of {N} samples needs t ({N},), U ({N}, {self.bank.nu}), Y ({N}, {m}); "
                              f"got {t.shape}, {U.shape}, {Y.shape}")
        R = N if keep else 1
        blk = Block(seq, t, U, Y, np.full(N, F.S_SKIPPED, np.int8), [], np.zeros((R, M)), np.zeros((R, M)),
                    np.full((R, m), np.nan), np.zeros((R, M)), np.zeros((R, M)), np.zeros((R, 2)),
                    np.zeros((R, 2), np.int64))
        k = 0
        while k < N:
            if self._bs is None or (seq[k] > self._ctr[F.C_LAST] and seq[k] - self._ctr[F.C_LAST] > MAX_GAP):
                self._start(blk, k, keep)
                k += 1
            elif self.fused:
                k = self._run_fused(blk, k, keep)
            else:
                self._step_general(blk, k, keep)
                k += 1
        return blk

    def _start(self, blk: Block, k: int, keep: bool) -> None:
        """The first sample, or the first after a gap too long to predict across: the
        filters (re)start from it; the detector keeps its state."""
        u, y = blk.U[k], blk.Y[k]
        if not np.all(np.isfinite(u)):
            if self._bs is None:
                raise ConfigError("the first sample must carry every input")
            u = np.where(np.isfinite(u), u, self._bs.u)
        if not np.isfinite(y).all():
            self._count("dropouts")
        if self._bs is not None:
            self._count("restarts")
        bs = self.bank.init(u, y)
        self._bs = BankState(np.ascontiguousarray(bs.x, float), bs.P, np.ascontiguousarray(bs.band, np.int64),
                             np.array(bs.u, float))
        if self._det is None:
            self._det = self.detector.pack(self.detector.init(float(blk.t[k])))
        self._ctr[F.C_LAST] = blk.seq[k]
        self._count("processed")
        blk.status[k] = F.S_STARTED
        if keep:
            self._keep(blk, k, None)

    def _count(self, key: str, n: int = 1) -> None:
        self._ctr[1 + F.COUNTS.index(key)] += n

    def _keep(self, blk: Block, k: int, out) -> None:
        """The record material of sample k after its step (``out``: the bank's StepOutput,
        None for a start)."""
        di, df, g, _onset, post, *_ = self._det
        c = int(di[DK.ACTIVE])
        if out is not None:
            blk.ll[k], blk.nis[k], blk.z[k] = out.ll, out.nis, out.z[c]
        blk.g[k], blk.post[k] = g, post
        blk.f[k] = df[DK.SCALE] * self._mult[c], df[DK.V]
        blk.act[k] = c, di[DK.UNEXPL]

    def _event(self, blk: Block, k: int, code: int) -> None:
        blk.detections.append((k, self.detector.event(int(blk.seq[k]), float(blk.t[k]), code, self._ev)))

    def _run_fused(self, blk: Block, k: int, keep: bool) -> int:
        bs, tab = self._bs, self._table
        k0 = k
        cfg = self.config.bank
        k, code = F.run_block(
            self._tb, self.bank._scheduled, blk.seq, blk.t, blk.U, blk.Y, k,
            bs.x, bs.band, bs.u, self.bank.params, self.bank.dt, self.bank._mean_hold, cfg.band_width, cfg.hysteresis,
            tab.slot_of, tab.b_lo, tab.K, tab.W, tab.logdet, tab.sd, tab.pidx, tab.pms,
            *self._det, self._prm, self._ctr, self.config.resync, RESYNC_AFTER, RESYNC_BELOW, RESYNC_SIGNATURE,
            MAX_GAP, self._dyn, self._zrun, self._rok, keep, blk.ll, blk.nis, blk.z, blk.g, blk.post, blk.f, blk.act, blk.status, self._ev,
            self._need)
        if keep and k > k0:  # the scale records in the hypotheses' sizes (the loop's are the filters')
            blk.f[k0:k, 0] *= self._mult[blk.act[k0:k, 0]]
        if code == F.MISS:  # solve the missing gains, redo the sample
            before = tab.used
            tab.ensure(self._need[1:], int(self._need[0]))
            self._solved_in_stream += tab.used - before
        elif code == F.EVENT:
            self._event(blk, k - 1, int(self._ev[3]))
            self._restore()
        elif code == F.RECENTRE:
            self._recentre(float(self._ev[0]), float(blk.t[k - 1]))
        return k

    def _step_general(self, blk: Block, k: int, keep: bool) -> None:
        """One sample through ``Bank.step`` and the detector kernel (EKF mode, and models
        without compiled kernels)."""
        s = int(blk.seq[k])
        last = int(self._ctr[F.C_LAST])
        if s <= last:
            self._count("duplicates" if s == last else "late")
            blk.status[k] = F.S_DUPLICATE if s == last else F.S_LATE
            return
        bs = self._bs
        u = np.where(np.isfinite(blk.U[k]), blk.U[k], bs.u)  # no input: hold the last one
        y = blk.Y[k]
        mask = np.isfinite(y)
        if not mask.all():
            self._count("dropouts")
        gap = s - last - 1
        if gap > 0:
            self._count("gaps")
            self._count("gap_samples", gap)
            for _ in range(gap):
                bs = self.bank.predict(bs, bs.u)
        c, base = int(self._det[0][DK.ACTIVE]), int(self._prm[DK.P_BASE])
        bs, out = self.bank.step(bs, u, y, mask, follow=(base, c) if c != base else None)
        code = DK.detector_advance(*self._det, out.ll, np.ascontiguousarray(out.w), out.logdet, float(blk.t[k]),
                                   self._prm, self._ev, self._lle)
        bs = self._resync(bs)
        self._bs = bs
        self._ctr[F.C_LAST] = s
        self._count("processed")
        blk.status[k] = F.S_PROCESSED
        if keep:
            self._keep(blk, k, out)
        if code != DK.NONE:
            self._count("detections")
            self._event(blk, k, code)
            self._restore()
        else:
            a = DK.recentre_due(self._det[0], self._det[1], self._rok, float(blk.t[k]), self.config.dt)
            if a != 0.0:
                self._recentre(a, float(blk.t[k]))

    def _set_size(self, j: int, mult: float) -> None:
        """Row j's filter at ``mult`` times its hypothesis' size."""
        self._mult[j] = mult
        if mult == 1.0:
            self.bank.params[j] = self._params0[j]
        else:
            h = self.bank.hypotheses[j]
            self.bank.params[j] = self.model.parameters(replace(h, size=h.size * mult))
        classes = getattr(self.model, "dynamics_classes", None)
        if classes is not None:
            self._dyn[:] = classes(self.bank.params)

    def _recentre(self, a: float, t: float) -> None:
        """Move the model in force c to a times its filter's size (``detect._kernels.recentre_due``
        says when): its parameters to that size; its state to the one a filter of that size
        would have to first order, ``x_0 + a (x_c - x_0)`` (x_0 the base filter's; the
        difference of the two is linear in the size as their innovations are); the
        detector's sums rescaled to it (``recentre_state``). The gains stay as looked up by
        the operating point: a sized kind's change is an offset proportional to its size, so
        the gain table's entries solved so far (at the hypothesis' size) are kept, not
        re-solved at the new one."""
        c, b = int(self._det[0][DK.ACTIVE]), int(self._prm[DK.P_BASE])
        x = self._bs.x
        x[c] = x[b] + a * (x[c] - x[b])
        self._set_size(c, self._mult[c] * a)
        DK.recentre_state(self._det[1], a, t)
        self._count("recentred")

    def _restore(self) -> None:
        """After a declaration: every row but the new model in force back at its hypothesis'
        size (an alternative is sized relative to it; the model in force keeps its own, also
        when the change was declared unexplained and it stays the reference)."""
        c = int(self._det[0][DK.ACTIVE])
        for j in np.flatnonzero(self._mult != 1.0):
            if j != c:
                self._set_size(int(j), 1.0)

    def _resync(self, st: BankState) -> BankState:
        """Restart every alternative whose CUSUM restarted from the estimate of the model in
        force. A CUSUM restart says: no change before now; the alternative filter then
        hypothesizes a change from now on, so it starts where the in-force filter is,
        instead of from the biased estimate its wrong model carried so far (which would
        make it lose evidence to a static look-alike for a spool time constant after a
        real change). Once it has been quiet (its CUSUM at 0, or below ``RESYNC_BELOW`` while
        its filter predicts unlike the in-force one: ``_fused.resync_rows``) for
        ``RESYNC_AFTER`` samples: a restart by noise just after a change would otherwise
        throw away the alignment of the true hypothesis' filter with it. Not the base model
        while another one is in force: the detector sizes the model in force from the
        difference of its innovations and the base filter's (``detect._cusum``), which holds for the base filter's own trajectory; a base filter
        restarted from the in-force estimate every sample would make a health change of
        another size than its hypothesis' look unexplained. The rule is ``_fused.resync_rows``,
        which the compiled loop calls too; it also counts each row's quiet samples, so this
        runs after every step, with resync on or off."""
        c = int(self._det[0][DK.ACTIVE])
        sel = self._sel
        if not F.resync_rows(self._det[2], self._zrun, c, int(self._prm[DK.P_BASE]), RESYNC_AFTER,
                             RESYNC_BELOW, RESYNC_SIGNATURE, self._lle[2], self._dyn, self.config.resync, sel):
            return st
        x = st.x.copy()
        x[sel] = st.x[c]
        if self.config.bank.mode == "ekf":
            P = st.P.copy()
            P[sel] = st.P[c]
            return st._replace(x=x, P=P)
        return st._replace(x=x)

    # ---- records -------------------------------------------------------------------
    def record(self, blk: Block, k: int) -> dict:
        """The /bank record of sample k of a block run with ``keep``."""
        c = int(blk.act[k, 0])
        rec = {"seq": int(blk.seq[k]), "t": float(blk.t[k]), "active": self.bank.names[c]}
        if blk.status[k] == F.S_STARTED:
            rec.update(dll=None, nis=None, cusum=[0.0] * self.bank.M)
        else:
            rec.update(dll=np.round(blk.ll[k] - blk.ll[k, c], 6).tolist(), nis=np.round(blk.nis[k], 4).tolist(),
                       cusum=np.round(blk.g[k], 4).tolist())
        rec["log_post"] = np.round(np.log(blk.post[k]), 4).tolist()
        rec["scale"] = round(float(blk.f[k, 0]), 4)
        rec["unexplained"] = bool(blk.act[k, 1])
        rec["consistency"] = round(float(blk.f[k, 1]), 4)
        return rec
