"""The sample wire format (DESIGN.md): one JSON object per instant of the test stand,

    {"stand": "cell-1", "seq": 1234, "t": 18.51, "u": {"Wf": 1.71}, "y": {"N1": 4349.2, ...}}

Encoding of simulated runs and decoding/validation of received payloads live here, so the
simulator, the streaming node and replay share one codec.
"""
from __future__ import annotations

import json
import math
from typing import Iterator

from .sim._truth import SimResult

__all__ = ["encode_samples", "sample_dict"]


def _decimals(res: float) -> int:
    return max(0, -int(round(math.log10(res))))


def sample_dict(stand: str, seq: int, t: float, u: dict, y: dict) -> dict:
    return {"stand": stand, "seq": int(seq), "t": t, "u": u, "y": y}


def encode_samples(run: SimResult, stand: str, *, index: int = 0, t0: float = 0.0) -> Iterator[tuple[int, float, bytes]]:
    """Yield ``(seq, t, payload bytes)`` for run ``index`` of a simulation, values at the
    recording resolution of each channel (see ``measurement_resolution``)."""
    y = run.y[index]
    u = run.u[index]
    dec_y = [_decimals(r) for r in run.y_resolution]
    dec_u = [_decimals(r) for r in run.u_resolution]
    yn, un = run.output_names, run.input_names
    for k in range(len(run.t)):
        t = round(t0 + float(run.t[k]), 9)
        payload = {
            "stand": stand,
            "seq": k,
            "t": t,
            "u": {n: round(float(u[k, j]), dec_u[j]) for j, n in enumerate(un)},
            "y": {n: round(float(y[k, j]), dec_y[j]) for j, n in enumerate(yn)},
        }
        yield k, t, json.dumps(payload, separators=(",", ":")).encode()
