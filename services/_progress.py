"""A progress bar on a terminal (stderr); silent otherwise."""
from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, label: str, *, stream=None, enabled: bool | None = None) -> None:
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.label = label
        self._t0 = time.monotonic()
        self._last = -1

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled or total <= 0:
            return
        pct = int(100 * done / total)
        if pct == self._last:
            return
        self._last = pct
        bar = "#" * (pct // 4) + "-" * (25 - pct // 4)
        el = time.monotonic() - self._t0
        self.stream.write(f"\r{self.label} [{bar}] {pct:3d}% {el:5.1f}s")
        if done >= total:
            self.stream.write("\n")
        self.stream.flush()
