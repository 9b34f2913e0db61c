"""The CUSUM detector: threshold formula, Siegmund's approximations by Monte Carlo, and
every shipped scenario replayed through the pipeline: the right event, in time; none on
the nominal run; no lock-out; no chatter."""
import math

import numpy as np
import pytest

from kfbank import ConfigError
from kfbank.detect import Detector, threshold_for_rate

from conftest import ROOT, run_cli


def test_threshold_from_a_false_alarm_rate():
    h = threshold_for_rate(0.1, 0.015, 29)
    assert h == pytest.approx(math.log(3600 / (0.1 * 0.015)) + math.log(28))
    with pytest.raises(ConfigError, match="positive number"):
        threshold_for_rate(0.0, 0.015, 29)
    with pytest.raises(ConfigError, match="more than one per sample"):
        threshold_for_rate(1e9, 0.015, 29)



def test_a_size_range_must_hold_the_hypothesis_size():
    names = ["nominal", "bias", "health"]
    det = Detector(names, 1.0, sizable=[None, True, (0.7, 2.0)])
    assert det.sizable.tolist() == [[0.0, 0.0], [0.05, 20.0], [0.7, 2.0]]
    prm = det.params()
    # upper ends, then lower ends, then the sentinel flags
    assert prm[-9:].tolist() == [0.0, 20.0, 2.0, 0.0, 0.05, 0.7, 0.0, 0.0, 0.0]
    with pytest.raises(ConfigError, match=r"sizable\[2\]: a size range"):
        Detector(names, 1.0, sizable=[None, None, (1.5, 3.0)])  # excludes the hypothesis' own size
    with pytest.raises(ConfigError, match="one entry per hypothesis"):
        Detector(names, 1.0, sizable=[None, True])

def _siegmund(h, I):
    delta = math.sqrt(2 * I)
    b = h + 1.166 * delta
    return (math.exp(b) - b - 1) / I, (math.exp(-b) + b - 1) / I


def _rate_for(h, dt=1.0):
    return 3600.0 / (math.exp(h) * dt)  # two hypotheses: h = ln(gamma)


def _run_length(det, rng, mu, limit=100_000):
    """Samples to the first alarm; the data are N(mu, 1), the hypotheses N(0,1), N(1,1)."""
    st = det.init(0.0)
    for k in range(1, limit):
        x = rng.normal(mu, 1.0)
        ll = np.array([-0.5 * x * x, -0.5 * (x - 1.0) ** 2])
        st, ev = det.step(st, ll, float(k), k)
        if ev is not None:
            return k
    raise AssertionError("no alarm")


def test_cusum_average_run_length_and_delay_agree_with_siegmund():
    h = 3.0
    I = 0.5  # KL rate of a unit mean shift in unit-variance noise
    arl_th, delay_th = _siegmund(h, I)
    det = Detector(["nominal", "shift"], 1.0, false_alarms_per_hour=_rate_for(h))
    assert det.h == pytest.approx(h)
    rng = np.random.default_rng(2024)
    arl = np.array([_run_length(det, rng, 0.0) for _ in range(400)])
    dl = np.array([_run_length(det, rng, 1.0) for _ in range(2000)])
    se_arl = arl.std(ddof=1) / math.sqrt(len(arl))
    se_dl = dl.std(ddof=1) / math.sqrt(len(dl))
    # Siegmund's formulas are approximations (a few % here) on top of Monte Carlo error;
    # the run length counts the sample of the alarm (the formulas count steps before it)
    assert abs(arl.mean() - arl_th) < 3 * se_arl + 0.05 * arl_th, (arl.mean(), arl_th, se_arl)
    assert abs(dl.mean() - delay_th) < 3 * se_dl + 0.05 * delay_th + 1.0, (dl.mean(), delay_th, se_dl)


def test_detector_rearms_in_both_directions_without_lockout():
    det = Detector(["nominal", "fault"], 1.0, false_alarms_per_hour=_rate_for(8.0), settle_s=0.0)
    rng = np.random.default_rng(7)
    st = det.init(0.0)
    events = []
    for k in range(1, 3000):
        mu = 1.0 if 1000 <= k < 2000 else 0.0
        x = rng.normal(mu, 1.0)
        st, ev = det.step(st, np.array([-0.5 * x * x, -0.5 * (x - 1) ** 2]), float(k), k)
        if ev:
            events.append((ev.t_detect, ev.from_, ev.to, ev.t_onset))
    assert [(e[1], e[2]) for e in events] == [("nominal", "fault"), ("fault", "nominal")]
    assert 1000 <= events[0][0] < 1060 and 2000 <= events[1][0] < 2060
    assert events[0][3] <= events[0][0] and abs(events[0][3] - 1000) < 30


EXPECT = {  # scenario: [(from, to-hypothesis family, true time)]
    "sensor-bias": [("nominal", "sensor_bias:T3:+5sigma", 97.31)],
    "sensor-bias-off-catalogue": [("nominal", "sensor_bias:Ps3:-5sigma", 88.62)],
    "flowmeter-bias": [("nominal", "flowmeter_bias:+2%", 121.43)],
    "health-change": [("nominal", "health:hpc_eta:-2%", 97.31)],
    "fault-and-recover": [("nominal", "sensor_bias:N2:+5sigma", 80.17),
                          ("sensor_bias:N2:+5sigma", "nominal", 160.53)],
    "nominal-cycle": [],
}


@pytest.mark.parametrize("name", list(EXPECT))
def test_each_scenario_gives_the_right_events_in_time(name):
    from services.replay import replay

    rep = replay(ROOT / "recordings" / f"{name}.mcap")
    got = [(d["from"], d["to"]) for d in rep["detections"]]
    assert got == [(a, b) for a, b, _ in EXPECT[name]], rep["detections"]
    # the threshold is the whole bank's: its 29 hypotheses and the engine's 4 sentinels
    assert len(rep["hypotheses"]) == 33 and rep["metrics"]["sentinels"] is True
    for d, (_, _, t_true) in zip(rep["detections"], EXPECT[name]):
        assert 0 <= d["t_detect"] - t_true < 0.5, d  # a fraction of a second
        assert d["t_onset"] <= d["t_detect"] and d["delay_s"] == pytest.approx(d["t_detect"] - d["t_onset"])
        assert d["threshold"] == pytest.approx(threshold_for_rate(0.1, 0.015, 33))
    m = rep["metrics"]
    assert m["processed"] == m["samples"] == 16001 or name == "nominal-cycle"
    # replay solves the operating range's gains before the first sample: only a dropout
    # pattern's are solved while samples wait (one entry per band it is met in)
    assert m["gains"]["entries"] >= 36
    assert (m["gains"]["solved_in_stream"] == 0) == (m["dropouts"] == 0), m
    if EXPECT[name]:
        assert m["false_alarms"] == 0 and m["isolated"] == len(EXPECT[name])


@pytest.mark.parametrize("kind, target, size, expect", [
    ("health", "lpt_flow", -3.0, "health:lpt_flow:-2%"),
    ("health", "fan_flow", -2.5, "health:fan_flow:-2%"),
    ("input_bias", "Wf", 0.021, "flowmeter_bias:+2%"),  # 0.73 % of the take-off fuel flow (the bank: 2 %)
])
def test_a_change_of_another_size_than_its_hypothesis_gives_one_event(kind, target, size, expect):
    """A health or flowmeter change (it moves the states, not only the readings) of
    another size than the catalogue's: one event, the right hypothesis, sized, and nothing
    after it (the model in force is sized against the base filter's own trajectory, which
    therefore is not restarted from the in-force estimate)."""
    from kfbank import Hypothesis, Turbofan
    from kfbank._pipeline import Pipeline
    from kfbank.sim import FUEL_VALVE, simulate
    from kfbank.sim._truth import Change

    eng = Turbofan()
    dt, T, t_on = 0.015, 70.0, 31.37
    t = np.arange(int(T / dt)) * dt
    cmd = np.where(t < 15.0, 0.9, 1.4) + 0.02 * np.sin(2 * np.pi * 0.31 * t)  # two power levels
    res = simulate(eng, cmd[:, None], dt, changes=[Change(Hypothesis("x", kind, target, size), t_on)],
                   actuator=FUEL_VALVE, seed=3)
    K = t.size
    pipe = Pipeline(eng, eng.default_hypotheses())
    blk = pipe.run(np.arange(K), t, res.u[0], res.y[0], keep=True)
    got = [(d.from_, d.to) for _, d in blk.detections]
    assert got == [("nominal", expect)], [(d.to, d.t_detect) for _, d in blk.detections]
    d = blk.detections[0][1]
    assert 0 <= d.t_detect - t_on < 1.0 and abs(d.t_onset - t_on) < 0.3, d
    ref = abs(eng.parameters(pipe.bank.hypotheses[pipe.bank.names.index(expect)]) - eng.parameters(
        pipe.bank.hypotheses[0])).max()
    true = abs(eng.parameters(Hypothesis("x", kind, target, size)) - eng.parameters(pipe.bank.hypotheses[0])).max()
    assert blk.f[-1, 0] == pytest.approx(true / ref, rel=0.15)  # the size, as a scale of the hypothesis'


def _hpc_eta_run(wf, key):
    """bench/detection.py's run of the HPC efficiency change (-2 %) at fuel flow ``wf``
    with onset 6 s (its seeds from ``default_rng([hypothesis index, key, wf * 100])``):
    declared(fused) gives each declaration (to, delay s) of the pipeline over it, read
    when called (the pipeline's constants as the test has them then)."""
    import kfbank._pipeline as P
    from kfbank import Turbofan
    from kfbank.sim import FUEL_VALVE, Change, simulate

    eng = Turbofan()
    hyps = eng.default_hypotheses()
    j = [h.name for h in hyps].index("health:hpc_eta:-2%")
    dt, t_on = 0.015, 6.0
    K = int(round((t_on + 3.0) / dt)) + 1
    rng = np.random.default_rng([j, key, int(wf * 100)])
    cmd = wf * (1 + 0.01 * np.sign(np.sin(2 * np.pi * 0.7 * np.arange(K) * dt + rng.uniform(0, 6))))[:, None]
    run = simulate(eng, cmd, dt, changes=[Change(hyps[j], t_on)], actuator=FUEL_VALVE,
                   seed=int(rng.integers(1 << 30)), x0=eng.equilibrium(wf))

    def declared(fused):
        blk = P.Pipeline(eng, hyps, fused=fused).run(np.arange(K), run.t, run.u[0], run.y[0])
        return [(d.to, d.t_detect - t_on) for _, d in blk.detections]

    return declared


def test_a_restart_by_noise_just_after_a_change_keeps_the_true_filter_aligned(monkeypatch):
    """An HPC efficiency change at 1.25 lbm/s (bench/detection.py's run of seed 3): noise
    restarts the true alternative's CUSUM one sample after the change. Resynced there
    (RESYNC_AFTER = 1), its filter starts from the nominal estimate, which has absorbed
    part of the change, and the HPT's efficiency is declared; resynced only at the second
    sample at 0 in a row (the pipeline's rule), the HPC's, once, in the compiled loop and
    the step path alike."""
    import kfbank._pipeline as P

    declared = _hpc_eta_run(1.25, 103)
    assert P.RESYNC_AFTER == 2
    for fused in (True, False):
        got = declared(fused)
        assert [to for to, _ in got] == ["health:hpc_eta:-2%"], got
        assert 0 < got[0][1] < 0.5, got
    monkeypatch.setattr(P, "RESYNC_AFTER", 1)  # the case the rule is for
    assert declared(True)[0][0] == "health:hpt_eta:-2%"


def test_a_restart_nearly_at_0_needs_a_signature_of_4(monkeypatch):
    """An HPC efficiency change at 2.2 lbm/s (bench/detection.py's quick run): a row below
    RESYNC_BELOW nats is restarted only where its filter predicts unlike the model in
    force, its signature |d|^2 at least RESYNC_SIGNATURE = 4. At a signature of 1 the HPC
    alternative's filter, whose evidence was building up, was restarted too, and the
    HPT's efficiency was declared after 0.09 s, then unexplained; at 4, the HPC's, once,
    in the compiled loop and the step path alike."""
    import kfbank._pipeline as P

    declared = _hpc_eta_run(2.2, 0)
    assert P.RESYNC_SIGNATURE == 4.0
    for fused in (True, False):
        got = declared(fused)
        assert [to for to, _ in got] == ["health:hpc_eta:-2%"], got
        assert 0 < got[0][1] < 0.5, got
    monkeypatch.setattr(P, "RESYNC_SIGNATURE", 1.0)  # the gate too low
    assert declared(True)[0][0] == "health:hpt_eta:-2%"


def test_a_change_outside_the_bank_is_declared_once_as_unexplained():
    """The hidden power extraction is in no hypothesis: one event, no chatter between
    catalogue hypotheses; the onset estimate is the change time."""
    from services.replay import replay

    rep = replay(ROOT / "recordings" / "hidden-power-extraction.mcap")
    got = [(d["from"], d["to"]) for d in rep["detections"]]
    assert got == [("nominal", "unexplained")], rep["detections"]
    d = rep["detections"][0]
    assert 0 <= d["t_detect"] - 47.31 < 3.0 and abs(d["t_onset"] - 47.31) < 0.2, d
    assert rep["metrics"]["isolated"] == 1 and rep["metrics"]["false_alarms"] == 0


def test_without_sentinels_the_change_outside_the_bank_is_declared_as_a_hypothesis(tmp_path):
    """`kfbank replay --no-sentinels`: the bank is the 29 without the model's sentinels, the
    report says so, and the hidden power extraction is declared as the hypothesis closest
    to it (an HPC efficiency change), not as unexplained; the node's config takes the same
    switch."""
    import json
    import tomllib

    r = run_cli("replay", str(ROOT / "recordings" / "hidden-power-extraction.mcap"), "--no-sentinels",
                "--report", str(tmp_path / "r.json"), timeout=300)
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "r.json").read_text())
    assert len(rep["hypotheses"]) == 29 and not any(n.startswith("unexplained") for n in rep["hypotheses"])
    assert rep["metrics"]["sentinels"] is False
    first = rep["detections"][0]
    assert first["from"] == "nominal" and first["to"].startswith("health:"), rep["detections"]
    assert rep["metrics"]["isolated"] == 0

    r = run_cli("node", "--print-config", "--no-sentinels", timeout=120)
    assert r.returncode == 0 and tomllib.loads(r.stdout)["sentinels"] is False, r.stderr
    (tmp_path / "bad.toml").write_text('sentinels = "off"\n')
    r = run_cli("node", "--config", str(tmp_path / "bad.toml"), timeout=120)
    assert r.returncode == 2 and "sentinels must be true or false, got 'off'" in r.stderr, r.stderr


def test_the_end_of_an_unexplained_change_is_declared():
    import dataclasses

    from kfbank import Turbofan
    from kfbank._pipeline import Pipeline
    from kfbank._samples import Sample
    from kfbank.sim import Term
    from kfbank.sim._scenarios import get_scenario, run_scenario

    engine = Turbofan()
    sc = dataclasses.replace(get_scenario("hidden-power-extraction"),
                             terms=(Term("d(N2)/dt", "step", -150.0, 47.31), Term("d(N2)/dt", "step", 150.0, 150.0)))
    run = run_scenario(sc, seed=2)
    pipe = Pipeline(engine, engine.default_hypotheses())
    outs = tuple(c.name for c in engine.outputs)
    events = []
    for k in range(len(run.t)):
        r = pipe.process(Sample("x", k, float(run.t[k]), {"Wf": float(run.u[0][k, 0])},
                                dict(zip(outs, map(float, run.y[0][k])))))
        if r.detection is not None:
            events.append(r.detection)
    assert [(d.from_, d.to) for d in events] == [("nominal", "unexplained"), ("unexplained", "nominal")]
    assert 47.31 <= events[0].t_detect < 50.31 and 150.0 <= events[1].t_detect < 151.5
    assert not pipe.dstate.unexplained


def _stream(det, lls):
    st = det.init(0.0)
    for k, ll in enumerate(lls, start=1):
        st, ev = det.step(st, np.asarray(ll, float), float(k), k)
        if ev is not None:
            return ev
    return None


def test_isolation_waits_until_the_declared_model_beats_every_other():
    # after the change, A fits a little better than B for 10 samples, then B (the truth) wins
    lls = [[0.0, 0.0, 0.0]] * 50 + [[0.0, 2.0, 1.8]] * 10 + [[0.0, -2.0, 2.0]] * 40
    names = ["nominal", "A", "B"]
    rate = 3600.0 / (math.exp(10.0 - math.log(2)) * 1.0)  # h = 10 nats with M = 3
    plain = Detector(names, 1.0, false_alarms_per_hour=rate, warmup_s=0.0, isolation_nats=0.0)
    assert plain.h == pytest.approx(10.0)
    assert _stream(plain, lls).to == "A"  # first across h
    # (dt is 1 s here: give the isolation 20 samples, as 1 s gives 67 at the stand's rate)
    isolating = Detector(names, 1.0, false_alarms_per_hour=rate, warmup_s=0.0, isolation_wait_s=20.0)
    ev = _stream(isolating, lls)
    assert ev.to == "B" and ev.t_onset == pytest.approx(50.0) and ev.t_detect == pytest.approx(62.0)
    # and if it never isolates within the wait, the best separated one is declared
    hurried = Detector(names, 1.0, false_alarms_per_hour=rate, warmup_s=0.0, isolation_wait_s=1.0)
    assert _stream(hurried, lls).t_detect == pytest.approx(56.0)


def test_an_alarm_not_isolated_in_time_declares_the_one_with_the_most_evidence():
    # A and B both fit the change; A gains 10 nats on B over its first 10 samples, then B
    # wins back 6: A still has the more evidence (g), B the larger pairwise statistic
    # (G[B, A] = 6 against G[A, B] = 4); neither beats the other by the margin of 20 nats
    lls = ([[0.0, 0.0, 0.0]] * 50 + [[0.0, 3.0, 2.0]] * 10 + [[0.0, 2.0, 2.6]] * 10
           + [[0.0, 2.0, 2.0]] * 20)
    names = ["nominal", "A", "B"]
    rate = 3600.0 / (math.exp(10.0 - math.log(2)) * 1.0)  # h = 10 nats with M = 3
    det = Detector(names, 1.0, false_alarms_per_hour=rate, warmup_s=0.0, isolation_nats=20.0,
                   isolation_wait_s=25.0)
    ev = _stream(det, lls)
    assert ev.to == "A" and ev.t_detect == pytest.approx(79.0)  # A alarms at 54: 25 samples on
    assert ev.llr == pytest.approx(29 * 2.0 + 10 * 1.0)
    assert Detector(names, 1.0, false_alarms_per_hour=rate).iso_wait == 3.0  # ISOLATION_WAIT_S


@pytest.mark.parametrize("wait", [1.0, 3.0])
def test_a_model_in_force_that_fits_nowhere_is_declared_unexplained_after_its_own_wait(wait):
    # no alternative alarms (their log-likelihoods equal the model's); from sample 51 the
    # innovations are 3 times too large on 4 channels: v gains 7.6 nats a sample, h = 10 is
    # crossed at 52, and "unexplained" follows unexplained_wait_s later, not the isolation wait
    rate = 3600.0 / (math.exp(10.0) * 1.0)  # h = 10 nats with M = 2
    det = Detector(["nominal", "A"], 1.0, false_alarms_per_hour=rate, warmup_s=0.0, isolation_wait_s=20.0,
                   unexplained_wait_s=wait)
    st, ev = det.init(0.0), None
    for k in range(1, 80):
        w = np.tile([1.0, -1.0, 1.0, -1.0], (2, 1)) * (3.0 if k > 50 else 1.0)
        st, ev = det.step(st, np.zeros(2), float(k), k, w=w, logdet=np.zeros(2))
        if ev is not None:
            break
    assert (ev.from_, ev.to, ev.t_onset, ev.t_detect) == ("nominal", "unexplained", 50.0, 52.0 + wait)
    with pytest.raises(ConfigError, match="unexplained_wait_s must be >= 0 s"):
        Detector(["nominal", "A"], 1.0, unexplained_wait_s=-1.0)


def test_a_sentinel_that_fits_best_is_declared_unexplained_and_must_beat_the_bank_by_twice_the_margin():
    names = ["nominal", "A", "S"]  # S: a change outside the bank (a sentinel)
    # (dt is 1 s here: an isolation wait of 20 samples, as 1 s gives 67 at the stand's rate)
    rate = 3600.0 / (math.exp(10.0 - math.log(2)) * 1.0)  # h = 10 nats with M = 3
    det = Detector(names, 1.0, false_alarms_per_hour=rate, warmup_s=0.0, isolation_wait_s=20.0,
                   sentinel=[False, False, True])
    assert det.h_iso == pytest.approx(math.log(100.0))
    # S fits best: 1 nat per sample over A; without the flag S itself would be declared
    lls = [[0.0, 0.0, 0.0]] * 50 + [[0.0, 1.0, 2.0]] * 40
    plain = _stream(Detector(names, 1.0, false_alarms_per_hour=rate, warmup_s=0.0, isolation_wait_s=20.0), lls)
    ev = _stream(det, lls)
    assert plain.to == "S" and plain.t_detect == pytest.approx(55.0)  # G[S, A] >= ln 100 after 5 samples
    assert (ev.from_, ev.to) == ("nominal", "unexplained") and ev.t_onset == pytest.approx(50.0)
    assert ev.t_detect == pytest.approx(60.0)  # G[S, A] >= 2 ln 100 after 10 samples
    assert ev.llr == pytest.approx(20.0)  # the sentinel's evidence
    # a bank hypothesis that beats the sentinel by the margin is declared as usual
    lls = [[0.0, 0.0, 0.0]] * 50 + [[0.0, 2.0, 1.0]] * 40
    det = Detector(names, 1.0, false_alarms_per_hour=rate, warmup_s=0.0, isolation_wait_s=20.0,
                   sentinel=[False, False, True])
    ev = _stream(det, lls)
    assert ev.to == "A" and ev.t_detect == pytest.approx(55.0)
    with pytest.raises(ConfigError, match="initial model 'nominal' cannot be a sentinel"):
        Detector(names, 1.0, sentinel=[True, False, False])
    with pytest.raises(ConfigError, match=r"sentinel: one entry per hypothesis \(3\)"):
        Detector(names, 1.0, sentinel=[False, True])


def test_a_sized_alternative_detects_a_change_of_a_quarter_of_its_size():
    """A change of a quarter of its hypothesis' size with a strong signature (100 nats a
    sample at the hypothesis' size): at the prior's a = 1 every sample's increment has the
    mean 100 (1/4 - 1/2) = -25 nats, so the CUSUM, and with it the size estimate, restarts
    at every sample. The background size sums (never restarted) move the prior to where the
    recent samples put the size once they do so significantly, and the change is declared."""
    rng = np.random.default_rng(11)
    names, ms = ["nominal", "A"], 4
    s = np.full(ms, 5.0)  # A's signature: |s|^2 = 100
    # (dt is 1 s here: the test of the model in force waits 20 samples, not 1)
    det = Detector(names, 1.0, false_alarms_per_hour=_rate_for(10.0), warmup_s=0.0, settle_s=0.0,
                   unexplained_wait_s=20.0, sizable=[None, (0.1, 5.0)])
    st = det.init(0.0)
    ev = None
    for k in range(1, 301):
        w0 = rng.standard_normal(ms) + (0.25 * s if k > 200 else 0.0)  # the change at t = 201
        w = np.stack([w0, w0 - s])
        ll = -0.5 * (w * w).sum(1) - 0.5 * ms * math.log(2 * math.pi)
        st, ev = det.step(st, ll, float(k), k, w=w, logdet=np.zeros(2))
        if ev is not None:
            break
    assert ev is not None and (ev.from_, ev.to) == ("nominal", "A"), ev
    assert 201 <= ev.t_detect <= 212 and ev.t_onset >= 200, ev  # 3 nats a sample at a = 1/4: 4 at least


def test_nothing_is_declared_during_warm_up():
    lls = [[0.0, 5.0]] * 20  # overwhelming evidence from the first sample on
    det = Detector(["nominal", "A"], 1.0, false_alarms_per_hour=_rate_for(8.0), warmup_s=10.0)
    ev = _stream(det, lls)
    # statistics are held at zero up to the last warm-up sample (t = 9), which is the onset
    assert ev is not None and ev.t_detect == pytest.approx(11.0) and ev.t_onset == pytest.approx(9.0)


def test_replay_shows_its_progress_to_the_end_and_its_errors_in_order(tmp_path, capsys):
    """Replay decodes ahead in a thread: the progress bar still ends at 100 % with a
    newline, and a file that is not a recording fails with the reader's error."""
    from services.recording import RecordingError
    from services.replay import replay

    rep = replay(ROOT / "recordings" / "sensor-bias.mcap", progress=True)
    err = capsys.readouterr().err
    assert err.rstrip("\n").endswith("s") and "100%" in err.splitlines()[-1] and err.endswith("\n"), err[-200:]
    assert rep["metrics"]["samples"] == 16001
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="not a readable MCAP file"):
        replay(bad, progress=False)
    cut = tmp_path / "cut.mcap"  # its metadata reads (none); the decoder's thread meets the end
    raw = (ROOT / "recordings" / "sensor-bias.mcap").read_bytes()
    cut.write_bytes(raw[:len(raw) // 2])
    with pytest.raises(RecordingError, match="runs past the end"):
        replay(cut, progress=False)
