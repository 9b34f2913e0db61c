"""Change detection on the bank's log-likelihoods: multi-hypothesis CUSUM."""
from ._cusum import UNEXPLAINED, Detection, Detector, DetectorState, threshold_for_rate
from ._evaluate import evaluate, matches

__all__ = sorted(["UNEXPLAINED", "Detection", "Detector", "DetectorState", "evaluate", "matches", "threshold_for_rate"])
