"""The one linear-algebra module: Cholesky factor, solve, log-determinant and the
Gaussian log-density. Everything in kfbank that needs them calls these; nothing calls
``inv``.

All functions take a leading batch axis (the bank axis ``M``) and broadcast over it.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from ._errors import DimensionError, NumericalError

__all__ = ["LOG_2PI", "chol", "chol_logdet", "chol_solve", "logpdf_white_row", "logpdf_whitened",
           "symmetrize", "tri_inverse", "whiten"]

LOG_2PI = float(np.log(2.0 * np.pi))


def symmetrize(P: np.ndarray) -> np.ndarray:
    """Return (P + P^T) / 2 over the last two axes."""
    return 0.5 * (P + np.swapaxes(P, -1, -2))


def chol(S: np.ndarray, name: str = "S") -> np.ndarray:
    """Lower Cholesky factor of a (batch of) symmetric positive definite matrices."""
    S = np.asarray(S, dtype=float)
    if S.ndim < 2 or S.shape[-1] != S.shape[-2]:
        raise DimensionError(f"{name}: expected (..., m, m), got shape {S.shape}")
    try:
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError as exc:
        raise NumericalError(f"{name} is not positive definite") from exc


def chol_logdet(L: np.ndarray) -> np.ndarray:
    """log det S from its lower Cholesky factor L."""
    return 2.0 * np.sum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), axis=-1)


def chol_solve(L: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Solve S X = B with S = L L^T; B is (..., m) or (..., m, k)."""
    vec = B.ndim == L.ndim - 1
    Bm = B[..., None] if vec else B
    Z = np.linalg.solve(L, Bm)
    X = np.linalg.solve(np.swapaxes(L, -1, -2), Z)
    return X[..., 0] if vec else X


def whiten(L: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """z = L^-1 nu (batched), for the Gaussian log-density."""
    return np.linalg.solve(L, nu[..., None])[..., 0]


def tri_inverse(L: np.ndarray) -> np.ndarray:
    """L^-1 of lower-triangular factors (batched), for precomputed whitening: computed
    once per gain-schedule entry, never per sample."""
    eye = np.broadcast_to(np.eye(L.shape[-1]), L.shape)
    return np.linalg.solve(L, eye)


@njit(cache=True)
def logpdf_white_row(zz: float, logdet: float, m: int) -> float:
    """log N(nu; 0, S) from |L^-1 nu|^2, log det S and the dimension m. The one place the
    Gaussian log-density is written; everything else calls it."""
    return -0.5 * (zz + logdet + m * LOG_2PI)


def logpdf_whitened(z: np.ndarray, logdet: np.ndarray) -> np.ndarray:
    """log N(nu; 0, S) from whitened innovations z = L^-1 nu (..., m) and log det S."""
    return logpdf_white_row(np.einsum("...i,...i->...", z, z), logdet, z.shape[-1])
