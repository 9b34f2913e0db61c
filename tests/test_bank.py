"""The filter bank against filterpy and scipy on linear models; properties."""
import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import solve_discrete_are
from scipy.stats import multivariate_normal

from kfbank import ConfigError, Hypothesis, Turbofan
from kfbank.bank import Bank, BankConfig
from kfbank.models._linear import LinearModel


def linear_model(seed=0, n=4, m=3):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A = A / (1.2 * max(abs(np.linalg.eigvals(A))))  # a stable discrete transition
    B = rng.normal(size=(n, 1))
    C = rng.normal(size=(m, n))
    Q = np.diag(rng.uniform(0.05, 0.2, n))
    R = np.diag(rng.uniform(0.1, 0.5, m))
    return LinearModel(A, B, C, Q=Q, R=R, discrete=True)


def data(model, K, seed=1, offset=None):
    rng = np.random.default_rng(seed)
    n, m = model.A.shape[0], model.C.shape[0]
    x = np.zeros(n)
    us, ys = [], []
    for k in range(K):
        u = np.array([np.sin(0.05 * k)])
        y = model.C @ x + rng.multivariate_normal(np.zeros(m), model.R)
        if offset is not None and k > K // 2:
            y = y + offset
        us.append(u); ys.append(y)
        x = model.A @ x + model.B @ u + rng.multivariate_normal(np.zeros(n), model.Q)
    return np.array(us), np.array(ys)


HYPS = (Hypothesis("nominal", "nominal"), Hypothesis("b0", "sensor_bias", "y0", 0.8),
        Hypothesis("b2", "sensor_bias", "y2", -0.6))


def test_ekf_mode_equals_filterpy_kalman_filter():
    mdl = linear_model()
    us, ys = data(mdl, 2000, offset=np.array([0.8, 0, 0]))
    bank = Bank(mdl, HYPS, 1.0, BankConfig(mode="ekf", input_hold="previous"))
    st_ = bank.init(us[0], ys[0])
    kfs = []
    for j, h in enumerate(HYPS):
        kf = KalmanFilter(dim_x=4, dim_z=3, dim_u=1)
        kf.F, kf.B, kf.H, kf.Q, kf.R = mdl.A, mdl.B, mdl.C, mdl.Q, mdl.R
        kf.x = st_.x[j].copy()
        kf.P = st_.P[j].copy()
        kfs.append(kf)
    bias = bank.params[:, 4 + 1:]  # sensor biases of each hypothesis
    worst_ll = worst_x = 0.0
    for k in range(1, len(ys)):
        st_, out = bank.step(st_, us[k], ys[k])
        for j, kf in enumerate(kfs):
            kf.predict(u=us[k - 1])
            kf.update(ys[k] - bias[j])
            worst_ll = max(worst_ll, abs(kf.log_likelihood - out.ll[j]))
            worst_x = max(worst_x, np.max(np.abs(kf.x - st_.x[j])))
            np.testing.assert_allclose(st_.P[j], kf.P, rtol=1e-9, atol=1e-12)
    assert worst_ll < 1e-9 and worst_x < 1e-9, (worst_ll, worst_x)


def test_constant_gain_mode_equals_filterpy_steady_state_update():
    mdl = linear_model(seed=4)
    us, ys = data(mdl, 1500, seed=5)
    bank = Bank(mdl, HYPS[:1], 1.0, BankConfig(mode="constant-gain", input_hold="previous"))
    P = solve_discrete_are(mdl.A.T, mdl.C.T, mdl.Q, mdl.R)
    S = mdl.C @ P @ mdl.C.T + mdl.R
    K = P @ mdl.C.T @ np.linalg.solve(S, np.eye(3))
    kf = KalmanFilter(dim_x=4, dim_z=3, dim_u=1)
    kf.F, kf.B, kf.H, kf.Q, kf.R = mdl.A, mdl.B, mdl.C, mdl.Q, mdl.R
    kf.K = K
    st_ = bank.init(us[0], ys[0])
    kf.x = st_.x[0].copy()
    for k in range(1, len(ys)):
        st_, out = bank.step(st_, us[k], ys[k])
        kf.predict(u=us[k - 1])
        nu = ys[k] - mdl.C @ kf.x
        kf.update_steadystate(ys[k])
        np.testing.assert_allclose(st_.x[0], kf.x, rtol=1e-10, atol=1e-10)
        assert out.ll[0] == pytest.approx(multivariate_normal(np.zeros(3), S).logpdf(nu), abs=1e-9)


def test_dropouts_update_with_the_channels_present_and_gaps_predict():
    mdl = linear_model(seed=2)
    us, ys = data(mdl, 50, seed=3)
    bank = Bank(mdl, HYPS, 1.0)
    st_ = bank.init(us[0], ys[0])
    y = ys[1].copy(); y[1] = np.nan
    st2, out = bank.step(st_, us[1], y)
    assert np.all(np.isnan(out.z[:, 1])) and np.all(np.isfinite(out.z[:, [0, 2]]))
    assert out.w.shape == (3, 2)
    # the reduced update is the Kalman update of the two channels with the band prior P
    P = bank.band_covariance(0)[0]
    H = mdl.C[[0, 2]]
    S = H @ P @ H.T + mdl.R[np.ix_([0, 2], [0, 2])]
    xp = mdl.A @ st_.x[0] + mdl.B @ ((us[0] + us[1]) / 2)
    nu = y[[0, 2]] - H @ xp
    np.testing.assert_allclose(st2.x[0], xp + P @ H.T @ np.linalg.solve(S, nu), rtol=1e-10)
    assert out.ll[0] == pytest.approx(multivariate_normal(np.zeros(2), S).logpdf(nu), abs=1e-10)
    # all missing: prediction only, zero log-likelihood increments
    st3, out3 = bank.step(st2, us[2], np.full(3, np.nan))
    assert np.all(out3.ll == 0) and not np.allclose(st3.x, st2.x)


@settings(max_examples=15, deadline=None, derandomize=True)
@given(perm=st.permutations(range(5)), mode=st.sampled_from(["constant-gain", "ekf"]))
def test_reordering_hypotheses_reorders_outputs_and_nothing_else(perm, mode):
    engine = Turbofan()
    hs = [h for h in engine.default_hypotheses() if h.name in (
        "nominal", "sensor_bias:T5:+5sigma", "flowmeter_bias:-2%", "health:hpc_eta:-2%", "sensor_bias:N1:-5sigma")]
    rng = np.random.default_rng(0)
    x = engine.equilibrium(1.6)
    u = np.array([1.6])
    y0 = engine.h(x[None], u[None], np.zeros((1, 19)))[0]
    ys = y0 + rng.normal(0, [engine.sensor_sigma[c.name] for c in engine.outputs], (20, 8))
    a = Bank(engine, hs, 0.015, BankConfig(mode=mode))
    b = Bank(engine, [hs[i] for i in perm], 0.015, BankConfig(mode=mode))
    sa, sb = a.init(u, ys[0]), b.init(u, ys[0])
    for y in ys[1:]:
        sa, oa = a.step(sa, u, y)
        sb, ob = b.step(sb, u, y)
        np.testing.assert_array_equal(ob.ll, oa.ll[list(perm)])
        np.testing.assert_array_equal(sb.x, sa.x[list(perm)])


def test_turbofan_bank_covariances_stay_symmetric_positive_definite():
    engine = Turbofan()
    hs = engine.default_hypotheses()[:4]
    bank = Bank(engine, hs, 0.015, BankConfig(mode="ekf"))
    x = engine.equilibrium(1.2)
    u = np.array([1.2])
    rng = np.random.default_rng(1)
    st_ = bank.init(u, engine.h(x[None], u[None], np.zeros((1, 19)))[0])
    for k in range(200):
        uk = u + 0.2 * np.sin(k / 20)
        y = engine.h(x[None], uk[None], np.zeros((1, 19)))[0] + rng.normal(0, 1, 8)
        st_, out = bank.step(st_, uk, y)
        np.testing.assert_array_equal(st_.P, np.swapaxes(st_.P, 1, 2))
        assert np.all(np.linalg.eigvalsh(st_.P) > -1e-9)


def test_the_compiled_step_equals_the_step_through_the_models_python_interface():
    """``Bank.step`` in constant gain runs one compiled call through the model's kernels
    (``models._compiled``); it gives the bits of the step through ``model.predict`` and
    ``model.h``, across gain-schedule band changes, dropouts, known effects and follow."""
    engine = Turbofan()
    hs = engine.default_hypotheses()[:6]
    rng = np.random.default_rng(7)
    p0 = engine.parameters(Hypothesis("nominal", "nominal"))[None]
    K = 600
    wf = 1.0 + 1.2 * np.clip(np.arange(K) / 400.0 - 0.1, 0.0, 1.0)  # a throttle ramp across bands
    x = engine.equilibrium(wf[0])[None]
    ys = np.empty((K, 8))
    for k in range(K):
        ys[k] = engine.h(x, wf[k:k + 1, None], p0)[0] + rng.normal(0, [engine.sensor_sigma[c.name] for c in engine.outputs])
        x = engine.predict(x, wf[k:k + 1, None], p0, 0.015)
    ys[rng.random((K, 8)) < 0.01] = np.nan  # dropouts
    a = Bank(engine, hs, 0.015, compiled=True)
    b = Bank(engine, hs, 0.015, compiled=False)
    sa, sb = a.init(wf[:1], ys[0]), b.init(wf[:1], ys[0])
    changes = dropouts = apart = 0
    for k in range(1, K):
        if k % 50 == 1:  # row 3 thrown off, bands away from row 0: then following it matters
            sa, sb = (s._replace(x=s.x + np.where(np.arange(6)[:, None] == 3, [[400.0, 0, 0, 0, 0]], 0.0))
                      for s in (sa, sb))
        kw = {}
        if k % 7 == 0:  # effects known to be in the data, as the gap workflow passes them
            kw["known"] = (rng.normal(0, 1.0, 5), rng.normal(0, 0.5, 8))
        if k % 5 == 0:
            kw["follow"] = (0, 3)
            apart += int(sa.band[0] != sa.band[3])
        mask = None if k % 11 else np.isfinite(ys[k])  # the mask given or taken from y
        band = sa.band
        sa, oa = a.step(sa, wf[k:k + 1], ys[k], mask, **kw)
        sb, ob = b.step(sb, wf[k:k + 1], ys[k], mask, **kw)
        changes += int(np.any(sa.band != band))
        dropouts += int(not np.isfinite(ys[k]).all())
        for f in ("ll", "nis", "z", "w", "logdet"):
            np.testing.assert_array_equal(getattr(oa, f), getattr(ob, f), err_msg=f"{f} at {k}")
        for f in ("x", "P", "band", "u"):
            np.testing.assert_array_equal(getattr(sa, f), getattr(sb, f), err_msg=f"{f} at {k}")
    assert changes >= 5 and dropouts >= 30 and apart >= 3, (changes, dropouts, apart)
    assert a._tb is not None and b._tb is None
    with pytest.raises(ConfigError, match="compiled"):
        Bank(engine, hs, 0.015, BankConfig(mode="ekf"), compiled=True)


def test_bad_config():
    with pytest.raises(ConfigError, match="bank mode"):
        BankConfig(mode="ukf")
    with pytest.raises(ConfigError, match="hysteresis"):
        BankConfig(band_width=1.0, hysteresis=2.0)


def test_dare_solutions_are_shared_by_identical_problems_only():
    """The process-wide DARE cache is keyed by the problem itself: the same matrices give
    the solution already found, any other problem its own (scipy's, to 1e-12)."""
    from scipy.linalg import solve_discrete_are

    from kfbank.bank._bank import _dare

    rng = np.random.default_rng(7)
    A = 0.9 * np.eye(3) + 0.05 * rng.normal(size=(3, 3))
    H, Q, R = rng.normal(size=(2, 3)), 0.1 * np.eye(3), np.eye(2)
    P = _dare(A, H, Q, R)
    assert _dare(A.copy(), H.copy(), Q.copy(), R.copy()) is P
    np.testing.assert_allclose(P, solve_discrete_are(A.T, H.T, Q, R), rtol=1e-12, atol=1e-12)
    A2 = A.copy()
    A2[0, 0] += 1e-9
    P2 = _dare(A2, H, Q, R)
    assert P2 is not P
    np.testing.assert_allclose(P2, solve_discrete_are(A2.T, H.T, Q, R), rtol=1e-12, atol=1e-12)
    assert not P.flags.writeable  # shared: nobody may change it in place


def test_the_doubling_dare_agrees_with_scipy_alone_or_together_and_falls_back_to_it(monkeypatch):
    """The bank's DARE solver (structure-preserving doubling, all problems at once) on
    the reference engine's linearization of every band at 67 Hz and 1 kHz: within 1e-12
    of scipy's solve_discrete_are, a smaller Riccati residual, and each problem's answer
    bit for bit the same alone as among the others; a problem the doubling does not
    finish goes to scipy."""
    from scipy.linalg import solve_discrete_are

    import kfbank.bank._bank as B
    from kfbank._linalg import symmetrize

    eng = Turbofan()
    for dt in (0.015, 0.001):
        bank = B.Bank(eng, eng.default_hypotheses(), dt)
        bank._linearize_bands(range(15, 51))
        lins = [bank._band_lin[b][2] for b in range(15, 51)]
        Ad, H, Q, R = (np.concatenate([lin[i] for lin in lins]) for i in (0, 2, 4, 5))
        B._DARE_CACHE.clear()
        X, stuck = B._sda(Ad, H, Q, R)
        assert stuck.size == 0
        ref = np.stack([symmetrize(solve_discrete_are(a.T, h.T, q, r)) for a, h, q, r in zip(Ad, H, Q, R)])
        assert np.max(np.abs(X - ref) / np.max(np.abs(ref), axis=(1, 2), keepdims=True)) < 1e-12

        def residual(P):
            S = H @ P @ np.swapaxes(H, 1, 2) + R
            K = Ad @ P @ np.swapaxes(H, 1, 2) @ np.linalg.inv(S)
            E = Ad @ P @ np.swapaxes(Ad, 1, 2) - K @ S @ np.swapaxes(K, 1, 2) + Q - P
            return np.max(np.abs(E)) / np.max(np.abs(P))

        assert residual(X) <= residual(ref)
        for j in (0, 17, len(Ad) - 1):  # alone: the same bits
            assert np.array_equal(B._sda(Ad[j:j + 1], H[j:j + 1], Q[j:j + 1], R[j:j + 1])[0][0], X[j])
    monkeypatch.setattr(B, "SDA_MAX_ITER", 1)
    B._DARE_CACHE.clear()
    P = B._dare_many(Ad[:2], H[:2], Q[:2], R[:2])
    for j in range(2):
        assert np.array_equal(P[j], symmetrize(solve_discrete_are(Ad[j].T, H[j].T, Q[j], R[j])))
    B._DARE_CACHE.clear()


def test_the_gain_table_filled_at_once_holds_what_band_by_band_gives():
    """Pipeline.prefill_gains fills the table with every band of the operating range
    before the first sample (the linearizations, DAREs and gains of all bands computed
    together): the same entries, bit for bit, as a table filled band by band when samples
    first need them; a dropout pattern is still computed when met."""
    from kfbank._pipeline import Pipeline, PipelineConfig
    import kfbank.bank._bank as B

    eng = Turbofan()
    full = (1 << len(eng.outputs)) - 1
    a = Pipeline(eng, eng.default_hypotheses(), PipelineConfig(dt=0.015))
    B._DARE_CACHE.clear()
    a.prefill_gains()
    lo, hi = a.bank.band_of(np.array(eng.operating_range))
    bands = np.arange(lo, hi + 1)
    assert a._table.used == len(bands)
    b = Pipeline(eng, eng.default_hypotheses(), PipelineConfig(dt=0.015))
    B._DARE_CACHE.clear()
    for band in bands[::-1]:  # one at a time, as samples meet them
        b._table.ensure(np.array([band]), full)
    for band in bands:
        sa, sb = a._table.slot_of[band - a._table.b_lo, full], b._table.slot_of[band - b._table.b_lo, full]
        assert sa >= 0 and sb >= 0
        for name in ("K", "W", "logdet", "sd"):
            assert np.array_equal(getattr(a._table, name)[sa], getattr(b._table, name)[sb]), (band, name)
    assert (a._table.slot_of[:, full - 1] < 0).all()  # a dropout pattern: not yet
