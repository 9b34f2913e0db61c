"""Model structure determination: where the model and the data disagree, and which term
is missing."""
from ._gap import Effect, GapReport, analyze
from ._regress import StepwiseResult, stepwise

__all__ = sorted(["Effect", "GapReport", "StepwiseResult", "analyze", "stepwise"])
