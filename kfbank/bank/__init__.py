"""The filter bank: one filter per hypothesis, stacked on a leading axis."""
from ._bank import Bank, BankConfig, BankState, GainTable, StepOutput

__all__ = sorted(["Bank", "BankConfig", "BankState", "GainTable", "StepOutput"])
