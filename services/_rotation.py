"""When a growing file is due to be closed and the next one opened: one rule for the
recorder's MCAP files and the dashboard's ``.rrd`` files."""
from __future__ import annotations

import time
from pathlib import Path


def rotation_due(path: Path, opened: float, *, rotate_bytes: float | None, rotate_s: float | None) -> bool:
    """True once the file at ``path``, opened at ``opened`` (``time.monotonic()``), has
    been open ``rotate_s`` seconds or holds ``rotate_bytes`` bytes (``None``: no limit).
    A file not on disk yet (a writer thread has not created it) is not due by size."""
    if rotate_s is not None and time.monotonic() - opened >= rotate_s:
        return True
    if rotate_bytes is None:
        return False
    try:
        return path.stat().st_size >= rotate_bytes
    except FileNotFoundError:
        return False
