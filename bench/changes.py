"""Changes of other sizes and at other times than the bank's, on recordings of the
independent stand (tests/independent_engine: another implementation of ENGINE.md, no
kfbank code): is each declared once, as the right hypothesis (a sensor and its sign, the
flowmeter and its sign, the health scaler)?

Sets (75 s runs at 67 Hz, the change at a random time between 35 and 50 s, seeded):

- random: changes of random kind, size and time (sensor biases of 2.5 to 12 sigma,
  flowmeter biases of 0.25 to 2 % of take-off fuel flow, health changes of -1 to -4 %),
  40 per seed, seeds 7, 8, 9 (quick: 10 of seed 7);
- grid: every health scaler at -1, -1.5, -3 and -6 %, flowmeter biases of +-0.5 and +-1 %
  (quick: -1 % on every scaler);
- large: sensor biases of 15, 25 and 40 sigma and of 2.5 sigma on each sensor, random
  sign (quick: 40 sigma);
- spool: steps in d(N1)/dt and d(N2)/dt, outside the bank, of 40, 60, 100 and 150 rpm/s,
  each sign (quick: 60 rpm/s), to be declared "unexplained" (the sentinels');
- control-grade: the random set's kinds and sizes on a stand with ENGINE.md's
  control-grade sensor noise (3 to 5 times the test stand's; sensor biases in its sigmas),
  the bank built for that profile, 40 of seed 26 (quick: 10).

Sensor noise and take-off fuel flow are the reference engine's (`Turbofan.sensor_sigma` of
the set's noise profile, `takeoff_fuel_flow`). A run counts as wrong unless it gives
exactly one event, to the right hypothesis; the delays of the right ones are printed
(median and largest). The peer is the target: none wrong. Ends with one JSON line.
"""
import sys
import time

import numpy as np

from _common import ROOT, args, emit, row

sys.path.insert(0, str(ROOT / "tests"))  # the independent stand lives with the tests
from independent_engine import stand_run  # noqa: E402

from kfbank import Turbofan  # noqa: E402
from kfbank._pipeline import Pipeline  # noqa: E402

DT = 0.015
ENGINE = Turbofan()
TAKEOFF_WF = ENGINE.takeoff_fuel_flow  # lbm/s (the flowmeter hypotheses' 2 % is 2 % of it)
SIGMA = ENGINE.sensor_sigma  # ENGINE.md's sensor noise, one sigma per output
SCALERS = ("fan_eta fan_flow booster_eta booster_flow hpc_eta hpc_flow hpt_eta hpt_flow lpt_eta "
           "lpt_flow").split()


def judge(engine, by_name, change, seed):
    """(right, [(declared, delay s)]) for one run on a stand with the engine's sensor noise
    profile; kind "spool" is a step in the spool's acceleration (target 0: N1, 1: N2), to
    be declared unexplained."""
    kind, target, size, t_on = change
    if kind == "spool":
        us, ys = stand_run(75.0, DT, seed, effects=[("step", target, size, t_on)], noise=engine.noise)
    else:
        us, ys = stand_run(75.0, DT, seed, change=change, noise=engine.noise)
    k = np.arange(len(us))
    blk = Pipeline(engine, engine.default_hypotheses()).run(k, k * DT, us.reshape(-1, 1), ys)
    got = [(d.to, round(d.t_detect - t_on, 2)) for _, d in blk.detections]
    if kind == "spool":
        return [g for g, _ in got] == ["unexplained"], got
    h = by_name.get(got[0][0]) if len(got) == 1 else None
    ok = h is not None and h.target == target and np.sign(h.size) == np.sign(size)
    return ok, got


def random_changes(seed, n, sigma=SIGMA):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        kind = str(rng.choice(["sensor", "flowmeter", "health"]))
        if kind == "sensor":
            tg = str(rng.choice(list(sigma)))
            size = float(rng.choice([-1, 1]) * rng.uniform(2.5, 12) * sigma[tg])
        elif kind == "flowmeter":
            tg, size = "Wf", float(rng.choice([-1, 1]) * rng.uniform(0.25, 2.0) / 100 * TAKEOFF_WF)
        else:
            tg, size = str(rng.choice(SCALERS)), float(-rng.uniform(1.0, 4.0))
        yield kind, tg, size, int(rng.integers(1, 10**6)), float(np.round(rng.uniform(35, 50), 2))


def grid_changes(quick):
    rng = np.random.default_rng(1)
    cases = [("health", s, size) for size in ([-1.0] if quick else [-1.0, -1.5, -3.0]) for s in SCALERS]
    cases += [] if quick else [("flowmeter", "Wf", p / 100 * TAKEOFF_WF) for p in (0.5, -0.5, 1.0, -1.0)]
    cases += [] if quick else [("health", s, -6.0) for s in SCALERS]  # after the others: their seeds stay
    for kind, tg, size in cases:
        yield kind, tg, size, int(rng.integers(1, 10**6)), float(np.round(rng.uniform(35, 50), 2))


def large_changes(quick):
    rng = np.random.default_rng(3)
    for k in ([40] if quick else [15, 25, 40, 2.5]):
        for tg in SIGMA:
            size = float(rng.choice([-1, 1]) * k * SIGMA[tg])
            yield "sensor", tg, size, int(rng.integers(1, 10**6)), float(np.round(rng.uniform(35, 50), 2))


def spool_steps(quick):
    rng = np.random.default_rng(5)
    for size in ([60] if quick else [40, 60, 100, 150]):
        for spool in (0, 1):
            for sign in (1, -1):
                yield "spool", spool, float(sign * size), int(rng.integers(1, 10**6)), float(
                    np.round(rng.uniform(35, 50), 2))


def main():
    a = args(__doc__)
    cg = Turbofan(noise="control-grade")
    print("changes of other sizes, independent stand" + (" (quick)" if a.quick else ""))
    print(f"  {'figure':<44} {'kfbank':>22}   {'peer':<26} verdict")
    t0 = time.time()
    sets = {f"random seed {seed}": random_changes(seed, 10 if a.quick else 40)
            for seed in ([7] if a.quick else [7, 8, 9])}
    sets["grid"] = grid_changes(a.quick)
    sets["large"] = large_changes(a.quick)
    sets["spool"] = spool_steps(a.quick)
    sets["control-grade"] = random_changes(26, 10 if a.quick else 40, cg.sensor_sigma)
    figures, wrong_all = {}, []
    for name, changes in sets.items():
        wrong = n = 0
        delays = []
        engine = cg if name == "control-grade" else ENGINE
        by_name = {h.name: h for h in engine.default_hypotheses()}
        for kind, tg, size, seed, t_on in changes:
            ok, got = judge(engine, by_name, (kind, tg, size, t_on), seed)
            n += 1
            if ok:
                delays.append(got[0][1])
            else:
                wrong += 1
                wrong_all.append(f"{kind} {tg} {size:+.4g} at {t_on} s (seed {seed}): {got}")
        figures[name] = {"runs": n, "wrong": wrong, "delay_s_median": float(np.median(delays)) if delays else None,
                         "delay_s_max": max(delays, default=None)}
        row(f"{name}: declared wrong", f"{wrong} of {n}", "target 0", "meets target" if wrong == 0
            else "MISSES target")
        if delays:
            print(f"    delay of the right ones: median {np.median(delays):.2f} s, largest {max(delays):.2f} s")
    for w in wrong_all:
        print(f"    wrong: {w}")
    print(f"  ({time.time() - t0:.0f} s)")
    emit("changes", {"sets": figures, "wrong": wrong_all, "quick": a.quick})


if __name__ == "__main__":
    main()
