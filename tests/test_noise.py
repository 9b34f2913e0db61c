"""ENGINE.md's two sensor noise profiles, selectable end to end: the noise measured from a
recording alone (kfbank.models.check_noise), a model file's profile, the node's config,
and `kfbank simulate` / `replay` / `node` with --noise."""
import json

import numpy as np
import pytest

from kfbank import ConfigError, Turbofan
from kfbank.models import (
    NOISE_PROFILES,
    check_noise,
    load_model,
    make_engine,
    measure_noise,
    model_from_data,
    noise_profiles,
    noise_spec,
)

from conftest import run_cli
from independent_engine import OUT, sensor_sigma, stand_run


def test_measure_noise_finds_white_noise_under_a_slow_signal_a_slam_and_gaps():
    """Second differences over consecutive samples, robust to a jump: each column's sigma
    within 5 %, on 3000 samples of a sine, a ramp, a step of 400 sigma and a 2 s gap."""
    rng = np.random.default_rng(3)
    dt = 0.015
    t = np.arange(3000) * dt
    t[1500:] += 2.0  # a gap in time: the triples across it are left out
    sig = np.array([2.6, 0.066, 55.0])
    clean = np.stack([1000 * np.sin(0.3 * t), 0.5 * t, np.where(t > 20, 400 * 55.0, 0.0)], axis=1)
    Y = clean + rng.normal(0.0, sig, (3000, 3))
    got = measure_noise(t, Y)
    np.testing.assert_allclose(got, sig, rtol=0.05)
    Y[::2, 1] = np.nan  # every other reading missing: no triple left in that column
    got = measure_noise(t, Y)
    assert np.isnan(got[1]) and np.isfinite(got[[0, 2]]).all()
    with pytest.raises(ValueError, match="samples, channels"):
        measure_noise(t, Y[:10])


@pytest.mark.parametrize("noise", NOISE_PROFILES)
def test_check_noise_tells_the_independent_stands_profile_from_its_first_samples(noise):
    """On the independent stand's readings (its own noise, sigmas from its own take-off
    trims) the first 2000 samples name the profile they were made with, fit it on every
    channel, and miss the other on every channel but the load cell's (the same in both)."""
    us, ys = stand_run(30.0, 0.015, seed=11, noise=noise)
    check = check_noise(np.arange(len(us)) * 0.015, np.round(ys, 4), OUT, noise_profiles(Turbofan()))
    assert check.best == noise and check.mismatched(noise) == {}
    other = next(p for p in NOISE_PROFILES if p != noise)
    assert set(check.mismatched(other)) == set(OUT) - {"Fn"}
    for ch, r in check.ratios[other].items():
        if ch != "Fn":  # control-grade is 3 to 5 times as noisy
            assert (r > 3.0) if noise == "control-grade" else (r < 1 / 3.0), (ch, r)
    d = check.to_dict(other)
    assert d["profile"] == other and d["best"] == noise and "--noise " + noise in d["warning"]
    assert check.to_dict(noise)["warning"] is None


def test_the_engines_control_grade_sigmas_are_the_independent_stands():
    """ENGINE.md's fractions of take-off, computed by kfbank and by the independent stand
    from the packaged data each its own way."""
    ours = Turbofan(noise="control-grade").sensor_sigma
    theirs = sensor_sigma("control-grade")
    for o in OUT:
        assert ours[o] == pytest.approx(theirs[o], rel=1e-12), o


def test_a_model_files_noise_profile_is_data_and_a_flag_overrides_it(tmp_path):
    """model.json says the profile it was made with; its digest is checked at that
    profile, and the model can be run at another; a profile that is not ENGINE.md's is an
    error naming it."""
    cg = Turbofan(noise="control-grade")
    data = {"base": cg.name, "base_digest": cg.digest(), "noise": "control-grade", "terms": []}
    assert model_from_data(data).base.noise == "control-grade"
    assert model_from_data(data, noise="test-stand").base.noise == "test-stand"
    old = {"base": cg.name, "base_digest": Turbofan().digest(), "terms": []}  # made before the key existed
    assert model_from_data(old).base.noise == "test-stand"
    assert model_from_data(old, noise="control-grade").base.noise == "control-grade"
    with pytest.raises(ConfigError, match="digest"):  # a test-stand digest that says control-grade
        model_from_data({**old, "noise": "control-grade"})
    with pytest.raises(ConfigError, match="'noise' must be one of test-stand, control-grade or a table of channel "
                                          "sigmas, got 'lab'"):
        model_from_data({**data, "noise": "lab"})
    with pytest.raises(ConfigError, match="model file: noise: unknown channel 'N9'"):
        model_from_data({**data, "noise": {"N9": 1.0}})
    p = tmp_path / "model.json"
    p.write_text(json.dumps(data))
    assert load_model(p).base.noise == "control-grade"
    assert make_engine(p, noise="test-stand").base.noise == "test-stand"
    assert make_engine(None).noise == "test-stand" and make_engine(None, noise="control-grade").noise == "control-grade"
    prof = noise_profiles(load_model(p))
    assert set(prof) == set(NOISE_PROFILES)
    np.testing.assert_array_equal(prof["control-grade"], [cg.sensor_sigma[o] for o in OUT])


def test_a_stands_own_noise_is_a_table_of_sigmas_checked_and_kept_in_the_digest():
    """Channels not in the table keep their test-stand sigmas; the profiles' digests are
    what they were; a wrong channel or sigma is an error naming it; a model file holds the
    table (noise_spec) and makes the same model again."""
    own = Turbofan(noise={"N1": 4.0, "T5": 6.5, "Wf": 0.004})
    ts = Turbofan()
    assert own.noise == "custom" and own.sensor_sigma["N1"] == 4.0 and own.input_sigma["Wf"] == 0.004
    assert own.sensor_sigma["N2"] == ts.sensor_sigma["N2"] == 7.3
    assert [h.size for h in own.default_hypotheses() if h.name == "sensor_bias:T5:+5sigma"] == [5 * 6.5]
    assert len({own.digest(), ts.digest(), Turbofan(noise="control-grade").digest(),
                Turbofan(noise={"N1": 4.5}).digest()}) == 4
    assert noise_spec(ts) == "test-stand" and noise_spec(own)["T5"] == 6.5
    again = make_engine(None, noise=noise_spec(own))
    assert again.digest() == own.digest()
    data = {"base": own.name, "base_digest": own.digest(), "noise": noise_spec(own), "terms": []}
    assert model_from_data(json.loads(json.dumps(data))).base.digest() == own.digest()
    assert set(noise_profiles(own)) == {*NOISE_PROFILES, "custom"}
    for bad, msg in (({"N9": 1.0}, "unknown channel 'N9'"), ({"N1": 0.0}, "sigma of N1 must be a positive number"),
                     ({"P25": "x"}, "sigma of P25"), ({"Fn": True}, "sigma of Fn"), ({"T3": float("nan")}, "T3")):
        with pytest.raises(ConfigError, match=msg):
            Turbofan(noise=bad)


def test_the_node_config_takes_a_noise_profile_or_a_table_and_rejects_others(tmp_path):
    from services.config import load_config

    assert load_config().noise == ""
    assert load_config(noise="control-grade").noise == "control-grade"
    bad = tmp_path / "node.toml"
    bad.write_text('noise = "lab-grade"\n')
    with pytest.raises(ConfigError, match="noise must be one of test-stand, control-grade.*'lab-grade'"):
        load_config(bad)
    table = tmp_path / "own.toml"
    table.write_text("[noise]\nN1 = 4\nT5 = 6.5\n")
    assert load_config(table).noise == {"N1": 4.0, "T5": 6.5}
    table.write_text("[noise]\nN7 = 4\n")
    with pytest.raises(ConfigError, match="noise: unknown channel 'N7'"):
        load_config(table)
    r = run_cli("node", "--noise", "control-grade", "--print-config")
    assert r.returncode == 0 and 'noise = "control-grade"' in r.stdout, r.stderr
    r = run_cli("node", "--noise", "lab", "--print-config")
    assert r.returncode == 2 and "invalid choice: 'lab'" in r.stderr


def test_simulate_with_control_grade_noise_and_replay_takes_the_profile_from_the_recording(tmp_path):
    """`kfbank simulate --noise control-grade` writes the profile into the recording's
    metadata (inspect measures it); replay runs with it (no flag), declares the health change right and raises
    no false alarm; forced to the test-stand profile it warns, naming the one that fits,
    and raises false alarms (what a user without the warning would see)."""
    rec = tmp_path / "cg.mcap"
    r = run_cli("simulate", "--scenario", "health-change", "--out", str(rec), "--noise", "control-grade")
    assert r.returncode == 0 and "control-grade noise" in r.stdout, r.stderr
    r = run_cli("inspect", str(rec))  # the per-channel noise, and the profile it fits
    assert r.returncode == 0 and "sensor noise: the reference engine's control-grade profile" in r.stdout, r.stdout
    n1 = next(line.split() for line in r.stdout.splitlines() if line.split()[:1] == ["N1"])
    assert float(n1[4]) == pytest.approx(Turbofan(noise="control-grade").sensor_sigma["N1"], rel=0.1), n1
    rep_path = tmp_path / "rep.json"
    r = run_cli("replay", str(rec), "--report", str(rep_path))
    assert r.returncode == 0 and "WARNING" not in r.stdout, r.stdout + r.stderr
    rep = json.loads(rep_path.read_text())
    assert rep["model"]["noise"] == "control-grade"
    assert rep["metrics"]["noise"]["source"] == "recording" and rep["metrics"]["noise"]["mismatched"] == []
    assert [d["to"] for d in rep["detections"]] == ["health:hpc_eta:-2%"]
    assert rep["metrics"]["false_alarms"] == 0 and rep["metrics"]["changes"][0]["isolated"] is True
    r = run_cli("replay", str(rec), "--noise", "test-stand", "--report", str(rep_path))
    assert r.returncode == 0
    assert "WARNING: the sensor noise measured on 2000 samples is not the test-stand profile's" in r.stdout
    assert "the control-grade profile fits it (--noise control-grade)" in r.stdout
    rep = json.loads(rep_path.read_text())
    assert rep["metrics"]["noise"]["source"] == "given" and rep["metrics"]["false_alarms"] > 0
    r = run_cli("replay", str(rec), "--noise", "lab")
    assert r.returncode == 2 and "argument --noise: invalid choice: 'lab'" in r.stderr
