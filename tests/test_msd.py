"""The gap workflow on data in which the effect is hidden (simulator, seeded), and the
stepwise regression against statsmodels."""
import dataclasses
import math

import numpy as np
import pytest
import statsmodels.api as sm

from kfbank import Turbofan
from kfbank.msd import analyze, stepwise
from kfbank.sim import Term, get_scenario, run_scenario

from conftest import ROOT, run_cli


def test_stepwise_selects_the_true_terms_and_matches_statsmodels():
    rng = np.random.default_rng(0)
    N, p = 5000, 40
    X = rng.normal(size=(N, p))
    beta = np.zeros(p)
    beta[[3, 17, 29]] = [0.5, -0.3, 0.2]
    y = X @ beta + rng.normal(size=N)
    res = stepwise(X.T @ X, X.T @ y, float(y @ y), N, alpha=1e-6)
    assert sorted(res.selected) == [3, 17, 29]
    ols = sm.OLS(y, X[:, list(res.selected)]).fit()
    np.testing.assert_allclose(res.coef, ols.params, rtol=1e-9)
    np.testing.assert_allclose(res.se, ols.bse, rtol=1e-9)
    np.testing.assert_allclose(res.f_ratio, ols.tvalues ** 2, rtol=1e-9)
    # the path's AIC/BIC are statsmodels' up to its additive constant
    const = N * (1 + np.log(2 * np.pi))  # -2 llf = N log(RSS/N) + N (1 + log 2 pi)
    assert res.path[-1]["aic"] + const == pytest.approx(ols.aic, rel=1e-9)
    assert res.path[-1]["bic"] + const == pytest.approx(ols.bic, rel=1e-9)
    assert res.path[-1]["rss"] == pytest.approx(ols.ssr, rel=1e-9)
    # the seed's PSE with the largest model's residual variance (statsmodels' scale)
    assert res.path[-1]["pse"] == pytest.approx((ols.ssr + 2 * ols.scale * 3) / N, rel=1e-9)


def _sim(terms, seed=3, duration=200.0, changes=()):
    """The simulator's hidden-power-extraction excitation with ``terms`` and ``changes``
    hidden, nothing else."""
    sc = dataclasses.replace(get_scenario("hidden-power-extraction"), terms=tuple(terms), changes=tuple(changes),
                             duration=duration)
    return run_scenario(sc, seed=seed)


def _run(terms, seed=3, duration=200.0):
    r = _sim(terms, seed, duration)
    return analyze(Turbofan(), r.t, r.u[0], r.y[0], dt=0.015)


def test_a_step_in_a_spool_equation_off_any_knot_grid():
    rep = _run([Term("d(N2)/dt", "step", -150.0, 47.31)])
    assert len(rep.effects) == 1
    e = rep.effects[0]
    assert (e.equation, e.kind) == ("d(N2)/dt", "step")
    assert e.t_change == pytest.approx(47.31, abs=0.05)
    lo, hi = e.t_change_ci95  # from the joint fit of the size and the change time through the filter
    assert lo <= 47.31 <= hi and hi - lo < 0.2, e.t_change_ci95
    assert e.ci95[0] <= -150.0 <= e.ci95[1]
    # the output-error fit through the open-loop simulation agrees, with its own interval
    oe = e.output_error
    assert oe["ci95"][0] <= -150.0 <= oe["ci95"][1] and abs(oe["t_change"] - 47.31) < 0.1, oe
    assert rep.gap["N2"]["after"] < 0.7 * rep.gap["N2"]["before"]
    assert rep.gap["N2"]["after"] < 1.15 * 7.3  # down to the sensor noise
    assert rep.validation["whiteness_p"] > 0.01
    # where: the N2 disagreement starts in the window of the change; the output error
    # (open-loop simulation) shrinks to the noise as well
    (win,) = rep.disagreement["channels"]["N2"]["windows"][:1]
    assert win["t_start"] <= 47.31 < win["t_start"] + 5.0 and win["rms_ratio"] > 1.3
    assert rep.gap["N2"]["output_error_after"] < 0.3 * rep.gap["N2"]["output_error_before"]
    assert rep.gap["N2"]["output_error_after"] < 1.5 * 7.3


def test_a_sensor_scale_error():
    rep = _run([Term("T5", "scale", 0.01, 0.0)])
    assert [(e.equation, e.kind) for e in rep.effects] == [("T5", "scale")]
    e = rep.effects[0]
    assert e.ci95[0] <= 0.01 <= e.ci95[1] or abs(e.coefficient - 0.01) < 2e-4
    assert rep.gap["T5"]["after"] < 0.5 * rep.gap["T5"]["before"]


def test_a_sensor_scale_that_changes_during_the_run():
    """N2 reads 0.4 % low from 50.3 s on (a gain switched): a scale from that time, not a
    step of the reading (its size moves with the speed: -52 to -58 rpm), the change time
    refined, the truth in the interval."""
    rep = _run([Term("N2", "scale", -0.004, 50.3)])
    assert [(e.equation, e.kind) for e in rep.effects] == [("N2", "scale")], rep.effects
    e = rep.effects[0]
    assert e.term.startswith("step(t-50.3") and e.term.endswith("*scale(N2)") and abs(e.t_change - 50.3) < 0.1, e
    assert e.ci95[0] <= -0.004 <= e.ci95[1], e
    assert e.look_alike["kind"] == "step" and e.look_alike["delta_chi2"] > 20, e.look_alike
    assert rep.gap["N2"]["after"] < 0.3 * rep.gap["N2"]["before"]


def test_a_drifting_sensor():
    rep = _run([Term("Fn", "ramp", -1.0, 71.9)])
    assert [(e.equation, e.kind) for e in rep.effects] == [("Fn", "ramp")]
    e = rep.effects[0]
    assert e.ci95[0] <= -1.0 <= e.ci95[1]
    assert abs(e.t_change - 71.9) < 1.5 and e.unit == "lbf/s" and "drifting" in e.label
    assert rep.gap["Fn"]["after"] < 0.6 * rep.gap["Fn"]["before"]


def test_no_effect_names_nothing():
    rep = _run([], seed=11, duration=150.0)
    assert rep.effects == ()
    assert len(rep.disagreement["channels"]) <= 1  # at a family-wise 1 % per channel and kind


def test_msd_command_on_the_shipped_recording(tmp_path):
    r = run_cli("msd", str(ROOT / "recordings" / "hidden-power-extraction.mcap"), "--out", str(tmp_path), timeout=600)
    assert r.returncode == 0, r.stderr
    import json

    rep = json.loads((tmp_path / "report.json").read_text())
    assert [(e["equation"], e["kind"], e["term"]) for e in rep["effects"]] == [("d(N2)/dt", "step", "step(t-47.31)")]
    e = rep["effects"][0]
    assert e["ci95"][0] <= -150.0 <= e["ci95"][1] and e["unit"] == "rpm/s"
    assert (tmp_path / "report.md").read_text().startswith("# Gap report")
    for png in ("gap.png", "criteria.png"):
        assert (tmp_path / "plots" / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    model = json.loads((tmp_path / "model.json").read_text())
    assert model["terms"][0]["term"] == "step(t-47.31)"
    # closing the loop: the model file is a hypothesis file for the bank; the change the
    # detector could only call unexplained is now a hypothesis, declared as such
    (added,) = rep["hypotheses_added"]
    assert added.startswith("state_offset:N2:-1")
    r = run_cli("replay", str(ROOT / "recordings" / "hidden-power-extraction.mcap"), "--hypotheses",
                str(tmp_path / "model.json"), "--report", str(tmp_path / "replay.json"), timeout=600)
    assert r.returncode == 0, r.stderr
    dets = json.loads((tmp_path / "replay.json").read_text())["detections"]
    assert [(d["from"], d["to"]) for d in dets] == [("nominal", added)], dets
    assert 0 <= dets[0]["t_detect"] - 47.31 < 0.5


def test_msd_command_with_the_held_out_prediction_error_as_criterion(tmp_path):
    """--criterion pse-holdout: the selection fits leave out every fourth 5 s block and
    the path is cut at its least error on them; the report says which criterion chose."""
    r = run_cli("msd", str(ROOT / "recordings" / "hidden-power-extraction.mcap"), "--out", str(tmp_path),
                "--criterion", "pse-holdout", timeout=600)
    assert r.returncode == 0, r.stderr
    import json

    rep = json.loads((tmp_path / "report.json").read_text())
    knots = rep["selection"].pop("change_knots")
    assert rep["selection"] == {"criterion": "pse-holdout", "alpha": None, "entry_f": 2.0}
    assert all(isinstance(k, float) for k in knots), knots
    # the step is named at its time (a criterion that lets a term stay at F > 2 may name a
    # small step beside it: PSE-type criteria overfit at thousands of samples)
    assert ("d(N2)/dt", "step", "step(t-47.31)") in [(e["equation"], e["kind"], e["term"]) for e in rep["effects"]]
    path = rep["path"]
    assert path and all(r["pse_holdout"] > 0 for r in path)
    assert "criterion `pse-holdout`" in (tmp_path / "report.md").read_text()


def test_a_ramp_degradation_along_one_health_direction():
    from kfbank.models import Hypothesis
    from kfbank.sim import Change

    r = _sim([], seed=3, changes=[Change(Hypothesis("hpc", "health", "hpc_eta", -0.02), 63.7, ramp=True)])
    rep = analyze(Turbofan(), r.t, r.u[0], r.y[0], dt=0.015)
    assert [(e.equation, e.kind) for e in rep.effects] == [("health:hpc_eta", "ramp")]
    e = rep.effects[0]
    assert e.ci95[0] <= -0.02 <= e.ci95[1], e
    assert abs(e.t_change - 63.7) < 1.5
    for ch in ("N2", "T3", "Ps3"):
        assert rep.gap[ch]["after"] < 0.5 * rep.gap[ch]["before"]


def test_a_fan_efficiency_ramp_is_not_taken_for_a_plain_ramp_in_the_fan_spool():
    """Fan efficiency acts on d(N1)/dt and, a little (17.6 lbf per %), on Fn: on the
    nominal filter's linearization the plain d(N1)/dt ramp fits better; the exchange test
    on the run with the found term entered puts the health ramp in its place, and the
    report says which look-alike it was told apart from."""
    from kfbank.models import Hypothesis
    from kfbank.sim import Change

    r = _sim([], seed=5, changes=[Change(Hypothesis("f", "health", "fan_eta", -0.015), 71.3, ramp=True)])
    rep = analyze(Turbofan(), r.t, r.u[0], r.y[0], dt=0.015)
    assert [(e.equation, e.kind) for e in rep.effects] == [("health:fan_eta", "ramp")], rep.effects
    e = rep.effects[0]
    assert e.ci95[0] <= -0.015 <= e.ci95[1], e
    assert abs(e.t_change - 71.3) < 1.5
    # the report names the look-alike it was told apart from, and by how much
    la = e.look_alike
    assert (la["equation"], la["kind"]) == ("d(N1)/dt", "ramp"), la
    assert la["delta_chi2"] > 20.0, la


def test_found_terms_are_entered_as_the_model_would_have_them():
    """Noise-free: the nominal filter with an LPT efficiency step entered as a found term
    has innovations of ~0 after the change, as a filter with the change in its model has
    (entered through the band's linearization instead they were 7000 times more)."""
    from kfbank.models import Hypothesis
    from kfbank.msd import _gap
    from kfbank.sim import FUEL_VALVE, Change, simulate

    hyp = Hypothesis("l", "health", "lpt_eta", -1.5)
    sc = get_scenario("hidden-power-extraction")
    model = Turbofan()
    r = simulate(model, sc.command(0.015, 1)[: int(120 / 0.015)], 0.015, changes=(Change(hyp, 55.5),),
                 actuator=FUEL_VALVE, seed=1, noise=False)
    t, u, y = r.t, r.u[0], r.y[0]
    bank, _, _, _, _, _, _, w0, xs, _ = _gap._run_filter(model, t, u, y, 0.015)
    lib, _ = _gap._candidates(model, bank, t, u, y, xs, 10.0)
    c = next(c for c in lib if c.equation == "health:lpt_eta" and c.kind == "health")
    c.tau = 55.5
    w = _gap._run_filter(model, t, u, y, 0.015, _gap._Known(model, [(c, -1.5)], t, 0.015, y))[7]
    late = t >= 70.0
    assert float((w0[late] ** 2).sum()) > 1e4  # the change is there to be seen
    assert float((w[late] ** 2).sum()) < 1.0


def test_the_filters_matrices_move_a_spool_steps_effect_on_the_innovations_as_the_filter_does():
    """Noise-free, a dwell at 1.5 lbm/s: a step of 40 rpm/s in d(N1)/dt from 60 s changes
    the nominal filter's innovations as the signature recursion through the run's matrices
    says (e <- A (e - K r) + G g, r = H e; method.md), within a tenth on every channel it
    moves by more than 5 % of the most moved one's change. The matrices are the model's
    Jacobians with the schedule; on the frozen-schedule ones the gains are designed on,
    N2, Ps3, T5 and Fn were 0.4 to 1.2 off, N1 0.12 (the step moves N1, and the schedule
    with it). (Along the transients of the
    hidden-power-extraction run, far from the bands' schedule points, these still leave
    0.25 to 0.5 on N2, T3 and Fn, the frozen ones 0.3 to 1.9: scratch, session 39.)"""
    from kfbank.msd import _gap
    from kfbank.sim import FUEL_VALVE, simulate

    model, dt = Turbofan(), 0.015
    k = np.arange(int(90 / dt))
    cmd = (1.5 * (1 + 0.01 * np.sign(np.sin(2 * np.pi * 0.7 * k * dt))))[:, None]
    runs = [simulate(model, cmd, dt, actuator=FUEL_VALVE, seed=1, noise=False, terms=terms,
                     x0=model.equilibrium(1.5)) for terms in ((), (Term("d(N1)/dt", "step", 40.0, 60.0),))]
    t = runs[0].t
    r0 = _gap._run_filter(model, t, runs[0].u[0], runs[0].y[0], dt)
    r1 = _gap._run_filter(model, t, runs[1].u[0], runs[1].y[0], dt)
    d = r1[7] - r0[7]
    _, bidx, A, G, H, K, W = r1[:7]
    k0 = int(np.ceil(60.0 / dt - 1e-9))
    e, sig = np.zeros(A.shape[1]), np.zeros_like(d)
    g = np.zeros(A.shape[1])
    g[0] = 40.0
    for k in range(k0, len(t)):
        i = bidx[k]
        r = H[i] @ e
        sig[k] = W[i] @ r
        e = A[i] @ (e - K[i] @ r) + G[i] @ g
    seen = slice(k0, len(t))
    size = np.abs(d[seen]).sum(0)
    moved = size > 0.05 * size.max()
    assert moved.sum() >= 5, size
    err = np.abs(d[seen] - sig[seen]).sum(0) / size
    assert np.all(err[moved] < 0.1), err


def test_the_change_scan_puts_knots_at_the_innovations_changes_and_few_elsewhere():
    """msd's data knots (``_change_knots``): white unit innovations, 200 s at 67 Hz, 8
    channels. On 40 seeds of noise alone, 4 knots in all (the level is pointwise, 1e-4:
    0.1 per run; a knot costs a few candidates, not a term); at most 8 allowed. With the
    mean of channel 2 moved by 0.5 from 40.01 s and that of channel 5 by -0.6 from
    121.37 s: a knot within 0.1 s of each, and no other (a shift in one channel is seen
    from about 0.4: the statistic's mean is the shift squared times half a window's 333
    samples, plus 8, against the level 31.8); none outside [lo, hi]; a sample marked
    invalid is left out (a huge value there makes no knot)."""
    from kfbank.msd import _gap

    dt = 0.015
    t = np.arange(int(200 / dt)) * dt
    valid = np.ones(t.size, bool)
    noise = [_gap._change_knots(t, np.random.default_rng(s).normal(size=(t.size, 8)), valid, dt, 6.0, 195.0).size
             for s in range(40)]
    assert sum(noise) <= 8, noise
    w = np.random.default_rng(12).normal(size=(t.size, 8))
    assert _gap._change_knots(t, w, valid, dt, 6.0, 195.0).size == 0
    bad = w.copy()
    bad[5000, 3], valid[5000] = 1e6, False
    assert _gap._change_knots(t, bad, valid, dt, 6.0, 195.0).size == 0
    w[t >= 40.01, 2] += 0.5
    w[t >= 121.37, 5] -= 0.6
    k = _gap._change_knots(t, w, valid, dt, 6.0, 195.0)
    assert k.size == 2, k
    assert abs(k[0] - 40.01) < 0.1 and abs(k[1] - 121.37) < 0.1, k
    assert _gap._change_knots(t, w, valid, dt, 60.0, 195.0).tolist() == [k[1]]


def test_a_lag_whose_time_constant_would_not_be_positive_is_not_kept():
    """msd's domain of the lags (``_unphysical``), each at its edge: a sensor the model reads
    without a lag, its tau itself; a lagged sensor (tau 0.7 s), kappa = 1/(tau + dtau) -
    1/tau, so tau + dtau > 0 is kappa > -1/tau; an input's tau; a spool's rate (1 + theta)
    times the model's. A step or a scale of either sign is not a lag."""
    from kfbank.msd import _gap

    z5, z8, e = np.zeros(5), np.zeros(8), np.eye(8)[6]
    ps3 = _gap._Cand("Ps3", "lag", _gap.SIGNAL, z5, e)
    t5 = _gap._Cand("T5", "lag", _gap.SIGNAL, np.eye(5)[4], z8, tau_model=0.7)
    wf = _gap._Cand("Wf", "input_lag", _gap.VEC, z5, z8)
    n1 = _gap._Cand("d(N1)/dt", "spool_lag", _gap.SIGNAL, np.eye(5)[0], z8)
    cases = [(ps3, 1e-4, -1e-4), (ps3, 0.2, 0.0), (t5, -1 / 0.7 + 1e-3, -1 / 0.7), (t5, 5.0, -1 / 0.7 - 1e-3),
             (wf, 1e-4, -1e-4), (n1, -1.0 + 1e-6, -1.0), (n1, 0.3, -1.5)]
    for c, ok, lead in cases:
        assert not _gap._unphysical(c, ok) and _gap._unphysical(c, lead), (c.equation, ok, lead)
    for kind in ("step", "scale"):
        assert not _gap._unphysical(_gap._Cand("Ps3", kind, _gap.STEP, z5, e), -10.0)


def test_a_polynomial_term_in_a_spool_equation():
    """-40 rpm/s ((N2 - 12000 rpm) / 1000 rpm)^2 in d(N2)/dt: found as N2^2 with its lower
    orders, the coefficient in raw units (rpm/s per rpm^2)."""
    term = Term("d(N2)/dt", "poly", -40.0, 0.0, powers={"N2": 2}, center={"N2": 12000.0}, scale={"N2": 1000.0})
    rep = _run([term])
    assert [(e.equation, e.kind, e.term) for e in rep.effects] == [("d(N2)/dt", "poly", "N2^2")]
    e = rep.effects[0]
    assert e.unit == "rpm/s/(rpm^2)"
    assert e.ci95[0] <= -40.0 / 1000.0 ** 2 <= e.ci95[1], e
    assert "N2" in e.expression and "N1" not in e.expression
    assert rep.gap["N2"]["after"] < 0.85 * rep.gap["N2"]["before"]


def test_a_local_nonlinearity_is_named_as_a_b_spline_with_its_knots():
    """-200 rpm/s times a cubic B-spline of N2 on knots 12900..13900 rpm in d(N2)/dt (the
    candidates' knots are a coarse grid over the recorded range, 503 rpm apart): named
    as a spline of N2 in that equation, its knots refined onto the truth's, the size
    inside its interval (the knots' uncertainty included), the N2 gap smaller."""
    term = Term("d(N2)/dt", "spline", -200.0, 0.0, variable="N2", knots=(12900.0, 13150.0, 13400.0, 13650.0, 13900.0))
    rep = _run([term])
    assert [(e.equation, e.kind) for e in rep.effects] == [("d(N2)/dt", "spline")], rep.effects
    e = rep.effects[0]
    var, kn = e.spline
    assert var == "N2" and e.term == f"bspline3(N2; {kn[0]:.6g}, {kn[-1]:.6g})" and e.unit == "rpm/s"
    assert abs(kn[2] - 13400.0) < 100.0 and abs((kn[4] - kn[0]) - 1000.0) < 200.0, kn
    assert e.ci95[0] <= -200.0 <= e.ci95[1], e
    assert rep.gap["N2"]["after"] < 0.9 * rep.gap["N2"]["before"]
    d = e.to_dict()
    assert d["variable"] == "N2" and d["knots"] == list(kn)


def _interaction():
    term = Term("d(N1)/dt", "poly", 30.0, 0.0, powers={"N1": 1, "Wf": 1}, center={"N1": 3500.0, "Wf": 1.2},
                scale={"N1": 500.0, "Wf": 0.5})
    return _run([term]), 30.0 / (500.0 * 0.5)


def test_an_interaction_term_is_named_alone_with_its_size_and_the_truth_in_its_interval():
    """N1 * Wf in d(N1)/dt: found as a hierarchical polynomial (its lower orders kept, so
    the fit does not depend on where N1 and Wf are centred), alone, the truth inside its
    interval (before the exact entry of found terms, the hierarchy and the final fit through
    the filter: 2.8 % high, an interval too narrow to hold it, step residues beside it)."""
    rep, coef = _interaction()
    assert [(e.equation, e.kind, e.term) for e in rep.effects] == [("d(N1)/dt", "poly", "N1*Wf")]
    e = rep.effects[0]
    assert e.unit == "rpm/s/(rpm*lbm/s)"
    assert abs(e.coefficient - coef) < 0.05 * coef, e
    assert e.ci95[0] <= coef <= e.ci95[1], e
    assert rep.gap["N1"]["after"] < 0.4 * rep.gap["N1"]["before"]


def test_no_effect_names_nothing_in_at_least_95_percent_of_seeds():
    found = []
    for seed in range(20):
        rep = _run([], seed=100 + seed, duration=120.0)
        found.append(len(rep.effects))
    assert sum(f == 0 for f in found) >= 19, found


def test_best_subset_by_branch_and_bound_matches_stepwise_and_brute_force():
    import itertools
    import math

    from kfbank.msd._regress import best_subset

    rng = np.random.default_rng(5)
    N, p = 4000, 12
    X = rng.normal(size=(N, p))
    X[:, 4] += 0.7 * X[:, 2]  # correlated candidates
    beta = np.zeros(p)
    beta[[2, 4, 9]] = [0.4, -0.25, 0.15]
    y = X @ beta + rng.normal(size=N)
    XtX, Xty, yty = X.T @ X, X.T @ y, float(y @ y)
    sel, crit, visited = best_subset(XtX, Xty, yty, N, range(p))

    def bic(s):
        rss = yty - float(Xty[list(s)] @ np.linalg.solve(XtX[np.ix_(s, s)], Xty[list(s)])) if s else yty
        return N * math.log(rss / N) + len(s) * math.log(N)

    brute = min(((bic(s), s) for k in range(p + 1) for s in itertools.combinations(range(p), k)),
                key=lambda x: x[0])
    assert sel == brute[1] and crit == pytest.approx(brute[0], rel=1e-12)
    assert visited < 2 ** p  # the bound cut branches
    assert tuple(sorted(stepwise(XtX, Xty, yty, N, alpha=1e-6).selected)) == sel == (2, 4, 9)


def test_the_criteria_at_twenty_thousand_samples_aic_and_pse_overfit_f_and_bic_do_not():
    """100 candidates, 3 true terms, N = 20,000, five seeds: the F test at a small alpha and
    BIC select the true terms (at most one spurious term in all); AIC and the seed's PSE
    (a term enters at F > 2) admit several in every seed. The held-out PSE on the path is
    the prediction error of each step's fit on rows left out of it, and "pse-holdout"
    keeps the path up to its least."""
    spurious = {"f": 0, "bic": 0}
    for seed in range(5):
        rng = np.random.default_rng(40 + seed)
        N, p = 20000, 100
        X = rng.normal(size=(N, p))
        beta = np.zeros(p)
        beta[[11, 50, 83]] = [0.1, -0.08, 0.06]
        y = X @ beta + rng.normal(size=N)
        held = np.arange(N) % 4 == 3
        Xa, ya, Xb, yb = X[~held], y[~held], X[held], y[held]
        args = (Xa.T @ Xa, Xa.T @ ya, float(ya @ ya), len(ya))
        hold = (Xb.T @ Xb, Xb.T @ yb, float(yb @ yb), len(yb))
        got = {c: stepwise(*args, criterion=c, max_terms=15, holdout=hold)
               for c in ("f", "bic", "aic", "pse", "pse-holdout")}
        for c in spurious:
            assert {11, 50, 83} <= set(got[c].selected), (seed, c, got[c].selected)
            spurious[c] += len(got[c].selected) - 3
        assert len(got["aic"].selected) - 3 >= 4 and len(got["pse"].selected) - 3 >= 4, seed
        for r in got["aic"].path:  # each step's held-out error, computed here from the rows
            idx = r["selected"]
            b = np.linalg.lstsq(Xa[:, idx], ya, rcond=None)[0]
            assert r["pse_holdout"] == pytest.approx(float(np.mean((yb - Xb[:, idx] @ b) ** 2)), rel=1e-9)
        best = min(got["pse-holdout"].path, key=lambda r: r["pse_holdout"])
        assert sorted(got["pse-holdout"].selected) == sorted(best["selected"])
        assert {11, 50, 83} <= set(got["pse-holdout"].selected)
    assert spurious["f"] <= 1 and spurious["bic"] <= 1, spurious
    with pytest.raises(ValueError, match="criterion"):
        stepwise(*args, criterion="cp")
    with pytest.raises(ValueError, match="held-out"):
        stepwise(*args, criterion="pse-holdout")


def test_selection_does_not_depend_on_the_units_of_data_or_candidates():
    rng = np.random.default_rng(9)
    N, p = 3000, 15
    X = rng.normal(size=(N, p))
    y = 0.3 * X[:, 1] - 0.2 * X[:, 7] + rng.normal(size=N)
    s = 10.0 ** rng.uniform(-4, 4, size=p)  # each candidate in another unit
    Xs, ys = X * s, y * 1e3
    a = stepwise(X.T @ X, X.T @ y, float(y @ y), N)
    b = stepwise(Xs.T @ Xs, Xs.T @ ys, float(ys @ ys), N)
    assert a.selected == b.selected == (1, 7)
    np.testing.assert_allclose(b.coef, a.coef * 1e3 / s[list(a.selected)], rtol=1e-9)
    np.testing.assert_allclose(b.f_ratio, a.f_ratio, rtol=1e-9)


def test_coloured_noise_is_prewhitened_before_selection():
    """Smooth regressors and AR(0.99) noise: plain least squares admits spurious terms
    (its F tests assume white noise); ``select`` fits the noise's AR and its selection on
    the prewhitened data is exact. Under white noise it fits no AR, and its selection is
    plain stepwise's on the data's own cross products (``select`` forms only their rows it
    reads, so its coefficients are those of the whole X'X to rounding)."""
    from scipy.signal import lfilter

    from kfbank.msd._regress import select

    rng = np.random.default_rng(11)
    N, v = 20000, 6
    Z = lfilter([1.0], [1.0, -0.9], rng.normal(size=(N, v)), axis=0)
    X = np.column_stack([Z] + [Z[:, i] * Z[:, j] for i in range(v) for j in range(i, v)])
    beta = np.zeros(X.shape[1])
    beta[[1, 8, 15]] = 1.0
    e = lfilter([1.0], [1.0, -0.99], rng.normal(size=N))
    y = X @ beta + e * np.std(X @ beta) / np.std(e)
    plain = stepwise(X.T @ X, X.T @ y, float(y @ y), N)
    assert set(plain.selected) > {1, 8, 15}  # spurious terms without prewhitening
    white, ar = select(X, y)
    assert ar[0] == pytest.approx(0.99, abs=0.1) or ar.sum() == pytest.approx(0.99, abs=0.05)
    assert sorted(white.selected) == [1, 8, 15] and white.n_obs == N - ar.size
    # white noise: no AR term is fitted and the selection is plain stepwise's
    y0 = X @ beta + rng.normal(size=N)
    res0, ar0 = select(X, y0)
    plain0 = stepwise(X.T @ X, X.T @ y0, float(y0 @ y0), N)
    assert ar0.size == 0 and res0.selected == plain0.selected and sorted(res0.selected) == [1, 8, 15]
    np.testing.assert_allclose(res0.coef, plain0.coef, rtol=1e-12)


def test_selection_from_the_data_forms_only_the_rows_it_reads():
    """``select``'s cross products (``Gram.of_data``): the diagonal, and the row of each term
    that enters, formed as it enters. Forward stepwise with backward checks, with a
    polynomial family among the moves, selects the same terms with the same coefficients
    (to rounding), F-ratios and path as on the whole X'X, and forms only the rows of the
    terms it entered (here 4 or 5 of 231)."""
    from kfbank.msd._regress import Gram

    rng = np.random.default_rng(21)
    N, v = 5000, 20
    Z = rng.normal(size=(N, v))
    X = np.column_stack([np.ones(N)] + [Z[:, i] for i in range(v)]
                        + [Z[:, i] * Z[:, j] for i in range(v) for j in range(i, v)])
    assert X.shape[1] == 231
    sq = 21 + sum(v - i for i in range(3))  # Z3^2: the squares and products of Z0, Z1, Z2 come first
    y = 0.4 * X[:, 5] - 0.3 * X[:, 30] + 0.2 * X[:, sq] + 0.25 * X[:, 4] + rng.normal(size=N)
    kw = dict(alpha=1e-6, groups=((4, sq),), required_by={4: frozenset({sq})})
    whole = stepwise(X.T @ X, X.T @ y, float(y @ y), N, **kw)
    g = Gram.of_data(X)
    lazy = stepwise(g, X.T @ y, float(y @ y), N, **kw)
    assert lazy.selected == whole.selected and sorted(whole.selected) == sorted([4, 5, 30, sq]), whole.selected
    np.testing.assert_allclose(lazy.coef, whole.coef, rtol=1e-12)
    np.testing.assert_allclose(lazy.f_ratio, whole.f_ratio, rtol=1e-9)
    assert [r["selected"] for r in lazy.path] == [r["selected"] for r in whole.path]
    np.testing.assert_allclose([r["rss"] for r in lazy.path], [r["rss"] for r in whole.path], rtol=1e-12)
    entered = {j for r in whole.path for j in np.atleast_1d(r["added"])}
    assert set(g._rows) == entered and len(entered) <= 5, (sorted(g._rows), entered)
    np.testing.assert_allclose(g.block(sorted(entered)), (X.T @ X)[np.ix_(sorted(entered), sorted(entered))],
                               rtol=1e-12)


def test_the_noise_ar_is_least_squares_on_the_lagged_rows():
    """``ar_fit`` solves each order from the cross products of its rows' lags; the answer
    (order by BIC, coefficients) is that of a direct least squares on the lagged rows, for
    white noise, AR(0.99), AR(2), MA(1), with and without gaps."""
    import math

    from scipy.signal import lfilter

    from kfbank.msd._regress import ar_fit

    def direct(e, max_order, ok):
        n0, idx = int(ok.sum()), np.arange(e.size)
        run = idx - np.maximum.accumulate(np.where(ok, -1, idx))
        best_bic, best = 0.0, np.zeros(0)
        for q in range(1, max_order + 1):
            rows = np.flatnonzero(run > q)
            E = np.column_stack([e[rows - i - 1] for i in range(q)])
            a = np.linalg.lstsq(E, e[rows], rcond=None)[0]
            r = e[rows] - E @ a
            bic = (rows.size * math.log(float(r @ r) / float(e[rows] @ e[rows])) + q * math.log(rows.size)) \
                * n0 / rows.size
            if bic < best_bic:
                best_bic, best = bic, a
        return best

    rng = np.random.default_rng(13)
    orders = set()
    for k in range(8):
        w = rng.normal(size=20000)
        e = [w, lfilter([1.0], [1.0, -0.99], w), lfilter([1.0], [1.0, -1.5, 0.7], w),
             lfilter([1.0, 0.5], [1.0], w)][k % 4]
        ok = np.ones(e.size, bool) if k < 4 else rng.random(e.size) > 0.05
        want, got = direct(e, 10, ok), ar_fit(e, 10, valid=ok)
        assert got.size == want.size, (k, got.size, want.size)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
        orders.add(got.size)
    assert 0 in orders and len(orders) >= 3, orders  # white, and coloured of several orders


def test_many_smooth_candidates_do_not_make_white_noise_look_coloured():
    """1035 smooth candidates at N = 20,000 (the benchmark's largest library): the fit on
    all of them leaves white noise with a fitted AR (it takes the noise's slow part);
    ``select``'s residuals, those of its selection, show none, so it makes one pass."""
    from scipy.signal import lfilter

    from kfbank.msd._regress import ar_fit, select

    rng = np.random.default_rng(5)
    N, v = 20000, 44
    Z = lfilter([1.0], [1.0, -0.9], rng.normal(size=(N, v)), axis=0)
    Z = (Z - Z.mean(0)) / Z.std(0)
    X = np.column_stack([np.ones(N)] + [Z[:, i] for i in range(v)]
                        + [Z[:, i] * Z[:, j] for i in range(v) for j in range(i, v)])
    assert X.shape[1] == 1035
    y = X[:, 3] + X[:, 10] + rng.normal(size=N)
    full = np.linalg.lstsq(X, y, rcond=None)[0]
    assert ar_fit(y - X @ full).size > 0  # the fit on every candidate: white noise looks coloured
    res, ar = select(X, y)
    assert ar.size == 0 and sorted(res.selected) == [3, 10]


def test_the_noise_colour_is_fitted_within_runs_of_valid_samples_only():
    """ar_fit with ``valid``: the AR of a series cut by gaps (dropouts, the left-out
    start) from its valid runs only; values in the gaps never enter (here they are 1e6),
    and a sample after a gap is not regressed on the one before it. Without gaps it is
    the plain fit."""
    from kfbank.msd._regress import ar_fit

    rng = np.random.default_rng(7)
    e, ok = [], []
    for _ in range(200):  # 200 independent AR(1) runs of 60 samples, 3 garbage samples between
        x = np.empty(60)
        x[0] = rng.normal() / np.sqrt(1 - 0.81)
        for k in range(1, 60):
            x[k] = 0.9 * x[k - 1] + rng.normal()
        e += [*x, 1e6, -1e6, 1e6]
        ok += [True] * 60 + [False] * 3
    e, ok = np.array(e), np.array(ok)
    a = ar_fit(e, 5, valid=ok)
    assert a.size >= 1 and abs(a[0] - 0.9) < 0.02 and np.all(np.abs(a[1:]) < 0.05), a
    plain = e[ok]  # the runs glued together (what was fitted before): a jump at every seam
    np.testing.assert_array_equal(ar_fit(plain, 5), ar_fit(plain, 5, valid=np.ones(plain.size, bool)))


def test_a_signature_starts_where_its_forcing_does():
    """``_starts``: the first sample at which a step's, a ramp's or a scale-from-a-time's
    forcing or offset is not zero (``forcing``), for change times between samples, on them
    and half a step after them; a signal's from the first sample."""
    from kfbank.msd._sensitivity import RAMP, SIGNAL, SIGSTEP, STEP, _starts, forcing_series

    dt, N = 0.015, 400
    t = np.arange(N) * dt
    rng = np.random.default_rng(4)
    taus = np.concatenate([rng.uniform(-1.0, N * dt + 1.0, 40), t[[0, 5, 77, N - 1]], t[[3, 90]] + dt,
                           t[[8, 200]] + 0.5 * dt, t[[8, 200]] - 0.5 * dt])
    for kind in (STEP, RAMP, SIGSTEP, SIGNAL):
        got = _starts(t, dt, np.full(len(taus), kind), taus)
        for tau, k in zip(taus, got):
            a, c = forcing_series(kind, tau, t, dt, np.ones(N))
            nz = np.flatnonzero((a != 0.0) | (c != 0.0))
            assert k == (nz[0] if len(nz) else N), (kind, tau, k)


def _colour_case(rng, nb=2, n=3, m=4):
    """Bands of a stable constant-gain filter (A, K, H, W as ``_run_filter`` gives them:
    e <- A (e - K r), r = H e, W lower triangular)."""
    A = np.stack([0.9 * np.eye(n) + 0.02 * rng.normal(size=(n, n)) for _ in range(nb)])
    H = rng.normal(size=(nb, m, n))
    K = np.stack([0.5 * h.T / np.linalg.norm(h, 2) ** 2 for h in H])  # A (I - K H) stable
    W = np.tril(0.2 * rng.normal(size=(nb, m, m))) + np.eye(m)[None]
    return A, K, H, W


def test_signatures_through_the_colour_filter_are_those_of_the_filtered_series():
    """signatures with a ColourFilter (computed block by block, the filter's state carried
    across blocks, each candidate from its first sample on, bands switching) equal the
    cross products of the whole signature and innovation series through the filter; at
    an invalid row the filter only predicts and its output is zero."""
    from kfbank.msd._colour import ColourFilter, Wander
    from kfbank.msd._sensitivity import RAMP, SIGNAL, SIGSTEP, STEP, _block, signatures

    rng = np.random.default_rng(0)
    N, n, m, p, dt = 1000, 3, 4, 6, 0.01
    t = np.arange(N) * dt
    A, K, H, W = _colour_case(rng)
    band = (t > 4.2).astype(np.int64)
    G = np.stack([0.01 * np.eye(n)] * 2)
    fvec, hvec = rng.normal(size=(p, n)), rng.normal(size=(p, m))
    kind = np.array([STEP, RAMP, SIGNAL, SIGSTEP, RAMP, STEP])  # in no order of their change times
    tau, sig_idx, signals = rng.uniform(1, 9, size=p), np.array([0, 0, 0, 1, 1, 1]), rng.normal(size=(2, N))
    w = rng.normal(size=(N, m))
    valid = np.ones(N, bool)
    valid[:3] = valid[500] = False
    w[~valid] = np.nan  # never read
    cf = ColourFilter(Wander((1, 3), (0.95, 0.8), (0.3, 0.1)), band, A, K, H, W, valid)
    XtX, Xtw, wtw, n_obs = signatures(t, dt, band, A, G, H, K, W, cf, fvec, hvec, kind, tau, sig_idx, signals, w,
                                      valid, block=70)
    out = np.empty((p, N * m))
    _block(0, N, t, dt, band, A, G, H, K, W, fvec, hvec, kind, tau, sig_idx, signals, np.zeros((p, n)),
           np.zeros(p, np.int64), out)  # every candidate from the first sample: the recursion as it is
    S = np.stack([cf.series(r.reshape(N, m)) for r in out])
    assert np.all(S[:, ~valid] == 0.0) and np.all(np.isfinite(S))
    Z, wz = S[:, valid, :].reshape(p, -1), cf.series(w)[valid].reshape(-1)
    np.testing.assert_allclose(XtX, Z @ Z.T, rtol=1e-12, atol=1e-12 * np.abs(XtX).max())
    np.testing.assert_allclose(Xtw, Z @ wz, rtol=1e-12, atol=1e-12 * np.abs(Xtw).max())
    assert wtw == pytest.approx(float(wz @ wz), rel=1e-12) and n_obs == valid.sum() * m


def _wandering_innovations(rng, A, K, H, W, band, wander, N):
    """The whitened innovations of the constant-gain filter whose model is right but for
    the wander of some sensors (b <- phi b + eta), simulated from the definition: the
    filter's white unit innovations plus W times the wander's innovation signature."""
    n, m = A.shape[1], H.shape[1]
    e, b = np.zeros(n), np.zeros(len(wander.channels))
    w = np.empty((N, m))
    for k in range(N):
        i = band[k]
        r = H[i] @ e
        r[list(wander.channels)] += b
        w[k] = W[i] @ r + rng.normal(size=m)
        e = A[i] @ (e - K[i] @ r)
        b = np.asarray(wander.phi) * b + rng.normal(size=b.size) * np.sqrt(wander.q)
    return w


def test_the_colour_filter_whitens_a_wander_and_fits_it():
    """Innovations of a filter whose model misses two sensors' wanders: every channel's
    are coloured (the filter passes the wanders into its states, and so into the other
    channels); fit_wander finds each wander's phi and q near the truth, and through the
    fitted filter the innovations are white (no AR order chosen by BIC) with unit
    variance. One sensor's wander alone leaves the others coloured."""
    from kfbank.msd._colour import ColourFilter, Wander, fit_wander
    from kfbank.msd._regress import ar_fit

    rng = np.random.default_rng(4)
    N = 20000
    A, K, H, W = _colour_case(rng)
    band = (np.arange(N) > N // 3).astype(np.int64)
    valid = np.ones(N, bool)
    truth = Wander((0, 2), (0.95, 0.9), (0.2, 0.5))
    w = _wandering_innovations(rng, A, K, H, W, band, truth, N)
    assert all(ar_fit(w[:, j]).sum() > 0.5 for j in range(4))
    got = fit_wander((0, 2), band, A, K, H, W, w, valid, valid)
    assert got.channels == (0, 2)
    np.testing.assert_allclose(got.phi, truth.phi, atol=0.02)
    np.testing.assert_allclose(got.q, truth.q, rtol=0.15)
    wp = ColourFilter(got, band, A, K, H, W, valid).series(w)
    assert all(ar_fit(wp[:, j]).size == 0 for j in range(4))
    np.testing.assert_allclose(wp[100:].var(axis=0), 1.0, atol=0.05)
    one = ColourFilter(fit_wander((0,), band, A, K, H, W, w, valid, valid), band, A, K, H, W, valid).series(w)
    assert ar_fit(one[:, 0]).size == 0 and all(ar_fit(one[:, j]).size > 0 for j in (1, 2, 3))


def test_a_wander_fitted_again_has_moved_where_its_low_frequency_sd_moved_by_a_quarter():
    """``_wander_moved``: a wander fitted again on what the found terms leave is taken as
    moved (the analysis runs once more with it) where a channel's sd at low frequency,
    sqrt(q) / (1 - phi), changed by more than WANDER_MOVED of it, whichever of phi and q
    moved it; a wander as fast with its sd at low frequency kept has not moved."""
    from kfbank.msd._colour import Wander
    from kfbank.msd._gap import WANDER_MOVED, _wander_moved

    before = Wander((4, 6), (0.95, 0.9), (0.04, 0.25))  # low-frequency sd 4 and 5
    lf = 1.0 + WANDER_MOVED
    assert not _wander_moved(before, None)
    assert not _wander_moved(before, before)
    assert not _wander_moved(before, Wander((4, 6), (0.95, 0.9), (0.04 * (0.98 * lf) ** 2, 0.25)))
    assert _wander_moved(before, Wander((4, 6), (0.95, 0.9), (0.04, 0.25 * (1.02 * lf) ** 2)))  # q alone
    assert _wander_moved(before, Wander((4, 6), (0.95, 0.9), (0.04 * (0.98 * (1.0 - WANDER_MOVED)) ** 2, 0.25)))  # down
    assert _wander_moved(before, Wander((4, 6), (0.97, 0.9), (0.04, 0.25)))  # phi alone: sd 4 -> 6.7
    # the sd at low frequency kept with phi and q both moved: not moved
    assert not _wander_moved(before, Wander((4, 6), (0.9, 0.9), (0.16, 0.25)))


def _wandering_t5(terms, seed, duration):
    """A simulator run whose T5 thermocouple noise also wanders: AR(0.95), as large as its
    white noise."""
    from scipy.signal import lfilter

    r = _sim(terms, seed, duration)
    model = Turbofan()
    j = [c.name for c in model.outputs].index("T5")
    y = r.y[0].copy()
    wander = lfilter([1.0], [1.0, -0.95], np.random.default_rng(1000 + seed).normal(size=len(y)))
    y[:, j] += wander * np.sqrt(model.measurement_noise()[j, j]) / np.std(wander)
    return analyze(model, r.t, r.u[0], y, dt=0.015)


def test_coloured_sensor_noise_is_whitened_in_the_gap_analysis():
    """No missing effect, T5's noise wandering: the white analysis takes the wander for
    steps and ramps in T5 (four, F 45 to 84); the AR of what its first terms leave says
    the channel is coloured, the wander is fitted as it was made, and the analysis by GLS
    names nothing."""
    rep = _wandering_t5([], 11, 150.0)
    assert rep.effects == (), rep.effects
    cn = rep.selection["coloured_noise"]
    assert list(cn) == ["T5"], cn
    # the wander as made: AR(0.95) per sample (0.29 s), its sd the white noise's (3.1 degR)
    assert cn["T5"]["unit"] == "degR" and abs(cn["T5"]["time_constant_s"] - 0.015 / -math.log(0.95)) < 0.1, cn
    assert abs(cn["T5"]["sigma"] - math.sqrt(Turbofan().measurement_noise()[6, 6])) < 0.25 * cn["T5"]["sigma"], cn
    # white data are analysed as they are
    assert "coloured_noise" not in _run([], seed=11, duration=150.0).selection


def test_a_step_under_coloured_sensor_noise():
    """The hidden N2 step with T5's noise wandering: by GLS the step alone (the white
    analysis found it with five T5 steps and ramps), the truth in its interval, the gap
    down to the noise."""
    rep = _wandering_t5([Term("d(N2)/dt", "step", -150.0, 47.31)], 3, 200.0)
    assert [(e.equation, e.kind) for e in rep.effects] == [("d(N2)/dt", "step")], rep.effects
    e = rep.effects[0]
    assert e.ci95[0] <= -150.0 <= e.ci95[1] and abs(e.t_change - 47.31) < 0.05
    assert list(rep.selection["coloured_noise"]) == ["T5"]
    assert rep.gap["N2"]["after"] < 1.15 * 7.3


def test_a_sensor_lag_mismatch():
    """The T5 sensor's time constant is 1.0 s where the model has 0.7 s."""
    rep = _run([Term("T5", "lag", 0.3, 0.0)])
    assert [(e.equation, e.kind, e.term) for e in rep.effects] == [("T5", "lag", "lag(T5)")]
    e = rep.effects[0]
    assert e.unit == "s" and e.ci95[0] <= 0.3 <= e.ci95[1], e
    assert rep.gap["T5"]["after"] < 0.7 * rep.gap["T5"]["before"]


def test_a_lag_of_a_sensor_the_model_reads_without_one():
    """Ps3 (a pressure line; the model reads it without a lag) lags with 0.2 s: named as
    lag(Ps3) with its time constant in seconds, alone, the gap shrinks; the model file
    with it explains the recording (msd on it finds nothing)."""
    from kfbank.models import model_from_data

    r = _sim([Term("Ps3", "lag", 0.2, 0.0)])
    rep = analyze(Turbofan(), r.t, r.u[0], r.y[0], dt=0.015)
    assert [(e.equation, e.kind, e.term) for e in rep.effects] == [("Ps3", "lag", "lag(Ps3)")], rep.effects
    e = rep.effects[0]
    # 0.1978 (0.1965 .. 0.1991) here: the regressor is the rate of the reading along the
    # filter's predicted states, whose estimation noise (errors in variables) and transients
    # a few tenths of a percent smaller than the simulator's cost 1 % that the interval
    # (the measurement noise only) does not hold; on the independent stand's recording the
    # truth is inside it (test_independent.py)
    assert e.unit == "s" and abs(e.coefficient - 0.2) < 0.004, e
    assert rep.gap["Ps3"]["after"] < 0.6 * rep.gap["Ps3"]["before"]
    assert rep.gap["Ps3"]["output_error_after"] < 0.4 * rep.gap["Ps3"]["output_error_before"]
    assert rep.validation["whiteness_p"] > 0.01
    aug = model_from_data({"base": Turbofan().name, "terms": [
        {"equation": "Ps3", "kind": "lag", "term": "lag(Ps3)", "coefficient": e.coefficient}]})
    assert analyze(aug, r.t, r.u[0], r.y[0], dt=0.015).effects == ()


def test_the_second_analysis_leaves_out_the_largest_of_a_group_of_changes_at_one_time():
    """Beside a sensor scale error (the largest term, no change time) an independent
    stand's d(N1)/dt step was found as an LPT efficiency step with steps in T5 and Fn
    within 0.6 s of it: the terms the analysis without one kind chooses among are those
    changes (the largest of them is left out next), not the scale error; two changes far
    apart are no group: then every term."""
    from kfbank.msd._gap import TOGETHER_S, Effect, _suspects

    def eff(eq, kind, f, t):
        return Effect(eq, kind, kind, "", 1.0, "", (0.5, 1.5), f, t)

    scale = eff("T3", "scale", 208390.0, None)
    group = [eff("health:lpt_eta", "health", 11395.0, 91.74), eff("T5", "step", 1036.0, 92.31),
             eff("Fn", "step", 69.0, 91.29)]
    assert _suspects([scale, *group]) == sorted(group, key=lambda e: e.t_change)
    # the biggest group wins over an earlier pair
    pair = [eff("N2", "step", 50.0, 20.0), eff("Ps3", "step", 40.0, 20.0 + 0.9 * TOGETHER_S)]
    assert set(map(id, _suspects([*pair, scale, *group]))) == set(map(id, group))
    apart = [eff("N2", "step", 50.0, 20.0), eff("T5", "step", 40.0, 20.0 + 2.0 * TOGETHER_S)]
    assert _suspects([scale, *apart]) == [scale, *apart]
    assert _suspects([scale]) == [scale]


def test_a_time_constant_the_spool_equations_lack():
    """The engine burns the measured Wf through a lag of 0.1 s (fuel reaching the burner
    after the flowmeter): named as lag(Wf), alone, its time constant in seconds, the gaps
    of the speeds and T5 shrink; the model file with it (a state Wf_lagged) explains the
    recording (msd on it finds nothing)."""
    from kfbank.models import model_from_data

    r = _sim([Term("Wf", "lag", 0.1, 0.0)])
    rep = analyze(Turbofan(), r.t, r.u[0], r.y[0], dt=0.015)
    assert [(e.equation, e.kind, e.term) for e in rep.effects] == [("Wf", "lag", "lag(Wf)")], rep.effects
    e = rep.effects[0]
    # 0.0986 (0.0975 .. 0.0997) on this seed, 0.1003 (0.0992 .. 0.1015) on seed 5 (scratch):
    # the truth just outside the interval here, as with the sensor lag above
    assert e.unit == "s" and abs(e.coefficient - 0.1) < 0.003, e
    assert e.look_alike["delta_chi2"] > 1000.0, e.look_alike
    for o in ("N1", "T5", "Fn"):
        assert rep.gap[o]["after"] < 0.9 * rep.gap[o]["before"], rep.gap
        assert rep.gap[o]["output_error_after"] < rep.gap[o]["output_error_before"], rep.gap
    assert rep.validation["whiteness_p"] > 0.001
    aug = model_from_data({"base": Turbofan().name, "terms": [
        {"equation": "Wf", "kind": "lag", "term": "lag(Wf)", "coefficient": e.coefficient}]})
    assert analyze(aug, r.t, r.u[0], r.y[0], dt=0.015).effects == ()


def test_the_model_file_loads_as_a_model_with_its_terms():
    """model.json is data: the base plus structural terms (polynomial, spline, lag, scale); the
    augmented model's Jacobians are its own derivatives; bad files are refused by name."""
    import json

    from kfbank import ConfigError
    from kfbank.models import load_model, model_from_data

    base = Turbofan()
    data = {"base": base.name, "base_digest": base.digest(), "terms": [
        {"equation": "d(N2)/dt", "kind": "poly", "term": "N2^2", "coefficient": -4e-5,
         "monomials": [{"powers": {"N2": 2}, "coefficient": -4e-5}, {"powers": {"N2": 1}, "coefficient": 0.96},
                       {"powers": {}, "coefficient": -5760.0}]},
        {"equation": "d(N2)/dt", "kind": "poly", "term": "N2^2", "coefficient": -4e-5,  # msd writes it per term
         "monomials": [{"powers": {"N2": 2}, "coefficient": -4e-5}, {"powers": {"N2": 1}, "coefficient": 0.96},
                       {"powers": {}, "coefficient": -5760.0}]},
        {"equation": "d(N1)/dt", "kind": "poly", "term": "N1*Wf", "coefficient": 0.12,
         "monomials": [{"powers": {"N1": 1, "Wf": 1}, "coefficient": 0.12}]},
        {"equation": "d(N1)/dt", "kind": "spline", "term": "bspline3(N2; 13300, 14100)", "coefficient": -90.0,
         "variable": "N2", "knots": [13300, 13500, 13700, 13900, 14100]},
        {"equation": "T5", "kind": "lag", "term": "lag(T5)", "coefficient": 0.3},
        {"equation": "Ps3", "kind": "scale", "term": "Ps3", "coefficient": 0.01},
        {"equation": "d(N2)/dt", "kind": "step", "term": "step(t-47.31)", "coefficient": -150.0, "t_change": 47.31}]}
    m = model_from_data(data)
    assert m.name == base.name + "+5terms" and m.digest() != base.digest()
    rng = np.random.default_rng(0)
    x = np.tile(base.equilibrium(1.6), (3, 1)) + rng.normal(0, [30, 60, 5, 5, 5], (3, 5))
    x[:, 1] = [13350.0, 13640.0, 14000.0]  # inside the spline's knots: its first, second and fourth piece
    u = np.full((3, 1), 1.6) + rng.normal(0, 0.05, (3, 1))
    p = np.zeros((3, 19))
    f0, f1 = base.f(x, u, p), m.f(x, u, p)
    np.testing.assert_allclose(f1[:, 1] - f0[:, 1], -4e-5 * x[:, 1] ** 2 + 0.96 * x[:, 1] - 5760.0, rtol=1e-12)
    s_ = (x[:, 1] - 13300.0) / 200.0  # the uniform cubic B-spline, written out piece by piece
    bsp = np.select([s_ < 1, s_ < 2, s_ < 3, s_ < 4], [s_ ** 3, -3 * s_ ** 3 + 12 * s_ ** 2 - 12 * s_ + 4,
                                                      3 * s_ ** 3 - 24 * s_ ** 2 + 60 * s_ - 44, (4 - s_) ** 3]) / 6
    np.testing.assert_allclose(f1[:, 0] - f0[:, 0], 0.12 * x[:, 0] * u[:, 0] - 90.0 * bsp, rtol=1e-12)
    np.testing.assert_allclose(f1[:, 4], f0[:, 4] * 0.7 / 1.0, rtol=1e-12)  # T5 sensor: tau 0.7 + 0.3 s
    np.testing.assert_allclose(m.h(x, u, p)[:, 4], 1.01 * base.h(x, u, p)[:, 4], rtol=1e-12)
    Fx, Fu, Hx, Hu = m.jacobians(x, u, p)
    lag = np.array([1, 1, 1, 1, 0.7])  # the lag scales the T5 sensor's row

    def g(xx, uu):  # the augmented model without its polynomials and spline
        return base.f(xx, uu, p) * lag

    bFx, bFu = base.jacobians(x, u, p)[:2]
    for i in range(5):  # the polynomials' and the spline's derivatives by central differences
        d = np.zeros(5)
        d[i] = 1e-3
        num = (m.f(x + d, u, p) - m.f(x - d, u, p) - g(x + d, u) + g(x - d, u)) / 2e-3
        np.testing.assert_allclose(Fx[:, :, i] - bFx[:, :, i] * lag, num, rtol=1e-6, atol=1e-6)
    num_u = (m.f(x, u + 1e-5, p) - m.f(x, u - 1e-5, p) - g(x, u + 1e-5) + g(x, u - 1e-5)) / 2e-5
    np.testing.assert_allclose(Fu[:, :, 0] - bFu[:, :, 0] * lag, num_u, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(Fx[:, 0, 0] - bFx[:, 0, 0], 0.12 * u[:, 0])  # d(0.12 N1 Wf)/dN1
    assert np.all(np.abs(Fx[:, 0, 1] - bFx[:, 0, 1]) > 1e-3)  # the spline's slope in N2 is there
    np.testing.assert_allclose(Hx[:, 4], 1.01 * base.jacobians(x, u, p)[2][:, 4])
    bad = [({"base": "other"}, "unknown base model"), ({"base": base.name, "base_digest": "x"}, "digest"),
           ({**data, "terms": [{"equation": "d(N2)/dt", "kind": "poly", "coefficient": 1.0,
                                "monomials": [{"powers": {"Q": 1}, "coefficient": 1.0}]}]}, "unknown variable 'Q'"),
           ({**data, "terms": [{"equation": "N1", "kind": "lag", "coefficient": -0.1}]}, "must be positive"),
           ({**data, "terms": [{"equation": "N1dot", "kind": "lag", "coefficient": 0.1}]}, "must be an output"),
           ({**data, "terms": [{"equation": "d(N1)/dt", "kind": "spline", "coefficient": 1.0, "variable": "N2",
                                "knots": [1, 3, 2, 4, 5]}]}, "five increasing numbers"),
           ({**data, "terms": [{"equation": "d(N1)/dt", "kind": "spline", "coefficient": 1.0, "variable": "Q",
                                "knots": [1, 2, 3, 4, 5]}]}, "variable must be a state or an input"),
           ({**data, "terms": [{"equation": "T5", "kind": "exp", "coefficient": 0.1}]}, "kind must be"),
           ({**data, "terms": [{"equation": "T5", "kind": "scale", "coefficient": "__import__('os')"}]}, "finite number")]
    for d, msg in bad:
        with pytest.raises(ConfigError, match=msg):
            model_from_data(d, "m.json")
    with pytest.raises(ConfigError, match="not JSON"):
        p_ = ROOT / "pyproject.toml"
        load_model(p_)
    assert json.loads(json.dumps(m.describe()))["terms"][0]["term"] == "N2^2"


def test_a_lag_of_an_input_is_a_state_of_the_model_file():
    """A lag term on Wf (fuel that reaches the burner tau after the flowmeter reads it)
    gives the model a state Wf_lagged that follows the measured Wf; the engine's equations
    (the base's, a polynomial in Wf, a lagged sensor's) take it in Wf's place: f and h are
    those of the model without the input lag at the lagged input, the Jacobians move Wf's
    columns to the state's; lags of one input add up."""
    from kfbank.models import model_from_data

    base = Turbofan()
    tau = 0.15
    others = [{"equation": "Ps3", "kind": "lag", "coefficient": 0.2},
              {"equation": "d(N1)/dt", "kind": "poly", "term": "N1*Wf", "coefficient": 0.12,
               "monomials": [{"powers": {"N1": 1, "Wf": 1}, "coefficient": 0.12}]}]
    m = model_from_data({"base": base.name, "terms": others + [
        {"equation": "Wf", "kind": "lag", "coefficient": 0.1}, {"equation": "Wf", "kind": "lag", "coefficient": 0.05}]})
    m2 = model_from_data({"base": base.name, "terms": others})  # the same without the input's lag
    assert [c.name for c in m.states] == [c.name for c in m2.states] + ["Wf_lagged"]
    assert m.input_taus == {"Wf": pytest.approx(tau)}
    assert m.process_noise(0.015).shape == (7, 7) and m.process_noise(0.015)[6].sum() == 0.0
    x0 = m.equilibrium(1.6)
    np.testing.assert_allclose(x0[:6], m2.equilibrium(1.6))
    assert x0[6] == 1.6
    rng = np.random.default_rng(2)
    x = np.tile(x0, (3, 1)) + rng.normal(0, [30, 60, 5, 5, 5, 0.3, 0.04], (3, 7))
    u = np.full((3, 1), 1.6) + rng.normal(0, 0.05, (3, 1))
    v = x[:, 6:]  # the fuel the engine burns
    p = np.zeros((3, 19))
    f = m.f(x, u, p)
    np.testing.assert_array_equal(f[:, :6], m2.f(x[:, :6], v, p))
    np.testing.assert_allclose(f[:, 6], (u[:, 0] - v[:, 0]) / tau, rtol=1e-12)
    np.testing.assert_array_equal(m.h(x, u, p), m2.h(x[:, :6], v, p))
    np.testing.assert_array_equal(m.true_outputs(x, u, p), m2.true_outputs(x[:, :6], v, p))
    Fx, Fu, Hx, Hu = m.jacobians(x, u, p)
    Fx2, Fu2, Hx2, Hu2 = m2.jacobians(x[:, :6], v, p)
    np.testing.assert_array_equal(Fx[:, :6, :6], Fx2)
    np.testing.assert_array_equal(Fx[:, :6, 6], Fu2[:, :, 0])
    np.testing.assert_array_equal(Hx[:, :, :6], Hx2)
    np.testing.assert_array_equal(Hx[:, :, 6], Hu2[:, :, 0])
    assert np.all(Fx[:, 6, :6] == 0.0) and np.allclose(Fx[:, 6, 6], -1.0 / tau)
    assert np.all(Fu[:, :6] == 0.0) and np.allclose(Fu[:, 6, 0], 1.0 / tau) and np.all(Hu == 0.0)
    d = np.zeros(7)
    d[6] = 1e-4  # the lagged input's column by central differences (f and h are linear in it)
    np.testing.assert_allclose((m.f(x + d, u, p) - m.f(x - d, u, p)) / 2e-4, Fx[:, :, 6], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose((m.h(x + d, u, p) - m.h(x - d, u, p)) / 2e-4, Hx[:, :, 6], rtol=1e-6, atol=1e-6)


def test_a_lag_of_a_spool_equation_divides_its_rate_in_the_model_file():
    """A lag term on d(N1)/dt (the N1 spool's time constants 1 + c times the base's: its
    inertia, or a lag its equation lacks): N1's rate and its row of the Jacobians are the
    base's divided by 1 + c, the polynomial terms beside it added unscaled, everything
    else as without it; two such terms multiply; c <= -1 and a state that is not the
    model's are refused, naming the term."""
    from kfbank import ConfigError
    from kfbank.models import model_from_data

    base = Turbofan()
    poly = {"equation": "d(N1)/dt", "kind": "poly", "term": "N1*Wf", "coefficient": 0.12,
            "monomials": [{"powers": {"N1": 1, "Wf": 1}, "coefficient": 0.12}]}
    lag = [{"equation": "d(N1)/dt", "kind": "lag", "term": "lag(N1)", "coefficient": 0.1, "unit": "1"},
           {"equation": "d(N1)/dt", "kind": "lag", "term": "lag(N1)", "coefficient": 0.05, "unit": "1"}]
    m = model_from_data({"base": base.name, "terms": [poly] + lag})
    m2 = model_from_data({"base": base.name, "terms": [poly]})
    fac = 1.1 * 1.05
    assert [c.name for c in m.states] == [c.name for c in base.states]
    rng = np.random.default_rng(4)
    x = np.tile(base.equilibrium(1.2), (3, 1)) + rng.normal(0, [30, 60, 5, 5, 5], (3, 5))
    u = np.full((3, 1), 1.2) + rng.normal(0, 0.05, (3, 1))
    p = np.zeros((3, 19))
    f, f2, fb = m.f(x, u, p), m2.f(x, u, p), base.f(x, u, p)
    pterm = f2[:, 0] - fb[:, 0]  # the polynomial's part of N1's rate
    np.testing.assert_allclose(f[:, 0], fb[:, 0] / fac + pterm, rtol=1e-12)
    np.testing.assert_array_equal(f[:, 1:], f2[:, 1:])
    np.testing.assert_array_equal(m.h(x, u, p), m2.h(x, u, p))
    Fx, Fu, Hx, Hu = m.jacobians(x, u, p)
    Fxb, Fub, _, _ = base.jacobians(x, u, p)
    Fx2, Fu2, Hx2, Hu2 = m2.jacobians(x, u, p)
    np.testing.assert_allclose(Fx[:, 0], Fxb[:, 0] / fac + (Fx2[:, 0] - Fxb[:, 0]), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(Fu[:, 0], Fub[:, 0] / fac + (Fu2[:, 0] - Fub[:, 0]), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(Fx[:, 1:], Fx2[:, 1:])
    np.testing.assert_array_equal(Hx, Hx2)
    with pytest.raises(ConfigError, match=r"term 1: the time constants of N2 scaled by 1 \+ -1 must stay positive"):
        model_from_data({"base": base.name, "terms": [{"equation": "d(N2)/dt", "kind": "lag", "coefficient": -1.0}]})
    with pytest.raises(ConfigError, match=r"term 1: a state equation's lag needs one of the model's states"):
        model_from_data({"base": base.name, "terms": [{"equation": "d(N3)/dt", "kind": "lag", "coefficient": 0.1}]})


def test_a_lag_of_a_sensor_the_base_reads_without_one_is_a_state_of_the_model_file():
    """A lag term on Ps3 (no lag in the base) gives the model a state Ps3_sensed that
    follows the true Ps3 with the time constant; the reading is that state plus the
    sensor's bias; Jacobians: the state's row is the base's Ps3 row over tau, the reading's
    row picks the state; the rest of the model is the base's."""
    from kfbank.models import model_from_data

    base = Turbofan()
    tau = 0.2
    m = model_from_data({"base": base.name, "terms": [{"equation": "Ps3", "kind": "lag", "coefficient": tau}]})
    assert [c.name for c in m.states] == [c.name for c in base.states] + ["Ps3_sensed"]
    assert m.process_noise(0.015).shape == (6, 6) and m.process_noise(0.015)[5].sum() == 0.0
    x0 = m.equilibrium(1.6)
    np.testing.assert_allclose(x0[:5], base.equilibrium(1.6))
    p = np.zeros((3, 19))
    p[:, 11 + 4] = 2.0  # a Ps3 sensor bias of 2 psia
    np.testing.assert_allclose(x0[5], base.true_outputs(x0[None, :5], np.array([[1.6]]), p[:1] * 0)[0, 4])
    rng = np.random.default_rng(1)
    x = np.tile(x0, (3, 1)) + rng.normal(0, [30, 60, 5, 5, 5, 3], (3, 6))
    u = np.full((3, 1), 1.6) + rng.normal(0, 0.05, (3, 1))
    f, fb = m.f(x, u, p), base.f(x[:, :5], u, p)
    np.testing.assert_array_equal(f[:, :5], fb)
    np.testing.assert_allclose(f[:, 5], (base.true_outputs(x[:, :5], u, p)[:, 4] - x[:, 5]) / tau, rtol=1e-12)
    y, yb = m.h(x, u, p), base.h(x[:, :5], u, p)
    np.testing.assert_array_equal(np.delete(y, 4, 1), np.delete(yb, 4, 1))
    np.testing.assert_allclose(y[:, 4], x[:, 5] + 2.0, rtol=1e-12)
    Fx, Fu, Hx, Hu = m.jacobians(x, u, p)
    bFx, bFu, bHx, bHu = base.jacobians(x[:, :5], u, p)
    np.testing.assert_array_equal(Fx[:, :5, :5], bFx)
    np.testing.assert_allclose(Fx[:, 5, :5], bHx[:, 4] / tau)
    np.testing.assert_allclose(Fx[:, 5, 5], -1.0 / tau)
    np.testing.assert_allclose(Fu[:, 5], bHu[:, 4] / tau)
    assert np.all(Hx[:, 4] == np.eye(6)[5]) and np.all(Hu[:, 4] == 0.0)
    # the filter of the augmented model runs (its gain schedule solves with the new state)
    from kfbank.bank import Bank
    from kfbank.models import Hypothesis
    bank = Bank(m, (Hypothesis("nominal", "nominal"),), 0.015)
    st = bank.init(np.array([1.6]), base.h(x0[None, :5], np.array([[1.6]]), p[:1] * 0)[0])
    st, out = bank.step(st, np.array([1.6]), base.h(x0[None, :5], np.array([[1.6]]), p[:1] * 0)[0])
    assert np.all(np.isfinite(out.ll)) and abs(out.nis[0]) < 1.0


def test_model_json_holds_the_found_terms_a_model_file_can_hold():
    """msd's model.json: the analysed model's terms, then each found term the loader
    accepts; a lag of Ps3 (no lag in the base) with a time constant <= 0 (the reading
    leads the model) is left out with the loader's reason, and so is a second lag that
    would take T5's time constant to 0; the rest is kept, and the result loads."""
    from kfbank.models import model_from_data
    from services.msd import model_terms

    base = Turbofan().name
    kept = [{"equation": "T5", "kind": "lag", "term": "lag(T5)", "coefficient": -0.5}]
    effects = [{"equation": "Ps3", "kind": "lag", "term": "lag(Ps3)", "coefficient": -0.01, "unit": "s"},
               {"equation": "T3", "kind": "scale", "term": "scale(T3)", "coefficient": 0.01, "unit": "1"},
               {"equation": "T5", "kind": "lag", "term": "lag(T5)", "coefficient": -0.2, "unit": "s"},
               {"equation": "P25", "kind": "lag", "term": "lag(P25)", "coefficient": 0.1, "unit": "s"},
               {"equation": "d(N2)/dt", "kind": "step", "term": "step(t-47.31)", "coefficient": -150.0,
                "unit": "rpm/s", "t_change": 47.31},
               {"equation": "N2", "kind": "scale", "term": "step(t-90.10)*scale(N2)", "coefficient": -0.004,
                "unit": "1", "t_change": 90.1}]
    terms, refused = model_terms(base, kept, effects)
    assert [t["term"] for t in terms] == ["lag(T5)", "scale(T3)", "lag(P25)", "step(t-47.31)",
                                          "step(t-90.10)*scale(N2)"]
    assert [(r["term"], r["equation"]) for r in refused] == [("lag(Ps3)", "Ps3"), ("lag(T5)", "T5")]
    assert "must be positive" in refused[0]["reason"] and "must be positive" in refused[1]["reason"]
    m = model_from_data({"base": base, "terms": terms})
    # the changes (the step; the scale from 90.1 s on) are not the model's structure
    assert [t["term"] for t in m.terms] == ["lag(T5)", "scale(T3)", "lag(P25)"]
    assert m.sensor_taus["T5"] == pytest.approx(0.2) and m.sensor_taus["P25"] == pytest.approx(0.1)
    assert [c.name for c in m.states][-1] == "P25_sensed"
    assert np.ndim(m.operating_point(m.equilibrium(1.2))) == 0  # one state in, one operating point out


def test_the_augmented_model_closes_the_loop_as_a_model(tmp_path):
    """msd on a recording with a hidden polynomial term writes model.json; replayed with
    it as the model (--model), the nominal filter explains the data: where the base model
    ends unexplained the augmented one declares nothing, and the normalized innovations
    of the model in force fall to the noise (NIS 31.7 -> 8.0 for 8 channels)."""
    import json

    from kfbank._samples import encode_samples
    from services.msd import run_msd
    from services.recording import McapRecorder
    from services.replay import replay

    term = Term("d(N2)/dt", "poly", -40.0, 0.0, powers={"N2": 2}, center={"N2": 12000.0}, scale={"N2": 1000.0})
    sc = dataclasses.replace(get_scenario("hidden-power-extraction"), terms=(term,), changes=(), duration=150.0)
    run = run_scenario(sc, seed=5)
    rec = tmp_path / "poly.mcap"
    with McapRecorder(rec) as w:
        for seq, t, payload in encode_samples(run, "c1"):
            w.write_raw("/samples", payload, log_time_ns=int(t * 1e9), publish_time_ns=int(t * 1e9))
    rep = run_msd(rec, tmp_path / "gap")
    assert [(e["equation"], e["term"]) for e in rep["effects"]] == [("d(N2)/dt", "N2^2")]
    model_file = tmp_path / "gap" / "model.json"
    assert json.loads(model_file.read_text())["terms"][0]["monomials"]

    nis = {}
    for name, mf in (("base", None), ("augmented", model_file)):
        acc = []
        out = replay(rec, model=mf, progress=False, bank_sink=lambda s, r: acc.append(r.record["nis"][0])
                     if r.record["nis"] is not None else None)
        nis[name] = (out, float(np.mean(acc[len(acc) // 3:])))
    base_rep, base_nis = nis["base"]
    aug_rep, aug_nis = nis["augmented"]
    assert aug_rep["model"]["name"].endswith("+1terms")
    assert aug_rep["detections"] == [], aug_rep["detections"]
    assert base_nis > 2.0 * 8 and aug_nis < 1.3 * 8, (base_nis, aug_nis)  # 8 channels: NIS ~ 8 when it fits
    # the base model: where the missing term grows, a look-alike health change, then (the
    # data fitting it no better) unexplained
    assert base_rep["detections"] and base_rep["detections"][-1]["to"] == "unexplained", base_rep["detections"]


def test_the_own_state_prior_counts_state_equations_whose_polynomial_uses_another_state_only():
    """A polynomial in d(N1)/dt in N2 (and Wf) but not N1 carries the own-state prior once;
    one in N1, one in an input alone and an output's polynomial carry none."""
    from collections import namedtuple

    from kfbank.msd._gap import OWN_STATE_PRIOR, _poly_prior

    C = namedtuple("C", "kind equation poly")
    states = ("N1", "N2", "T25_sensed")
    cross = [C("poly", "d(N1)/dt", (("N2", 1), ("Wf", 1))), C("poly", "d(N1)/dt", (("N2", 1),)),
             C("poly", "d(N1)/dt", (("Wf", 1),))]
    assert _poly_prior(cross, states) == pytest.approx(OWN_STATE_PRIOR) and OWN_STATE_PRIOR == pytest.approx(5.99, abs=0.01)
    assert _poly_prior(cross + [C("poly", "d(N1)/dt", (("N1", 1),))], states) == 0.0
    assert _poly_prior([C("poly", "d(N2)/dt", (("Wf", 2),)), C("poly", "T5", (("N1", 1),)),
                        C("step", "d(N2)/dt", ())], states) == 0.0
    assert _poly_prior(cross + [C("poly", "d(N2)/dt", (("N1", 2),))], states) == pytest.approx(2 * OWN_STATE_PRIOR)


def test_the_fit_segment_reaches_past_a_disagreement_that_starts_late():
    """``_fit_end``: a channel whose disagreement starts in the validation segment and lasts
    to the end moves the fit's end halfway from there to the end, where that gives the fit
    and the validation at least one 5 s window each; a channel that disagreed in the fit
    segment already, a late window that ends before the end, one that starts in the last
    10 s, or none, does not."""
    from kfbank.msd._gap import _fit_end

    t = np.arange(20000) * 0.01  # 200 s: t[-1] = 199.99
    k70 = 14000

    def ch(*wins):
        return {"windows": [{"t_start": a, "t_end": b, "rms_ratio": 2.0} for a, b in wins]}

    assert _fit_end(t, {"channels": {}}, k70) == (k70, None)
    assert _fit_end(t, {"channels": {"T3": ch((30, 35), (120, 125), (185, 199.99))}}, k70) == (k70, None)  # a lag
    assert _fit_end(t, {"channels": {"P25": ch((160, 165))}}, k70) == (k70, None)  # over before the end
    k, late = _fit_end(t, {"channels": {"T3": ch((30, 35)), "N1": ch((160, 199.99)), "T5": ch((165, 180)),
                                        "N2": ch((175, 185), (190, 199.99))}}, k70)
    assert late == 160.0 and t[k] == pytest.approx(180.0)
    k, late = _fit_end(t, {"channels": {"N1": ch((185, 199.99))}}, k70)
    assert late == 185.0 and t[k] == pytest.approx(192.5)  # in the last 10 %: fitted to halfway
    k, late = _fit_end(t, {"channels": {"N1": ch((190.01, 199.99))}}, k70)
    assert late == 190.01 and k == k70  # in the last 10 s: reported, not fitted


def test_a_change_found_near_the_fit_segments_end_moves_it_to_halfway_from_there():
    """``_near_fit_end``: a found change less than 20 s before the fit segment's end (its
    shape rests on what the fit saw of it) moves the fit on to halfway between the change
    and the end of the recording, the one with the least fit after it deciding, where that
    is further and leaves 10 s to fit and to validate; a change earlier, after the fit
    segment, too close to the end, an untimed term or no term, does not."""
    from kfbank.msd._gap import Effect, GapReport, _near_fit_end

    def rep(*times, t_start=140.0):
        effects = tuple(Effect("d(N1)/dt", "step" if tc is not None else "lag", "x", "x", 1.0, "u", (0.5, 1.5),
                               50.0, tc) for tc in times)
        return GapReport(effects=effects, gap={}, validation={"t_start": t_start, "t_end": 200.0})

    e, until = _near_fit_end(rep(131.8), 200.0)
    assert e.t_change == 131.8 and until == pytest.approx(165.9)
    e, until = _near_fit_end(rep(60.0, 121.0, 135.0), 200.0)
    assert e.t_change == 135.0 and until == pytest.approx(167.5)  # the least fit after it decides
    assert _near_fit_end(rep(119.9), 200.0) is None  # 20.1 s of it fitted
    assert _near_fit_end(rep(150.0), 200.0) is None  # after the fit segment (``_fit_end``'s)
    assert _near_fit_end(rep(None), 200.0) is None and _near_fit_end(rep(), 200.0) is None
    assert _near_fit_end(rep(182.0, t_start=185.0), 200.0) is None  # 9 s to fit and to validate
    assert _near_fit_end(rep(131.8, t_start=None), 200.0) is None  # no validation segment


def test_report_md_says_where_the_found_terms_widen_the_gap_and_why_the_fit_moved():
    """report.md warns in bold where the found terms widen the validation gap, and says
    when the fit segment was moved on for a change found near its end, naming that change,
    what the first analysis found and the channels it widened."""
    from services.msd import report_md

    val = {"t_start": 165.915, "t_end": 199.98, "whiteness_p": 0.6, "late_disagreement": None,
           "late_fitted": False, "widened": []}
    rep = {"effects": [], "not_in_model": [], "hypotheses_added": [], "disagreement": {"channels": {}},
           "gap": {"N1": {"before": 3.6, "after": 14.6, "output_error_before": 10.4, "output_error_after": 66.1}},
           "selection": {"criterion": "f", "alpha": 1e-6, "entry_f": 23.9}, "candidates": 999, "validation": val}
    assert "widen" not in report_md(rep, "r.mcap")
    md = report_md({**rep, "validation": {**val, "widened": ["N1", "Fn"]}}, "r.mcap")
    assert "**The terms found widen the gap on the validation segment** (N1, Fn: innovation rms more than 1.1" in md
    moved = {"term": "ramp(t-131.83)", "equation": "d(N1)/dt", "t_change": 131.831, "fit_s": 8.164,
             "first_found": ["d(N1)/dt: ramp(t-131.83)"], "widened": ["N1", "T5"]}
    md = report_md({**rep, "validation": {**val, "refit_for": moved}}, "r.mcap")
    assert ("a first analysis found `ramp(t-131.83)` in `d(N1)/dt` at 131.83 s, 8.2 s before the end of its fit "
            "segment, and its terms (`d(N1)/dt: ramp(t-131.83)`) widened the gap on the validation segment (N1, T5)"
            in md), md
    assert "**The terms found widen" not in md


def _state_dependent_terms(model, t, y):
    """Found terms of every kind whose rate depends on the state (``_Known.state_terms``) and
    a lagged input, as msd's candidates enter them: N2*Wf, N1^3 and N2^2 in the spool
    equations, a B-spline of N2, a T5 sensor lag, an N1 spool lag, the burned fuel lagged."""
    from kfbank.msd import _gap
    from kfbank.msd._sensitivity import SIGNAL

    N, m = y.shape

    def vec(i, v):
        out = np.zeros(5)
        out[i] = v
        return out

    norm = {"N1": (4000.0, 1000.0, "rpm"), "N2": (12500.0, 800.0, "rpm"), "Wf": (1.2, 0.5, "lbm/s")}
    rate = np.sin(0.3 * t)  # a stand-in for the filter run's d(Wf)/dt
    C = _gap._Cand
    return [
        (C("d(N2)/dt", "poly", SIGNAL, vec(1, 1.0), np.zeros(m), poly=(("N2", 1), ("Wf", 1)), norm=norm), 30.0),
        (C("d(N1)/dt", "poly", SIGNAL, vec(0, 1.0), np.zeros(m), poly=(("N1", 3),), norm=norm), -20.0),
        (C("d(N2)/dt", "poly", SIGNAL, vec(1, 1.0), np.zeros(m), poly=(("N2", 2),), norm=norm), 15.0),
        (C("d(N1)/dt", "spline", SIGNAL, vec(0, 1.0), np.zeros(m), spline=("N2", (12000.0, 12300.0, 12600.0, 12900.0,
                                                                                 13200.0))), 25.0),
        (C("T5", "lag", SIGNAL, vec(4, -1.0), np.zeros(m), tau_model=0.7), 0.3),
        (C("d(N1)/dt", "spool_lag", SIGNAL, vec(0, 1.0), np.zeros(m)), -0.1),
        (C("Wf", "input_lag", SIGNAL, np.zeros(5), np.zeros(m),
           values={"rate": rate, "input": 0, "dy": np.zeros((N, m))}), 0.05),
    ]


def test_the_compiled_filter_loop_equals_the_step_by_step_one():
    """msd's nominal filter over a recording (``_run_filter``) in ``_fastfilter``'s
    compiled loop: the bits of the loop over ``Bank.step``, without found terms, with
    steps and ramps in the spool equations and an output offset, and with terms whose
    rate depends on the state within each RK4 stage (polynomials, a sensor's and a spool's
    lag) and a lagged input, over dropouts; the same for the open-loop simulation
    (``_simulate``). A spline's basis function is computed otherwise (Cox-de Boor, not
    scipy's), so with one the two agree within rounding."""
    from kfbank.msd import _gap

    r = _sim([], seed=5, duration=40.0)
    t, u, y = r.t, r.u[0], r.y[0].copy()
    y[np.random.default_rng(5).random(y.shape) < 0.02] = np.nan  # channel dropouts
    model = Turbofan()
    kn = _gap._Known(model, [], t, 0.015, y)
    kn.g_time[800:, 1] = 60.0  # a step in d(N2)/dt from sample 800
    kn.g_time[1500:, 0] = 0.05 * np.arange(len(t) - 1500)  # a ramp in d(N1)/dt
    kn.dy[1200:, 7] = 40.0  # an Fn offset
    kn.active = kn.g_time.any(axis=1)
    terms = _state_dependent_terms(model, t, y)
    state = _gap._Known(model, [tc for tc in terms if tc[0].kind != "spline"], t, 0.015, y)
    spline = _gap._Known(model, terms, t, 0.015, y)
    assert {k for _, k, _ in spline.state_terms} == {"poly", "spline", "lag", "rate"} and spline.input_shift
    assert _gap._compiled_ok(model, u, 0.015)
    for known in (None, kn, state, spline):
        exact = known is not spline
        fast = _gap._run_filter(model, t, u, y, 0.015, known, compiled=True)
        slow = _gap._run_filter(model, t, u, y, 0.015, known, compiled=False)
        for i, name in enumerate(("bank", "bidx", "A", "G", "H", "K", "W", "w", "xs", "valid")):
            if name == "bank":
                continue
            if exact or fast[i].dtype != float:
                np.testing.assert_array_equal(fast[i], slow[i], err_msg=name)
            else:
                np.testing.assert_allclose(fast[i], slow[i], rtol=1e-9, atol=1e-9 * np.abs(slow[i]).max(),
                                           err_msg=name)
        assert 0.8 * len(t) < fast[9].sum() < 0.9 * len(t)  # samples with a dropout are left out (0.98^8 = 85 %)
        # the open-loop simulation too
        a = _gap._simulate(model, t, u, y, 0.015, known, compiled=True)
        b = _gap._simulate(model, t, u, y, 0.015, known, compiled=False)
        if exact:
            np.testing.assert_array_equal(a, b)
        else:
            scale = np.abs(b).max(axis=0)  # per channel
            np.testing.assert_allclose(a / scale, b / scale, rtol=0, atol=1e-9)
    # the terms do move the filter: its innovations differ from the plain filter's
    plain = _gap._run_filter(model, t, u, y, 0.015, None)[7]
    moved = _gap._run_filter(model, t, u, y, 0.015, state)[7]
    assert np.abs(moved - plain).max() > 0.1


def test_the_compiled_loops_run_a_model_file_as_the_model_runs_it():
    """A model file on the turbofan (``AugmentedModel``) that adds no state runs in
    ``_fastfilter``'s compiled loops too (``kfbank msd --model``): a polynomial in a spool
    equation (N2*Wf) and in an output (Wf^2 in Fn, a cubic of N1 in d(N1)/dt), a spline of
    N2, a lagged sensor's longer time constant (T25), a spool's (N1), a scale error of T3;
    with no found terms and with found steps, offsets and state-dependent terms on it: the
    bits of the step-by-step filter and simulation (with the spline within rounding). A
    lag of a sensor the base reads without one adds a state: that file runs step by step."""
    from kfbank.models import model_from_data
    from kfbank.msd import _fastfilter, _gap

    r = _sim([], seed=7, duration=30.0)
    t, u, y = r.t, r.u[0], r.y[0].copy()
    y[np.random.default_rng(7).random(y.shape) < 0.02] = np.nan
    base = Turbofan()
    poly = [{"equation": "d(N2)/dt", "kind": "poly", "coefficient": 1.0,
             "monomials": [{"powers": {"N2": 1, "Wf": 1}, "coefficient": 2e-3},
                           {"powers": {"N2": 1}, "coefficient": -1e-3}]},
            {"equation": "d(N1)/dt", "kind": "poly", "coefficient": 1.0,
             "monomials": [{"powers": {"N1": 3}, "coefficient": -1e-9}]},
            {"equation": "Fn", "kind": "poly", "coefficient": 1.0,
             "monomials": [{"powers": {"Wf": 2}, "coefficient": 30.0}]},
            {"equation": "T25", "kind": "lag", "coefficient": 0.3},
            {"equation": "d(N1)/dt", "kind": "lag", "coefficient": 0.1},
            {"equation": "T3", "kind": "scale", "coefficient": 0.01}]
    spline = {"equation": "d(N1)/dt", "kind": "spline", "coefficient": 20.0, "variable": "N2",
              "knots": [12000.0, 12300.0, 12600.0, 12900.0, 13200.0]}
    files = {"exact": model_from_data({"base": base.name, "terms": poly}),
             "spline": model_from_data({"base": base.name, "terms": poly + [spline]})}
    for name, model in files.items():
        assert _gap._compiled_ok(model, u, 0.015), name
        state = _gap._Known(model, [tc for tc in _state_dependent_terms(model, t, y) if tc[0].kind != "spline"],
                            t, 0.015, y)
        state.g_time[800:, 1] += 60.0  # a step in d(N2)/dt from sample 800
        state.dy[1200:, 7] += 40.0  # an Fn offset
        state.active = state.g_time.any(axis=1) | True
        for known in (None, state):
            fast = _gap._run_filter(model, t, u, y, 0.015, known, compiled=True)
            slow = _gap._run_filter(model, t, u, y, 0.015, known, compiled=False)
            a = _gap._simulate(model, t, u, y, 0.015, known, compiled=True)
            b = _gap._simulate(model, t, u, y, 0.015, known, compiled=False)
            for what, f, s in [*zip(("bidx", "w", "xs", "valid"), (fast[1], *fast[7:]), (slow[1], *slow[7:])),
                               ("simulation", a, b)]:
                if name == "exact" or f.dtype != float:
                    np.testing.assert_array_equal(f, s, err_msg=f"{name} {what}")
                else:
                    scale = np.nanmax(np.abs(s), axis=0)  # per column
                    np.testing.assert_allclose(f / scale, s / scale, rtol=0, atol=1e-9, err_msg=f"{name} {what}")
    # the file's terms do move the filter and the simulation
    plain = _gap._simulate(base, t, u, y, 0.015)
    moved = _gap._simulate(files["exact"], t, u, y, 0.015)
    assert np.all(np.abs(moved - plain).max(axis=0)[[0, 1, 2, 3, 7]] > 0.1)
    lagged = model_from_data({"base": base.name, "terms": [{"equation": "Ps3", "kind": "lag", "coefficient": 0.1}]})
    assert _fastfilter.loop_model(lagged, 0.015) is None and not _gap._compiled_ok(lagged, u, 0.015)


def test_the_kept_nominal_filter_gives_the_bits_of_a_new_one():
    """msd's many filter runs of one analysis share the model's nominal filter (its bank,
    gain table and band matrices, ``_nominal_filter``): a run on the kept one gives the
    bits of a run on a new one, compiled or step by step, for the same model object; a
    new model object gets its own, and only the latest ``FILTER_CACHE`` are kept."""
    from kfbank.msd import _gap

    r = _sim([], seed=6, duration=30.0)
    t, u, y = r.t, r.u[0], r.y[0]
    model = Turbofan()
    _gap._FILTERS.clear()
    first = _gap._run_filter(model, t, u, y, 0.015)
    kept = _gap._nominal_filter(model, 0.015)
    assert first[0] is kept.bank and _gap._nominal_filter(model, 0.015) is kept
    for compiled in (True, False):
        again = _gap._run_filter(model, t, u, y, 0.015, compiled=compiled)
        assert again[0] is kept.bank
        _gap._FILTERS.clear()
        fresh = _gap._run_filter(model, t, u, y, 0.015, compiled=compiled)
        assert fresh[0] is not kept.bank
        for a, b in zip(again[1:], fresh[1:]):
            np.testing.assert_array_equal(a, b)
        kept = _gap._nominal_filter(model, 0.015)
    other = Turbofan()
    assert _gap._nominal_filter(other, 0.015) is not kept and _gap._nominal_filter(model, 0.02) is not kept
    for _ in range(_gap.FILTER_CACHE):
        _gap._nominal_filter(Turbofan(), 0.015)
    assert len(_gap._FILTERS) == _gap.FILTER_CACHE and _gap._nominal_filter(model, 0.015) is not kept


def test_the_compiled_spline_basis_is_the_model_files():
    """``_fastfilter``'s cubic B-spline basis function (Cox-de Boor) equals ``bspline3``'s
    (scipy's basis element, the one the model file evaluates) within rounding, inside the
    knots, at them and outside them."""
    from kfbank.models._augmented import bspline3
    from kfbank.msd._fastfilter import _bspline_basis

    kn = np.array([12000.0, 12300.0, 12650.0, 12900.0, 13400.0])
    v = np.concatenate([np.linspace(11800.0, 13600.0, 2001), kn])
    got = np.array([_bspline_basis(x, kn) for x in v])
    want = bspline3(kn)[0](v)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)
    assert got.max() > 0.5 and got[v < kn[0]].max() == 0.0 and got[v > kn[-1]].max() == 0.0


def test_a_change_time_is_refined_within_the_fit_segment_only():
    """``_refine_tau`` keeps a change time at most ``_tau_max`` (TAU_MARGIN_S before the fit
    segment's last sample): past it a step has no signature in the fit, and the fit was
    singular (a step at 187.3 s of 200 s with the fit ending at 193.6 s). Inside the bound
    it finds the minimum."""
    from kfbank.msd._gap import STEP, TAU_MARGIN_S, _Cand, _refine_tau, _tau_max

    t = np.arange(2000) * 0.1
    fit = t < 150.0
    t_max = _tau_max(t, fit)
    assert t_max == pytest.approx(149.9 - TAU_MARGIN_S)
    assert _tau_max(t, np.zeros_like(fit)) == np.inf

    def cand(tau):
        return _Cand("d(N2)/dt", "step", STEP, np.zeros(5), np.zeros(8), tau=tau)

    c = cand(145.0)
    seen = []

    def rss():  # least at 152 s, beyond the fit segment
        seen.append(c.tau)
        return (c.tau - 152.0) ** 2

    _refine_tau(c, rss, 10.0, t_max=t_max)
    assert max(seen) <= t_max and c.tau == pytest.approx(t_max, abs=1e-2)
    c = cand(130.0)
    _refine_tau(c, lambda: (c.tau - 133.3) ** 2, 10.0, t_max=t_max)
    assert c.tau == pytest.approx(133.3, abs=1e-2)
    c = cand(160.0)  # a knot past the bound: held at it
    _refine_tau(c, lambda: 0.0, 10.0, t_max=t_max)
    assert c.tau == pytest.approx(t_max)


def test_a_change_time_refined_beside_times_with_no_fit_warns_of_nothing():
    """``_refine_tau`` where the fit is singular before a time, the least at that time (as
    a change time beside another found term's can be, in the analysis run without any
    health term of an N1 step beside an HPC efficiency step: scratch, session 41): the
    bounded search's parabolic step through two such times was NaN, and numpy's invalid-value
    warning printed on the terminal (here, with warnings as errors, it raised). The least is
    found, at the edge of the times with a fit."""
    import warnings

    from kfbank.msd._gap import STEP, _Cand, _refine_tau

    edge = 120.325
    c = _Cand("d(N2)/dt", "step", STEP, np.zeros(5), np.zeros(8), tau=118.0)

    def rss():
        if c.tau < edge:
            raise np.linalg.LinAlgError("singular")
        return 5000.0 + (c.tau - edge) ** 2

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _refine_tau(c, rss, 10.0, step_s=0.03)
    assert edge <= c.tau < edge + 1e-3


def test_a_change_time_on_a_rough_profile_is_its_least_with_the_profile_interval():
    """``_refine_tau`` on a rough sum of squares (local minima every 0.25 s, as a change
    inside a spool transient gives): the scan of the window and the local search find the
    least one (from three of these four knots a bounded search over the whole window
    stops in a local minimum, 0.25 s off), and ``tau_profile`` holds the times whose sum
    of squares is within 3.84 s2 of it (s2 = least / dof), computed here on a dense grid."""
    from kfbank.msd._gap import STEP, _Cand, _refine_tau, _tau_interval

    def rough(tau):
        return 5000.0 + 10.0 * (tau - 120.3) ** 2 + 4.0 * np.cos(2 * np.pi * (tau - 120.35) / 0.25)

    dense = np.arange(118.0, 123.0, 1e-4)
    least = dense[np.argmin(rough(dense))]  # 120.2256
    d = rough(dense) - rough(least)
    under = dense[d <= 3.84 * rough(least) / 5000]
    for knot in (115.0, 118.0, 122.0, 125.0):
        c = _Cand("d(N1)/dt", "step", STEP, np.zeros(5), np.zeros(8), tau=knot)
        _refine_tau(c, lambda: rough(c.tau), 10.0, dof=5000, step_s=0.03)
        assert c.tau == pytest.approx(least, abs=2e-3), knot
        lo, hi = c.tau_profile
        assert under.min() - 0.03 <= lo <= under.min() and under.max() <= hi <= under.max() + 0.03, (lo, hi)
        assert _tau_interval(c) == (round(lo, 3), round(hi, 3))  # no normal interval yet: the profile's
        c.tau_se = 0.01  # with one from the final fit: the hull of the two
        assert _tau_interval(c) == (round(lo, 3), round(hi, 3))
        c.tau_se = 1.0
        assert _tau_interval(c) == (round(c.tau - 1.96, 3), round(c.tau + 1.96, 3))
    # a flat sum of squares (a change time the data do not tell): the interval is the whole
    # window, walked on the coarse scan beyond a second from the least
    c = _Cand("d(N1)/dt", "step", STEP, np.zeros(5), np.zeros(8), tau=120.0)
    calls = []
    _refine_tau(c, lambda: calls.append(c.tau) or 5000.0, 10.0, dof=5000, step_s=0.03)
    assert c.tau_profile == (110.0, 130.0) and len(calls) < 250, (c.tau_profile, len(calls))
    # a wide window (grid_s = 20: the coarse scan's points 0.5 s apart, more than
    # TAU_PROFILE_BEYOND_S) and a broad bowl, under the level 2.77 s each side: the walk
    # goes on along the coarse points and each end is the first one past the bowl's edge
    c = _Cand("d(N1)/dt", "step", STEP, np.zeros(5), np.zeros(8), tau=118.0)
    _refine_tau(c, lambda: 5000.0 + 0.5 * (c.tau - 120.3) ** 2, 20.0, dof=5000, step_s=0.03)
    half = math.sqrt(3.84 * 2.0 * (5000.0 / 5000))
    lo, hi = c.tau_profile
    assert 120.3 - half - 0.5 <= lo < 120.3 - half and 120.3 + half < hi <= 120.3 + half + 0.5, (lo, hi)


def test_the_coefficients_interval_ends_where_the_filters_sum_of_squares_reaches_the_level():
    """The variance ``_beside`` hands to the coefficient's profile (``_retime``'s): an Fn
    drift of -4 lbf/s from 30.3 s, the sensors' noise twice what the filter expects (s2 near
    4, so a variance given as var or var / s2^2 instead of var / s2 would be off by that).
    Through the filter, the drift entered at its coefficient +- sqrt(3.84 s2 var / s2) raises
    the whitened innovations' sum of squares by 3.84 s2 (the curvature: the mean of the two
    rises less the rise at the coefficient, 0.21, the filter's own nonlinearity). After
    ``_retime``, the coefficient's profile interval is the projection of the region under
    the level found through the filter alone: at 21 start times across the change time's
    profile interval, the drift entered at three slopes and the sum of squares' quadratic
    in the slope solved for the level (0.15 % apart; a variance half the size in
    ``_coef_profile`` moved the ends by 8 %)."""
    from kfbank.msd import _gap
    from kfbank.sim import FUEL_VALVE, simulate

    model, dt = Turbofan(), 0.015
    k = np.arange(int(60 / dt))
    cmd = (1.5 * (1 + 0.01 * np.sign(np.sin(2 * np.pi * 0.7 * k * dt))))[:, None]
    r = simulate(model, cmd, dt, actuator=FUEL_VALVE, seed=3, terms=(Term("Fn", "ramp", -4.0, 30.3),),
                 x0=model.equilibrium(1.5))
    t, u, y = r.t, r.u[0], r.y[0].copy()
    y += np.random.default_rng(4).standard_normal(y.shape) * np.sqrt(3.0 * np.diag(model.measurement_noise()))
    bank, _, _, _, _, _, _, _, xs, fit = _gap._run_filter(model, t, u, y, dt)
    lib, sigs = _gap._candidates(model, bank, t, u, y, xs, 10.0)
    c = next(c for c in lib if c.equation == "Fn" and c.kind == "ramp")
    c.tau = 30.3

    def half_width():
        solve, dof = _gap._beside(model, [], c, lib, t, u, y, dt, fit, sigs, None)
        rss, b, v = solve(var=True)
        return rss, float(b[-1]), rss / dof, math.sqrt(3.84 * rss / dof * v)

    def through(coef):  # the sum of squares through the filter, the drift entered at coef
        return _gap._rss(_gap._run_filter(model, t, u, y, dt, _gap._Known(model, [(c, coef)], t, dt, y))[7], fit,
                         None)

    rss, b, s2, half = half_width()
    assert s2 > 3.0
    rise = [through(b + d) - rss for d in (-half, 0.0, half)]
    assert abs(rise[1]) < 0.05 * 3.84 * s2  # the filter's sum of squares near the signatures' at b
    assert 0.5 * (rise[0] + rise[2]) - rise[1] == pytest.approx(3.84 * s2, rel=0.01), rise
    _gap._retime(model, [(c, b)], lib, t, u, y, dt, fit, sigs, 5.0, None)
    assert 25.3 < c.tau_profile[0] < c.tau < c.tau_profile[1] < 35.3  # inside its window
    _, b, _, half = half_width()  # at the refined time
    quads = []
    for tau in np.linspace(*c.tau_profile, 21):
        c.tau = float(tau)
        quads.append(np.polyfit([-half, 0.0, half], [through(b + d) for d in (-half, 0.0, half)], 2))
    level = min(np.polyval(q, -q[1] / (2 * q[0])) for q in quads) * (1.0 + 3.84 / (np.count_nonzero(fit) * 8 - 1))
    ends = np.concatenate([np.roots(q - [0.0, 0.0, level]) for q in quads])
    ends = np.real(ends[np.isreal(ends)])
    lo, hi = c.coef_profile
    assert lo == pytest.approx(ends.min(), rel=0.01) and hi == pytest.approx(ends.max(), rel=0.01), (lo, hi, ends)


def test_a_ramps_slope_interval_takes_in_how_it_trades_against_the_start():
    """``_refine_tau`` with ``profile`` (the coefficient refitted at each change time):
    where slope and start trade (the best slope rising k per second of the start), the
    coefficient's profile interval is the projection of the joint 95 % region, +-
    sqrt(L (v + k^2 / a)) for a sum of squares r0 + a (tau - t0)^2 + (b - b0 - k (tau -
    t0))^2 / v (L = 3.84 s2), wider than the interval at the best time alone, +- sqrt(L v);
    ``_describe`` reports the hull of that and the normal interval."""
    from kfbank.msd._gap import RAMP, _Cand, _describe, _refine_tau

    r0, a, v, k, t0, b0, dof = 5000.0, 2.0, 4e-4, 0.05, 80.3, 1.8, 5000
    c = _Cand("d(N2)/dt", "ramp", RAMP, np.zeros(5), np.zeros(8), tau=78.0, unit="rpm/s^2")

    def profile():
        return r0 + a * (c.tau - t0) ** 2, b0 + k * (c.tau - t0), v

    _refine_tau(c, lambda: profile()[0], 10.0, dof=dof, step_s=0.03, profile=profile)
    assert c.tau == pytest.approx(t0, abs=2e-3)
    level = 3.84 * r0 / dof  # the level above the least
    joint, alone = math.sqrt(level * (v + k * k / a)), math.sqrt(level * v)
    lo, hi = c.coef_profile
    assert joint > 1.5 * alone  # the trade matters here
    assert lo == pytest.approx(-joint, rel=0.01) and hi == pytest.approx(joint, rel=0.01), (lo, hi, joint)
    e = _describe(c, b0, math.sqrt(v), 100.0)  # the normal interval narrower: the profile's
    assert e.ci95 == pytest.approx((b0 + lo, b0 + hi))
    e = _describe(c, b0, 0.1, 100.0)  # wider: the normal one
    assert e.ci95 == pytest.approx((b0 - 0.196, b0 + 0.196))
    # no trade (k = 0): the interval at the best time
    k = 0.0
    _refine_tau(c, lambda: profile()[0], 10.0, dof=dof, step_s=0.03, profile=profile)
    assert c.coef_profile == pytest.approx((-alone, alone), rel=1e-6)


def test_samples_with_a_gap_are_put_on_the_grid_the_filter_steps_on():
    """``on_grid``: each sample at its nearest grid time (jitter under half an interval),
    the grid times of a gap filled with no outputs and the inputs interpolated linearly, a
    second sample on one grid time left out and counted; times that go back raise, naming
    the sample. ``analyze`` refuses samples that are not every dt, pointing to on_grid."""
    from kfbank import KfbankError
    from kfbank.msd import on_grid

    dt = 0.02
    k = np.array([0, 1, 2, 3, 7, 8, 8, 9])  # a gap of 3 samples after the 4th; one sample twice
    jitter = np.array([0.0, 0.003, -0.004, 0.0, 0.001, 0.0, 0.002, -0.002])
    t = 10.0 + k * dt + jitter
    u = np.column_stack([1.0 + 0.5 * k, np.arange(8.0)])
    y = np.column_stack([100.0 + k, -k.astype(float)])
    tg, ug, yg, filled = on_grid(t, u, y, dt)
    np.testing.assert_allclose(tg, 10.0 + dt * np.arange(10))
    assert filled == {"missing": 3, "gaps": [(10.0 + 4 * dt, 10.0 + 6 * dt)], "duplicates": 1}
    assert np.all(np.isnan(yg[4:7])) and np.isfinite(yg[[0, 1, 2, 3, 7, 8, 9]]).all()
    np.testing.assert_array_equal(yg[[0, 1, 2, 3, 7, 8, 9], 0], [100, 101, 102, 103, 107, 108, 109])
    np.testing.assert_array_equal(ug[[0, 1, 2, 3, 7, 8, 9], 1], [0, 1, 2, 3, 4, 5, 7])  # the first at 8 kept
    # the gap's inputs on the line between the samples either side (at their own times)
    np.testing.assert_allclose(ug[4:7, 0], np.interp(tg[4:7], t[[3, 4]], u[[3, 4], 0]))
    again = on_grid(tg, ug, yg, dt)  # on the grid already: as it is
    assert again[3] == {"missing": 0, "gaps": [], "duplicates": 0}
    for a, b in zip(again[:3], (tg, ug, yg)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(KfbankError, match=r"sample 3 at 10\.01 s comes after one at 10\.04 s"):
        on_grid(np.array([10.0, 10.02, 10.04, 10.01]), u[:4], y[:4], dt)
    with pytest.raises(KfbankError, match="the 3 samples span 7 sample times of 0.02 s"):
        on_grid(np.array([10.0, 10.02, 10.12]), u[:3], y[:3], dt)
    with pytest.raises(KfbankError, match="not every dt = 0.02 s.*on_grid"):
        analyze(Turbofan(), t, np.ones((8, 1)), np.ones((8, 8)), dt=dt)
