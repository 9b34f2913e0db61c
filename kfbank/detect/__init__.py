"""Change detection on the bank's log-likelihoods: multi-hypothesis CUSUM."""
from ._cusum import Detection, Detector, DetectorState, threshold_for_rate

__all__ = sorted(["Detection", "Detector", "DetectorState", "threshold_for_rate"])
