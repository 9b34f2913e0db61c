"""`kfbank node`: the long-running daemon next to a test stand.

Data path: zenoh subscriber callback -> bounded FIFO -> one worker thread running the
pipeline (the same ``kfbank`` pipeline as ``kfbank replay``) -> sinks (zenoh publishers,
the MCAP recorder, a process of its own: ``services.recorder``; the Rerun dashboard). The
callback never blocks and does no math: it stamps the receive time and hands the raw
bytes over; when the FIFO is full the payload is counted as overflow and kept (bounded)
for the recording's /rejects.
"""
from __future__ import annotations

import base64
import gc
import json
import queue
import threading
import time
import uuid

import numpy as np
import zenoh

from kfbank._pipeline import Pipeline, PipelineConfig
from kfbank._samples import RejectedPayload, decode_sample
from kfbank.models import check_noise, hypotheses_to_data, load_hypotheses, make_engine, noise_profiles

from ._noise import noise_of
from .config import NodeConfig
from .recorder import RotatingRecorder
from .recording import versions
from .zsession import open_session

__all__ = ["Node", "RotatingRecorder"]


def reject_record(raw: bytes, reason: str) -> dict:
    """The /rejects message of a payload: its text (UTF-8), or for bytes that are not UTF-8
    the exact bytes in base64 (and a readable rendering). Nothing is truncated."""
    try:
        return {"raw": raw.decode("utf-8"), "reason": reason, "size": len(raw)}
    except UnicodeDecodeError:
        return {"raw": raw.decode("utf-8", "backslashreplace"), "raw_base64": base64.b64encode(raw).decode(),
                "reason": reason, "size": len(raw)}


NOISE_SAMPLES = 2000  # the sensor noise is checked on the first samples (30 s at 67 Hz)


class Node:
    def __init__(self, cfg: NodeConfig, *, out=print) -> None:
        self.cfg = cfg
        self.out = out
        self.engine = make_engine(cfg.model, noise=cfg.noise or None)
        self.hyps = load_hypotheses(cfg.hypotheses) if cfg.hypotheses else self.engine.default_hypotheses()
        self.pipe = Pipeline(self.engine, self.hyps,
                             PipelineConfig(dt=cfg.dt, false_alarms_per_hour=cfg.false_alarms_per_hour,
                                            sentinels=cfg.sentinels),
                             stand=cfg.stand)
        self.inputs = tuple(c.name for c in self.engine.inputs)
        self.outputs = tuple(c.name for c in self.engine.outputs)
        self.id = uuid.uuid4().hex[:12]
        self.q: queue.Queue = queue.Queue(maxsize=cfg.queue_size)
        self.overflow: list[tuple[int, bytes]] = []
        self._overflow_lock = threading.Lock()
        self.stop = threading.Event()
        self.t_start = time.time()
        self.counts = {"received": 0, "accepted": 0, "rejected": 0, "overflow": 0, "published": 0, "errors": 0}
        self.last_lag_s = 0.0
        self.recorder: RotatingRecorder | None = None
        self.dashboard = None
        self.dashboard_error: str | None = None  # set when the dashboard failed; the node runs on without it
        # the sensor noise of the first NOISE_SAMPLES accepted samples against the profile in use
        self._noise_rows: list | None = []
        self.noise_check: dict | None = None

    # ---- zenoh callbacks (never block, no math) ------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        item = (time.time_ns(), sample.payload.to_bytes())
        self.counts["received"] += 1
        try:
            self.q.put_nowait(item)
        except queue.Full:
            with self._overflow_lock:
                self.counts["overflow"] += 1
                if len(self.overflow) < 100_000:
                    self.overflow.append(item)

    def status(self) -> dict:
        pc = self.pipe.counts
        return {
            "stand": self.cfg.stand, "node": self.id, "uptime_s": round(time.time() - self.t_start, 3),
            "received": self.counts["received"], "accepted": self.counts["accepted"],
            "rejected": self.counts["rejected"], "overflow": self.counts["overflow"], "errors": self.counts["errors"],
            "duplicates": pc["duplicates"], "late": pc["late"], "gaps": pc["gaps"], "gap_samples": pc["gap_samples"],
            "dropouts": pc["dropouts"], "detections": pc["detections"], "queue_depth": self.q.qsize(),
            "lag_s": round(self.last_lag_s, 6), "active": self.pipe.active, "unexplained": self.pipe.unexplained,
            "hypotheses": len(self.hyps), "config_digest": self.cfg.digest(), "model_digest": self.engine.digest(),
            "recording": [str(p) for p in self.recorder.files] if self.recorder else [],
            "dashboard": self._dashboard_status(),
            "recorder": ({"error": self.recorder.error, "restarts": self.recorder.restarts,
                          "lost": self.recorder.lost, "pending": self.recorder.pending} if self.recorder else None),
            "gains": self.pipe.gains,
            "noise": self.noise_check or {"profile": noise_of(self.engine), "samples": 0},
        }

    def _dashboard_status(self) -> dict | None:
        d = self.dashboard
        if d is None:
            return None
        st = ({"files": [str(p) for p in d.files.files]} if d.files is not None else
              {"url": d.url} if d.url else {"spec": self.cfg.rerun})
        return {**st, "error": self.dashboard_error}

    def _on_status(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, json.dumps(self.status()))

    def _on_hypotheses(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, json.dumps(hypotheses_to_data(self.hyps)))

    # ---- worker ------------------------------------------------------------------
    def _reject(self, recv_ns: int, raw: bytes, reason: str) -> None:
        self.counts["rejected"] += 1
        if self.recorder:
            self.recorder.write("/rejects", reject_record(raw, reason), t=recv_ns / 1e9, log_time_ns=recv_ns)

    def _handle(self, recv_ns: int, raw: bytes, pubs) -> None:
        try:
            s = decode_sample(raw, stand=self.cfg.stand, inputs=self.inputs, outputs=self.outputs)
        except RejectedPayload as exc:
            self._reject(recv_ns, raw, str(exc))
            return
        try:
            res = self.pipe.process(s)
        except Exception as exc:  # a sample the pipeline cannot take must not stop the node
            self._reject(recv_ns, raw, f"pipeline error: {type(exc).__name__}: {exc}")
            return
        if res.status != "processed":
            self._reject(recv_ns, raw, f"{res.status} seq {s.seq} (last processed {self.pipe.last_seq})")
            return
        self.counts["accepted"] += 1
        self.last_lag_s = time.time() - recv_ns / 1e9
        ev = None
        if res.detection is not None:  # publish first: nothing else waits in front of it
            ev = res.detection.to_dict()
            try:
                pubs["det"].put(json.dumps(ev))
                self.counts["published"] += 1
            except Exception as exc:  # still recorded below, on /detections
                self._fault(exc)
        if self.recorder:
            self.recorder.write("/samples", raw, t=s.t, log_time_ns=recv_ns)
            self.recorder.write("/bank", res.record, t=s.t, log_time_ns=recv_ns)
            if ev is not None:
                self.recorder.write("/detections", ev, t=s.t, log_time_ns=time.time_ns())
        if ev is not None:
            self.out(f"detection: t = {ev['t_detect']:.3f} s {ev['from']} -> {ev['to']} "
                     f"(onset {ev['t_onset']:.3f} s, llr {ev['llr']:.1f})")
        if self.dashboard is not None and self.dashboard_error is None:
            try:
                self.dashboard.log(s, res)
            except Exception as exc:  # a view: its failure (a rotation's new file, say) must not stop the node
                self.dashboard_error = f"{type(exc).__name__}: {exc}"
                self.out(f"warning: the dashboard stopped at t = {s.t:.3f} s ({self.dashboard_error}); "
                         "detection and recording go on")
        now = time.monotonic()
        if now - pubs["state_t"] >= 1.0 / self.cfg.state_hz:
            pubs["state_t"] = now
            d = self.pipe.dstate
            pubs["state"].put(json.dumps({"stand": self.cfg.stand, "seq": s.seq, "t": s.t, "active": self.pipe.active,
                                          "unexplained": self.pipe.unexplained, "log_post": res.record["log_post"], "cusum": res.record["cusum"],
                                          "names": list(self.pipe.bank.names), "scale": float(d.scale)}))
        if self._noise_rows is not None:  # after the sample's outputs: the check runs once, at the 2000th
            self._note_noise(s)

    def _note_noise(self, s) -> None:
        """Keep the readings of the first NOISE_SAMPLES samples; then hold their noise
        against the profile in use once (``kfbank.models.check_noise``), in the status and,
        where it does not fit, as a warning: the node cannot change its profile while it
        runs, its user can (``--noise``)."""
        self._noise_rows.append((s.t, [np.nan if s.y.get(o) is None else s.y[o] for o in self.outputs]))
        if len(self._noise_rows) < NOISE_SAMPLES:
            return
        t = np.array([r[0] for r in self._noise_rows])
        Y = np.array([r[1] for r in self._noise_rows], float)
        self._noise_rows = None
        check = check_noise(t, Y, self.outputs, noise_profiles(self.engine), dt=self.cfg.dt)
        self.noise_check = check.to_dict(noise_of(self.engine))
        if self.noise_check["warning"]:
            self.out(f"warning: {self.noise_check['warning']}")

    def _drain_overflow(self) -> None:
        with self._overflow_lock:
            items, self.overflow = self.overflow, []
        for recv_ns, raw in items:
            self._reject(recv_ns, raw, "queue overflow: node could not keep up")

    def _fault(self, exc: Exception) -> None:
        """A fault past the pipeline: counted in the status' ``errors``, the first printed."""
        self.counts["errors"] += 1
        if self.counts["errors"] == 1:
            self.out(f"warning: handling a sample failed ({type(exc).__name__}: {exc}); counted in "
                     "the status' errors, the node goes on")

    def _worker(self, pubs) -> None:
        while True:
            try:
                recv_ns, raw = self.q.get(timeout=0.1)
            except queue.Empty:
                if self.stop.is_set():
                    break
                continue
            try:
                self._handle(recv_ns, raw, pubs)
            except Exception as exc:  # a fault past the pipeline (publishing the state, say): take the next sample
                self._fault(exc)
            if self.overflow:
                self._drain_overflow()
        self._drain_overflow()

    # ---- lifecycle -----------------------------------------------------------------
    def run(self, ready: threading.Event | None = None) -> int:
        cfg = self.cfg
        meta = {"versions": versions(), "config": cfg.to_dict(), "config_digest": cfg.digest(),
                "model": self.engine.describe(), "model_digest": self.engine.digest(),
                "hypotheses": hypotheses_to_data(self.hyps), "stand": cfg.stand, "dt": repr(cfg.dt),
                "source": "kfbank node", "node": self.id}
        if cfg.record_dir:
            self.recorder = RotatingRecorder(cfg.record_dir, cfg.stand, meta, rotate_mb=cfg.rotate_mb,
                                             rotate_s=cfg.rotate_s)
        if cfg.rerun != "off":
            from .dashboard import Dashboard

            self.dashboard = Dashboard.from_spec(cfg.rerun, self.pipe.bank.names, self.outputs, out=self.out,
                                                 rotate_mb=cfg.rotate_mb, rotate_s=cfg.rotate_s)
        self.pipe.warm_up()  # compiled kernels ready before the first sample (numba caches them on disk)
        self.pipe.prefill_gains()  # and every band's gains: no sample waits for a DARE
        session = open_session(listen=cfg.listen, connect=cfg.connect, multicast=cfg.multicast, extra=cfg.zenoh)
        try:
            base = f"kfbank/{cfg.stand}"
            pubs = {"det": session.declare_publisher(f"{base}/detections", congestion_control=zenoh.CongestionControl.BLOCK),
                    "state": session.declare_publisher(f"{base}/state"), "state_t": 0.0}
            session.declare_queryable(f"{base}/status", self._on_status)
            session.declare_queryable(f"{base}/hypotheses", self._on_hypotheses)
            worker = threading.Thread(target=self._worker, args=(pubs,), name="kfbank-worker", daemon=True)
            worker.start()
            gc.collect()
            gc.freeze()  # long-lived objects out of the collector's way: shorter pauses
            sub = session.declare_subscriber(f"{base}/samples", self._on_sample)
            # the token last: a client that sees it finds the subscriber in place
            token = session.liveliness().declare_token(f"{base}/node/{self.id}")
            self.out(f"kfbank node {self.id}: stand {cfg.stand}, {len(self.hyps)} hypotheses, listening on "
                     f"{', '.join(cfg.listen) or '-'}, connecting to {', '.join(cfg.connect) or '-'}"
                     + (f", recording to {cfg.record_dir}" if cfg.record_dir else ""))
            if ready is not None:
                ready.set()
            while not self.stop.wait(0.25):  # wakes for signals
                pass
            sub.undeclare()  # stop taking samples, then drain what was taken
            worker.join(timeout=60)
            token.undeclare()
        finally:
            if self.recorder:
                self.recorder.close()
            if self.dashboard is not None:
                try:
                    self.dashboard.close()
                except Exception as exc:  # the recording is closed already; say it, exit as usual
                    self.out(f"warning: closing the dashboard: {type(exc).__name__}: {exc}")
            session.close()
        st = self.status()
        self.out(f"kfbank node {self.id}: stopped; received {st['received']}, accepted {st['accepted']}, "
                 f"rejected {st['rejected']}, detections {st['detections']}")
        return 0
