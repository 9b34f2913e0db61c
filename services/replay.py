"""`kfbank replay`: the pipeline offline over a recording, as fast as it goes.

Reads ``/samples`` of any recording in the DESIGN.md layout (also ones written by other
tools, without ``/truth`` or kfbank metadata), runs the same pipeline as the streaming
node, and reports the detections and, where ``/truth`` exists, the metrics.
"""
from __future__ import annotations

import json
import queue
import threading
from pathlib import Path

import numpy as np

from kfbank._fused import S_PROCESSED, S_STARTED
from kfbank._pipeline import Pipeline, PipelineConfig, PipelineResult
from kfbank._samples import decode_samples
from kfbank.detect import evaluate
from kfbank.models import hypotheses_from_data, load_hypotheses, make_engine

from ._noise import engine_for_recording, noise_of
from ._progress import Progress
from .recording import RecordingError, iter_message_blocks, read_metadata

__all__ = ["replay"]


def _node_settings(path) -> dict:
    """dt, false-alarm rate, sentinels and hypotheses of the node that wrote a recording, if it did."""
    meta = read_metadata(path).get("kfbank", {})
    if meta.get("source") != "kfbank node":
        return {}
    cfg = json.loads(meta.get("config", "{}"))
    out = {"dt": cfg.get("dt"), "false_alarms_per_hour": cfg.get("false_alarms_per_hour"),
           "sentinels": cfg.get("sentinels")}
    if "hypotheses" in meta:
        out["hypotheses"] = hypotheses_from_data(json.loads(meta["hypotheses"]), f"{path} metadata")
    return out


def replay(path: str | Path, *, hypotheses: str | Path | None = None, false_alarms_per_hour: float | None = None,
           dt: float | None = None, progress: bool | None = None, bank_sink=None, rrd: str | Path | None = None,
           model: str | Path | None = None, sentinels: bool | None = None, noise: str | None = None) -> dict:
    """Replay a recording; returns the report ``{"detections": [...], "metrics": {...}}``.

    A recording written by ``kfbank node`` is replayed with that node's sample time,
    false-alarm rate, sentinels and hypotheses unless others are given, so replay
    reproduces the node's detections. ``model``: a model file (``kfbank msd``'s model.json)
    instead of the reference engine. ``sentinels``: run the model's sentinels (changes
    outside the bank declared "unexplained"; default on). ``noise``: the sensor noise
    profile (``"test-stand"`` or ``"control-grade"``); default: the one a kfbank node or
    ``kfbank simulate`` wrote the recording with, else the one the noise of the first
    DT_SAMPLES samples fits, else the model file's, else test-stand (``metrics.noise``
    says which, and warns where the profile in use does not fit the readings)."""
    engine = make_engine(model)  # its channels, the same in every noise profile (the profile: below)
    node = _node_settings(path)
    if false_alarms_per_hour is None:
        false_alarms_per_hour = node.get("false_alarms_per_hour") or 0.1
    dt = dt if dt is not None else node.get("dt")
    if sentinels is None:
        sentinels = node.get("sentinels") is not False
    inputs = tuple(c.name for c in engine.inputs)
    outputs = tuple(c.name for c in engine.outputs)
    truth, rejects, n_raw, n = [], [], 0, 0
    pending: list = []  # decoded blocks waiting for the pipeline (it needs dt and the stand first)
    pipe = dash = bar = None
    detections = []
    decoded = _decode_ahead(path, inputs, outputs, truth)

    def show(done):  # progress once the decoder (ahead) knows the total
        if bar is not None and decoded.finished:
            bar(done, decoded.total)

    try:
        for item in decoded:
            if item is not _DONE:
                sa, rej, raw = item
                rejects.extend(rej)
                n_raw += raw
                if len(sa):
                    pending.append(sa)
                if pipe is None and sum(len(p) for p in pending) < DT_SAMPLES:
                    continue  # the sample time is the median spacing of the first DT_SAMPLES
            if pipe is None and pending:
                t0 = np.concatenate([p.t for p in pending])[:DT_SAMPLES]
                engine, noise_check = engine_for_recording(path, model, noise, t0,
                                                           np.concatenate([p.Y for p in pending])[:DT_SAMPLES])
                if hypotheses:
                    hyps = load_hypotheses(hypotheses)
                else:  # (the default ones are sized in the noise profile's sigmas)
                    hyps = node.get("hypotheses") or engine.default_hypotheses()
                pipe, dash, bank_sink = _start(engine, hyps, pending, dt, false_alarms_per_hour, rrd, bank_sink,
                                               outputs, sentinels)
                dt = pipe.config.dt
                bar = Progress(f"replay {Path(path).name}", enabled=progress)
            for part in pending:
                n = _run_part(pipe, part, n, detections, bank_sink, inputs, outputs, show)
            pending = []
        show(n)  # the end (the decoder's total is known by now: its last item was read)
    finally:
        decoded.close()
    if not n_raw:
        raise RecordingError(f"{path} has no /samples")
    if pipe is None:
        raise RecordingError(f"{path}: none of {n_raw} samples is valid (first: {rejects[0]})")
    if dash is not None:
        dash.close()
    metrics = {"samples": n, "rejected": len(rejects), "dt": dt, **pipe.counts,
               "threshold": pipe.detector.h, "false_alarm_rate_per_hour_set": false_alarms_per_hour,
               "sentinels": sentinels, "gains": pipe.gains, "noise": noise_check}
    if truth:
        metrics.update(evaluate(detections, truth, hyps, decoded.t_first, decoded.t_last))
    return {"detections": detections, "metrics": metrics, "hypotheses": list(pipe.bank.names),
            "model": {"name": engine.name, "digest": engine.digest(), "noise": noise_of(engine)}}


DT_SAMPLES = 2000  # the recording's own sample time and sensor noise: from its first samples
_DONE = object()


class _decode_ahead:
    """The recording's /samples decoded part by part (DT_SAMPLES payloads of an MCAP chunk)
    in a thread of its own, ahead of the pipeline: the decoder and the compiled loop both run without
    the GIL, so on two cores the decoding is hidden behind the filtering. Iterating yields
    (SampleArrays, rejects, payloads in the part) per part in file order, then ``_DONE``
    after the last (``finished`` is set, and ``total``, the valid samples of all, as soon as
    the thread has decoded every block, usually long before the caller is there); /truth
    records are appended to ``truth``. An error of the reader is raised where it is met, in
    order. ``close()`` stops the thread."""

    def __init__(self, path, inputs, outputs, truth: list) -> None:
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self.finished, self.total = False, 0
        self.t_first = self.t_last = None
        self._thread = threading.Thread(target=self._produce, args=(path, inputs, outputs), daemon=True,
                                        name="kfbank-replay-decode")
        self._truth = truth
        self._thread.start()

    def _produce(self, path, inputs, outputs) -> None:
        try:
            total = 0
            for b in iter_message_blocks(path, ["/samples", "/truth"]):
                if self._stop.is_set():
                    return
                if b.topic == "/samples":  # in parts of DT_SAMPLES: the pipeline starts after the first
                    for k0 in range(0, b.start.size, DT_SAMPLES):
                        st, sz = b.start[k0:k0 + DT_SAMPLES], b.size[k0:k0 + DT_SAMPLES]
                        sa, rej = decode_samples([(b.buf, st, sz)], inputs=inputs, outputs=outputs)
                        total += len(sa)
                        self._q.put(("s", sa, rej, int(st.size)))
                else:
                    self._q.put(("t", [json.loads(b.payload(k)) for k in range(b.start.size)]))
            self.total = total
            self.finished = True  # (after total: the caller's thread reads both)
            self._q.put(("done",))
        except BaseException as exc:  # raised in the caller's thread, in order
            self._q.put(("error", exc))

    def __iter__(self):
        while True:
            item = self._q.get()
            if item[0] == "s":
                sa = item[1]
                if len(sa):
                    self.t_first = float(sa.t[0]) if self.t_first is None else self.t_first
                    self.t_last = float(sa.t[-1])
                yield item[1:]
            elif item[0] == "t":
                self._truth.extend(item[1])
            elif item[0] == "done":
                yield _DONE
                return
            else:
                raise item[1]

    def close(self) -> None:
        self._stop.set()
        self._thread.join()


def _start(engine, hyps, pending, dt, false_alarms_per_hour, rrd, bank_sink, outputs, sentinels):
    """The pipeline for a recording, its sample time (given, or the median spacing of the
    first samples) and stand from its first decoded blocks; the dashboard sink with
    ``rrd``. Returns (pipeline, dashboard or None, the bank sink)."""
    if dt is None:
        ts = np.unique(np.concatenate([p.t for p in pending])[:DT_SAMPLES])
        dts = np.sort(np.diff(ts))
        dt = round(float(dts[len(dts) // 2]), 9) if dts.size else 0.015
    stand = next((p.stand for p in pending if p.stand is not None), None)
    pipe = Pipeline(engine, hyps, PipelineConfig(dt=dt, false_alarms_per_hour=false_alarms_per_hour,
                                                 sentinels=sentinels), stand=stand)
    pipe.prefill_gains()  # every band's gains at once, before the first sample
    dash = None
    if rrd is not None:
        from .dashboard import Dashboard

        dash = Dashboard.from_spec(f"save:{rrd}", pipe.bank.names, outputs, footer=True)
        inner = bank_sink

        def bank_sink(s, res):  # the dashboard is one more sink
            dash.log(s, res)
            if inner is not None:
                inner(s, res)
    return pipe, dash, bank_sink


def _run_part(pipe, sa, n, detections, bank_sink, inputs, outputs, show) -> int:
    """One decoded block through the pipeline, in steps of STEP samples (``show(samples
    run)`` between them); returns the samples run so far."""
    for k0 in range(0, len(sa), STEP):
        sl = slice(k0, min(len(sa), k0 + STEP))
        blk = pipe.run(sa.seq[sl], sa.t[sl], sa.U[sl], sa.Y[sl], keep=bank_sink is not None)
        detections.extend(d.to_dict() for _k, d in blk.detections)
        if bank_sink is not None:
            _sink(pipe, blk, sa, k0, bank_sink, inputs, outputs)
        show(n + sl.stop)
    return n + len(sa)


STEP = 4096  # samples per call of the pipeline's compiled loop; progress between them


def _sink(pipe: Pipeline, blk, sa, k0: int, bank_sink, inputs, outputs) -> None:
    """Hand each processed sample of a block, with its record, to ``bank_sink(sample, result)``."""
    events = dict(blk.detections)
    for k in np.flatnonzero((blk.status == S_PROCESSED) | (blk.status == S_STARTED)):
        k = int(k)
        z = None if blk.status[k] == S_STARTED else blk.z[k].copy()
        res = PipelineResult(pipe.record(blk, k), events.get(k), "processed", z)
        bank_sink(sa.sample(k0 + k, inputs, outputs), res)


def report_text(path, rep: dict) -> str:
    m = rep["metrics"]
    lines = [f"{path}: {m['samples']} samples, {m['rejected']} rejected, {len(rep['detections'])} detections "
             f"(threshold {m['threshold']:.2f} nats at {m['false_alarm_rate_per_hour_set']} false alarms/h)"]
    for d in rep["detections"]:
        lines.append(f"  t = {d['t_detect']:8.3f} s  {d['from']} -> {d['to']}  "
                     f"(onset {d['t_onset']:.3f} s, delay {d['delay_s'] * 1000:.0f} ms, llr {d['llr']:.1f})")
    for c in m.get("changes", []):
        if c["detected"]:
            iso = "" if c["isolated"] is None else (", isolated right" if c["isolated"] else ", isolated WRONG")
            lines.append(f"  truth {c['kind']} {c['name']} at {c['t']:.2f} s: detected after "
                         f"{c['delay_s'] * 1000:.0f} ms as {c['declared']}{iso}")
        else:
            lines.append(f"  truth {c['kind']} {c['name']} at {c['t']:.2f} s: NOT detected")
    if (m.get("noise") or {}).get("warning"):
        lines.append(f"  WARNING: {m['noise']['warning']}")
    if "false_alarms" in m:
        lines.append(f"  false alarms: {m['false_alarms']} ({m['false_alarms_per_hour']:.2f}/h over "
                     f"{m['duration_s']:.0f} s)")
    return "\n".join(lines)
