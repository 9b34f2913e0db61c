"""Node configuration: a TOML file, overridden by command-line flags, frozen.

```toml
stand = "cell-1"
listen = ["tcp/127.0.0.1:7447"]
connect = []
multicast = false
dt = 0.015
false_alarms_per_hour = 0.1
sentinels = true           # run the model's sentinels: changes outside the bank are declared "unexplained"
hypotheses = ""            # file (.toml/.json); empty: the 29 of the reference engine
model = ""                 # model file (kfbank msd's model.json); empty: the reference engine
noise = ""                 # sensor noise profile: test-stand | control-grade; empty: the model file's, else test-stand
                           # (or a table, [noise] N1 = 4.0 ...: the stand's own sigmas, the rest test-stand)
record_dir = "recordings/live"   # empty: no recording
rotate_mb = 256.0
rotate_s = 3600.0
rerun = "off"              # off | save:PATH | serve | connect:URL
queue_size = 100000
state_hz = 10.0

[zenoh]                    # passed to the zenoh session as is (TLS, user/password, ACL, router mode)
```
"""
from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

from kfbank import ConfigError
from kfbank.models import NOISE_PROFILES, custom_sigma

__all__ = ["NodeConfig", "load_config"]


@dataclass(frozen=True, kw_only=True)
class NodeConfig:
    stand: str = "cell-1"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    multicast: bool = False
    dt: float = 0.015
    false_alarms_per_hour: float = 0.1
    sentinels: bool = True
    hypotheses: str = ""
    model: str = ""
    noise: str | dict = ""
    record_dir: str = ""
    rotate_mb: float = 256.0
    rotate_s: float = 3600.0
    rerun: str = "off"
    queue_size: int = 100_000
    state_hz: float = 10.0
    zenoh: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.stand, str) or not self.stand or any(c in self.stand for c in "/*$?# "):
            raise ConfigError(f"stand must be a non-empty id without '/', '*', '$', '?', '#' or spaces, got {self.stand!r}")
        for name in ("dt", "false_alarms_per_hour", "rotate_mb", "rotate_s", "state_hz"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ConfigError(f"{name} must be a positive number, got {v!r}")
        if not isinstance(self.sentinels, bool):
            raise ConfigError(f"sentinels must be true or false, got {self.sentinels!r}")
        if isinstance(self.noise, dict):  # a [noise] table: the stand's own sigmas
            object.__setattr__(self, "noise", custom_sigma(self.noise))
        elif self.noise not in ("", *NOISE_PROFILES):
            raise ConfigError(f"noise must be one of {', '.join(NOISE_PROFILES)}, a [noise] table of channel sigmas, "
                              f"or empty (the model file's, else test-stand), got {self.noise!r}")
        if not isinstance(self.queue_size, int) or self.queue_size < 1:
            raise ConfigError(f"queue_size must be a positive integer, got {self.queue_size!r}")
        for name in ("listen", "connect"):
            v = getattr(self, name)
            if isinstance(v, str) or not all(isinstance(e, str) and "/" in e for e in v):
                raise ConfigError(f"{name} must be a list of zenoh endpoints like 'tcp/127.0.0.1:7447', got {v!r}")
            object.__setattr__(self, name, tuple(v))
        r = self.rerun
        ok = r in ("off", "serve") or r.startswith(("save:", "connect:")) or (
            r.startswith("serve:") and r[6:].isdigit())
        if not ok:
            raise ConfigError(f"rerun must be off, save:PATH, serve[:PORT] or connect:URL, got {r!r}")
        if not isinstance(self.zenoh, dict):
            raise ConfigError("[zenoh] must be a table")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["listen"], d["connect"] = list(self.listen), list(self.connect)
        return d

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


def load_config(path: str | Path | None = None, **overrides) -> NodeConfig:
    """Defaults <- TOML file <- overrides (None values are ignored)."""
    data: dict = {}
    if path:
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except OSError as exc:
            raise ConfigError(f"cannot read config {p}: {exc.strerror}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config {p} is not valid TOML: {exc}") from None
        known = {f.name for f in fields(NodeConfig)}
        extra = set(data) - known
        if extra:
            raise ConfigError(f"config {p}: unknown key(s) {sorted(extra)}; known: {sorted(known)}")
    cfg = NodeConfig(**data)
    return replace(cfg, **{k: v for k, v in overrides.items() if v is not None})
