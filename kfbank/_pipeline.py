"""The one pipeline of live and replay: validated sample -> bank step -> detector.

``Pipeline.process(sample)`` returns what the sinks need: the bank record of the sample
(per-hypothesis log-likelihood increments, innovation norms, CUSUM statistics, model in
force, whether no hypothesis explains the data and the consistency statistic behind it)
and a detection event or None. The pipeline never knows its source.
Duplicates and out-of-order samples (``seq`` not above the last processed) are counted
and skipped; a gap in ``seq`` is predicted across.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple, Sequence

import numpy as np

from ._errors import ConfigError
from ._samples import Sample
from .bank import Bank, BankConfig
from .detect import Detection, Detector
from .models._hypotheses import Hypothesis

__all__ = ["Pipeline", "PipelineConfig", "PipelineResult"]

MAX_GAP = 10_000  # samples predicted across at most; a longer gap restarts the filters


@dataclass(frozen=True, kw_only=True)
class PipelineConfig:
    dt: float = 0.015
    false_alarms_per_hour: float = 0.1
    settle_s: float = 1.0
    initial: str | None = None
    resync: bool = True
    bank: BankConfig = field(default_factory=BankConfig)


class PipelineResult(NamedTuple):
    """record: the /bank record; detection: an event or None; status: "processed",
    "duplicate" or "late"; z: (m,) normalized innovations of the model in force."""

    record: dict | None
    detection: Detection | None
    status: str
    z: np.ndarray | None = None


class Pipeline:
    def __init__(self, model, hypotheses: Sequence[Hypothesis], config: PipelineConfig | None = None,
                 *, stand: str = "") -> None:
        self.config = config or PipelineConfig()
        self.model = model
        self.bank = Bank(model, hypotheses, self.config.dt, self.config.bank)
        self.detector = Detector(self.bank.names, self.config.dt,
                                 false_alarms_per_hour=self.config.false_alarms_per_hour,
                                 initial=self.config.initial, stand=stand, settle_s=self.config.settle_s)
        self.outputs = tuple(c.name for c in model.outputs)
        self.inputs = tuple(c.name for c in model.inputs)
        self.stand = stand
        self.bstate = None
        self.dstate = None
        self.last_seq: int | None = None
        self.counts = {"processed": 0, "duplicates": 0, "late": 0, "gaps": 0, "gap_samples": 0,
                       "dropouts": 0, "restarts": 0, "detections": 0}

    @property
    def active(self) -> str | None:
        return None if self.dstate is None else self.bank.names[self.dstate.active]

    @property
    def unexplained(self) -> bool:
        """True while no hypothesis explains the data (the detector declared
        ``unexplained``; the model in force stays the bank's reference)."""
        return self.dstate is not None and bool(self.dstate.unexplained)

    def _vectors(self, s: Sample) -> tuple[np.ndarray, np.ndarray]:
        u = np.array([np.nan if s.u.get(n) is None else s.u[n] for n in self.inputs], float)
        y = np.array([np.nan if s.y.get(n) is None else s.y[n] for n in self.outputs], float)
        return u, y

    def process(self, s: Sample) -> PipelineResult:
        if self.last_seq is not None and s.seq <= self.last_seq:
            key = "duplicates" if s.seq == self.last_seq else "late"
            self.counts[key] += 1
            return PipelineResult(None, None, "duplicate" if key == "duplicates" else "late")
        u, y = self._vectors(s)
        if not np.all(np.isfinite(u)):
            # no input, no prediction: hold the last input (counted as a dropout)
            if self.bstate is None:
                raise ConfigError("the first sample must carry every input")
            u = np.where(np.isfinite(u), u, self.bstate.u)
        mask = np.isfinite(y)
        if not mask.all():
            self.counts["dropouts"] += 1
        if self.bstate is None or (s.seq - self.last_seq) > MAX_GAP:
            if self.bstate is not None:
                self.counts["restarts"] += 1
            self.bstate = self.bank.init(u, np.where(mask, y, np.nan))
            if self.dstate is None:
                self.dstate = self.detector.init(s.t)
            self.last_seq = s.seq
            self.counts["processed"] += 1
            return PipelineResult(self._record(s, None), None, "processed")
        gap = s.seq - self.last_seq - 1
        if gap > 0:
            self.counts["gaps"] += 1
            self.counts["gap_samples"] += gap
            for _ in range(gap):
                self.bstate = self.bank.predict(self.bstate, self.bstate.u)
        self.bstate, out = self.bank.step(self.bstate, u, y, mask)
        self.dstate, det = self.detector.step(self.dstate, out.ll, s.t, s.seq, w=out.w, logdet=out.logdet)
        if self.config.resync:
            self.bstate = self._resync(self.bstate)
        self.last_seq = s.seq
        self.counts["processed"] += 1
        if det is not None:
            self.counts["detections"] += 1
        return PipelineResult(self._record(s, out), det, "processed", out.z[self.dstate.active])

    def _resync(self, st):
        """Restart every alternative whose CUSUM restarted from the estimate of the model in
        force. A CUSUM restart says: no change before now; the alternative filter then
        hypothesizes a change from now on, so it starts where the in-force filter is,
        instead of from the biased estimate its wrong model carried so far (which would
        make it lose evidence to a static look-alike for a spool time constant after a
        real change)."""
        c = self.dstate.active
        sel = self.dstate.g == 0.0
        sel[c] = False
        if not sel.any():
            return st
        x = st.x.copy()
        x[sel] = st.x[c]
        if self.config.bank.mode == "ekf":
            P = st.P.copy()
            P[sel] = st.P[c]
            return st._replace(x=x, P=P)
        return st._replace(x=x)

    def _record(self, s: Sample, out) -> dict:
        d = self.dstate
        rec = {"seq": s.seq, "t": s.t, "active": self.bank.names[d.active]}
        if out is None:
            rec.update(dll=None, nis=None, cusum=[0.0] * self.bank.M)
        else:
            rec.update(dll=np.round(out.ll - out.ll[d.active], 6).tolist(),
                       nis=np.round(out.nis, 4).tolist(),
                       cusum=np.round(d.g, 4).tolist())
        rec["log_post"] = np.round(d.log_post, 4).tolist()
        rec["scale"] = round(float(d.scale), 4)
        rec["unexplained"] = bool(d.unexplained)
        rec["consistency"] = round(float(d.v), 4)
        return rec
