"""The truth simulator: determinism, integration accuracy, and the engine it simulates
checked against an independent implementation of ENGINE.md."""
import dataclasses

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from kfbank import ScenarioError, Turbofan
from kfbank.models import Hypothesis
from kfbank.sim import FUEL_VALVE, SCENARIOS, Change, Term, get_scenario, run_scenario, simulate

from independent_engine import OUT, IndependentEngine


def short(name, duration=40.0):
    return dataclasses.replace(get_scenario(name), duration=duration)


def test_same_seed_same_bytes_other_seed_other_noise():
    sc = short("sensor-bias", 8.0)
    a = run_scenario(sc, seed=5)
    b = run_scenario(sc, seed=5)
    c = run_scenario(sc, seed=6)
    assert a.y.tobytes() == b.y.tobytes() and a.u.tobytes() == b.u.tobytes()
    assert a.y.tobytes() != c.y.tobytes()


def test_batched_runs_equal_their_statistics_not_their_noise():
    sc = short("sensor-bias", 4.0)
    r = run_scenario(sc, runs=3, seed=2)
    assert r.y.shape == (3, len(r.t), 8)
    assert not np.array_equal(r.y[0], r.y[1])


def test_rk4_substeps_agree_with_a_tight_reference_integrator(engine):
    """Noise off: the 5 ms RK4 equals scipy's DOP853 at 1e-10 on the same held command."""
    dt = 0.015
    K = 400
    cmd = np.full((K, 1), 0.9)
    cmd[100:] = 2.2  # a slam
    res = simulate(engine, cmd, dt, noise=False, actuator=FUEL_VALVE)
    z = np.concatenate([engine.equilibrium(0.9), [0.9]])

    def rhs(t, zz, c):
        rate = np.clip((c - zz[5]) / 0.1, -2.25, 2.25)
        xd = engine.f(zz[None, :5], np.array([[zz[5]]]), np.zeros((1, 19)))[0]
        return np.concatenate([xd, [rate]])

    ref = [z[:5].copy()]
    for k in range(K - 1):
        sol = solve_ivp(rhs, (0, dt), z, args=(cmd[k, 0],), method="DOP853", rtol=1e-10, atol=1e-8)
        z = sol.y[:, -1]
        ref.append(z[:5].copy())
    ref = np.array(ref)
    err = np.max(np.abs(res.x[0] - ref), axis=0)
    assert np.all(err < [0.02, 0.02, 0.01, 0.01, 0.01]), err  # rpm, degR: far below noise


def test_simulated_samples_reproduced_by_an_independent_engine_within_noise(engine):
    """ENGINE.md's Done-when: an independent implementation fed the recorded Wf reproduces
    the recorded outputs within noise."""
    sc = short("nominal-cycle", 130.0)  # idle, slam to take-off, hold, chop
    run = run_scenario(sc, seed=11)
    wf = run.u[0, :, 0]
    y = run.y[0]
    ind = IndependentEngine()
    # start from the first sample, as a user would (sensor states at their reading)
    z0 = np.array([y[0, 0], y[0, 1], y[0, 3], y[0, 5], y[0, 6]])
    yi = ind.run(wf, run.dt, z0)
    resid = y - yi
    sig = np.array([engine.sensor_sigma[o] for o in OUT])
    skip = int(5.0 / run.dt)  # initial transient of the start from noisy readings
    rms = np.sqrt(np.mean(resid[skip:] ** 2, axis=0))
    bias = np.abs(np.mean(resid[skip:], axis=0))
    # open loop, the process noise random-walks the spools (about 7 rpm on N2 at low power)
    # and the flowmeter noise enters through D; everything else is sensor noise
    assert np.all(rms < 2.0 * sig), dict(zip(OUT, rms / sig))
    assert np.all(bias < 0.6 * sig), dict(zip(OUT, bias / sig))


def test_changes_and_terms_switch_on_when_scripted(engine):
    cmd = np.full((400, 1), 1.5)
    hyp = Hypothesis("sensor_bias:T5:+20", "sensor_bias", "T5", 20.0)
    res = simulate(engine, cmd, 0.015, noise=False, changes=[Change(hyp, 2.0, 4.0)])
    k2, k4 = int(round(2.0 / 0.015)), int(round(4.0 / 0.015))
    j = OUT.index("T5")
    base = res.y[0, 0, j]
    assert res.y[0, k2 - 1, j] == pytest.approx(base, abs=0.02)
    assert res.y[0, k2 + 1, j] == pytest.approx(base + 20, abs=0.02)
    assert res.y[0, k4 + 1, j] == pytest.approx(base, abs=0.02)
    assert [e["kind"] for e in res.truth] == ["fault_onset", "fault_clear"]

    step = Term("d(N2)/dt", "step", -150.0, 1.0)
    res2 = simulate(engine, cmd, 0.015, noise=False, terms=[step])
    n2 = res2.y[0, :, 1]
    assert n2[60] == pytest.approx(n2[0], abs=1e-6) and n2[-1] < n2[0] - 15
    assert res2.truth[0]["kind"] == "hidden_effect" and res2.truth[0]["detail"]["term"] == "step(t-1)"

    ramp = Change(Hypothesis("hpc", "health", "hpc_eta", -0.5), 1.0, ramp=True)  # -0.5 %/s
    res3 = simulate(engine, cmd, 0.015, noise=False, changes=[ramp])
    nominal = simulate(engine, cmd, 0.015, noise=False)
    dn2 = res3.y[0, :, 1] - nominal.y[0, :, 1]
    k1 = int(round(1.0 / 0.015))
    assert np.all(dn2[: k1 + 1] == 0.0)
    # the ramp grows: the N2 deficit keeps growing (L_N2 = +180 rpm/s per % of hpc_eta)
    assert dn2[-1] < dn2[k1 + 100] < dn2[k1 + 10] < 0


def test_flowmeter_bias_means_less_fuel_burned():
    e = Turbofan()
    cmd = np.full((300, 1), 1.5)
    hyp = Hypothesis("fm", "input_bias", "Wf", 0.05)
    res = simulate(e, cmd, 0.015, noise=False, changes=[Change(hyp, 1.0)], actuator=FUEL_VALVE)
    # measured Wf reads 0.05 high; the valve still delivers 1.5, so speeds stay put
    assert res.u[0, -1, 0] == pytest.approx(1.55, abs=1e-6)
    assert res.y[0, -1, 0] == pytest.approx(res.y[0, 0, 0], abs=1e-3)


def test_bad_scenarios_and_terms():
    with pytest.raises(ScenarioError, match="unknown scenario 'nope'"):
        get_scenario("nope")
    with pytest.raises(ScenarioError, match="no state 'N3'"):
        simulate(Turbofan(), np.ones((3, 1)), 0.015, terms=[Term("d(N3)/dt", "step", 1.0)])
    with pytest.raises(ScenarioError, match="term kind"):
        Term("N1", "wiggle", 1.0)
    with pytest.raises(ScenarioError, match="measured input and the engine's must be > 0 s"):
        simulate(Turbofan(), np.ones((3, 1)), 0.015, terms=[Term("Wf", "lag", 0.0)])
    with pytest.raises(ScenarioError, match="2 lag terms on Ps3"):
        simulate(Turbofan(), np.ones((3, 1)), 0.015, terms=[Term("Ps3", "lag", 0.1), Term("Ps3", "lag", 0.2)])


def test_a_lag_of_the_input_delays_the_engine_not_the_flowmeter():
    """Term("Wf", "lag", tau): the engine burns the measured fuel flow through a lag; the
    flowmeter reads the flow at once, the speeds follow later, and settle where they would."""
    e = Turbofan()
    cmd = np.full((400, 1), 1.2)
    cmd[100:] = 1.4
    plain = simulate(e, cmd, 0.015, noise=False)
    lag = simulate(e, cmd, 0.015, noise=False, terms=[Term("Wf", "lag", 0.2)])
    np.testing.assert_array_equal(lag.u, plain.u)
    np.testing.assert_array_equal(lag.y[0, :100], plain.y[0, :100])  # before the step
    rise = lambda r: r.y[0, 110, 1] - r.y[0, 100, 1]  # noqa: E731  N2, 0.15 s after the step
    assert 0.0 < rise(lag) < 0.6 * rise(plain)
    assert lag.y[0, -1, 1] == pytest.approx(plain.y[0, -1, 1], abs=2.0)


def test_scenarios_cover_each_fault_family_and_a_hidden_effect():
    kinds = {c.hypothesis.kind for sc in SCENARIOS.values() for c in sc.changes}
    assert {"sensor_bias", "input_bias", "health"} <= kinds
    assert any(sc.terms for sc in SCENARIOS.values())
    nom = SCENARIOS["nominal-cycle"]
    assert nom.duration >= 600 and not nom.changes and not nom.terms


@pytest.mark.parametrize("dt", [0.001, 0.02, 0.05])
def test_any_sample_time(dt):
    sc = short("sensor-bias", 3.0)
    r = run_scenario(sc, dt=dt)
    assert len(r.t) == int(round(3.0 / dt)) + 1
    assert np.all(np.isfinite(r.y))
