"""Model structure determination: where the model and the data disagree, and which term
is missing."""
from ._gap import WIDENED, Effect, GapReport, analyze, colour_factor, effect_hypotheses
from ._grid import on_grid
from ._regress import CRITERIA, StepwiseResult, stepwise

__all__ = sorted(["CRITERIA", "WIDENED", "Effect", "GapReport", "StepwiseResult", "analyze", "colour_factor", "effect_hypotheses", "on_grid", "stepwise"])
