"""The reference engine against the published NASA data (ENGINE.md)."""
import json
from importlib import resources

import numpy as np
import pytest
from scipy.signal import cont2discrete

from kfbank import DimensionError, Hypothesis, HypothesisError, Turbofan
from kfbank.models import dump_hypotheses, load_hypotheses, zoh

OUT = ["N1", "N2", "P25", "T25", "Ps3", "T3", "T5", "Fn"]
COL = {"N1": 0, "N2": 1, "P25": 4, "T25": 5, "Ps3": 6, "T3": 7, "T5": 9, "Fn": 12}


def sls_models():
    data = json.loads(resources.files("kfbank").joinpath("data/ttectra_linear_models.json").read_text())
    return [m for m in data["models"] if m["alt_ft"] == 0 and m["mach"] == 0 and m["dT_amb_degR"] == 0]


@pytest.mark.parametrize("m", sls_models(), ids=lambda m: m["tag"])
def test_equilibrium_reproduces_published_trims(engine, m):
    x = engine.equilibrium(m["u_trim"])
    y = engine.h(x[None], np.array([[m["u_trim"]]]), np.zeros((1, 19)))[0]
    y_pub = np.array([m["y_trim"][COL[o]] for o in OUT])
    # PC21 sits below the schedule clamp (30.05 % > 30.048 %): the interpolated trims there
    # are those at 30.05 %, which moves Fn by 0.3 lbf of 1684.
    rel = 3e-4 if m["nf_corrected_pct"] < 30.05 else 1e-5
    np.testing.assert_allclose(x[:2], m["x_trim"], rtol=rel)
    np.testing.assert_allclose(y, y_pub, rtol=rel)
    # the equilibrium really is one: zero derivatives
    f = engine.f(x[None], np.array([[m["u_trim"]]]), np.zeros((1, 19)))[0]
    np.testing.assert_allclose(f, 0.0, atol=1e-6)


@pytest.mark.parametrize("m", sls_models(), ids=lambda m: m["tag"])
def test_frozen_jacobians_reproduce_published_ABCD(engine, m):
    # at the published operating point; sigma = 100 N1 / 5222.27 lands on the knot up to
    # the rounding of the published N1 and nf (about 5e-5 %), except PC21 below the 30.05 % clamp
    x = np.zeros((1, 5))
    x[0, :2] = m["x_trim"]
    Fx, Fu, Hx, Hu = engine.jacobians(x, np.array([[m["u_trim"]]]), np.zeros((1, 19)))
    rel = 5e-4 if m["nf_corrected_pct"] < 30.05 else 2e-5

    def close(actual, published):
        published = np.asarray(published, float)
        # relative to each row's largest entry: tiny cross terms carry the same absolute
        # rounding as the large ones
        scale = np.max(np.abs(published), axis=-1, keepdims=True) if published.ndim > 1 else np.abs(published)
        assert np.all(np.abs(actual - published) <= rel * scale + 1e-12), (actual, published)

    close(Fx[0, :2, :2], m["A"])
    close(Fu[0, :2, 0], m["B"])
    C = np.array([m["C"][COL[o]] for o in OUT])
    D = np.array([m["D"][COL[o]] for o in OUT])
    temps = [OUT.index(o) for o in ("T25", "T3", "T5")]
    others = [i for i in range(8) if i not in temps]
    close(Hx[0, others, :2], C[others])
    close(Hu[0, others, 0], D[others])
    # sensor lag: T_sensed' = (C x + D u - T_sensed) / 0.7
    close(Fx[0, 2:, :2], C[temps] / 0.7)
    close(Fu[0, 2:, 0], D[temps] / 0.7)
    np.testing.assert_allclose(Fx[0, 2:, 2:], -np.eye(3) / 0.7)
    np.testing.assert_allclose(Hx[0, temps, 2:], np.eye(3))


def test_jacobians_match_finite_differences_between_knots(engine):
    """Away from the knots the frozen Jacobian is the derivative at fixed sigma."""
    rng = np.random.default_rng(3)
    for wf in (0.6, 1.4, 2.3):
        x = engine.equilibrium(wf)[None] + rng.normal(0, [5, 5, 1, 1, 1])
        u = np.array([[wf]])
        p = np.zeros((1, 19))
        Fx, Fu, Hx, Hu = engine.jacobians(x, u, p)
        eps = 1e-3
        for j in range(1, 5):  # N2 and the sensor states do not move the schedule
            dx = np.zeros((1, 5)); dx[0, j] = eps
            fd = (engine.f(x + dx, u, p) - engine.f(x - dx, u, p)) / (2 * eps)
            np.testing.assert_allclose(fd[0], Fx[0, :, j], rtol=1e-6, atol=1e-9)
        fd = (engine.f(x, u + eps, p) - engine.f(x, u - eps, p)) / (2 * eps)
        np.testing.assert_allclose(fd[0], Fu[0, :, 0], rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("dt", [0.001, 0.015, 0.02, 0.1])
def test_zoh_equals_scipy_matrix_exponential(engine, dt):
    x = engine.equilibrium(1.7)[None]
    Fx, Fu, Hx, Hu = engine.jacobians(x, np.array([[1.7]]), np.zeros((1, 19)))
    Ad, Bd = zoh(Fx[0], Fu[0], dt)
    ref = cont2discrete((Fx[0], Fu[0], Hx[0], Hu[0]), dt, method="zoh")
    np.testing.assert_allclose(Ad, ref[0], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(Bd, ref[1], rtol=1e-12, atol=1e-14)
    # batched over the bank axis
    Ad2, Bd2 = zoh(np.stack([Fx[0]] * 3), np.stack([Fu[0]] * 3), dt)
    np.testing.assert_allclose(Ad2[2], Ad, rtol=0, atol=0)


def test_default_catalog_names_and_sizes(engine):
    hs = engine.default_hypotheses()
    names = [h.name for h in hs]
    assert len(hs) == 29 and len(set(names)) == 29
    assert names[0] == "nominal"
    for o in OUT:
        assert f"sensor_bias:{o}:+5sigma" in names and f"sensor_bias:{o}:-5sigma" in names
    assert "flowmeter_bias:+2%" in names and "flowmeter_bias:-2%" in names
    for sc in ("fan_eta", "fan_flow", "booster_eta", "booster_flow", "hpc_eta", "hpc_flow",
               "hpt_eta", "hpt_flow", "lpt_eta", "lpt_flow"):
        assert f"health:{sc}:-2%" in names
    by = {h.name: h for h in hs}
    assert by["sensor_bias:T5:+5sigma"].size == pytest.approx(5 * 3.1)
    assert by["sensor_bias:Fn:-5sigma"].size == pytest.approx(-5 * 55)
    assert by["flowmeter_bias:+2%"].size == pytest.approx(0.02 * 2.86628)


def test_each_hypothesis_moves_outputs_in_the_direction_of_its_data(engine):
    health = json.loads(resources.files("kfbank").joinpath("data/health_influence.json").read_text())
    hdir = {p["name"]: p for p in health["parameters"]}
    x = engine.equilibrium(2.2)[None]
    u = np.array([[2.2]])
    p0 = np.zeros((1, 19))
    f0, y0, yt0 = engine.f(x, u, p0)[0], engine.h(x, u, p0)[0], engine.true_outputs(x, u, p0)[0]
    Fx, Fu, Hx, Hu = engine.jacobians(x, u, p0)
    for hyp in engine.default_hypotheses():
        p = engine.parameters(hyp)[None]
        df = engine.f(x, u, p)[0] - f0
        dy = engine.h(x, u, p)[0] - y0
        dyt = engine.true_outputs(x, u, p)[0] - yt0
        if hyp.kind == "nominal":
            assert not np.any(df) and not np.any(dy)
        elif hyp.kind == "sensor_bias":
            j = OUT.index(hyp.target)
            expect = np.zeros(8); expect[j] = hyp.size
            np.testing.assert_allclose(dy, expect, atol=1e-9)
            assert not np.any(df)
        elif hyp.kind == "input_bias":
            # the flowmeter reads high: less fuel burns than measured
            np.testing.assert_allclose(df[:2], -Fu[0, :2, 0] * hyp.size, rtol=1e-9)
            assert hyp.size > 0 and np.all(df[:2] < 0) or hyp.size < 0 and np.all(df[:2] > 0)
        elif hyp.kind == "health":
            d = hdir[hyp.target]
            np.testing.assert_allclose(df[:2], [d["L"]["N1"] * hyp.size, d["L"]["N2"] * hyp.size], atol=1e-9)
            for o in ("P25", "T25", "Ps3", "T3", "T5", "Fn"):
                assert dyt[OUT.index(o)] == pytest.approx(d["M"][o] * hyp.size, abs=1e-9)
            # temperatures: through the 0.7 s sensor lag, not instantly
            for k, o in enumerate(("T25", "T3", "T5")):
                assert df[2 + k] == pytest.approx(d["M"][o] * hyp.size / 0.7, abs=1e-9)
                assert dy[OUT.index(o)] == 0.0


def test_control_grade_profile(engine):
    cg = Turbofan(noise="control-grade")
    assert cg.sensor_sigma["N1"] == pytest.approx(0.0025 * 5222.27)
    assert cg.sensor_sigma["Ps3"] == pytest.approx(0.005 * 415.036)
    assert cg.sensor_sigma["T5"] == pytest.approx(0.0075 * 1554.82)
    assert cg.sensor_sigma["Fn"] == engine.sensor_sigma["Fn"]
    assert cg.digest() != engine.digest()
    with pytest.raises(ValueError, match="noise profile"):
        Turbofan(noise="lab")


def test_wrong_shapes_are_rejected_with_the_argument_name(engine):
    with pytest.raises(DimensionError, match=r"^x: expected shape \(any, 5\)"):
        engine.f(np.zeros(5), np.zeros((1, 1)), np.zeros((1, 19)))
    with pytest.raises(DimensionError, match=r"^u: "):
        engine.h(np.zeros((2, 5)), np.zeros((1, 1)), np.zeros((2, 19)))
    with pytest.raises(DimensionError, match=r"^p: "):
        engine.jacobians(np.zeros((1, 5)), np.zeros((1, 1)), np.zeros((1, 18)))


def test_hypothesis_errors_name_what_is_wrong(engine):
    with pytest.raises(HypothesisError, match="unknown sensor 'T9'"):
        engine.parameters(Hypothesis("x", "sensor_bias", "T9", 1.0))
    with pytest.raises(HypothesisError, match="kind must be one of"):
        Hypothesis("x", "explode", "T5", 1.0)
    with pytest.raises(HypothesisError, match="finite"):
        Hypothesis("x", "sensor_bias", "T5", float("nan"))


@pytest.mark.parametrize("suffix", [".json", ".toml"])
def test_hypothesis_files_round_trip(engine, tmp_path, suffix):
    hs = engine.default_hypotheses()
    path = tmp_path / f"bank{suffix}"
    dump_hypotheses(hs, path)
    assert load_hypotheses(path) == hs


def test_bad_hypothesis_files(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"hypotheses": [{"name": "a", "kind": "nominal"}, {"name": "a", "kind": "nominal"}]}')
    with pytest.raises(HypothesisError, match="duplicate"):
        load_hypotheses(bad)
    bad.write_text('{"hypotheses": [{"name": "a", "kind": "nominal", "code": "__import__"}]}')
    with pytest.raises(HypothesisError, match="unknown field"):
        load_hypotheses(bad)
    bad.write_text("not json")
    with pytest.raises(HypothesisError, match="not valid"):
        load_hypotheses(bad)
    with pytest.raises(HypothesisError, match="cannot read"):
        load_hypotheses(tmp_path / "missing.toml")
