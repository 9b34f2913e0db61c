"""`kfbank replay`: the pipeline offline over a recording, as fast as it goes.

Reads ``/samples`` of any recording in the DESIGN.md layout (also ones written by other
tools, without ``/truth`` or kfbank metadata), runs the same pipeline as the streaming
node, and reports the detections and, where ``/truth`` exists, the metrics.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from kfbank import Turbofan
from kfbank._fused import S_PROCESSED, S_STARTED
from kfbank._pipeline import Pipeline, PipelineConfig, PipelineResult
from kfbank._samples import decode_samples
from kfbank.detect import evaluate
from kfbank.models import hypotheses_from_data, load_hypotheses, load_model

from ._progress import Progress
from .recording import RecordingError, iter_message_blocks, read_metadata

__all__ = ["replay"]


def _node_settings(path) -> dict:
    """dt, false-alarm rate and hypotheses of the node that wrote a recording, if it did."""
    meta = read_metadata(path).get("kfbank", {})
    if meta.get("source") != "kfbank node":
        return {}
    cfg = json.loads(meta.get("config", "{}"))
    out = {"dt": cfg.get("dt"), "false_alarms_per_hour": cfg.get("false_alarms_per_hour")}
    if "hypotheses" in meta:
        out["hypotheses"] = hypotheses_from_data(json.loads(meta["hypotheses"]), f"{path} metadata")
    return out


def replay(path: str | Path, *, hypotheses: str | Path | None = None, false_alarms_per_hour: float | None = None,
           dt: float | None = None, progress: bool | None = None, bank_sink=None, rrd: str | Path | None = None,
           model: str | Path | None = None) -> dict:
    """Replay a recording; returns the report ``{"detections": [...], "metrics": {...}}``.

    A recording written by ``kfbank node`` is replayed with that node's sample time,
    false-alarm rate and hypotheses unless others are given, so replay reproduces the
    node's detections. ``model``: a model file (``kfbank msd``'s model.json) instead of the
    reference engine."""
    engine = load_model(model) if model else Turbofan()
    node = _node_settings(path)
    if hypotheses:
        hyps = load_hypotheses(hypotheses)
    else:
        hyps = node.get("hypotheses") or engine.default_hypotheses()
    if false_alarms_per_hour is None:
        false_alarms_per_hour = node.get("false_alarms_per_hour") or 0.1
    dt = dt if dt is not None else node.get("dt")
    inputs = tuple(c.name for c in engine.inputs)
    outputs = tuple(c.name for c in engine.outputs)
    blocks, truth = [], []
    for b in iter_message_blocks(path, ["/samples", "/truth"]):
        if b.topic == "/samples":
            blocks.append((b.buf, b.start, b.size))
        else:
            truth.extend(json.loads(b.payload(k)) for k in range(b.start.size))
    n_raw = sum(int(b[1].size) for b in blocks)
    if not n_raw:
        raise RecordingError(f"{path} has no /samples")
    sa, rejects = decode_samples(blocks, inputs=inputs, outputs=outputs)
    if not len(sa):
        raise RecordingError(f"{path}: none of {n_raw} samples is valid (first: {rejects[0]})")
    if dt is None:  # the recording's own sample time: median spacing
        ts = np.unique(sa.t[:2000])
        dts = np.sort(np.diff(ts))
        dt = round(float(dts[len(dts) // 2]), 9) if dts.size else 0.015
    cfg = PipelineConfig(dt=dt, false_alarms_per_hour=false_alarms_per_hour)
    pipe = Pipeline(engine, hyps, cfg, stand=sa.stand)
    dash = None
    if rrd is not None:
        from .dashboard import Dashboard

        dash = Dashboard.from_spec(f"save:{rrd}", pipe.bank.names, outputs, footer=True)
        inner = bank_sink

        def bank_sink(s, res):  # noqa: F811 - the dashboard is one more sink
            dash.log(s, res)
            if inner is not None:
                inner(s, res)
    bar = Progress(f"replay {Path(path).name}", enabled=progress)
    n = len(sa)
    detections = []
    step = 4096  # blocks of samples through the pipeline's compiled loop; progress between them
    for k0 in range(0, n, step):
        sl = slice(k0, min(n, k0 + step))
        blk = pipe.run(sa.seq[sl], sa.t[sl], sa.U[sl], sa.Y[sl], keep=bank_sink is not None)
        detections.extend(d.to_dict() for _k, d in blk.detections)
        if bank_sink is not None:
            _sink(pipe, blk, sa, k0, bank_sink, inputs, outputs)
        bar(sl.stop, n)
    if dash is not None:
        dash.close()
    metrics = {"samples": n, "rejected": len(rejects), "dt": dt, **pipe.counts,
               "threshold": pipe.detector.h, "false_alarm_rate_per_hour_set": false_alarms_per_hour}
    if truth:
        metrics.update(evaluate(detections, truth, hyps, float(sa.t[0]), float(sa.t[-1])))
    return {"detections": detections, "metrics": metrics, "hypotheses": list(pipe.bank.names),
            "model": {"name": engine.name, "digest": engine.digest()}}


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
    if "false_alarms" in m:
        lines.append(f"  false alarms: {m['false_alarms']} ({m['false_alarms_per_hour']:.2f}/h over "
                     f"{m['duration_s']:.0f} s)")
    return "\n".join(lines)
