"""Hypotheses as data: a hypothesis is the nominal model plus one change.

A hypothesis file is JSON (``{"hypotheses": [...]}``) or TOML (``[[hypothesis]]``
tables); each entry has ``name``, ``kind``, ``target`` and ``size`` (in the unit of
the target; percent for health). Files are data, never code.

Kinds a model may support (the reference turbofan supports all of them):

- ``nominal``: no change.
- ``sensor_bias``: ``target`` is an output name; ``size`` adds to its measured value.
- ``input_bias``: ``target`` is an input name; the measured input is the true one plus
  ``size`` (a flowmeter bias on ``Wf``).
- ``health``: ``target`` is a component health scaler; ``size`` in percent.
- ``state_offset``: ``target`` is a state name; ``size`` adds to its derivative.
"""
from __future__ import annotations

import json
import math
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path

import tomli_w

from .._errors import HypothesisError

__all__ = [
    "HYPOTHESIS_KINDS",
    "Hypothesis",
    "dump_hypotheses",
    "hypotheses_from_data",
    "hypotheses_to_data",
    "load_hypotheses",
]

HYPOTHESIS_KINDS = ("nominal", "sensor_bias", "input_bias", "health", "state_offset")


@dataclass(frozen=True)
class Hypothesis:
    """One hypothesized model: the nominal model plus one change."""

    name: str
    kind: str
    target: str = ""
    size: float = 0.0
    unit: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise HypothesisError(f"hypothesis name must be a non-empty string, got {self.name!r}")
        if self.kind not in HYPOTHESIS_KINDS:
            raise HypothesisError(
                f"hypothesis {self.name!r}: kind must be one of {', '.join(HYPOTHESIS_KINDS)}, "
                f"got {self.kind!r}"
            )
        if not isinstance(self.size, (int, float)) or isinstance(self.size, bool) or not math.isfinite(self.size):
            raise HypothesisError(f"hypothesis {self.name!r}: size must be a finite number, got {self.size!r}")
        if self.kind != "nominal" and not self.target:
            raise HypothesisError(f"hypothesis {self.name!r}: kind {self.kind!r} needs a target")
        object.__setattr__(self, "size", float(self.size))

    def scaled(self, factor: float, name: str | None = None) -> "Hypothesis":
        """The same change with its size multiplied by ``factor``."""
        return Hypothesis(name or self.name, self.kind, self.target, self.size * factor, self.unit)


_FIELDS = ("name", "kind", "target", "size", "unit")


def hypotheses_from_data(data: object, source: str = "hypotheses") -> tuple[Hypothesis, ...]:
    """Build hypotheses from parsed JSON/TOML data; errors name the entry."""
    if isinstance(data, dict):
        entries = data.get("hypotheses", data.get("hypothesis"))
    else:
        entries = data
    if not isinstance(entries, list) or not entries:
        raise HypothesisError(f"{source}: expected a non-empty list under 'hypotheses'")
    out: list[Hypothesis] = []
    for i, e in enumerate(entries):
        if not isinstance(e, dict):
            raise HypothesisError(f"{source}: entry {i} must be a table/object, got {type(e).__name__}")
        extra = set(e) - set(_FIELDS)
        if extra:
            raise HypothesisError(f"{source}: entry {i} has unknown field(s) {sorted(extra)}")
        if "name" not in e or "kind" not in e:
            raise HypothesisError(f"{source}: entry {i} needs 'name' and 'kind'")
        out.append(Hypothesis(**{k: e[k] for k in _FIELDS if k in e}))
    names = [h.name for h in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise HypothesisError(f"{source}: duplicate hypothesis name(s) {dup}")
    return tuple(out)


def hypotheses_to_data(hyps: tuple[Hypothesis, ...] | list[Hypothesis]) -> dict:
    return {"hypotheses": [asdict(h) for h in hyps]}


def load_hypotheses(path: str | Path) -> tuple[Hypothesis, ...]:
    """Read a hypothesis file (.json or .toml)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise HypothesisError(f"cannot read hypothesis file {p}: {exc.strerror}") from None
    try:
        if p.suffix.lower() == ".toml":
            data = tomllib.loads(raw.decode("utf-8"))
        else:
            data = json.loads(raw)
    except (ValueError, UnicodeDecodeError) as exc:
        raise HypothesisError(f"hypothesis file {p} is not valid {p.suffix.lstrip('.') or 'JSON'}: {exc}") from None
    return hypotheses_from_data(data, str(p))


def dump_hypotheses(hyps: tuple[Hypothesis, ...] | list[Hypothesis], path: str | Path) -> None:
    """Write hypotheses as .toml or .json (by suffix)."""
    p = Path(path)
    data = hypotheses_to_data(hyps)
    if p.suffix.lower() == ".toml":
        p.write_text(tomli_w.dumps({"hypothesis": data["hypotheses"]}))
    else:
        p.write_text(json.dumps(data, indent=1) + "\n")
