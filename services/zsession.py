"""Opening zenoh sessions the way DESIGN.md says: peer mode, explicit endpoints,
multicast scouting off unless asked for, a [zenoh] section passed through as is."""
from __future__ import annotations

import json
from typing import Iterable

import zenoh

from kfbank import ConfigError


def zenoh_config(*, listen: Iterable[str] = (), connect: Iterable[str] = (), multicast: bool = False,
                 extra: dict | None = None, mode: str = "peer") -> zenoh.Config:
    conf = zenoh.Config()
    try:
        conf.insert_json5("mode", json.dumps(mode))
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
        for key, value in _leaves(extra or {}):
            conf.insert_json5(key, json.dumps(value))
    except Exception as exc:  # zenoh raises its own ZError for bad keys/values
        raise ConfigError(f"invalid zenoh configuration: {exc}") from None
    return conf


def _leaves(d: dict, prefix: str = ""):
    """(path, value) for every non-table value: tables merge into zenoh's defaults key by
    key instead of replacing whole sections."""
    for k, v in d.items():
        path = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            yield from _leaves(v, path + "/")
        else:
            yield path, v


def open_session(**kw) -> zenoh.Session:
    try:
        return zenoh.open(zenoh_config(**kw))
    except Exception as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"cannot open zenoh session: {exc}") from None
