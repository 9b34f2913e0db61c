"""Filter-bank speed: (a) the default 29-hypothesis bank (33 filters with the engine's 4
sentinels) on the reference engine, streaming (per sample) and offline replay
(throughput); (b) a synthetic bank of 16 linear filters, 6 states, 4 outputs, beside
filterpy's MMAEFilterBank on the same data, with the agreement of their log-likelihoods.
Medians of repeated runs (the speed-up: the median ratio of runs of the two banks in turn);
ends with one JSON line.

Targets (issue 3): (b) at least 150x faster than filterpy per sample with the same
answers; (a) replay at least 2000x real time at 67 Hz.
"""
import numpy as np
from filterpy.kalman import KalmanFilter, MMAEFilterBank
from scipy.linalg import solve_discrete_are
from threadpoolctl import threadpool_limits

from _common import ROOT, args, emit, limit_blas_threads, median_time, paired_times, row, verdict

from kfbank import Hypothesis, Turbofan
from kfbank._pipeline import Pipeline
from kfbank._samples import decode_sample, decode_samples
from kfbank.bank import Bank, BankConfig
from kfbank.bank import _bank
from kfbank.models._linear import LinearModel
from services.recording import iter_message_blocks, iter_messages
from services.replay import replay


def synthetic(seed=0, n=6, m=4, M=16):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A = 0.95 * A / max(abs(np.linalg.eigvals(A)))
    B = rng.normal(size=(n, 1))
    C = rng.normal(size=(m, n))
    Q = 0.01 * np.eye(n)
    R = 0.1 * np.eye(m)
    model = LinearModel(A, B, C, Q=Q, R=R, discrete=True, states=[f"x{i}" for i in range(n)])
    hyps = [Hypothesis("nominal", "nominal")] + [
        Hypothesis(f"x{i % n}:{'+' if i % 2 else '-'}", "state_offset", f"x{i % n}", (0.3 if i % 2 else -0.3))
        for i in range(1, M)]
    return model, hyps


def simulate_linear(model, T, seed=1):
    rng = np.random.default_rng(seed)
    n, m = model.A.shape[0], model.C.shape[0]
    x = np.zeros(n)
    us, ys = np.zeros((T, 1)), np.zeros((T, m))
    for k in range(T):
        us[k] = np.sin(0.02 * k)
        ys[k] = model.C @ x + rng.normal(0, np.sqrt(np.diag(model.R)))
        x = model.A @ x + model.B @ us[k] + rng.normal(0, np.sqrt(np.diag(model.Q)))
    return us, ys


def filterpy_bank(model, hyps, x0):
    P = solve_discrete_are(model.A.T, model.C.T, model.Q, model.R)  # steady-state prior
    S = model.C @ P @ model.C.T + model.R
    K = P @ model.C.T @ np.linalg.solve(S, np.eye(len(S)))
    Ppost = (np.eye(len(P)) - K @ model.C) @ P
    filters = []
    for h in hyps:
        kf = KalmanFilter(dim_x=model.A.shape[0], dim_z=model.C.shape[0], dim_u=2)
        p = model.parameters(h)
        dx = p[1:1 + model.A.shape[0]]
        kf.F, kf.H, kf.Q, kf.R = model.A, model.C, model.Q, model.R
        kf.B = np.column_stack([model.B, dx])  # the state offset as a constant input
        kf.x = x0.copy()
        kf.P = Ppost.copy()
        filters.append(kf)
    return MMAEFilterBank(filters, np.full(len(hyps), 1.0 / len(hyps)), model.A.shape[0])


BLAS_LIMIT = limit_blas_threads()  # as `kfbank replay` runs


def main():
    a = args(__doc__)
    T = 500 if a.quick else 3000
    reps = 5 if a.quick else 9
    print("bank benchmark" + (" (quick)" if a.quick else ""))
    print(f"  {'figure':<44} {'kfbank':>22}   {'peer':<26} verdict")

    # (b) synthetic linear bank vs filterpy
    model, hyps = synthetic()
    us, ys = simulate_linear(model, T)
    bank = Bank(model, hyps, 1.0, BankConfig(mode="constant-gain", input_hold="previous"))
    state0 = bank.init(us[0], ys[0])
    ll_ours = np.zeros((T - 1, len(hyps)))

    def run_ours():
        st = state0
        for k in range(1, T):
            st, out = bank.step(st, us[k], ys[k])
            ll_ours[k - 1] = out.ll

    ll_fp = np.zeros((T - 1, len(hyps)))

    def run_fp():
        mm = filterpy_bank(model, hyps, state0.x[0])
        for k in range(1, T):
            mm.predict(u=np.array([us[k - 1, 0], 1.0]))
            mm.update(ys[k])
            ll_fp[k - 1] = [f.log_likelihood for f in mm.filters]

    run_ours()  # compiled kernels loaded (numba's disk cache) before the clock
    t_ours, t_fp, ratio = paired_times(run_ours, run_fp, reps)
    t_ours, t_fp = t_ours / (T - 1), t_fp / (T - 1)
    agree = float(np.max(np.abs(ll_ours - ll_fp)))
    row("(b) 16 linear filters, 6 states, 4 outputs", f"{t_ours * 1e6:8.1f} us/sample",
        f"filterpy MMAE {t_fp * 1e6:8.1f} us", "")
    row("(b) speed-up over filterpy", f"{ratio:8.1f}x", "target >= 150x", verdict(ratio, 150))
    row("(b) max |log-likelihood difference|", f"{agree:.2e}", "target <= 1e-9", verdict(agree, 1e-9, False))

    # (a) the default bank on the reference engine
    engine = Turbofan()
    rec = ROOT / "recordings" / "sensor-bias.mcap"
    outputs = tuple(c.name for c in engine.outputs)
    samples = [decode_sample(d, stand=None, inputs=("Wf",), outputs=outputs)
               for _t, _l, _p, d in iter_messages(rec, ["/samples"])]
    samples = samples[:600] if a.quick else samples[:4000]

    def stream():
        pipe = Pipeline(engine, engine.default_hypotheses())
        for s in samples:
            pipe.process(s)

    stream()  # warm the gain cache the same way a running node has it warm
    t_stream = median_time(stream, reps) / len(samples)
    row("(a) 29 hypotheses + 4 sentinels, streaming per sample", f"{t_stream * 1e6:8.1f} us/sample",
        "budget at 67 Hz 14925 us", verdict(1 / 67 / t_stream, 1.0))
    n_rep = 3 if a.quick else 7
    replay(rec)  # compiled kernels loaded once, as a fresh process loads them from numba's disk cache

    def cold():  # as a fresh `kfbank replay` process: no DARE solution kept from an earlier run
        _bank._DARE_CACHE.clear()
        return replay(rec)

    t_replay = median_time(cold, n_rep)
    thr = 16001 / t_replay
    rt = thr / 67.0
    rt_warm = 16001 / median_time(lambda: replay(rec), n_rep) / 67.0  # a process replaying recordings in turn
    rt_pool = None
    if BLAS_LIMIT is not None:  # the same replay with the BLAS libraries' default thread pools
        with threadpool_limits(limits=BLAS_LIMIT.get_original_num_threads()):
            rt_pool = 16001 / median_time(cold, n_rep) / 67.0

    def read_decode():
        blocks = [(b.buf, b.start, b.size) for b in iter_message_blocks(rec, ["/samples"])]
        return decode_samples(blocks, inputs=("Wf",), outputs=outputs)[0]

    t_io = median_time(read_decode, n_rep) / 16001
    sa = read_decode()
    t_pipe = median_time(lambda: Pipeline(engine, engine.default_hypotheses()).run(sa.seq, sa.t, sa.U, sa.Y),
                         n_rep) / 16001
    row("(a) replay: read + decode", f"{t_io * 1e6:8.2f} us/sample", "", "")
    row("(a) replay: pipeline incl. gain solves", f"{t_pipe * 1e6:8.2f} us/sample", "", "")
    row("(a) offline replay throughput", f"{thr:8.0f} samples/s", "", "")
    row("(a) replay speed at 67 Hz", f"{rt:8.1f}x real time", "target >= 2000x", verdict(rt, 2000))
    row("(a) replay speed, DARE solutions kept", f"{rt_warm:8.1f}x real time", "the same process again", "")
    if rt_pool is not None:
        row("(a) replay speed, BLAS default thread pools", f"{rt_pool:8.1f}x real time",
            "kfbank replay runs 1 thread", f"ratio {rt / rt_pool:.2f}")
    emit("bank", {"synthetic_us_per_sample": t_ours * 1e6, "filterpy_us_per_sample": t_fp * 1e6,
                  "speedup_vs_filterpy": ratio, "loglik_max_abs_diff": agree,
                  "engine_stream_us_per_sample": t_stream * 1e6, "engine_replay_samples_per_s": thr,
                  "engine_replay_x_realtime_67hz": rt, "engine_replay_x_realtime_67hz_dare_kept": rt_warm,
                  "engine_replay_io_us_per_sample": t_io * 1e6,
                  "engine_replay_pipeline_us_per_sample": t_pipe * 1e6,
                  "engine_replay_x_realtime_67hz_blas_default_threads": rt_pool, "quick": a.quick})


if __name__ == "__main__":
    main()
