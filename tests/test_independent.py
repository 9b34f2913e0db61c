"""Recordings made by an independent implementation of ENGINE.md (tests/independent_engine:
its own throttle, fuel valve, integrator, noise and MCAP writer; no kfbank code): replay
raises no false alarm on nominal running and declares each change, of sizes and at times
off the catalogue, once, with the right hypothesis (a bias of another size counts as that
sensor and sign); `kfbank msd` names an effect hidden in its recordings, also when a
sensor's noise wanders, and nothing where there is nothing."""
import numpy as np
import pytest

from independent_engine import OUT, stand_run, write_mcap

DT = 0.015


def _replay(tmp_path, us, ys, name):
    from services.replay import replay

    path = tmp_path / f"{name}.mcap"
    write_mcap(path, us, ys, DT)
    return replay(path, progress=False)


def test_no_false_alarm_on_independent_nominal_running(tmp_path):
    us, ys = stand_run(240.0, DT, seed=101)
    rep = _replay(tmp_path, us, ys, "nominal")
    assert rep["metrics"]["processed"] == len(us)
    assert rep["detections"] == []


# ENGINE.md's test cycle, written out here (the stand shares no code with kfbank): idle
# (0.32 lbm/s), a slam to take-off (2.866 lbm/s) at 30 s, the take-off hold, a chop to idle
# at 120 s, then steps between power levels; a slam or chop moves the command in 0.05 s,
# the stand's fuel valve follows at its rate limit
CYCLE = [(0, 0.32), (30, 0.32), (30.05, 2.866), (120, 2.866), (120.05, 0.32), (150, 0.32), (152, 1.258),
         (210, 1.258), (212, 1.705), (270, 1.705), (272, 2.092), (330, 2.092), (332, 2.561), (390, 2.561),
         (392, 2.2), (450, 2.2), (452, 1.522), (510, 1.522), (512, 0.857), (570, 0.857), (572, 0.505),
         (620, 0.505), (622, 0.32), (660, 0.32)]


def test_no_false_alarm_over_the_test_cycle_with_slams_and_take_off(tmp_path):
    """The whole 11 min cycle, idle to take-off and back (the other stand runs dwell levels
    below 60 % of take-off fuel flow): no event."""
    us, ys = stand_run(660.0, DT, seed=31, profile=CYCLE)
    rep = _replay(tmp_path, us, ys, "cycle")
    assert rep["metrics"]["processed"] == len(us)
    assert rep["detections"] == []


@pytest.mark.parametrize("change, target, sign, seed", [
    (("health", "hpc_eta", -1.5, 31.0), "hpc_eta", -1, 701),  # during the slam to take-off
    (("sensor", "Ps3", 3.72, 120.3), "Ps3", +1, 702),  # +6 sigma during the chop to idle
    (("flowmeter", "Wf", 0.03, 30.2), "Wf", +1, 703),  # 1 % of take-off fuel flow, at the slam's start
])
def test_a_change_during_a_slam_or_chop_is_declared_once_right(tmp_path, change, target, sign, seed):
    us, ys = stand_run(200.0, DT, seed=seed, change=change, profile=[p for p in CYCLE if p[0] <= 200])
    rep = _replay(tmp_path, us, ys, "slam")
    by = {h.name: h for h in _bank_hypotheses()}
    assert len(rep["detections"]) == 1, rep["detections"]
    d = rep["detections"][0]
    h = by[d["to"]]
    assert (h.target, np.sign(h.size)) == (target, sign), d
    assert 0.0 <= d["t_detect"] - change[3] < 1.0, d


def _bank_hypotheses():
    from kfbank import Turbofan

    return Turbofan().default_hypotheses()


@pytest.mark.parametrize("change, kind, target, sign, seed", [
    (("sensor", "T3", 12.0, 37.31), "sensor_bias", "T3", +1, 202),  # +4 sigma (the bank holds 5)
    (("sensor", "N2", -22.0, 41.77), "sensor_bias", "N2", -1, 202),  # -3 sigma
    (("sensor", "T5", 6.2, 38.64), "sensor_bias", "T5", +1, 202),  # +2 sigma: the bank's +5 sigma sized
    (("sensor", "Fn", -110.0, 40.05), "sensor_bias", "Fn", -1, 202),  # -2 sigma
    (("sensor", "T3", 36.0, 37.31), "sensor_bias", "T3", +1, 202),  # +12 sigma, on a lagged sensor
    (("sensor", "N1", -26.0, 40.2), "sensor_bias", "N1", -1, 202),  # -10 sigma
    (("flowmeter", "Wf", 0.021, 39.23), "input_bias", "Wf", +1, 202),  # 0.73 % of take-off fuel flow (the bank: 2 %)
    (("health", "lpt_flow", -3.0, 44.12), "health", "lpt_flow", -1, 202),
    (("health", "fan_flow", -2.5, 36.58), "health", "fan_flow", -1, 202),
    # health changes of other sizes than the bank's -2 %: at its size these were isolated
    # as the HPT's and the LPT's efficiency, then declared unexplained
    (("health", "hpc_eta", -3.19, 42.10), "health", "hpc_eta", -1, 6741),
    (("health", "fan_eta", -3.68, 38.56), "health", "fan_eta", -1, 5713),
    # -1.5 %: with the health alternatives sized from -1.8 % up, isolated as a Ps3 bias and
    # as the fan's efficiency, each then unexplained
    (("health", "hpt_flow", -1.5, 43.12), "health", "hpt_flow", -1, 961657),
    (("health", "lpt_eta", -1.5, 37.41), "health", "lpt_eta", -1, 924931),
    # large biases on sensors a health change moves at once: isolated at their first
    # sample as fan and booster flow changes, until the opponents were sized (see method.md)
    (("sensor", "Fn", -566.6, 47.47), "sensor_bias", "Fn", -1, 2182),  # -10 sigma
    (("sensor", "P25", -0.779, 46.33), "sensor_bias", "P25", -1, 4414),  # -12 sigma
    # 25 sigma: declared right, then "unexplained" a second later (the misfit while the
    # model in force was being sized; see method.md, "A change in no hypothesis")
    (("sensor", "N2", 182.5, 38.7), "sensor_bias", "N2", +1, 310),
    (("sensor", "T5", -77.5, 40.55), "sensor_bias", "T5", -1, 315),
    # 40 sigma, 8 times its hypothesis' size: declared right, then "unexplained" 29.7 s
    # later, when the base filter's gain band switched 0.4 s apart from the in-force
    # filter's during a spool-up and the sizing (linear in the difference of their
    # innovations) multiplied the difference by 8; the base filter now takes the band of
    # the model in force (``Bank.step``'s follow)
    (("sensor", "P25", -2.64, 41.5), "sensor_bias", "P25", -1, 94129),
    # -6 %, three times the bank's -2 %: with the health alternatives sized up to twice
    # their size, isolated as a P25 bias, as a Ps3 bias and declared unexplained (a spool
    # step fitted better than the fan's efficiency at -4 %); sized up to 5 times: right
    (("health", "booster_flow", -6.0, 48.92), "health", "booster_flow", -1, 28689),
    (("health", "hpt_flow", -6.0, 42.67), "health", "hpt_flow", -1, 621883),
    (("health", "fan_eta", -6.0, 42.49), "health", "fan_eta", -1, 133802),
    # -0.5 %, a quarter of the bank's -2 %: at the prior's a = 1 every sample's evidence was
    # negative, so the CUSUM and with it the size estimate restarted at every sample;
    # isolated as a Ps3 bias, or declared unexplained (the background size sums, method.md)
    (("health", "hpt_flow", -0.5, 36.91), "health", "hpt_flow", -1, 544536),
    (("health", "lpt_flow", -0.5, 42.8), "health", "lpt_flow", -1, 311299),
    (("health", "hpt_eta", -0.5, 45.94), "health", "hpt_eta", -1, 663764),
    # 60 sigma and 12 % of take-off fuel flow, 12 and 6 times their hypotheses' sizes: right,
    # then unexplained as the settling ended, on the misfit of the sized extrapolation before
    # the model in force was re-centred (now re-centred at the settling time's last sample,
    # the evidence of misfit restarted with it)
    (("sensor", "N1", 156.0, 41.37), "sensor_bias", "N1", +1, 362967),
    (("flowmeter", "Wf", -0.344, 45.4), "input_bias", "Wf", -1, 185779),
    # the largest the README claims: health -8 % (4 times the bank's; the fan's efficiency,
    # the slowest of session 28's ten at that size), flowmeter +12 % (6 times)
    (("health", "fan_eta", -8.0, 47.56), "health", "fan_eta", -1, 35856),
    (("flowmeter", "Wf", 0.344, 43.8), "input_bias", "Wf", +1, 542217),
])
def test_each_independent_change_is_declared_once_with_the_right_hypothesis(tmp_path, change, kind, target, sign,
                                                                            seed):
    from kfbank import Turbofan

    us, ys = stand_run(75.0, DT, seed=seed, change=change)
    rep = _replay(tmp_path, us, ys, target)
    by_name = {h.name: h for h in Turbofan().default_hypotheses()}
    got = [(d["from"], d["to"]) for d in rep["detections"]]
    assert len(got) == 1 and got[0][0] == "nominal", rep["detections"]
    h = by_name[got[0][1]]
    assert (h.kind, h.target, np.sign(h.size)) == (kind, target, sign), got
    d = rep["detections"][0]
    t_on = change[3]
    assert 0.0 <= d["t_detect"] - t_on < 1.5 and abs(d["t_onset"] - t_on) < 0.5, d


def _declared(change, seed, fused=True, noise="test-stand"):
    """Each declaration (to, delay s) of the pipeline (the compiled loop, or the step path)
    over a 75 s stand run with ``change``, on the reference engine at that sensor noise;
    the pipeline's constants as the calling test has them."""
    import kfbank._pipeline as P
    from kfbank import Turbofan

    eng = Turbofan(noise=noise)
    us, ys = stand_run(75.0, DT, seed=seed, change=change, noise=noise)
    k = np.arange(len(us))
    blk = P.Pipeline(eng, eng.default_hypotheses(), fused=fused).run(k, k * DT, us[:, None], ys)
    return [(d.to, round(d.t_detect - change[3], 3)) for _, d in blk.detections]


def test_a_large_fan_efficiency_change_is_not_taken_for_the_lpts(monkeypatch):
    """Fan efficiency -6 and -5 % (3 and 2.5 times the bank's -2 %), whose N1 direction the
    LPT's efficiency shares. Before each change noise held the fan alternative's CUSUM a
    few tenths above 0 for three samples, so its filter carried the fan's change from
    three samples too early; at 600 rpm/s on N1 that cost more evidence than the LPT's
    misfit, and the LPT's efficiency was declared after 0.2 s, then "unexplained". A row
    below RESYNC_BELOW nats whose filter predicts unlike the model in force (its
    signature at least RESYNC_SIGNATURE) is restarted too: the fan's, once, in the
    compiled loop and the step path alike."""
    import kfbank._pipeline as P

    six, five = (("health", "fan_eta", -6.0, 37.87), 759494), (("health", "fan_eta", -5.0, 41.3), 11)
    for change, seed, fused in ((*six, True), (*six, False), (*five, True)):
        got = _declared(change, seed, fused)
        assert [to for to, _ in got] == ["health:fan_eta:-2%"] and 0 < got[0][1] < 1.0, (change, fused, got)
    monkeypatch.setattr(P, "RESYNC_BELOW", 0.0)  # restarted at 0 only: the case the rule is for
    assert _declared(*six)[0][0] == "health:lpt_eta:-2%"


def test_a_control_grade_hpc_efficiency_change_is_not_taken_for_the_hpts(monkeypatch):
    """HPC efficiency -1.7 and -2.0 % on a stand with control-grade sensors (bench/changes.py's
    control-grade set), changes buried in the noise. The restart nearly at 0 (a row below
    RESYNC_BELOW nats) is gated by the signature: without the gate (RESYNC_SIGNATURE = 0)
    the HPC alternative's filter was restarted over and over while its evidence built up,
    and the HPT's efficiency was declared; with it, the HPC's, once, in the compiled loop
    and the step path alike."""
    import kfbank._pipeline as P

    cases = ((("health", "hpc_eta", -1.703, 45.69), 391917), (("health", "hpc_eta", -2.028, 37.67), 336944))
    for (change, seed), fused in ((cases[0], True), (cases[0], False), (cases[1], True)):
        got = _declared(change, seed, fused, noise="control-grade")
        assert [to for to, _ in got] == ["health:hpc_eta:-2%"] and 0 < got[0][1] < 1.5, (change, fused, got)
    monkeypatch.setattr(P, "RESYNC_SIGNATURE", 0.0)  # every row below RESYNC_BELOW restarted
    for change, seed in cases:
        assert _declared(change, seed, noise="control-grade")[0][0] == "health:hpt_eta:-2%", (change, seed)


def test_replay_reports_how_often_the_model_in_force_was_recentred(tmp_path):
    """`kfbank replay --report`: a -6 % HPC flow change, three times the bank's -2 %, is
    declared once as that hypothesis, and the report's metrics count the re-centring of
    its filter at its size estimate (docs/cli.md); on nominal running the count is 0."""
    import json

    from conftest import run_cli

    counts = {}
    for name, change, seed in (("hpc-flow", ("health", "hpc_flow", -6.0, 42.08), 861283), ("nominal", None, 861283)):
        us, ys = stand_run(75.0, DT, seed=seed, change=change)
        write_mcap(tmp_path / f"{name}.mcap", us, ys, DT)
        out = tmp_path / f"{name}.json"
        r = run_cli("replay", str(tmp_path / f"{name}.mcap"), "--report", str(out), timeout=300)
        assert r.returncode == 0, r.stderr
        rep = json.loads(out.read_text())
        assert rep["metrics"]["processed"] == len(us)
        counts[name] = rep["metrics"]["recentred"], [d["to"] for d in rep["detections"]]
    assert counts["hpc-flow"][1] == ["health:hpc_flow:-2%"] and counts["hpc-flow"][0] >= 1, counts
    assert counts["nominal"] == (0, []), counts


@pytest.mark.parametrize("effect, seed", [
    (("step", 1, -150.0, 41.3), 404),  # a power extraction on the HP spool
    (("step", 0, 80.0, 44.7), 405),  # before the sentinels: an N1 bias, then unexplained
    (("step", 1, 100.0, 39.9), 406),  # before: a Ps3 bias 2.5 s late; then, with sentinels but
    # the model in force kept, unexplained and back to nominal every second or two
])
def test_a_spool_step_outside_the_bank_is_declared_once_as_unexplained(tmp_path, effect, seed):
    us, ys = stand_run(75.0, DT, seed=seed, effects=[effect])
    rep = _replay(tmp_path, us, ys, "spool-step")
    assert [(d["from"], d["to"]) for d in rep["detections"]] == [("nominal", "unexplained")], rep["detections"]
    d = rep["detections"][0]
    t_on = effect[3]
    assert 0.0 <= d["t_detect"] - t_on < 1.5 and abs(d["t_onset"] - t_on) < 0.5, d


@pytest.mark.parametrize("effects, seed, want", [
    # a spool step that an LPT efficiency step plus two sensor steps mimicked (see analyze)
    ([("step", 0, 60.0, 91.7)], 4, ("d(N1)/dt", "step", 60.0, 91.7)),
    # a spool step as the fuel flow rises, 4.2 s from the grid's knot: at the grid's times
    # alone an N1 spline, a step from 30.12 s and a Wf term (msd _change_knots)
    ([("step", 1, -80.0, 54.22)], 9001, ("d(N2)/dt", "step", -80.0, 54.22)),
    ([("health_ramp", "hpc_eta", -0.02, 63.7)], 2, ("health:hpc_eta", "ramp", -0.02, 63.7)),
    # from idle, 5 s before a slam: named a ramp from 72.27 s with an HPT flow step of
    # -0.134 % at 70.07 s beside it (msd _drop_retimed)
    ([("health_ramp", "hpt_flow", -0.0285, 67.43)], 420102, ("health:hpt_flow", "ramp", -0.0285, 67.43)),
    ([("lag", "T3", 1.0)], 2, ("T3", "lag", 0.3, None)),  # the model's sensor: 0.7 s
    ([("drift", "Fn", 1.3, 58.4)], 3, ("Fn", "ramp", 1.3, 58.4)),  # a thrust load cell drifting
    ([("lag", "Ps3", 0.2)], 3, ("Ps3", "lag", 0.2, None)),  # a pressure line: no lag in the model
    # a shorter one (bench/gap.py's seed 3303, draw 8): 0.106 s (interval missing the truth)
    # beside an N2 "lag" of -0.008 s, a reading leading the model; now no lag that leads is kept
    # (msd _unphysical)
    ([("lag", "Ps3", 0.112)], 330308, ("Ps3", "lag", 0.112, None)),
    ([("lag", "Wf", 0.12)], 6, ("Wf", "lag", 0.12, None)),  # the fuel burned lags the flowmeter's reading
    ([("scale", "N2", -0.004, 90.1)], 6, ("N2", "scale", -0.004, 90.1)),  # N2 reads 0.4 % low from 90.1 s
    # 30 rpm/s (N1 - 3500 rpm) / 1000 rpm (Wf - 1.2 lbm/s) / 0.5 lbm/s: N2*Wf fits better
    # by 2.2 in chi-square, less than the own-state prior (msd OWN_STATE_PRIOR)
    ([("poly", 0, lambda n1, n2, wf: 30.0 * (n1 - 3500.0) / 1000.0 * (wf - 1.2) / 0.5)], 2,
     ("d(N1)/dt", "poly", 0.06, None, "N1*Wf")),
    # a heavier fan rotor: the N1 spool's time constants 15 % longer than ENGINE.md's
    ([("inertia", 0, 0.15)], 8, ("d(N1)/dt", "lag", 0.15, None, "lag(N1)")),
], ids=["N1-step", "N2-step-as-fuel-rises", "hpc-eta-ramp", "hpt-flow-ramp-from-idle", "T3-lag", "Fn-drift", "Ps3-lag", "Ps3-short-lag",
        "Wf-lag", "N2-scale", "N1xWf", "N1-inertia"])
def test_msd_names_an_effect_hidden_in_an_independent_recording(tmp_path, effects, seed, want):
    """`kfbank msd` on an independent stand's recording (its own integrator, valve, noise
    and writer) with one effect the reference engine does not have: that effect alone,
    its equation and kind, the truth inside its interval, the change time, the gap smaller."""
    us, ys = stand_run(200.0, DT, seed=seed, effects=effects)
    _msd_names(tmp_path, us, ys, want)


@pytest.mark.parametrize("effects, seed, want", [
    # on dwell levels below 60 % of take-off fuel flow this seed's N2*Wf was named N2^2 (N2
    # and Wf move together there); the slam and take-off hold tell them apart
    ([("poly", 1, lambda n1, n2, wf: 50.0 * (n2 - 12500.0) / 800.0 * (wf - 1.5) / 0.5)], 2,
     ("d(N2)/dt", "poly", 0.125, None, "N2*Wf")),
    # a cubic in N1 that the dwell levels' N1 range named as N1 and N1^2
    ([("poly", 0, lambda n1, n2, wf: -10.0 * ((n1 - 4000.0) / 1000.0) ** 3)], 3,
     ("d(N1)/dt", "poly", -1e-8, None, "N1^3")),
], ids=["N2xWf", "N1-cubed"])
def test_msd_names_a_polynomial_hidden_in_the_test_cycle(tmp_path, effects, seed, want):
    """The same on the first 200 s of ENGINE.md's test cycle (idle, slam to take-off, hold,
    chop, a step): the operating range that tells a polynomial from its look-alikes."""
    us, ys = stand_run(200.0, DT, seed=seed, effects=effects, profile=[p for p in CYCLE if p[0] <= 200])
    _msd_names(tmp_path, us, ys, want)


def test_msd_names_a_local_bump_as_a_spline_with_its_place_and_depth(tmp_path):
    """A bump the reference engine does not have and no candidate is: -60 rpm/s
    exp(-((N2 - 13300)/250)^2) in d(N2)/dt, over the test cycle. It is named as a cubic
    B-spline of N2 (one term, nothing else), centred within 100 rpm of the bump, its peak
    (2/3 of the coefficient: the basis function's height) within 10 rpm/s of -60, and the
    open-loop simulation's N2 error shrinks (the filter's innovations hardly show a slow
    term). Seed 32 was the only seed run over the cycle (its look-alike, a spline of Wf,
    fits worse by 19.4 in chi-square); on dwell levels, seed 31 named it too (a spline of
    N1 its look-alike, 6.9 worse)."""
    us, ys = stand_run(200.0, DT, seed=32, profile=[p for p in CYCLE if p[0] <= 200],
                       effects=[("poly", 1, lambda n1, n2, wf: -60.0 * np.exp(-((n2 - 13300.0) / 250.0) ** 2))])
    rep = _msd_report(tmp_path, us, ys)
    assert [(e["equation"], e["kind"], e["variable"]) for e in rep["effects"]] == [("d(N2)/dt", "spline", "N2")], \
        rep["effects"]
    e = rep["effects"][0]
    assert abs(e["knots"][2] - 13300.0) < 100.0 and abs(2.0 / 3.0 * e["coefficient"] + 60.0) < 10.0, e
    g = rep["gap"]["N2"]
    assert g["output_error_after"] < 0.8 * g["output_error_before"], g


def test_msd_names_a_spool_time_constant_beside_a_sensor_scale_error(tmp_path):
    """Two effects: the N2 spool's time constants 12 % longer than ENGINE.md's (a heavier
    rotor) and T5 reading 0.8 % high from 71.4 s, over the test cycle. Both are named,
    nothing else, each with the truth inside its interval, the scale's change time within
    0.5 s; the T5 gap shrinks. Seed 11 was the only one run."""
    us, ys = stand_run(200.0, DT, seed=11, profile=[p for p in CYCLE if p[0] <= 200],
                       effects=[("inertia", 1, 0.12), ("scale", "T5", 0.008, 71.4)])
    rep = _msd_report(tmp_path, us, ys)
    got = {(e["equation"], e["kind"], e["term"]): e for e in rep["effects"]}
    assert sorted(got) == [("T5", "scale", "step(t-71.40)*scale(T5)"), ("d(N2)/dt", "lag", "lag(N2)")], \
        rep["effects"]
    lag, scale = got[("d(N2)/dt", "lag", "lag(N2)")], got[("T5", "scale", "step(t-71.40)*scale(T5)")]
    assert lag["ci95"][0] <= 0.12 <= lag["ci95"][1], lag
    assert scale["ci95"][0] <= 0.008 <= scale["ci95"][1] and abs(scale["t_change"] - 71.4) < 0.5, scale
    assert rep["gap"]["T5"]["after"] < 0.8 * rep["gap"]["T5"]["before"], rep["gap"]


def test_msd_names_a_pressure_lag_beside_a_spool_step_at_its_time(tmp_path):
    """Two effects on dwell levels: a Ps3 lag of 0.15 s (a pressure line) and an N2 step of
    -100 rpm/s at 88.8 s. Round 0 took a Ps3 step at 88.08 s with the N2 step, whose change
    time it refined beside it to 88.18 s; the Ps3 step went later, and the fit through the
    filter kept the N2 step at 88.25 s (88.095 .. 88.365). Refined again on the settled set
    (msd ``_retime``): both named, each size inside its interval, the change time within
    0.25 s and inside its own interval; the N2 and Ps3 gaps shrink."""
    us, ys = stand_run(200.0, DT, seed=17, effects=[("lag", "Ps3", 0.15), ("step", 1, -100.0, 88.8)])
    rep = _msd_report(tmp_path, us, ys)
    got = {(e["equation"], e["kind"]): e for e in rep["effects"]}
    assert sorted(got) == [("Ps3", "lag"), ("d(N2)/dt", "step")], rep["effects"]
    lag, step = got[("Ps3", "lag")], got[("d(N2)/dt", "step")]
    assert lag["ci95"][0] <= 0.15 <= lag["ci95"][1], lag
    assert step["ci95"][0] <= -100.0 <= step["ci95"][1], step
    assert abs(step["t_change"] - 88.8) < 0.25 and step["t_change_ci95"][0] <= 88.8 <= step["t_change_ci95"][1], step
    for ch in ("N2", "Ps3"):
        assert rep["gap"][ch]["after"] < 0.8 * rep["gap"][ch]["before"], rep["gap"]


def test_msd_names_an_effect_switched_on_late_beside_an_early_one(tmp_path):
    """An N1 step at 161.7 s of 200 s, inside the usual validation segment (the last 30 %),
    beside a Ps3 scale error from 95.3 s: the N1 disagreement starts late, the fit segment
    reaches past it (msd ``_fit_end``), and both are named, each with its size and time;
    the gap on the later validation segment shrinks."""
    us, ys = stand_run(200.0, DT, seed=7, effects=[("step", 0, 50.0, 161.7), ("scale", "Ps3", 0.006, 95.3)],
                       profile=[p for p in CYCLE if p[0] <= 200])
    rep = _msd_report(tmp_path, us, ys)
    got = sorted((e["equation"], e["kind"], e["coefficient"], e["ci95"], e["t_change"]) for e in rep["effects"])
    assert [g[:2] for g in got] == [("Ps3", "scale"), ("d(N1)/dt", "step")], rep["effects"]
    for (_eq, _kind, _c, ci, tc), (true, t_on) in zip(got, [(0.006, 95.3), (50.0, 161.7)]):
        assert ci[0] <= true <= ci[1] and abs(tc - t_on) < 0.5, got
    v = rep["validation"]
    assert 160.0 <= v["late_disagreement"] < 161.7 and 161.7 < v["t_start"] <= 182.0, v
    assert rep["gap"]["N1"]["after"] < 0.8 * rep["gap"]["N1"]["before"], rep["gap"]
    assert "a channel first disagrees at 160.0 s" in (tmp_path / "out" / "report.md").read_text()


def test_msd_names_an_effect_switched_on_in_the_last_tenth(tmp_path):
    """An N2 step at 186.3 s of 200 s (in the last 10 %, which the fit once never reached):
    the fit segment reaches halfway from the disagreement's start to the end, keeping
    the last 5 s (one window) for validation, and the step is named with its size and
    time; the gap on what is left shrinks. (Seeds 41, 44, 45, 46 tried: seed 41's size
    interval misses the truth by 1 rpm/s, the estimate 2.2 sigma off; the other three hold it.)"""
    t_on = 186.3
    us, ys = stand_run(200.0, DT, seed=44, effects=[("step", 1, -150.0, t_on)],
                       profile=[p for p in CYCLE if p[0] <= 200])
    rep = _msd_names(tmp_path, us, ys, ("d(N2)/dt", "step", -150.0, t_on))
    assert abs(rep["effects"][0]["t_change"] - t_on) < 0.5, rep["effects"]
    v = rep["validation"]
    assert 180.0 <= v["late_disagreement"] < t_on and t_on < v["t_start"] <= 195.0 and v["t_end"] > 199.9, v
    assert v["late_fitted"] is True, v
    assert rep["gap"]["N2"]["after"] < 0.8 * rep["gap"]["N2"]["before"], rep["gap"]


def test_msd_reports_an_effect_switched_on_in_the_last_ten_seconds_and_fits_nothing_to_it(tmp_path):
    """An N2 step at 192.0 s of 200 s: too little left to fit it and validate the fit (a
    5 s window each), so the fit segment does not move (``late_fitted`` false), nothing is
    named for it, and report.md says where the disagreement starts and that it was not
    analysed (fitted on the 3 s of it a fit could have, this step came out as a ramp that
    widened the gap)."""
    t_on = 192.0
    us, ys = stand_run(200.0, DT, seed=42, effects=[("step", 1, -150.0, t_on)],
                       profile=[p for p in CYCLE if p[0] <= 200])
    rep = _msd_report(tmp_path, us, ys)
    v = rep["validation"]
    assert v["late_fitted"] is False and 185.0 <= v["late_disagreement"] < t_on, v
    assert v["t_start"] < 150.0, v  # the usual 70 %
    assert rep["effects"] == [], rep["effects"]
    md = (tmp_path / "out" / "report.md").read_text()
    assert (f"A channel first disagrees at {v['late_disagreement']:.1f} s" in md
            and "too close to the end to fit and validate (under 10 s): not analysed." in md), md


def test_msd_names_a_step_shortly_before_the_fit_segments_end_a_step_not_a_ramp(tmp_path):
    """An N2 step of -60 rpm/s at 134.1 s of 200 s on dwell levels (seed 501; fuel flow
    0.95 lbm/s, where the spool's response builds up over seconds), 5.9 s before the end
    of the fit segment (the first 70 %): it was named a ramp from 130.7 s, its rivals
    ranked at their coarse change times, where a step between two knots loses to a ramp
    from the knot before it. The same equation's other shape is now always refined
    beside the best-ranked rival (msd ``_look_alikes``): a step, its size and time. The gap
    shrinks in the open-loop simulation to a quarter (32.2 -> 8.3 rpm); the filter's
    innovations, which track much of a step at this power, by 16 % (8.9 -> 7.5 rpm)."""
    us, ys = stand_run(200.0, DT, seed=501, effects=[("step", 1, -60.0, 134.1)])
    rep = _msd_report(tmp_path, us, ys)
    assert [(e["equation"], e["kind"]) for e in rep["effects"]] == [("d(N2)/dt", "step")], rep["effects"]
    e = rep["effects"][0]
    assert e["ci95"][0] <= -60.0 <= e["ci95"][1] and abs(e["t_change"] - 134.1) < 0.3, e
    g = rep["gap"]["N2"]
    assert g["output_error_after"] < 0.5 * g["output_error_before"] and g["after"] < 0.9 * g["before"], g
    assert rep["validation"]["widened"] == [], rep["validation"]


def test_msd_fits_again_on_more_where_a_change_found_near_the_fit_segments_end_widens_the_gap(tmp_path):
    """An N1 step of +30 rpm/s at 134.6 s at idle on the test cycle (seed 502), 5.4 s
    before the end of the fit segment: the first analysis names a ramp from 131.8 s that
    widens the N1 innovation rms on the validation segment from 3.7 to 14.6 rpm. So the
    analysis runs again with the fit on to halfway between that change and the end
    (msd ``_near_fit_end``; ``validation.refit_for``), and names the step there, its size
    inside its interval, the gap narrowing. (Its change time, 134.34 s, 134.23 .. 134.45,
    misses the truth: the model misfits the stand's idle. Before the rivals were ranked
    re-gridded at the found change's time, the refit named a fan efficiency step of
    +0.27 % at 134.54 s, 20 in chi-square worse than this step.)"""
    us, ys = stand_run(200.0, DT, seed=502, effects=[("step", 0, 30.0, 134.6)],
                       profile=[p for p in CYCLE if p[0] <= 200])
    rep = _msd_report(tmp_path, us, ys)
    v = rep["validation"]
    r = v["refit_for"]
    assert r["equation"] == "d(N1)/dt" and 0.0 < r["fit_s"] < 20.0 and "N1" in r["widened"], v
    assert abs(v["t_start"] - 0.5 * (r["t_change"] + v["t_end"])) < 0.1 and v["widened"] == [], v
    assert [(e["equation"], e["kind"]) for e in rep["effects"]] == [("d(N1)/dt", "step")], rep["effects"]
    e = rep["effects"][0]
    assert e["ci95"][0] <= 30.0 <= e["ci95"][1] and abs(e["t_change"] - 134.6) < 0.5, e
    g = rep["gap"]["N1"]
    assert g["after"] < g["before"] and g["output_error_after"] < 0.5 * g["output_error_before"], rep["gap"]
    md = (tmp_path / "out" / "report.md").read_text()
    assert f"a first analysis found `{r['term']}` in `d(N1)/dt`" in md and "widened the gap" in md, md


@pytest.mark.parametrize("effects, seed, want, alternative", [
    # an N1 step and an N2 step a second apart: an LPT flow step of -0.34 % at 83.55 s alone
    # fitted both (the analysis without its kind took two LPT flow ramps)
    ([("step", 0, 40.0, 83.5), ("step", 1, -50.0, 84.5)], 601,
     [("d(N1)/dt", "step", 40.0, 83.5), ("d(N2)/dt", "step", -50.0, 84.5)], True),
    # an N1 step beside a T5 scale error from 0.8 s later: at the grid's times alone the first
    # analysis found the scale error, a fan efficiency step of +0.33 % and a spurious Fn
    # step; with the knots from the data (msd _change_knots) it names the two itself
    ([("step", 0, 35.0, 43.2), ("scale", "T5", 0.02, 44.0)], 602,
     [("T5", "scale", 0.02, 44.0), ("d(N1)/dt", "step", 35.0, 43.2)], False),
], ids=["N1-and-N2-steps", "N1-step-and-T5-scale"])
def test_msd_names_changes_in_several_equations_that_one_health_term_mimics(tmp_path, effects, seed, want,
                                                                            alternative):
    """A health direction moves every equation at once, so changes in several equations at
    about the same time can pass for one health change: where a health term is found the
    analysis also runs without any (msd ``HEALTH_KINDS``, ``_analyze_best``) and keeps the
    better by its sum of squares plus the criterion's F per term. Each change named, its
    size inside its interval (the scale error's within 2 %: its interval is narrower than
    the stand's misfit), its time within 0.5 s; where the first analysis took a health
    term (``alternative``), what it found is in ``selection.alternative_to``, else the
    first analysis is the one reported."""
    us, ys = stand_run(200.0, DT, seed=seed, effects=effects)
    rep = _msd_report(tmp_path, us, ys)
    got = sorted(rep["effects"], key=lambda e: e["equation"])
    assert [(e["equation"], e["kind"]) for e in got] == sorted(w[:2] for w in want), rep["effects"]
    for e, (_, kind, size, t_on) in zip(got, sorted(want)):
        if kind == "scale":  # its interval, 0.01985 .. 0.019999, is narrower than the stand's misfit
            assert abs(e["coefficient"] - size) < 0.02 * abs(size) and abs(e["t_change"] - t_on) < 0.1, e
        else:
            assert e["ci95"][0] <= size <= e["ci95"][1] and abs(e["t_change"] - t_on) < 0.5, e
    if alternative:
        assert any(f.startswith("health:") for f in rep["selection"]["alternative_to"]), rep["selection"]
    else:
        assert "alternative_to" not in rep["selection"], rep["selection"]
    for eq, *_ in want:  # each change's channel: N1 for d(N1)/dt, T5 for T5
        g = rep["gap"][eq[2:-4] if eq.startswith("d(") else eq]
        assert g["after"] < g["before"] and g["output_error_after"] < g["output_error_before"], rep["gap"]


def _msd_report(tmp_path, us, ys, dt=DT):
    """`kfbank msd` on the recording of (us, ys), sampled every dt: its report.json."""
    import json

    from conftest import run_cli

    path = tmp_path / "effect.mcap"
    write_mcap(path, us, ys, dt)
    r = run_cli("msd", str(path), "--out", str(tmp_path / "out"), timeout=1200)
    assert r.returncode == 0, r.stderr
    return json.loads((tmp_path / "out" / "report.json").read_text())


def _msd_names(tmp_path, us, ys, want, dt=DT):
    """`kfbank msd` on the recording of (us, ys) names one effect: want = (equation, kind,
    true coefficient, change time or None[, term]); returns the report."""
    rep = _msd_report(tmp_path, us, ys, dt)
    assert [(e["equation"], e["kind"]) for e in rep["effects"]] == [want[:2]], rep["effects"]
    e = rep["effects"][0]
    assert e["ci95"][0] <= want[2] <= e["ci95"][1], e
    if want[3] is not None:
        assert abs(e["t_change"] - want[3]) < 1.0, e
    if len(want) > 4:
        assert e["term"] == want[4], e
    # a polynomial of the state is slow: the filter's innovations hardly show it (N1 2.93 ->
    # 2.84, 2.6 being noise), the open-loop simulation does
    pre = "output_error_" if want[1] == "poly" else ""
    assert any(g[pre + "after"] < 0.8 * g[pre + "before"] for g in rep["gap"].values()), rep["gap"]
    return rep


@pytest.mark.parametrize("dt, effects, want", [
    (0.02, [("step", 1, -100.0, 61.3)], ("d(N2)/dt", "step", -100.0, 61.3)),
    (0.02, [("lag", "Ps3", 0.2)], ("Ps3", "lag", 0.2, None)),
    (0.005, [("lag", "Wf", 0.1)], ("Wf", "lag", 0.1, None)),
], ids=["50Hz-N2-step", "50Hz-Ps3-lag", "200Hz-Wf-lag"])
def test_msd_names_the_hidden_effect_at_another_sample_time(tmp_path, dt, effects, want):
    """ENGINE.md: every part works at any sample time (stands log at 50 Hz to 1 kHz). The
    stand at 50 and 200 Hz: `kfbank msd` takes the sample time from the recording, names
    the effect with the truth inside its interval (a step's time within 0.3 s) and shrinks
    the gap. (At 1 kHz the N2 step was named too, -100.99 (-102.76 .. -99.22) at 61.27 s,
    in 519 s with the stand's simulation, beside other jobs: scratch, session 41.)"""
    us, ys = stand_run(200.0, dt, seed=71, effects=effects)
    rep = _msd_names(tmp_path, us, ys, want, dt)
    if want[3] is not None:
        assert abs(rep["effects"][0]["t_change"] - want[3]) < 0.3, rep["effects"]
    assert rep["noise"]["samples"] == int(round(200.0 / dt)), rep["noise"]


@pytest.mark.parametrize("seed, effects, ratio, want", [
    # the white analysis (before GLS) named an HPT flow ramp and two Ps3 steps here
    (5, [], 2.0, None),
    (5, [("step", 1, -120.0, 63.3)], 1.0, ("d(N2)/dt", "step", -120.0, 63.3, "N2")),
    # by GLS through each channel's AR (before the wander was a state): two Ps3 scale
    # steps (+0.4 % at 17.15 s, -0.34 % at 20.31 s; F 51 and 34, 24 to enter) ...
    (3612, [], 2.0, None),
    # ... and beside the N1 step a Ps3 scale step, a Ps3 ramp and a Ps3 step
    (3611, [("step", 0, 40.0, 83.7)], 2.0, ("d(N1)/dt", "step", 40.0, 83.7, "N1")),
])
def test_msd_on_an_independent_recording_whose_ps3_noise_wanders(tmp_path, seed, effects, ratio, want):
    """The independent stand's Ps3 reading also wanders: AR(0.95) noise ``ratio`` times as
    large as its white noise. `kfbank msd` fits the wander (its sd and time constant as
    made), analyses by GLS through the filter that carries it, and names nothing where
    there is nothing, the hidden step alone where it is."""
    from independent_engine import sensor_sigma

    us, ys = stand_run(200.0, DT, seed=seed, effects=effects + [("wander", "Ps3", 0.95, ratio)])
    rep = _msd_report(tmp_path, us, ys)
    cn = rep["selection"]["coloured_noise"]
    assert list(cn) == ["Ps3"], cn
    sd = ratio * sensor_sigma()["Ps3"]
    assert abs(cn["Ps3"]["sigma"] - sd) < 0.15 * sd and abs(cn["Ps3"]["time_constant_s"] - DT / -np.log(0.95)) < 0.1, cn
    assert "Coloured sensor noise on Ps3" in (tmp_path / "out" / "report.md").read_text()
    if _named_alone(rep, want):
        g = rep["gap"][want[4]]
        assert g["after"] < 0.8 * g["before"], rep["gap"]


def test_the_colour_filter_whitens_a_slow_wander_of_a_spool_speed_reading_on_every_channel():
    """The independent stand's N1 reading wanders, AR(0.995) three times its white noise
    (a 3 s time constant). Through the colour filter that carries that wander, every
    channel's innovations are white (no AR order by BIC). The filter's errors move by the
    Jacobians with the schedule (``_NominalFilter.band``): on the frozen-schedule ones that
    the gains are designed on, a reading of N1 that wanders moves N2 and the temperatures
    otherwise, and T5's innovations stayed coloured (a colour factor of 3.9); the analysis
    by GLS through this wander named six T5 steps there (F 91 to 517)."""
    from independent_engine import sensor_sigma
    from kfbank import Turbofan
    from kfbank.msd import _gap
    from kfbank.msd._colour import Wander

    phi, sd = 0.995, 3.0 * sensor_sigma()["N1"]
    us, ys = stand_run(200.0, DT, seed=93, effects=[("wander", "N1", phi, 3.0)])
    model, t = Turbofan(), np.arange(len(us)) * DT
    run = _gap._run_filter(model, t, us.reshape(-1, 1), ys, DT)
    fit, _ = _gap._segments(run[9], int(0.7 * len(t)), 200)
    plain = _gap._colour(run[7], fit, None, ys.shape[1])
    assert len(plain[0]) > 0 and len(plain[6]) > 0, plain  # N1 and, through the filter, T5 coloured
    cf = _gap._colour_filter(Wander((0,), (phi,), (sd ** 2 * (1 - phi ** 2),)), run)
    assert [len(a) for a in _gap._colour(run[7], fit, cf, ys.shape[1])] == [0] * ys.shape[1]


@pytest.mark.parametrize("seed, effects, phi, ratio, want", [
    # on the frozen-schedule matrices (before session 39): two LPT efficiency steps, two Fn
    # scale steps and a constant in d(N1)/dt here ...
    (93, [], 0.995, 3.0, None),
    # ... and beside the step, found at 83.35 s, a T5 wander
    (98, [("step", 0, 40.0, 83.7)], 0.99, 2.0, ("d(N1)/dt", "step", 40.0, 83.7, "N1")),
])
def test_msd_on_an_independent_recording_whose_n1_reading_wanders_slowly(tmp_path, seed, effects, phi, ratio,
                                                                          want):
    """The independent stand's N1 reading wanders slowly (AR(phi), a time constant of 1.5
    to 3 s, ``ratio`` times its white noise). `kfbank msd` fits that wander, names nothing
    where there is nothing and the hidden N1 step alone where it is."""
    from independent_engine import sensor_sigma

    us, ys = stand_run(200.0, DT, seed=seed, effects=effects + [("wander", "N1", phi, ratio)])
    rep = _msd_report(tmp_path, us, ys)
    cn = rep["selection"]["coloured_noise"]
    assert list(cn) == ["N1"], cn
    sd = ratio * sensor_sigma()["N1"]
    assert abs(cn["N1"]["sigma"] - sd) < 0.25 * sd, cn
    if _named_alone(rep, want):
        g = rep["gap"][want[4]]
        assert g["after"] < 0.8 * g["before"], rep["gap"]


def _named_alone(rep, want) -> bool:
    """Nothing named if want is None (then False), else that (equation, kind) alone, the
    truth (want[2]) in its interval and its change time within 0.5 s of want[3] (True)."""
    if want is None:
        assert rep["effects"] == [], rep["effects"]
        return False
    assert [(e["equation"], e["kind"]) for e in rep["effects"]] == [want[:2]], rep["effects"]
    e = rep["effects"][0]
    assert e["ci95"][0] <= want[2] <= e["ci95"][1] and abs(e["t_change"] - want[3]) < 0.5, e
    return True


OUTPUTS = ("N1", "N2", "P25", "T25", "Ps3", "T3", "T5", "Fn")


@pytest.mark.parametrize("seed,effects,want", [
    # with at most three wanders (before session 38) six spurious terms here ...
    (11, [], None),
    # ... and five beside the step (Ps3 and T25 steps and scale errors)
    (12, [("step", 1, -80.0, 77.7)], ("d(N2)/dt", "step", -80.0, 77.7, "N2")),
])
def test_msd_on_an_independent_recording_whose_every_sensor_wanders(tmp_path, seed, effects, want):
    """Every sensor's noise of the independent stand also wanders, AR(0.9) as large as
    its white noise: `kfbank msd` fits a wander on each of the 8 channels (its sd and time
    constant as made), names nothing where there is nothing and the hidden step alone
    where it is; the validation's innovations through the wander's filter are white."""
    from independent_engine import sensor_sigma

    us, ys = stand_run(200.0, DT, seed=seed, effects=effects + [("wander", o, 0.9, 1.0) for o in OUTPUTS])
    rep = _msd_report(tmp_path, us, ys)
    cn = rep["selection"]["coloured_noise"]
    assert sorted(cn) == sorted(OUTPUTS), cn
    for o, c in cn.items():
        sd = sensor_sigma()[o]
        assert abs(c["sigma"] - sd) < 0.15 * sd and abs(c["time_constant_s"] - DT / -np.log(0.9)) < 0.05, (o, c)
    assert rep["validation"]["whiteness_p"] > 0.01, rep["validation"]
    if _named_alone(rep, want):
        g = rep["gap"][want[4]]
        assert g["output_error_after"] < 0.5 * g["output_error_before"], rep["gap"]


# ENGINE.md's control-grade sensor noise (speeds 0.25 %, pressures 0.5 %, temperatures
# 0.75 % of take-off: 3 to 5 times the test stand's): the recordings carry no metadata,
# so replay and msd measure the profile from the readings (kfbank.models.check_noise)
def _cg_sigma(output):
    from independent_engine import sensor_sigma

    return sensor_sigma("control-grade")[output]


def test_no_false_alarm_on_ten_minutes_of_a_control_grade_stand(tmp_path):
    us, ys = stand_run(600.0, DT, seed=1103, noise="control-grade")
    rep = _replay(tmp_path, us, ys, "cg-nominal")
    nz = rep["metrics"]["noise"]
    assert (nz["source"], nz["profile"], nz["mismatched"]) == ("measured", "control-grade", []), nz
    assert rep["detections"] == []


@pytest.mark.parametrize("change, kind, target, sign, seed", [
    (("sensor", "T5", 7.0 * _cg_sigma("T5"), 44.1), "sensor_bias", "T5", 1, 1201),
    (("sensor", "N1", -3.5 * _cg_sigma("N1"), 39.7), "sensor_bias", "N1", -1, 1202),
    (("health", "lpt_eta", -3.0, 46.3), "health", "lpt_eta", -1, 1203),
    (("health", "hpc_flow", -1.5, 41.9), "health", "hpc_flow", -1, 1204),
    (("flowmeter", "Wf", -0.01 * 2.86628, 43.4), "input_bias", "Wf", -1, 1205),  # 1 % of take-off fuel flow
], ids=["T5+7sigma", "N1-3.5sigma", "lpt_eta-3%", "hpc_flow-1.5%", "flowmeter-1%"])
def test_each_change_on_a_control_grade_stand_is_declared_once_right(tmp_path, change, kind, target, sign, seed):
    """Off-catalogue sizes on a control-grade stand (sensor biases in its own sigmas):
    replay, with no flag, runs the control-grade bank and declares each once, right."""
    from kfbank import Turbofan

    us, ys = stand_run(75.0, DT, seed=seed, change=change, noise="control-grade")
    rep = _replay(tmp_path, us, ys, "cg-change")
    assert rep["model"]["noise"] == "control-grade" and rep["metrics"]["noise"]["source"] == "measured"
    by_name = {h.name: h for h in Turbofan(noise="control-grade").default_hypotheses()}
    got = [(d["from"], d["to"]) for d in rep["detections"]]
    assert len(got) == 1 and got[0][0] == "nominal", rep["detections"]
    h = by_name[got[0][1]]
    assert (h.kind, h.target, np.sign(h.size)) == (kind, target, sign), got
    assert 0.0 <= rep["detections"][0]["t_detect"] - change[3] < 2.0, rep["detections"]


@pytest.mark.parametrize("change, effects, noise, want, seed", [
    # a fan efficiency change, an LPT efficiency change and an N1 step sentinel fit alike
    # for 1.2 s (within 5 nats of 420) and apart by 3: declared "unexplained" at 1.2 s when
    # the isolation wait was 1 s
    (("health", "fan_eta", -1.436, 46.55), [], "control-grade", ("health", "fan_eta", -1), 183656),
    # a flowmeter bias of 0.27 % of take-off fuel flow: alarms after 1.5 s, isolated by
    # none in 3 s more; the most evidence is the flowmeter's ("unexplained" at the 1 s wait)
    (("flowmeter", "Wf", -0.007856, 36.04), [], "control-grade", ("input_bias", "Wf", -1), 818034),
    # an N1 step that the fan efficiency direction follows for 3 s: the sentinel has the
    # more evidence (1034 nats to 1025); the margins, near 0, named the fan's
    (None, [("step", 0, -100.0, 48.47)], "test-stand", None, 434948),
], ids=["cg-fan_eta-1.4%", "cg-flowmeter-0.27%", "N1-100rpm/s"])
def test_a_change_that_a_look_alike_fits_as_well_is_declared_right_once_the_wait_tells_them_apart(
        tmp_path, change, effects, noise, want, seed):
    """Where no alternative beats every other by the isolation margin, the detector waits
    up to 3 s (`ISOLATION_WAIT_S`) and then declares the one with the most evidence."""
    from kfbank import Turbofan

    us, ys = stand_run(75.0, DT, seed=seed, change=change, effects=effects, noise=noise)
    rep = _replay(tmp_path, us, ys, "look-alike")
    got = [(d["from"], d["to"]) for d in rep["detections"]]
    assert len(got) == 1 and got[0][0] == "nominal", rep["detections"]
    if want is None:
        assert got[0][1] == "unexplained", got
    else:
        h = {h.name: h for h in Turbofan(noise=noise).default_hypotheses()}[got[0][1]]
        assert (h.kind, h.target, np.sign(h.size)) == want, got
    t_on = (change or effects[0])[3]
    assert 0.0 <= rep["detections"][0]["t_detect"] - t_on < 5.0, rep["detections"]


def _write_samples(path, us, ys, *, bad=None, gap=None, late=None):
    """/samples of (us, ys) as `write_mcap` writes them, with the payloads ``bad`` {k:
    bytes} before sample k, none of the samples at times in ``gap`` (t_from, t_to), and
    sample ``late`` logged after the next one."""
    import json

    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="independent-stand")
        sid = w.register_schema(name="sample", encoding="jsonschema", data=b'{"type": "object"}')
        cid = w.register_channel(topic="/samples", message_encoding="json", schema_id=sid)
        order = list(range(len(us)))
        if late is not None:
            order[late], order[late + 1] = late + 1, late
        for k in order:
            t = round(k * DT, 6)
            ns = int(round(t * 1e9))
            if bad and k in bad:
                w.add_message(cid, log_time=ns, publish_time=ns, data=bad[k])
            if gap and gap[0] <= t < gap[1]:
                continue
            msg = {"stand": "s", "seq": k, "t": t, "u": {"Wf": round(float(us[k]), 5)},
                   "y": {o: round(float(ys[k, j]), 4) for j, o in enumerate(OUT)}}
            w.add_message(cid, log_time=ns, publish_time=ns, data=json.dumps(msg).encode())
        w.finish()


@pytest.mark.parametrize("effects", [[], [("step", 1, -100.0, 61.3)]], ids=["nothing", "N2-step"])
def test_msd_across_a_gap_in_the_recording_names_the_effect_and_nothing_the_gap_makes(tmp_path, effects):
    """Two seconds of samples lost in a fuel slam (1.44 -> 0.90 lbm/s at 105.88 s), with
    nothing hidden or an N2 step of -100 rpm/s at 61.3 s: `kfbank msd` puts the samples on
    the grid (``on_grid``), the filter predicts across the gap, and its settling after it is
    not fitted. Nothing is named, or the step alone, the truth inside its interval; the
    report gives the gap. (With nothing hidden and the gap filled but the settling fitted,
    two sensor lags of -0.13 s were named in T3 and T25; with the samples either side
    joined, the filter took them as dt apart: scratch, session 41.)"""
    import json

    from conftest import run_cli

    us, ys = stand_run(200.0, DT, seed=75, effects=effects)
    path = tmp_path / "gap.mcap"
    _write_samples(path, us, ys, gap=(105.5, 107.5))
    r = run_cli("msd", str(path), "--out", str(tmp_path / "out"), timeout=1200)
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert [(e["equation"], e["kind"]) for e in rep["effects"]] == [("d(N2)/dt", "step")] * len(effects), \
        rep["effects"]
    for e in rep["effects"]:
        assert e["ci95"][0] <= -100.0 <= e["ci95"][1] and abs(e["t_change"] - 61.3) < 0.3, e
    sm = rep["sampling"]
    assert (sm["samples"], sm["missing"], sm["gaps"]) == (13333 - 133, 133, [[105.51, 107.49]]), sm
    md = (tmp_path / "out" / "report.md").read_text()
    assert "133 missing in 1 gaps (105.510 .. 107.490 s), the filter predicting across them" in md, md[:400]


def test_msd_leaves_out_payloads_that_are_not_samples_and_says_how_many_and_why(tmp_path):
    """A recording with three bad payloads among 4000 samples (not JSON, a reading that is
    not a number, no time) and one sample logged after the next: `kfbank msd` analyses the
    valid samples in the order of their times (a nominal run: nothing named) and
    report.json's ``sampling`` gives their count, the sample time, the sample put back in
    order and the rejected payloads with their reasons; report.md and the terminal say
    so."""
    import json

    from conftest import run_cli

    us, ys = stand_run(60.0, DT, seed=73)
    path = tmp_path / "bad.mcap"
    bad = {1000: b"not json", 2000: json.dumps({"stand": "s", "seq": 2000, "t": 30.0, "u": {"Wf": 1.0},
                                                "y": {"N1": "abc"}}).encode(),
           3000: json.dumps({"stand": "s", "seq": 3000, "u": {"Wf": 1.0}, "y": {"N1": 1.0}}).encode()}
    _write_samples(path, us, ys, bad=bad, late=1500)
    r = run_cli("msd", str(path), "--out", str(tmp_path / "out"), timeout=600)
    assert r.returncode == 0, r.stderr
    assert "WARNING: 3 payloads on /samples are not valid samples and were left out: not JSON" in r.stdout, r.stdout
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["effects"] == [], rep["effects"]
    sm = rep["sampling"]
    assert (sm["samples"], sm["dt"], sm["rejected"], sm["missing"], sm["reordered"]) == (4000, DT, 3, 0, 1), sm
    assert [x.split(":")[0] for x in sm["rejected_reasons"]] == [
        "not JSON", "'y.N1' must be a number or null, got str", "missing field 't'"], sm
    md = (tmp_path / "out" / "report.md").read_text()
    assert ("4000 samples every 0.015 s; 1 logged after a later one, put in time order; 3 payloads rejected and left "
            "out (not JSON") in md, md[:400]


def test_msd_on_a_control_grade_stand_names_the_hidden_step_and_writes_the_profile(tmp_path):
    """`kfbank msd` measures the profile too: the N2 step alone, the truth inside its
    interval; model.json says control-grade, and loads as that model."""
    import json

    from kfbank.models import load_model

    us, ys = stand_run(200.0, DT, seed=71, effects=[("step", 1, -100.0, 61.3)], noise="control-grade")
    rep = _msd_names(tmp_path, us, ys, ("d(N2)/dt", "step", -100.0, 61.3))
    assert (rep["noise"]["source"], rep["noise"]["profile"]) == ("measured", "control-grade"), rep["noise"]
    model_path = tmp_path / "out" / "model.json"
    assert json.loads(model_path.read_text())["noise"] == "control-grade"
    assert load_model(model_path).base.noise == "control-grade"


def test_a_stand_with_its_own_noise_is_replayed_with_the_sigmas_measured_from_its_readings(tmp_path):
    """A stand whose sensors fit neither of ENGINE.md's profiles (twice the test stand's
    noise, N1 three times): replay measures each channel's sigma and runs the bank with
    them; 5 minutes of nominal running raise no alarm, a T3 bias of 6 of its sigmas is
    declared once, right. Forced to the test-stand profile, the same nominal run raises a
    false alarm, and the warning gives the measured sigmas."""
    from independent_engine import SIGMA

    from services.replay import replay

    own = {k: 2.0 * v for k, v in SIGMA.items() if k != "Fn"}
    own["N1"] = 3.0 * SIGMA["N1"]
    us, ys = stand_run(300.0, DT, seed=55, noise=own)
    rep = _replay(tmp_path, us, ys, "own-nominal")
    nz = rep["metrics"]["noise"]
    assert (nz["source"], nz["profile"], nz["mismatched"]) == ("measured sigmas (no profile fits)", "custom", []), nz
    assert nz["measured"]["N1"] == pytest.approx(own["N1"], rel=0.1)
    assert rep["detections"] == []
    forced = replay(tmp_path / "own-nominal.mcap", noise="test-stand", progress=False)
    assert forced["detections"], "a bank on the wrong noise raised no alarm"
    assert "no profile fits it. The sigmas measured: N1 " in forced["metrics"]["noise"]["warning"]
    us, ys = stand_run(75.0, DT, seed=56, change=("sensor", "T3", 6.0 * own["T3"], 41.2), noise=own)
    rep = _replay(tmp_path, us, ys, "own-t3")
    assert [(d["from"], d["to"]) for d in rep["detections"]] == [("nominal", "sensor_bias:T3:+5sigma")]
    assert 0.0 <= rep["detections"][0]["t_detect"] - 41.2 < 1.0
