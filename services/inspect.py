"""`kfbank inspect`: a human summary of a recording."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from kfbank import Turbofan
from kfbank.models import check_noise, measure_noise, noise_profiles

from .recording import read_recording


def _num(v) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else np.nan


def _profile_lines(t, Y, names) -> list[str]:
    """Which of the reference engine's sensor noise profiles the readings fit, when the
    recording has its outputs."""
    engine = Turbofan()
    outs = [c.name for c in engine.outputs]
    if not set(outs) <= set(names):
        return []
    cols = [names.index(o) for o in outs]
    check = check_noise(t, Y[:, cols], outs, noise_profiles(engine))
    if check.best is not None and not check.mismatched(check.best):
        return [f"  sensor noise: the reference engine's {check.best} profile (--noise {check.best})"]
    return ["  sensor noise: fits neither of the reference engine's profiles"]


def inspect_text(path: str | Path) -> str:
    rec = read_recording(path)
    lines = [f"{path}:"]
    for topic, msgs in sorted(rec.messages.items()):
        lines.append(f"  {topic:<12} {len(msgs):7d} messages")
    samples = rec.samples
    if samples:
        t0, t1 = samples[0]["t"], samples[-1]["t"]
        rate = (len(samples) - 1) / (t1 - t0) if t1 > t0 else float("nan")
        lines.append(f"  stand {samples[0].get('stand')!r}: t = {t0:.3f} .. {t1:.3f} s, {rate:.1f} Hz")
        chans: dict[str, list[float]] = {}
        for s in samples:
            for grp in ("u", "y"):
                for k, v in (s.get(grp) or {}).items():
                    if isinstance(v, (int, float)):
                        chans.setdefault(k, []).append(float(v))
        t = np.array([s["t"] for s in samples], float)
        names = list(chans)
        Y = np.array([[_num((s.get("u") or {}).get(k, (s.get("y") or {}).get(k))) for k in names] for s in samples])
        noise = dict(zip(names, measure_noise(t, Y))) if names else {}
        lines.append(f"  {'channel':<8} {'min':>12} {'mean':>12} {'max':>12} {'noise':>12}")
        for k, vals in chans.items():
            mean = math.fsum(vals) / len(vals)
            lines.append(f"  {k:<8} {min(vals):12.4f} {mean:12.4f} {max(vals):12.4f} {noise[k]:12.4g}")
        lines.append("  (noise: the white-noise sigma of each channel, measured from its second differences)")
        lines += _profile_lines(t, Y, names)
    for ev in rec.truth:
        lines.append(f"  truth: {ev['kind']} {ev['name']} at t = {ev['t']:.2f} s")
    meta = rec.metadata.get("kfbank")
    if meta:
        lines.append(f"  metadata: scenario {meta.get('scenario', '?')}, seed {meta.get('seed', '?')}, "
                     f"model digest {meta.get('model_digest', '?')}")
    return "\n".join(lines)
