"""Keep numba's on-disk caches of kfbank true to its sources.

numba checks a cached function against its own file only, not against the functions it
inlines or calls from other modules (numba issue #1833, documented in numba's caching
notes): after an edit of ``bank/_kernels.py`` the cached pipeline loop of ``_fused.py``
would still run the old update. kfbank keeps a digest of all its sources beside the
caches and clears them when it changes. Called once, on import of the package, before
any compiled function loads.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

_ROOT = Path(__file__).resolve().parent
_STAMP = "kfbank-sources.sha256"


def refresh() -> None:
    try:
        files = sorted(p for p in _ROOT.rglob("*.py") if "__pycache__" not in p.parts)
        h = hashlib.sha256()
        for p in files:
            h.update(str(p.relative_to(_ROOT)).encode() + b"\0" + p.read_bytes())
        digest = h.hexdigest()
        stamp = _ROOT / "__pycache__" / _STAMP
        if stamp.exists() and stamp.read_text() == digest:
            return
        for cache in _ROOT.rglob("__pycache__/*.nb[ic]"):
            cache.unlink(missing_ok=True)
        stamp.parent.mkdir(exist_ok=True)
        stamp.write_text(digest)
    except OSError:  # a read-only install: numba's user-wide cache, refreshed per file on upgrade
        return
