"""The engine model protocol.

Every algorithm in kfbank (filter bank, detector, simulator, model structure
determination) takes a model through this protocol and never names the turbofan.

Conventions (one shape per quantity):

- ``x``: (M, n) states, ``u``: (M, nu) inputs as *measured*, ``p``: (M, n_p) change
  parameters, one row per hypothesis; M is the bank axis and leads.
- ``f(x, u, p)`` -> (M, n) continuous state derivatives.
- ``h(x, u, p)`` -> (M, m) measured outputs (noise-free).
- ``jacobians(x, u, p)`` -> (A (M,n,n), B (M,n,nu), C (M,m,n), D (M,m,nu)), the model's
  own linearization (analytic where the model has one).
- ``process_noise(dt)`` -> (n, n) covariance of the per-step random state change;
  ``measurement_noise()`` -> (m, m) covariance of the sensor noise.
- ``parameters(hypothesis)`` -> (n_p,) the change a hypothesis makes, linear in its size.
- ``operating_point(x, u)`` -> (M,) the scheduling variable the gain schedule bands on.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from .._errors import DimensionError

if TYPE_CHECKING:
    from ._hypotheses import Hypothesis

__all__ = ["Channel", "Model", "check_shape"]


@dataclass(frozen=True)
class Channel:
    """A named signal with its unit."""

    name: str
    unit: str


@runtime_checkable
class Model(Protocol):
    """What a model must provide. See the module docstring for shapes."""

    name: str
    states: tuple[Channel, ...]
    inputs: tuple[Channel, ...]
    outputs: tuple[Channel, ...]
    param_names: tuple[str, ...]

    def f(self, x: np.ndarray, u: np.ndarray, p: np.ndarray) -> np.ndarray: ...

    def h(self, x: np.ndarray, u: np.ndarray, p: np.ndarray) -> np.ndarray: ...

    def jacobians(
        self, x: np.ndarray, u: np.ndarray, p: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]: ...

    def process_noise(self, dt: float) -> np.ndarray: ...

    def measurement_noise(self) -> np.ndarray: ...

    def parameters(self, hypothesis: "Hypothesis") -> np.ndarray: ...

    def operating_point(self, x: np.ndarray, u: np.ndarray) -> np.ndarray: ...

    def digest(self) -> str: ...


def check_shape(name: str, a: np.ndarray, shape: tuple[int | None, ...]) -> np.ndarray:
    """Return ``a`` as a float array if it has ``shape`` (None = any size); else raise
    a :class:`DimensionError` naming the argument. Never reshapes."""
    arr = np.asarray(a, dtype=float)
    ok = arr.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, arr.shape))
    if not ok:
        want = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"
        raise DimensionError(f"{name}: expected shape {want}, got {arr.shape}")
    return arr
