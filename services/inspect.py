"""`kfbank inspect`: a human summary of a recording."""
from __future__ import annotations

import math
from pathlib import Path

from .recording import read_recording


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
        lines.append(f"  {'channel':<8} {'min':>12} {'mean':>12} {'max':>12}")
        for k, vals in chans.items():
            mean = math.fsum(vals) / len(vals)
            lines.append(f"  {k:<8} {min(vals):12.4f} {mean:12.4f} {max(vals):12.4f}")
    for ev in rec.truth:
        lines.append(f"  truth: {ev['kind']} {ev['name']} at t = {ev['t']:.2f} s")
    meta = rec.metadata.get("kfbank")
    if meta:
        lines.append(f"  metadata: scenario {meta.get('scenario', '?')}, seed {meta.get('seed', '?')}, "
                     f"model digest {meta.get('model_digest', '?')}")
    return "\n".join(lines)
