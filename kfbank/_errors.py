"""The one exception tree of kfbank.

Every error a user can cause is a :class:`KfbankError`; each subclass also derives from
the built-in exception that fits, so ``except ValueError`` keeps working.
"""
from __future__ import annotations

__all__ = [
    "ConfigError",
    "DimensionError",
    "HypothesisError",
    "KfbankError",
    "ModelError",
    "NumericalError",
    "ScenarioError",
]


class KfbankError(Exception):
    """Base of every error raised by kfbank."""


class DimensionError(KfbankError, ValueError):
    """An array has the wrong shape; the message names the argument."""


class ConfigError(KfbankError, ValueError):
    """A configuration value or file is invalid."""


class ModelError(KfbankError, ValueError):
    """A model definition or model file is invalid."""


class HypothesisError(KfbankError, ValueError):
    """A hypothesis cannot be expressed in the model it is applied to."""


class ScenarioError(KfbankError, LookupError):
    """An unknown scenario or an invalid scenario definition."""


class NumericalError(KfbankError, ArithmeticError):
    """A covariance lost positive definiteness or a solve failed."""
