"""The gap workflow on hidden effects of the kinds issue 5 names, each at a size, time
and variable the tests do not use: is it named right (equation, kind, term), how far is
the coefficient from the truth, is the truth inside the reported 95 % interval, what else
is named beside it, and how much does the gap shrink.

Two sets:
- the reference simulator: seeded truth runs of 200 s (the `hidden-power-extraction`
  profile), one `analyze` each;
- independent recordings (tests/independent_engine: another implementation of ENGINE.md,
  no kfbank code): 16 runs of 200 s (quick: 2), each with one effect of a random kind
  (spool steps and ramps, health steps and ramps, sensor biases, scale errors, drifts,
  sensor lags, a lag of the burned fuel, a heavier rotor, or nothing), size, time and
  place, drawn from seed 3101; each written to MCAP and put through `kfbank msd`'s
  `run_msd`, as a user would. Right: the effect's equation and kind named and nothing
  else (nothing at all where there is nothing).

No peer does this (the peers of bench/msd.py select terms from a given library; none
starts from a gap), so the figures stand alone. Ends with one JSON line.
"""
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import ROOT, args, emit, row

from kfbank import Turbofan
from kfbank.models import Hypothesis
from kfbank.msd import analyze
from kfbank.sim import Change, Term, get_scenario, run_scenario
from services.msd import run_msd

sys.path.insert(0, str(ROOT / "tests"))  # the independent stand lives with the tests
from independent_engine import OUT, SIGMA, stand_run, write_mcap  # noqa: E402

# name: (terms, changes, (equation, kind, term or None), true coefficient in the report's unit, channel)
CASES = {
    "step +40 rpm/s in d(N1)/dt at 83.7 s": ((Term("d(N1)/dt", "step", 40.0, 83.7),), (),
                                              ("d(N1)/dt", "step", None), 40.0, "N1"),
    "Fn sensor bias +200 lbf at 90.2 s": ((Term("Fn", "step", 200.0, 90.2),), (), ("Fn", "step", None), 200.0, "Fn"),
    "LPT efficiency -1.5 % at 55.5 s": ((), (Change(Hypothesis("l", "health", "lpt_eta", -1.5), 55.5),),
                                        ("health:lpt_eta", "health", None), -1.5, "N1"),
    "fan efficiency ramp -0.015 %/s from 71.3 s": ((), (Change(Hypothesis("f", "health", "fan_eta", -0.015), 71.3,
                                                               ramp=True),),
                                                   ("health:fan_eta", "ramp", None), -0.015, "N1"),
    "N2*Wf interaction in d(N2)/dt": ((Term("d(N2)/dt", "poly", 50.0, 0.0, powers={"N2": 1, "Wf": 1},
                                            center={"N2": 12500.0, "Wf": 1.2}, scale={"N2": 800.0, "Wf": 0.5}),), (),
                                      ("d(N2)/dt", "poly", "N2*Wf"), 50.0 / (800.0 * 0.5), "N2"),
    "N1^3 in d(N1)/dt": ((Term("d(N1)/dt", "poly", -10.0, 0.0, powers={"N1": 3}, center={"N1": 4000.0},
                               scale={"N1": 1000.0}),), (), ("d(N1)/dt", "poly", "N1^3"), -10.0 / 1000.0 ** 3, "N1"),
    "T3 scale error +1.5 %": ((Term("T3", "scale", 0.015, 0.0),), (), ("T3", "scale", None), 0.015, "T3"),
    "T25 sensor lag +0.4 s": ((Term("T25", "lag", 0.4, 0.0),), (), ("T25", "lag", None), 0.4, "T25"),
    "P25 sensor lag 0.15 s (none in the model)": ((Term("P25", "lag", 0.15, 0.0),), (), ("P25", "lag", None), 0.15,
                                                  "P25"),
    "Wf lag 0.1 s (the fuel burned behind the flowmeter)": ((Term("Wf", "lag", 0.1, 0.0),), (), ("Wf", "lag", None),
                                                             0.1, "N1"),
}
QUICK = ("step +40 rpm/s in d(N1)/dt at 83.7 s", "Fn sensor bias +200 lbf at 90.2 s")

DT = 0.015
RANDOM_SEED, RANDOM_N = 3101, 16
RANDOM_QUICK = (3, 7)  # of seed 3101's draws: an N1 bias, and nothing
HEALTH = ("fan_eta", "fan_flow", "booster_eta", "booster_flow", "hpc_eta", "hpc_flow", "hpt_eta", "hpt_flow",
          "lpt_eta", "lpt_flow")
KINDS = ("spool_step", "spool_ramp", "health_step", "health_ramp", "bias", "scale", "drift", "tlag", "slag",
         "wflag", "inertia", "nothing")
T_LAG = 0.7  # ENGINE.md's temperature sensor time constant (s): the model's; a slower sensor's excess is named


def draw(rng):
    """One random effect: (kind, stand_run's keywords, (equation, kind, true coefficient in
    the report's unit, true change time or None) or None for nothing)."""
    k = KINDS[rng.integers(len(KINDS))]
    sgn = rng.choice([-1.0, 1.0])
    t = round(float(rng.uniform(40, 130)), 2)
    if k == "spool_step":
        s = int(rng.integers(2))
        size = round(float(sgn * rng.uniform(*((25, 80) if s == 0 else (50, 130)))), 1)
        return k, dict(effects=[("step", s, size, t)]), (f"d(N{s + 1})/dt", "step", size, t)
    if k == "spool_ramp":
        s, t = int(rng.integers(2)), round(float(rng.uniform(40, 100)), 2)
        size = round(float(sgn * rng.uniform(*((0.4, 1.2) if s == 0 else (0.8, 2.0)))), 2)
        return k, dict(effects=[("ramp", s, size, t)]), (f"d(N{s + 1})/dt", "ramp", size, t)
    if k == "health_step":
        h, size = HEALTH[rng.integers(10)], round(float(-rng.uniform(1.0, 3.0)), 2)
        return k, dict(change=("health", h, size, t)), (f"health:{h}", "health", size, t)
    if k == "health_ramp":
        h, size = HEALTH[rng.integers(10)], round(float(-rng.uniform(0.01, 0.03)), 4)
        t = round(float(rng.uniform(40, 100)), 2)
        return k, dict(effects=[("health_ramp", h, size, t)]), (f"health:{h}", "ramp", size, t)
    if k == "bias":
        o = OUT[rng.integers(8)]
        size = round(float(sgn * rng.uniform(4, 10) * SIGMA[o]), 3)
        return k, dict(change=("sensor", o, size, t)), (o, "step", size, t)
    if k == "scale":
        o = ("N2", "T25", "T3", "T5", "Ps3", "P25")[rng.integers(6)]
        size = round(float(sgn * rng.uniform(0.005, 0.02)), 4)
        return k, dict(effects=[("scale", o, size, t)]), (o, "scale", size, t)
    if k == "drift":
        o, t = OUT[rng.integers(8)], round(float(rng.uniform(40, 100)), 2)
        size = round(float(sgn * rng.uniform(5, 15) * SIGMA[o] / 60.0), 4)
        return k, dict(effects=[("drift", o, size, t)]), (o, "ramp", size, t)
    if k == "tlag":
        o, tau = ("T25", "T3", "T5")[rng.integers(3)], round(float(rng.uniform(0.95, 1.3)), 3)
        return k, dict(effects=[("lag", o, tau)]), (o, "lag", round(tau - T_LAG, 3), None)
    if k == "slag":
        o, tau = ("Ps3", "P25")[rng.integers(2)], round(float(rng.uniform(0.1, 0.3)), 3)
        return k, dict(effects=[("lag", o, tau)]), (o, "lag", tau, None)
    if k == "wflag":
        tau = round(float(rng.uniform(0.06, 0.15)), 3)
        return k, dict(effects=[("lag", "Wf", tau)]), ("Wf", "lag", tau, None)
    if k == "inertia":
        s, f = int(rng.integers(2)), round(float(rng.uniform(0.1, 0.25)), 3)
        return k, dict(effects=[("inertia", s, f)]), (f"d(N{s + 1})/dt", "lag", f, None)
    return k, {}, None


def random_independent(quick: bool) -> dict:
    rng = np.random.default_rng(RANDOM_SEED)
    draws = [draw(rng) for _ in range(RANDOM_N)]
    picks = RANDOM_QUICK if quick else range(RANDOM_N)
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for i in picks:
            kind, kw, truth = draws[i]
            us, ys = stand_run(200.0, DT, seed=RANDOM_SEED * 100 + i, **kw)
            path = Path(tmp) / f"{i:02d}.mcap"
            write_mcap(path, us, ys, DT)
            rep = run_msd(path, Path(tmp) / f"{i:02d}")
            eff = rep["effects"]
            ratio, ch = min((g["after"] / g["before"], c) for c, g in rep["gap"].items())
            res = {"kind": kind, "truth": truth, "named": [f"{e['kind']} {e['term']} in {e['equation']}" for e in eff],
                   "right": False, "truth_in_ci": None, "t_change_error_s": None, "t_change_in_ci": None,
                   "gap_ratio": ratio, "gap_channel": ch}
            if truth is None:
                res["right"] = not eff
                row(f"{i:02d} nothing", "nothing named" if not eff else f"{len(eff)} NAMED", "")
            else:
                eq, knd, size, t_on = truth
                hit = [e for e in eff if e["equation"] == eq and e["kind"] == knd]
                res["right"] = len(hit) == 1 and len(eff) == 1
                label = f"{i:02d} {kind}: {knd} in {eq}"
                if hit:
                    e = hit[0]
                    res["truth_in_ci"] = e["ci95"][0] <= size <= e["ci95"][1]
                    err = 100.0 * (e["coefficient"] - size) / abs(size)
                    dt_s = ""
                    if t_on is not None and e.get("t_change") is not None:
                        res["t_change_error_s"] = e["t_change"] - t_on
                        dt_s = f", t {e['t_change'] - t_on:+.2f} s"
                        if e.get("t_change_ci95"):  # where the fit through the filter moved it
                            res["t_change_in_ci"] = e["t_change_ci95"][0] <= t_on <= e["t_change_ci95"][1]
                            dt_s += " (in)" if res["t_change_in_ci"] else " (OUT)"
                    row(label, f"yes {err:+6.1f} %" + ("" if res["right"] else f" +{len(eff) - 1}"),
                        f"{'in' if res['truth_in_ci'] else 'OUT'} ci{dt_s}, {ch} x{ratio:.2f}")
                else:
                    row(label, "NO", f"named: {', '.join(res['named'][:2]) or 'nothing'}"[:60])
            out[f"{i:02d}-{kind}"] = res
    return out


def reference_set(names) -> dict:
    out = {}
    for name in names:
        terms, changes, (eq, kind, term), coef, ch = CASES[name]
        sc = dataclasses.replace(get_scenario("hidden-power-extraction"), terms=terms, changes=changes, duration=200.0)
        r = run_scenario(sc, seed=11)
        rep = analyze(Turbofan(), r.t, r.u[0], r.y[0], dt=0.015)
        hit = [e for e in rep.effects if e.equation == eq and e.kind == kind and (term is None or e.term == term)]
        extra = len(rep.effects) - (1 if hit else 0)
        g = rep.gap.get(ch, {})
        shrink = g.get("after", float("nan")) / g.get("before", float("nan")) if g else float("nan")
        if hit:
            e = hit[0]
            err = 100.0 * (e.coefficient - coef) / abs(coef)
            inside = e.ci95[0] <= coef <= e.ci95[1]
            row(name, f"yes {err:+6.1f} %", f"{'in' if inside else 'OUT'} ci, +{extra}, {ch} x{shrink:.2f}")
        else:
            err, inside = None, False
            got = ", ".join(f"{e.kind} {e.term} in {e.equation}" for e in rep.effects[:3]) or "nothing"
            row(name, "NO", f"named: {got}"[:60])
        out[name] = {"named": bool(hit), "coef_error_pct": err, "truth_in_ci": inside, "extra_terms": extra,
                     "gap_ratio": shrink}
    return out


def main():
    a = args(__doc__)
    print("hidden-effect benchmark" + (" (quick)" if a.quick else ""))
    print(f"  {'hidden effect (reference simulator)':<44} {'named / coefficient':>22}   "
          f"{'truth in ci, extra, gap':<26}")
    t0 = time.time()
    out = reference_set(QUICK if a.quick else tuple(CASES))
    named = sum(v["named"] for v in out.values())
    inside = sum(v["truth_in_ci"] for v in out.values())
    row("named right", f"{named} of {len(out)}", "")
    row("truth inside the 95 % interval", f"{inside} of {len(out)}", "")
    print(f"  ({time.time() - t0:.0f} s)")
    print(f"  {f'random effects, independent stand (seed {RANDOM_SEED})':<44} {'named / coefficient':>22}   "
          f"{'truth in ci, t_change, gap':<26}")
    t0 = time.time()
    rnd = random_independent(a.quick)
    right = sum(v["right"] for v in rnd.values())
    with_truth = [v for v in rnd.values() if v["truth"] is not None]
    r_inside = sum(bool(v["truth_in_ci"]) for v in with_truth)
    row("right (that effect and nothing else)", f"{right} of {len(rnd)}", "")
    row("truth inside the 95 % interval", f"{r_inside} of {len(with_truth)}", "")
    timed = [v for v in with_truth if v["t_change_in_ci"] is not None]
    t_inside = sum(v["t_change_in_ci"] for v in timed)
    row("change time inside its 95 % interval", f"{t_inside} of {len(timed)}", "(where the fit moved it)")
    print(f"  ({time.time() - t0:.0f} s)")
    emit("gap", {"quick": a.quick, "named": named, "truth_in_ci": inside, "cases": out,
                 "random": {"seed": RANDOM_SEED, "right": right, "runs": len(rnd), "truth_in_ci": r_inside,
                            "with_truth": len(with_truth), "t_change_in_ci": t_inside, "timed": len(timed),
                            "cases": rnd}})


if __name__ == "__main__":
    main()
