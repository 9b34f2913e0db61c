"""Truth simulation of test-stand runs and the named scenarios."""
from ._scenarios import FUEL_VALVE, SCENARIOS, Scenario, get_scenario, run_scenario
from ._truth import Actuator, Change, SimResult, Term, measurement_resolution, simulate

__all__ = sorted([
    "Actuator",
    "Change",
    "FUEL_VALVE",
    "SCENARIOS",
    "Scenario",
    "SimResult",
    "Term",
    "get_scenario",
    "measurement_resolution",
    "run_scenario",
    "simulate",
])
