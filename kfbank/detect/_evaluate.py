"""Scoring detections against ground truth (``/truth`` events of a simulated recording).

Each truth change (``fault_onset``, ``fault_clear``, ``hidden_effect``) owns the first
detection within ``max_delay`` seconds after it and before the next change: detected or
not, delay from the true change time, isolated right or not. A fault is isolated right
when the declared hypothesis has the same kind and target and a size of the same sign (a
bias of another size than the catalogue's counts as that sensor and sign); a cleared fault
when the declared hypothesis is nominal; a hidden effect (in no hypothesis) when it is
declared ``unexplained``. Every other detection is a false alarm.
"""
from __future__ import annotations

import math
from typing import Sequence

from ..models._hypotheses import Hypothesis
from ._cusum import UNEXPLAINED

__all__ = ["evaluate", "matches"]


def matches(declared: Hypothesis, kind: str, target: str, size: float) -> bool:
    if declared.kind != kind:
        return False
    if kind == "nominal":
        return True
    return declared.target == target and math.copysign(1.0, declared.size) == math.copysign(1.0, size)


def evaluate(detections: Sequence[dict], truth: Sequence[dict], hypotheses: Sequence[Hypothesis],
             t_start: float, t_end: float, *, max_delay: float = 10.0) -> dict:
    by_name = {h.name: h for h in hypotheses}
    changes = sorted((e for e in truth if e.get("kind") in ("fault_onset", "fault_clear", "hidden_effect")),
                     key=lambda e: e["t"])
    used: set[int] = set()
    per_change = []
    for i, ev in enumerate(changes):
        t_c = float(ev["t"])
        t_next = float(changes[i + 1]["t"]) if i + 1 < len(changes) else math.inf
        hit = None
        for k, d in enumerate(detections):
            if k not in used and t_c <= d["t_detect"] < min(t_c + max_delay, t_next):
                hit = k
                break
        entry = {"t": t_c, "kind": ev["kind"], "name": ev["name"], "detected": hit is not None,
                 "delay_s": None, "declared": None, "isolated": None}
        if hit is not None:
            used.add(hit)
            d = detections[hit]
            entry["delay_s"] = d["t_detect"] - t_c
            entry["declared"] = d["to"]
            det = by_name.get(d["to"])
            detail = ev.get("detail") or {}
            if ev["kind"] == "fault_onset" and det is not None:
                entry["isolated"] = matches(det, detail.get("kind", ""), detail.get("target", ""),
                                            float(detail.get("size", 0.0)))
            elif ev["kind"] == "fault_clear" and det is not None:
                entry["isolated"] = det.kind == "nominal"
            elif ev["kind"] == "hidden_effect":  # in no hypothesis: right when declared unexplained
                entry["isolated"] = d["to"] == UNEXPLAINED
        per_change.append(entry)
    false = [d for k, d in enumerate(detections) if k not in used]
    hours = max(t_end - t_start, 1e-9) / 3600.0
    onsets = [c for c in per_change if c["kind"] in ("fault_onset", "fault_clear", "hidden_effect")]
    return {
        "changes": per_change,
        "detected": sum(c["detected"] for c in per_change),
        "isolated": sum(bool(c["isolated"]) for c in onsets),
        "n_changes": len(per_change),
        "false_alarms": len(false),
        "false_alarm_times": [d["t_detect"] for d in false],
        "duration_s": t_end - t_start,
        "false_alarms_per_hour": len(false) / hours,
    }
