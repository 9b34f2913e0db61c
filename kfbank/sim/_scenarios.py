"""Named, seeded, reproducible test-stand runs of the reference engine.

A scenario is a throttle profile (fuel-flow command breakpoints, with a small
pseudo-random binary fuel excitation for identifiability) and, at known times, changes:
catalogued faults, faults of other sizes, or hidden extra terms for the gap workflow.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .._errors import ScenarioError
from ..models._hypotheses import Hypothesis
from ..models._turbofan import Turbofan
from ._truth import Actuator, Change, SimResult, Term, simulate

__all__ = ["FUEL_VALVE", "SCENARIOS", "Scenario", "get_scenario", "run_scenario"]

# Fuel metering valve in front of the flowmeter (AGTF30): lag 0.1 s, 2.25 lbm/s^2.
FUEL_VALVE = Actuator(input="Wf", tau=0.1, rate_limit=2.25)

IDLE = 0.32  # lbm/s, just above the 30 % (PC21) trim of 0.268 lbm/s


@dataclass(frozen=True)
class Scenario:
    """A named run: Wf command breakpoints ``(t, Wf)`` (linear between them), excitation
    (relative amplitude and dwell range of the binary fuel excitation), changes, terms."""

    name: str
    summary: str
    duration: float
    profile: tuple[tuple[float, float], ...]
    changes: tuple[Change, ...] = ()
    terms: tuple[Term, ...] = ()
    excitation: float = 0.015
    dwell: tuple[float, float] = (0.4, 2.0)
    seed: int = 1
    noise: str = "test-stand"
    meta: dict = field(default_factory=dict)

    def command(self, dt: float, seed: int | None = None) -> np.ndarray:
        """Fuel-flow command (K, 1) at t_k = k dt: breakpoints times (1 + excitation)."""
        K = int(round(self.duration / dt)) + 1
        t = np.arange(K) * dt
        bt, bw = zip(*self.profile)
        base = np.interp(t, bt, bw)
        rng = np.random.default_rng([self.seed if seed is None else seed, 7919])
        # switching times drawn in continuous time from 5 s on, so the excitation is the
        # same signal at any sample time
        switches, tt = [], 5.0
        while tt < self.duration:
            switches.append(tt)
            tt += rng.uniform(*self.dwell)
        sign = np.ones(len(switches))
        sign[1::2] = -1.0
        idx = np.searchsorted(np.asarray(switches), t, side="right") - 1
        prbs = np.where(idx >= 0, sign[np.clip(idx, 0, None)] if len(switches) else 0.0, 0.0)
        return (base * (1.0 + self.excitation * prbs))[:, None]


def _hyp(engine: Turbofan, name: str) -> Hypothesis:
    for h in engine.default_hypotheses():
        if h.name == name:
            return h
    raise ScenarioError(f"no catalogued hypothesis {name!r}")


def _ramp(points):
    """Breakpoints from (t, Wf) holds; each move takes 2 s (a throttle movement),
    except moves marked with a negative time (a slam: 0.05 s)."""
    out = []
    for t, w in points:
        tt, slam = abs(t), t < 0
        if out:
            out.append((tt, out[-1][1]))
            tt += 0.05 if slam else 2.0
        out.append((tt, w))
    return tuple(out)


_CYCLE = _ramp([(0, IDLE), (-30, 2.866), (-120, IDLE), (150, 1.258), (210, 1.705), (270, 2.092),
                (330, 2.561), (390, 2.2), (450, 1.522), (510, 0.857), (570, 0.505), (620, IDLE),
                (660, IDLE)])
_SHORT = _ramp([(0, IDLE), (20, 1.522), (60, 2.561), (150, 1.258), (240, 1.258)])


def _catalog() -> dict[str, Scenario]:
    e = Turbofan()
    sig = e.sensor_sigma
    off_cat = Hypothesis("sensor_bias:Ps3:-3sigma", "sensor_bias", "Ps3", -3.0 * sig["Ps3"], "psia")
    s = [
        Scenario("nominal-cycle", "11 min cycle: idle, slam to take-off, chop, steps 63-95 %; no change "
                 "(the false-alarm run)", 660.0, _CYCLE),
        Scenario("sensor-bias", "T3 sensor bias +5 sigma (catalogued) at 97.31 s, 95 % power hold",
                 240.0, _SHORT, (Change(_hyp(e, "sensor_bias:T3:+5sigma"), 97.31),)),
        Scenario("sensor-bias-off-catalogue", "Ps3 sensor bias -3 sigma (not in the catalogue) at 88.62 s",
                 240.0, _SHORT, (Change(off_cat, 88.62),)),
        Scenario("flowmeter-bias", "flowmeter reads +2 % of take-off fuel flow high from 121.43 s",
                 240.0, _SHORT, (Change(_hyp(e, "flowmeter_bias:+2%"), 121.43),)),
        Scenario("health-change", "HPC efficiency -2 % from 97.31 s (a sudden deterioration)",
                 240.0, _SHORT, (Change(_hyp(e, "health:hpc_eta:-2%"), 97.31),)),
        Scenario("fault-and-recover", "N2 sensor bias +5 sigma from 80.17 s, gone again at 160.53 s",
                 240.0, _SHORT, (Change(_hyp(e, "sensor_bias:N2:+5sigma"), 80.17, 160.53),)),
        Scenario("hidden-power-extraction", "hidden effect: HP spool power extraction (-150 rpm/s on "
                 "d(N2)/dt) switched on at 47.31 s; not a catalogued hypothesis", 240.0, _SHORT,
                 terms=(Term("d(N2)/dt", "step", -150.0, 47.31,
                             label="HP spool power extraction switched on at 47.31 s"),)),
    ]
    return {sc.name: sc for sc in s}


SCENARIOS: dict[str, Scenario] = _catalog()


def get_scenario(name: str) -> Scenario:
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ScenarioError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}") from None


def run_scenario(sc: Scenario | str, *, dt: float = 0.015, seed: int | None = None,
                 runs: int = 1, progress=None, model: Turbofan | None = None) -> SimResult:
    """Simulate a scenario of the reference engine."""
    sc = get_scenario(sc) if isinstance(sc, str) else sc
    engine = model or Turbofan(noise=sc.noise)
    seed = sc.seed if seed is None else seed
    return simulate(engine, sc.command(dt, seed), dt, changes=sc.changes, terms=sc.terms,
                    actuator=FUEL_VALVE, runs=runs, seed=seed, progress=progress)
