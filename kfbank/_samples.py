"""The sample wire format (DESIGN.md): one JSON object per instant of the test stand,

    {"stand": "cell-1", "seq": 1234, "t": 18.51, "u": {"Wf": 1.71}, "y": {"N1": 4349.2, ...}}

Encoding of simulated runs and decoding/validation of received payloads live here, so the
simulator, the streaming node and replay share one codec.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Iterable, Iterator

import numpy as np

from ._errors import KfbankError
from .sim._truth import SimResult

__all__ = ["MAX_PAYLOAD", "RejectedPayload", "Sample", "SampleArrays", "decode_sample", "decode_samples",
           "encode_rows", "encode_samples"]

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


@dataclass
class SampleArrays:
    """Decoded samples as arrays (NaN: a missing or null channel), in payload order, the
    rejected ones left out; ``stand`` is the first sample's."""

    seq: np.ndarray
    t: np.ndarray
    U: np.ndarray
    Y: np.ndarray
    stand: str | None

    def __len__(self) -> int:
        return int(self.seq.shape[0])

    def sample(self, k: int, inputs: tuple[str, ...], outputs: tuple[str, ...]) -> Sample:
        """Sample k as a :class:`Sample` (null channels appear as None)."""
        f = lambda v: None if math.isnan(v) else float(v)  # noqa: E731
        return Sample(self.stand or "", int(self.seq[k]), float(self.t[k]),
                      {n: f(self.U[k, j]) for j, n in enumerate(inputs)},
                      {n: f(self.Y[k, j]) for j, n in enumerate(outputs)})


def decode_samples(blocks: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]], *, inputs: tuple[str, ...],
                   outputs: tuple[str, ...]) -> tuple[SampleArrays, list[str]]:
    """Decode many payloads at once: ``blocks`` of (buf uint8, start, size), payload k of a
    block being ``buf[start[k]:start[k] + size[k]]``. Returns the valid samples as arrays
    and the reasons of the rejected ones. The same answers as :func:`decode_sample` on each
    (``stand=None``): the plain payloads are decoded by the compiled decoder
    (``_fastjson``), every other one by ``decode_sample``."""
    from . import _fastjson as fj

    un, uo = fj.encode_names(inputs)
    yn, yo = fj.encode_names(outputs)
    fast = max(len(inputs), len(outputs)) <= fj.MAX_CHANNELS
    parts, rejects, stand = [], [], None
    for buf, start, size in blocks:
        n = start.shape[0]
        seq, t = np.zeros(n, np.int64), np.zeros(n)
        U, Y = np.full((n, len(inputs)), np.nan), np.full((n, len(outputs)), np.nan)
        spans, ok = np.zeros((n, 2), np.int64), np.zeros(n, np.bool_)
        if fast:
            fj.decode_block(buf, np.ascontiguousarray(start, np.int64), np.ascontiguousarray(size, np.int64),
                            MAX_PAYLOAD, un, uo, yn, yo, *fj.KEYS, fj.P10, seq, t, U, Y, spans, ok)
        for k in np.flatnonzero(~ok):  # declined: the general decoder accepts or rejects it
            raw = buf[start[k]:start[k] + size[k]].tobytes()
            try:
                s = decode_sample(raw, stand=None, inputs=inputs, outputs=outputs)
            except RejectedPayload as exc:
                rejects.append(str(exc))
                continue
            seq[k], t[k] = s.seq, s.t
            U[k] = [np.nan if s.u.get(c) is None else s.u[c] for c in inputs]
            Y[k] = [np.nan if s.y.get(c) is None else s.y[c] for c in outputs]
            ok[k] = True
            spans[k] = -1
        if stand is None and ok.any():
            k = int(np.flatnonzero(ok)[0])
            stand = (buf[spans[k, 0]:spans[k, 1]].tobytes().decode() if spans[k, 0] >= 0 else
                     decode_sample(buf[start[k]:start[k] + size[k]].tobytes(), stand=None, inputs=inputs,
                                   outputs=outputs).stand)
        parts.append((seq[ok], t[ok], U[ok], Y[ok]))
    if not parts:
        return SampleArrays(np.zeros(0, np.int64), np.zeros(0), np.zeros((0, len(inputs))),
                            np.zeros((0, len(outputs))), None), rejects
    cat = [np.concatenate(p) for p in zip(*parts)]
    return SampleArrays(*cat, stand), rejects


def _decimals(res: float) -> int:
    return max(0, -int(round(math.log10(res))))


def encode_samples(run: SimResult, stand: str, *, index: int = 0, t0: float = 0.0) -> Iterator[tuple[int, float, bytes]]:
    """Yield ``(seq, t, payload bytes)`` for run ``index`` of a simulation, values at the
    recording resolution of each channel (see ``measurement_resolution``)."""
    seq = range(len(run.t))
    t = [round(t0 + float(x), 9) for x in run.t]
    payloads = encode_rows(stand, seq, t, run.u[index], run.y[index], run.input_names, run.output_names,
                           run.u_resolution, run.y_resolution)
    yield from zip(seq, t, payloads)


def encode_rows(stand: str, seq, t, u, y, input_names, output_names, u_resolution, y_resolution) -> Iterator[bytes]:
    """Sample payloads from arrays: ``seq`` and ``t`` (n), ``u`` (n, inputs), ``y`` (n,
    outputs), each value rounded to its channel's recording resolution."""
    dec_u = [_decimals(r) for r in u_resolution]
    dec_y = [_decimals(r) for r in y_resolution]
    for k in range(len(seq)):
        payload = {
            "stand": stand,
            "seq": int(seq[k]),
            "t": float(t[k]),
            "u": {n: round(float(u[k, j]), dec_u[j]) for j, n in enumerate(input_names)},
            "y": {n: round(float(y[k, j]), dec_y[j]) for j, n in enumerate(output_names)},
        }
        yield json.dumps(payload, separators=(",", ":")).encode()
