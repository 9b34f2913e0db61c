"""The sample wire format (DESIGN.md): one JSON object per instant of the test stand,

    {"stand": "cell-1", "seq": 1234, "t": 18.51, "u": {"Wf": 1.71}, "y": {"N1": 4349.2, ...}}

Encoding of simulated runs and decoding/validation of received payloads live here, so the
simulator, the streaming node and replay share one codec.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Iterator

from ._errors import KfbankError
from .sim._truth import SimResult

__all__ = ["MAX_PAYLOAD", "RejectedPayload", "Sample", "decode_sample", "encode_samples"]

MAX_PAYLOAD = 64 * 1024  # bytes; a sample is about 200


class RejectedPayload(KfbankError, ValueError):
    """A received payload that is not a valid sample; the message is the reason."""


@dataclass(frozen=True)
class Sample:
    stand: str
    seq: int
    t: float
    u: dict
    y: dict


def _channels(obj, name: str, known: tuple[str, ...]) -> dict:
    if not isinstance(obj, dict):
        raise RejectedPayload(f"'{name}' must be an object of channel values, got {type(obj).__name__}")
    for k, v in obj.items():
        if k not in known:
            raise RejectedPayload(f"unknown channel '{name}.{k}' (known: {', '.join(known)})")
        if v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise RejectedPayload(f"'{name}.{k}' must be a number or null, got {type(v).__name__}")
        if not math.isfinite(v):
            raise RejectedPayload(f"'{name}.{k}' is not finite ({v})")
    return obj


def _no_constants(c: str):
    raise ValueError(f"non-standard JSON constant {c}")


def decode_sample(raw: bytes | str, *, stand: str | None, inputs: tuple[str, ...],
                  outputs: tuple[str, ...]) -> Sample:
    """Parse and validate one payload; raise :class:`RejectedPayload` naming what is wrong.

    A missing or null channel is a dropout, not an error."""
    if len(raw) > MAX_PAYLOAD:
        raise RejectedPayload(f"payload of {len(raw)} bytes exceeds {MAX_PAYLOAD}")
    try:
        obj = json.loads(raw, parse_constant=_no_constants)
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        raise RejectedPayload(f"not JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise RejectedPayload(f"a sample must be a JSON object, got {type(obj).__name__}")
    for key in ("stand", "seq", "t", "u", "y"):
        if key not in obj:
            raise RejectedPayload(f"missing field '{key}'")
    if not isinstance(obj["stand"], str):
        raise RejectedPayload("'stand' must be a string")
    if stand is not None and obj["stand"] != stand:
        raise RejectedPayload(f"stand {obj['stand']!r} is not this node's stand {stand!r}")
    seq = obj["seq"]
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
        raise RejectedPayload(f"'seq' must be a non-negative integer, got {seq!r}")
    t = obj["t"]
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t):
        raise RejectedPayload(f"'t' must be a finite number of seconds, got {t!r}")
    u = _channels(obj["u"], "u", inputs)
    y = _channels(obj["y"], "y", outputs)
    return Sample(obj["stand"], seq, float(t), u, y)


def _decimals(res: float) -> int:
    return max(0, -int(round(math.log10(res))))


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
