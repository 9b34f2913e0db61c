"""Model structure determination: where the model and the data disagree, and which term
is missing."""
from ._gap import Effect, GapReport, analyze, effect_hypotheses
from ._regress import StepwiseResult, stepwise

__all__ = sorted(["Effect", "GapReport", "StepwiseResult", "analyze", "effect_hypotheses", "stepwise"])
