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
- ``operating_point(x, u)`` -> (M,) the scheduling variable the gain schedule bands on;
  ``schedule_point(sigma)`` -> (x (n,), u (nu,)) a linearization point at that value.
- ``predict(x, u, p, dt)`` -> (M, n) the state after dt with u held (the discrete
  transition the filters use); ``rk4_predict`` serves models without a closed form.
- ``initial_state(u, y)`` -> (n,) a starting state from the first sample.
- optional ``scheduled = False``: the model has no operating-point schedule (one band).
- optional ``operating_range = (lo, hi)``: where ``operating_point`` goes; the pipeline
  computes the gains of every band in it before the first sample (``Pipeline.prefill_gains``).
- optional ``sentinel_hypotheses()`` -> hypotheses of changes outside any bank (the
  turbofan: a step in either spool's acceleration, either sign): the pipeline runs them
  beside the bank and declares ``unexplained`` when one fits best (``detect._cusum``).
- optional ``dynamics_classes(p)`` -> (M,) int: rows of one class have the same
  prediction from the same state and input (their parameters differ only in what the
  outputs see); the compiled pipeline loop predicts such rows once (``dynamics_classes``
  builds it from the parameter columns the prediction reads), and computes their outputs
  before the output-only parameters once too (``models._compiled.h_pre_into``, which must
  read no parameter outside those columns).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from .._errors import DimensionError

if TYPE_CHECKING:
    from ._hypotheses import Hypothesis

__all__ = ["Channel", "Model", "check_shape", "dynamics_classes", "rk4_predict"]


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
    # for the kinds the detector sizes (sensor_bias, input_bias, health: ``_pipeline.SIZABLE``)
    # the change must be an offset proportional to ``hypothesis.size``: the pipeline
    # re-centres a model in force at another size through ``parameters(replace(h, size=...))``

    def operating_point(self, x: np.ndarray, u: np.ndarray) -> np.ndarray: ...

    def predict(self, x: np.ndarray, u: np.ndarray, p: np.ndarray, dt: float) -> np.ndarray: ...

    def schedule_point(self, sigma: float) -> tuple[np.ndarray, np.ndarray]: ...

    def initial_state(self, u: np.ndarray, y: np.ndarray) -> np.ndarray: ...

    def input_noise(self) -> np.ndarray: ...

    def digest(self) -> str: ...


def rk4_predict(f, x: np.ndarray, u: np.ndarray, p: np.ndarray, dt: float, max_step: float) -> np.ndarray:
    """Integrate ``xdot = f(x, u, p)`` over ``dt`` with u held: classical RK4 in equal steps
    of at most ``max_step``."""
    n = max(1, int(np.ceil(dt / max_step - 1e-9)))
    h = dt / n
    for _ in range(n):
        k1 = f(x, u, p)
        k2 = f(x + (h / 2) * k1, u, p)
        k3 = f(x + (h / 2) * k2, u, p)
        k4 = f(x + h * k3, u, p)
        x = x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def check_shape(name: str, a: np.ndarray, shape: tuple[int | None, ...]) -> np.ndarray:
    """Return ``a`` as a float array if it has ``shape`` (None = any size); else raise
    a :class:`DimensionError` naming the argument. Never reshapes."""
    arr = np.asarray(a, dtype=float)
    ok = arr.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, arr.shape))
    if not ok:
        want = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"
        raise DimensionError(f"{name}: expected shape {want}, got {arr.shape}")
    return arr


def dynamics_classes(p: np.ndarray, columns: slice) -> np.ndarray:
    """(M,) class of each row of ``p`` (M, n_p): rows with equal ``p[:, columns]`` (the
    parameters a model's prediction reads) share a class."""
    _, inv = np.unique(np.asarray(p, float)[:, columns], axis=0, return_inverse=True)
    return inv.reshape(-1).astype(np.int64)
