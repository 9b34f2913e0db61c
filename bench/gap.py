"""The gap workflow on hidden effects of the kinds issue 5 names, each at a size, time
and variable the tests do not use: is it named right (equation, kind, term), how far is
the coefficient from the truth, is the truth inside the reported 95 % interval, what else
is named beside it, and how much does the gap shrink. Seeded truth runs of 200 s (the
`hidden-power-extraction` profile), one `analyze` each. No peer does this (the peers of
bench/msd.py select terms from a given library; none starts from a gap), so the figures
stand alone. Ends with one JSON line.
"""
import dataclasses
import time

from _common import args, emit, row

from kfbank import Turbofan
from kfbank.models import Hypothesis
from kfbank.msd import analyze
from kfbank.sim import Change, Term, get_scenario, run_scenario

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


def main():
    a = args(__doc__)
    names = QUICK if a.quick else tuple(CASES)
    print("hidden-effect benchmark" + (" (quick)" if a.quick else ""))
    print(f"  {'hidden effect':<44} {'named / coefficient':>22}   {'truth in ci, extra, gap':<26}")
    out = {}
    t0 = time.time()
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
    named = sum(v["named"] for v in out.values())
    inside = sum(v["truth_in_ci"] for v in out.values())
    row("named right", f"{named} of {len(out)}", "")
    row("truth inside the 95 % interval", f"{inside} of {len(out)}", "")
    print(f"  ({time.time() - t0:.0f} s)")
    emit("gap", {"quick": a.quick, "named": named, "truth_in_ci": inside, "cases": out})


if __name__ == "__main__":
    main()
