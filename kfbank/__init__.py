"""kfbank: which engine model explains the test stand, while it runs.

A bank of Kalman filters, one per hypothesized engine model, with innovation-based
log-likelihood ratios and CUSUM change detection; model structure determination for the
gap between a simulation and measured data. After Gupta, Hall & Trankle (1978).

This package is pure numerics (numpy, scipy): no zenoh, mcap or rerun import.
"""
from . import _jitcache

_jitcache.refresh()  # before any compiled function loads from numba's cache

from ._errors import (  # noqa: E402
    ConfigError,
    DimensionError,
    HypothesisError,
    KfbankError,
    ModelError,
    NumericalError,
    ScenarioError,
)
from .models import Channel, Hypothesis, Model, Turbofan, load_hypotheses, zoh  # noqa: E402

__version__ = "0.1.0"

__all__ = sorted([
    "Channel",
    "ConfigError",
    "DimensionError",
    "Hypothesis",
    "HypothesisError",
    "KfbankError",
    "Model",
    "ModelError",
    "NumericalError",
    "ScenarioError",
    "Turbofan",
    "__version__",
    "load_hypotheses",
    "zoh",
])
