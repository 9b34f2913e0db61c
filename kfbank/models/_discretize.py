"""Exact zero-order-hold discretization of a local linearization.

For ``xdot = A x + B u`` with u held over a step of length dt:
``x+ = Ad x + Bd u`` with ``[[Ad, Bd], [0, I]] = expm([[A, B], [0, 0]] dt)``.
Batched over a leading axis.
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import expm

from .._errors import ConfigError

__all__ = ["check_dt", "zoh"]


def check_dt(dt: float) -> float:
    """A sample time must be a finite positive number of seconds."""
    try:
        val = float(dt)
    except (TypeError, ValueError):
        raise ConfigError(f"sample time dt must be a number of seconds, got {dt!r}") from None
    if not np.isfinite(val) or val <= 0.0:
        raise ConfigError(f"sample time dt must be finite and > 0 s, got {dt!r}")
    if val > 1.0:
        raise ConfigError(f"sample time dt must be at most 1 s, got {val!r}")
    return val


def zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """ZOH discretization of (A, B); A (..., n, n), B (..., n, nu)."""
    dt = check_dt(dt)
    A = np.asarray(A, float)
    B = np.asarray(B, float)
    n, nu = A.shape[-1], B.shape[-1]
    batch = A.shape[:-2]
    blk = np.zeros(batch + (n + nu, n + nu))
    blk[..., :n, :n] = A * dt
    blk[..., :n, n:] = B * dt
    E = expm(blk)
    return E[..., :n, :n], E[..., :n, n:]
