"""Detection quality over the fault catalogue, against the optimum.

For every fault hypothesis of the default bank, at several power levels and onset times,
a seeded truth run (ENGINE.md simulator) steady at that power with fuel excitation, the
fault switching on at the onset; the pipeline (bank + detector, default settings) runs on
it. Figures:

- mean delay over the optimal delay. The optimum is computed exactly from the linearized
  models, not from this Monte Carlo: with the nominal constant-gain filter (A_d, H, K, S)
  of that operating point, an additive change gives the innovation mean
  rho_k = H e_k + b, e_{k+1} = A_d (e_k - K rho_k) + g, e_0 = 0 (g, b: the change's
  per-step state offset and output offset), the KL increments I_k = rho_k' S^-1 rho_k / 2
  (the hypotheses share K and S, the matched filter's innovations are white), and the
  optimal delay d* is the first d with I_0 + ... + I_(d-1) >= ln(gamma), gamma = 3600 /
  (rate * dt) (Lorden). Reported beside it: the same with the bank's threshold h.
- beside it, the mean delay over the optimum of detection *and isolation* (Lai 2000,
  Nikiforov 1995): the first d at which ln(gamma) of evidence has built up against the
  nominal model and the bank's isolation margin h_iso = ln(100 (M - 2)) (about 1 %
  misisolation) against every other hypothesis (each pair's increments as above, with
  g, b the difference of the two changes: the other filter, restarted at the onset,
  predicts its own change). A declaration names the change, so it waits for this; the
  target stays the issue's detection optimum.
- correct isolation in percent (the declared hypothesis is the fault).
- false alarms per hour on simulated nominal running (10 h in full mode).

Targets (issue 3): delay within 1.1x of the optimum, isolation >= 99 %, false alarms no
more than the set rate. Ends with one JSON line.
"""
import math
import sys
import time

import numpy as np

from _common import args, emit, limit_blas_threads, row, verdict

from kfbank import Turbofan
from kfbank._pipeline import Pipeline, PipelineConfig
from kfbank.models import zoh
from kfbank.sim import FUEL_VALVE, Change, simulate

DT = 0.015
RATE = 0.1


def kl_increments(pipe: Pipeline, hyp_index: int, sigma: float, n: int = 400, against: int | None = None) -> np.ndarray:
    """I_k (nats per sample) after the onset of hypothesis ``hyp_index`` at ``sigma``: the
    evidence per sample against the nominal model, or against hypothesis ``against`` (its
    filter, restarted at the onset, sees the difference of the two changes)."""
    bank = pipe.bank
    band = int(bank.band_of(np.array([sigma]))[0])
    Ad, _, H, _, _, _ = bank._linearization(band)
    P = bank.band_covariance(band)[0]
    H0 = H[0]
    S = H0 @ P @ H0.T + bank._linearization(band)[5][0]
    K = P @ H0.T @ np.linalg.solve(S, np.eye(len(S)))
    x0, u0 = bank.model.schedule_point(sigma)
    X, U = x0[None], u0[None]
    p0 = np.zeros((1, bank.params.shape[1])) if against is None else bank.params[against][None]
    pj = bank.params[hyp_index][None]
    fp = (bank.model.f(X, U, pj) - bank.model.f(X, U, p0))[0]
    b = (bank.model.h(X, U, pj) - bank.model.h(X, U, p0))[0]
    Fx, _, _, _ = bank.model.jacobians(X, U, np.zeros_like(p0))
    _, Gd = zoh(Fx[0], np.eye(len(x0)), DT)
    g = Gd @ fp
    Sinv = np.linalg.solve(S, np.eye(len(S)))
    e = np.zeros(len(x0))
    out = np.empty(n)
    for k in range(n):
        rho = H0 @ e + b
        out[k] = 0.5 * rho @ Sinv @ rho
        e = Ad[0] @ (e - K @ rho) + g
    return out


def first_crossing(inc: np.ndarray, level: float) -> float:
    c = np.cumsum(inc)
    hit = np.flatnonzero(c >= level)
    return float(hit[0] + 1) if hit.size else math.inf  # samples


RESYNC = "--no-resync" not in sys.argv


def run_pipeline(engine, hyps, u, y, t):
    """The detections of one run: the whole run as one block through the pipeline (what
    replay does; the node's per-sample calls give the same, tests/test_pipeline.py)."""
    pipe = Pipeline(engine, hyps, PipelineConfig(resync=RESYNC))
    blk = pipe.run(np.arange(len(t)), t, u, y)
    return [d for _, d in blk.detections]


limit_blas_threads()  # as `kfbank replay` runs (services/cli.py)


def main():
    a = args(__doc__)
    engine = Turbofan()
    hyps = engine.default_hypotheses()
    faults = [i for i, h in enumerate(hyps) if h.kind != "nominal"]
    levels = [1.25, 2.2] if a.quick else [0.86, 1.52, 2.56]
    onsets = [6.0] if a.quick else [6.0, 6.37, 6.71]
    nominal_hours = 1 / 6 if a.quick else 10.0
    print("detection benchmark" + (" (quick)" if a.quick else ""))
    t0 = time.time()
    ref = Pipeline(engine, hyps)
    gamma = 3600.0 / (RATE * DT)
    h = ref.detector.h  # the bank's threshold (its sentinels counted)
    h_iso = ref.detector.h_iso
    ratios, ratios_h, ratios_iso, isolated, missed = [], [], [], 0, 0
    confused = []
    family: dict[str, list[float]] = {}
    worst = []
    for wf in levels:
        x_eq = engine.equilibrium(wf)
        sigma = float(engine.operating_point(x_eq[None])[0])
        for j in faults:
            inc = kl_increments(ref, j, sigma)
            d_opt = first_crossing(inc, math.log(gamma))
            d_h = first_crossing(inc, h)
            # detection and isolation (Lai 2000; Nikiforov 1995): ln(gamma) of evidence
            # against the nominal model, and the bank's isolation margin against every other
            d_iso = max([d_opt] + [first_crossing(kl_increments(ref, j, sigma, against=i2), h_iso)
                                   for i2 in faults if i2 != j])
            for k_on, t_on in enumerate(onsets):
                T = t_on + 3.0
                K = int(round(T / DT)) + 1
                rng = np.random.default_rng([j, k_on, int(wf * 100)])
                cmd = wf * (1 + 0.01 * np.sign(np.sin(2 * np.pi * 0.7 * np.arange(K) * DT + rng.uniform(0, 6))))[:, None]
                run = simulate(engine, cmd, DT, changes=[Change(hyps[j], t_on)], actuator=FUEL_VALVE,
                               seed=int(rng.integers(1 << 30)), x0=x_eq)
                dets = [d for d in run_pipeline(engine, hyps, run.u[0], run.y[0], run.t) if d.t_detect >= t_on]
                if not dets:
                    missed += 1
                    continue
                d = dets[0]
                k_on = math.ceil(t_on / DT - 1e-9)  # the first sample that carries the change
                delay = d.seq - k_on + 1  # faulty samples seen when the change is declared
                isolated += d.to == hyps[j].name
                if d.to != hyps[j].name:
                    confused.append((hyps[j].name, d.to, wf))
                if math.isfinite(d_opt):
                    ratios.append(delay / d_opt)
                    ratios_h.append(delay / d_h)
                    if math.isfinite(d_iso):
                        ratios_iso.append(delay / d_iso)
                    worst.append((delay / d_opt, hyps[j].name, wf))
                    family.setdefault(hyps[j].kind, []).append(delay / d_opt)
    n_runs = len(levels) * len(faults) * len(onsets)
    iso_pct = 100.0 * isolated / n_runs
    mean_ratio = float(np.mean(ratios)) if ratios else math.inf
    mean_ratio_h = float(np.mean(ratios_h)) if ratios_h else math.inf
    mean_ratio_iso = float(np.mean(ratios_iso)) if ratios_iso else math.inf

    # false alarms on nominal running: batched truth runs of 10 min, each replayed
    minutes = 10.0
    n_nom = max(1, int(round(nominal_hours * 60 / minutes)))
    K = int(round(minutes * 60 / DT)) + 1
    fa = 0
    levels_nom = [0.5, 0.86, 1.25, 1.7, 2.2, 2.56]
    done = 0
    for li, wf in enumerate(levels_nom):
        runs = n_nom // len(levels_nom) + (1 if li < n_nom % len(levels_nom) else 0)
        if runs == 0:
            continue
        cmd = wf * (1 + 0.01 * np.sign(np.sin(2 * np.pi * 0.7 * np.arange(K) * DT + li)))[:, None]
        batch = simulate(engine, cmd, DT, actuator=FUEL_VALVE, seed=1000 + li, x0=engine.equilibrium(wf), runs=runs)
        for r in range(runs):  # independent noise per run, one pipeline each
            fa += len(run_pipeline(engine, hyps, batch.u[r], batch.y[r], batch.t))
        done += runs
    n_nom = done
    hours = n_nom * minutes / 60
    fa_rate = fa / hours
    print(f"  {'figure':<44} {'kfbank':>22}   {'optimum / target':<26} verdict")
    row("mean delay / optimal delay ln(gamma)/I", f"{mean_ratio:8.2f}", "target <= 1.1", verdict(mean_ratio, 1.1, False))
    row("mean delay / delay at the bank threshold h", f"{mean_ratio_h:8.2f}", f"h = {h:.1f} nats", "")
    row("mean delay / detection-and-isolation optimum", f"{mean_ratio_iso:8.2f}",
        f"h_iso = {h_iso:.1f} nats, {len(ratios_iso)} runs", "")
    row("correct isolation", f"{iso_pct:8.1f} %", "target >= 99 %", verdict(iso_pct, 99.0))
    row("missed changes", f"{missed:8d} of {n_runs}", "", "")
    row(f"false alarms on {hours:.1f} h nominal", f"{fa:8d} ({fa_rate:.2f}/h)", f"set rate {RATE}/h",
        verdict(fa_rate, RATE, False) if hours >= 10 else "(too short to verify the rate)")
    for kind, rs in sorted(family.items()):
        row(f"  {kind}: mean delay / optimal", f"{np.mean(rs):8.2f}", f"{len(rs)} runs", "")
    worst.sort(reverse=True)
    for r_, name, wf in worst[:3]:
        print(f"    slowest relative to optimum: {name} at Wf {wf}: {r_:.2f}x")
    for true, declared, wf in confused:
        print(f"    isolated wrong: {true} declared as {declared} at Wf {wf}")
    print(f"  ({time.time() - t0:.0f} s)")
    emit("detection", {"delay_over_optimal": mean_ratio, "delay_over_threshold_optimal": mean_ratio_h,
                       "delay_over_isolation_optimal": mean_ratio_iso,
                       "isolation_pct": iso_pct, "missed": missed, "runs": n_runs,
                       "false_alarms": fa, "nominal_hours": hours, "false_alarms_per_hour": fa_rate,
                       "set_rate_per_hour": RATE, "quick": a.quick,
                       "delay_over_optimal_by_kind": {k: float(np.mean(v)) for k, v in family.items()}})


if __name__ == "__main__":
    main()
