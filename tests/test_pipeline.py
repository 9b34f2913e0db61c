"""The pipeline's compiled loop against the step-by-step path (Bank.step + the detector
kernel), and the bulk decoder of replay against decode_sample."""
import json
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from kfbank import Turbofan
from kfbank._fused import S_DUPLICATE, S_LATE, S_PROCESSED, S_STARTED
from kfbank._pipeline import MAX_GAP, Pipeline
from kfbank._samples import RejectedPayload, decode_sample, decode_samples
import dataclasses

from kfbank.sim import get_scenario, run_scenario

from test_bank import HYPS, data, linear_model

ENGINE = Turbofan()
OUT = tuple(c.name for c in ENGINE.outputs)


def _stream():
    """A T3 bias scenario with every irregularity the pipeline handles: dropouts of some
    and of all channels, a missing input, duplicates, a late sample, gaps in seq, and a
    gap too long to predict across (the filters restart)."""
    run = run_scenario(dataclasses.replace(get_scenario("sensor-bias"), duration=110.0), seed=4)
    n = len(run.t)
    seq = np.arange(n, dtype=np.int64)
    t = run.t.astype(float).copy()
    U, Y = run.u[0].copy(), run.y[0].copy()
    rng = np.random.default_rng(7)
    Y[rng.random(Y.shape) < 0.03] = np.nan  # channel dropouts
    Y[rng.choice(n, 40, replace=False)] = np.nan  # nothing measured
    U[rng.choice(n, 30, replace=False)] = np.nan  # no input: held
    keep = np.ones(n, bool)
    keep[rng.choice(np.arange(100, n), 200, replace=False)] = False  # gaps in seq
    idx = np.flatnonzero(keep)
    dup = rng.choice(idx[10:], 20, replace=False)
    order = np.sort(np.concatenate([idx, dup]))  # duplicates follow their original
    order = list(order)
    order.insert(3000, order[2990])  # a late sample
    seq, t, U, Y = seq[order], t[order], U[order], Y[order]
    j = len(seq) * 3 // 4  # a gap longer than MAX_GAP: the filters restart
    seq[j:] += MAX_GAP + 5
    return seq, t, U, Y


def _run(fused, model, hyps, seq, t, U, Y, **kw):
    pipe = Pipeline(model, hyps, fused=fused, **kw)
    blocks = [pipe.run(seq[a:a + 1500], t[a:a + 1500], U[a:a + 1500], Y[a:a + 1500], keep=True)
              for a in range(0, len(seq), 1500)]
    cat = {f: np.concatenate([getattr(b, f) for b in blocks]) for f in ("status", "ll", "nis", "z", "g", "post", "f", "act")}
    dets = [(a * 1500 + k, d) for a, b in enumerate(blocks) for k, d in b.detections]
    return pipe, cat, dets


def test_compiled_loop_equals_the_step_by_step_path():
    seq, t, U, Y = _stream()
    pf, a, da = _run(True, ENGINE, ENGINE.default_hypotheses(), seq, t, U, Y)
    pg, b, db = _run(False, ENGINE, ENGINE.default_hypotheses(), seq, t, U, Y)
    assert pf.fused and not pg.fused
    for f in a:
        np.testing.assert_array_equal(a[f], b[f], err_msg=f)
    assert [(k, d.to_dict()) for k, d in da] == [(k, d.to_dict()) for k, d in db]
    assert pf.counts == pg.counts
    c = pf.counts
    assert c["duplicates"] == 20 and c["late"] == 1 and c["restarts"] == 1 and c["gaps"] > 150
    assert c["dropouts"] > 100 and c["detections"] >= 1
    st_ = a["status"]
    assert (st_ == S_DUPLICATE).sum() == 20 and (st_ == S_LATE).sum() == 1 and (st_ == S_STARTED).sum() == 2
    assert (st_ == S_PROCESSED).sum() == c["processed"] - 2
    assert any(d.to.startswith("sensor_bias:T3:+") for _, d in da)
    np.testing.assert_array_equal(pf.bstate.x, pg.bstate.x)
    assert pf.dstate.active == pg.dstate.active


def test_gains_solved_ahead_leave_only_dropout_patterns_to_the_stream():
    """``prefill_gains`` puts the operating range's bands in the table before the first
    sample: on samples with every channel present none is solved while they wait; the
    stream's dropout patterns still are (and without the prefill, every entry is)."""
    seq, t, U, Y = _stream()
    full = np.isfinite(Y).all(axis=1)
    for prefill, rows in ((True, full), (True, slice(None)), (False, full)):
        pipe = Pipeline(ENGINE, ENGINE.default_hypotheses())
        if prefill:
            pipe.prefill_gains()
            assert pipe.gains == {"entries": 36, "solved_in_stream": 0}
        pipe.run(seq[rows], t[rows], U[rows], Y[rows])
        g = pipe.gains
        if not prefill:
            assert g["solved_in_stream"] == g["entries"] > 0, g
        elif rows is full:
            assert g == {"entries": 36, "solved_in_stream": 0}, g
        else:  # the dropout patterns met, each in the bands it is met in
            assert g["solved_in_stream"] == g["entries"] - 36 > 10, g


def test_compiled_loop_equals_the_step_by_step_path_on_a_linear_model():
    model = linear_model()
    U, Y = data(model, 800, offset=np.array([0.9, 0.0, 0.0]))
    Y[::37, 1] = np.nan
    seq, t = np.arange(800), np.arange(800) * 1.0
    from kfbank._pipeline import PipelineConfig
    from kfbank.bank import BankConfig
    cfg = PipelineConfig(dt=1.0, false_alarms_per_hour=1.0, bank=BankConfig(input_hold="previous"))
    pf, a, da = _run(True, model, HYPS, seq, t, U, Y, config=cfg)
    pg, b, db = _run(False, model, HYPS, seq, t, U, Y, config=cfg)
    for f in a:
        np.testing.assert_array_equal(a[f], b[f], err_msg=f)
    assert [d.to_dict() for _, d in da] == [d.to_dict() for _, d in db]
    assert [d.to for _, d in da] == ["b0"]


def test_process_is_a_block_of_one():
    """The streaming node's per-sample call gives the records and events of one block."""
    seq, t, U, Y = _stream()
    seq, t, U, Y = seq[:2500], t[:2500], U[:2500], Y[:2500]
    whole = Pipeline(ENGINE, ENGINE.default_hypotheses())
    blk = whole.run(seq, t, U, Y, keep=True)
    one = Pipeline(ENGINE, ENGINE.default_hypotheses())
    from kfbank._samples import Sample
    f = lambda v: None if math.isnan(v) else float(v)  # noqa: E731
    for k in range(len(seq)):
        s = Sample("x", int(seq[k]), float(t[k]), {"Wf": f(U[k, 0])}, {n: f(Y[k, j]) for j, n in enumerate(OUT)})
        r = one.process(s)
        if blk.status[k] in (S_DUPLICATE, S_LATE):
            assert r.record is None and r.status in ("duplicate", "late")
        else:
            assert r.record == whole.record(blk, k)
    assert one.counts == whole.counts


# ---- the bulk decoder -----------------------------------------------------------------
NUM = st.one_of(st.floats(allow_nan=False, allow_infinity=False, width=64),
                st.integers(-10**20, 10**20), st.floats(-1e4, 1e4).map(lambda v: round(v, 3)),
                st.just(0), st.just(-0.0))


def _fmt_num(v, style):
    if isinstance(v, int):
        return str(v)
    return {0: repr(v), 1: f"{v:.6e}", 2: f"{v:.17g}", 3: f"{v:E}"}[style] if math.isfinite(v) else repr(v)


@st.composite
def payloads(draw):
    """Sample payloads as text: plain ones in many spellings and the near misses the
    fast path must decline (escapes, unknown or repeated keys, bad types, extra data)."""
    ws = st.sampled_from(["", " ", "\n", "\t ", "\r\n"])
    rare = lambda: draw(st.integers(0, 9)) == 0  # noqa: E731
    items = {"stand": json.dumps(draw(st.sampled_from(["cell-1", "cell-1", "c\u00e9", "x\"y", ""]))),
             "seq": str(draw(st.sampled_from([0, 7, 123456, 2**60]) if not rare() else
                             st.sampled_from([-1, "1.0", "1e3", "007", "true", "null", '"3"']))),
             "t": _fmt_num(draw(NUM), draw(st.integers(0, 3))) if not rare() else
             draw(st.sampled_from(["null", "NaN", "Infinity", "1e999", "-", "01.5", "2."]))}
    for key, names in (("u", ("Wf",)), ("y", OUT)):
        chans = draw(st.lists(st.sampled_from(names + ("bogus",) if rare() else names),
                              max_size=len(names) + 1, unique=not rare()))
        body = []
        for c in chans:
            v = (_fmt_num(draw(NUM), draw(st.integers(0, 3))) if draw(st.integers(0, 19)) else
                 draw(st.sampled_from(["null", "null", "true", "\"1\"", "[1]", "1.5e-400"])))
            body.append(f'{draw(ws)}"{c}"{draw(ws)}:{draw(ws)}{v}')
        items[key] = "{" + ",".join(body) + draw(ws) + "}"
    keys = draw(st.permutations(list(items)))
    keys = keys[:len(keys) - (1 if rare() else 0)]
    if rare():
        keys = keys + [draw(st.sampled_from(["seq", "extra"]))]
        items.setdefault("extra", "[1, {\"a\": 2}]")
    text = "{" + ",".join(f'{draw(ws)}"{k}"{draw(ws)}:{draw(ws)}{items[k]}' for k in keys) + draw(ws) + "}"
    return text + (draw(st.sampled_from(["x", "{}", "]"])) if rare() else draw(ws))


def _one(raw: bytes):
    try:
        s = decode_sample(raw, stand=None, inputs=("Wf",), outputs=OUT)
    except RejectedPayload as exc:
        return ("rejected", str(exc))
    return ("ok", s.seq, s.t, [s.u.get("Wf")], [s.y.get(n) for n in OUT], s.stand)


@settings(max_examples=400, deadline=None, derandomize=True)
@given(st.lists(payloads(), min_size=1, max_size=12))
def test_bulk_decoder_gives_the_answers_of_decode_sample(texts):
    raws = [t.encode() for t in texts]
    buf = np.frombuffer(b"".join(raws) or b"\0", np.uint8)
    size = np.array([len(r) for r in raws], np.int64)
    start = np.concatenate([[0], np.cumsum(size)[:-1]]).astype(np.int64)
    sa, rejects = decode_samples([(buf, start, size)], inputs=("Wf",), outputs=OUT)
    want = [_one(r) for r in raws]
    assert rejects == [w[1] for w in want if w[0] == "rejected"]
    ok = [w for w in want if w[0] == "ok"]
    assert len(sa) == len(ok)
    for k, w in enumerate(ok):
        assert sa.seq[k] == w[1] and sa.t[k] == w[2] and math.copysign(1, sa.t[k]) == math.copysign(1, w[2])
        for got, exp in ((sa.U[k], w[3]), (sa.Y[k], w[4])):
            for g, e in zip(got, exp):
                assert (math.isnan(g) and e is None) or (g == e and math.copysign(1, g) == math.copysign(1, float(e)))
    assert sa.stand == (ok[0][5] if ok else None)


def test_bulk_decoder_decodes_plain_payloads_itself():
    """The recordings' payloads take the compiled path (none falls back), so replay's
    speed does not depend on luck."""
    from kfbank import _fastjson as fj
    raws = [json.dumps({"stand": "c1", "seq": k, "t": round(0.015 * k, 9), "u": {"Wf": 1.2345},
                        "y": {n: round(1000.0 + k * 0.37, 2) for n in OUT}}, separators=(",", ":")).encode()
            for k in range(50)]
    buf = np.frombuffer(b"".join(raws), np.uint8)
    size = np.array([len(r) for r in raws], np.int64)
    start = np.concatenate([[0], np.cumsum(size)[:-1]]).astype(np.int64)
    n = len(raws)
    out = (np.zeros(n, np.int64), np.zeros(n), np.zeros((n, 1)), np.zeros((n, 8)), np.zeros((n, 2), np.int64),
           np.zeros(n, bool))
    un, uo = fj.encode_names(("Wf",))
    yn, yo = fj.encode_names(OUT)
    fj.decode_block(buf, start, size, 65536, un, uo, yn, yo, *fj.KEYS, fj.P10, *out)
    assert out[5].all()
    assert [float(v) for v in out[3][:, 2]] == [json.loads(r)["y"]["P25"] for r in raws]


def test_numba_caches_are_cleared_when_a_source_changes(tmp_path, monkeypatch):
    """numba checks a cache against its own function's file only; kfbank clears its
    caches when any of its sources changes (an inlined helper of another module)."""
    from kfbank import _jitcache

    (tmp_path / "sub" / "__pycache__").mkdir(parents=True)
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "sub" / "b.py").write_text("y = 2\n")
    cache = tmp_path / "sub" / "__pycache__" / "b.f-3.py311.nbi"
    monkeypatch.setattr(_jitcache, "_ROOT", tmp_path)
    cache.write_bytes(b"old")
    _jitcache.refresh()  # no stamp yet: caches of unknown sources go
    assert not cache.exists() and (tmp_path / "__pycache__" / _jitcache._STAMP).exists()
    cache.write_bytes(b"new")
    _jitcache.refresh()  # sources unchanged: kept
    assert cache.exists()
    (tmp_path / "a.py").write_text("x = 3\n")  # another module changed
    _jitcache.refresh()
    assert not cache.exists()


WARM_SCRIPT = """
import sys
import numpy as np
from numba.core.registry import CPUDispatcher
from kfbank import Turbofan
from kfbank._pipeline import Pipeline
from kfbank._samples import Sample
from independent_engine import stand_run

def compiled():
    return {f"{m}.{k}": len(v.signatures) for m, mod in list(sys.modules.items()) if m.startswith("kfbank")
            for k, v in vars(mod).items() if isinstance(v, CPUDispatcher)}

dt = 0.015
us, ys = stand_run(60.0, dt, 861283, change=("health", "hpc_flow", -6.0, 42.08))
engine = Turbofan()
outs = [c.name for c in engine.outputs]
pipe = Pipeline(engine, engine.default_hypotheses())
pipe.warm_up()
pipe.prefill_gains()
before = compiled()
dets = [r.detection.to for k in range(len(us))
        if (r := pipe.process(Sample("s", k, k * dt, {"Wf": float(us[k])}, dict(zip(outs, map(float, ys[k])))))).detection]
after = compiled()
print({"new": {k: (before.get(k, 0), v) for k, v in after.items() if v != before.get(k, 0)},
       "recentred": pipe.counts["recentred"], "detections": dets})
"""


def test_after_warm_up_a_run_with_a_declaration_and_a_re_centring_compiles_nothing():
    """The node warms up before its first sample; after that nothing it runs waits for
    numba (compiling, or loading from the cache on disk): not the first declaration, not
    the first re-centring (once 113 ms on a fresh install). A fresh process, so that no
    other test's calls count."""
    import ast
    import os
    import subprocess
    import sys

    from conftest import ROOT

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "tests")])}
    out = subprocess.run([sys.executable, "-c", WARM_SCRIPT], capture_output=True, text=True, timeout=600,
                         env=env, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    got = ast.literal_eval(out.stdout.strip().splitlines()[-1])
    assert got["detections"] == ["health:hpc_flow:-2%"] and got["recentred"] >= 1, got
    assert got["new"] == {}, got


def test_the_base_filter_takes_the_band_of_the_model_in_force():
    """While another model is in force, the base filter runs on that model's gain band
    (``Bank.step``'s follow), in the compiled loop and in the step path alike: the
    detector sizes the model in force by the difference of the two filters' innovations,
    linear in the size only while their gains are the same. The case: a P25 bias of 40
    sigma (8 times its hypothesis') on the independent stand, whose two filters' own
    bands split for 0.4 s during a spool-up (it was then declared unexplained)."""
    from independent_engine import stand_run

    dt = 0.015
    us, ys = stand_run(75.0, dt, 94129, change=("sensor", "P25", -2.64, 41.5))
    U, k = us.reshape(-1, 1), np.arange(len(us))
    runs = {}
    for fused in (True, False):
        pipe = Pipeline(ENGINE, ENGINE.default_hypotheses(), fused=fused)
        base = pipe.bank.names.index("nominal")
        apart, followed, dets, act = 0, 0, [], []
        for a in range(0, len(k), 5):  # the bands looked at every 5 samples
            blk = pipe.run(k[a:a + 5], k[a:a + 5] * dt, U[a:a + 5], ys[a:a + 5], keep=True)
            dets += [d.to for _, d in blk.detections]
            act.append(blk.act)
            c = pipe.bank.names.index(pipe.active)
            band = pipe.bstate.band
            if c != base:
                followed += 1
                apart += band[base] != band[c]
        runs[fused] = (dets, np.concatenate(act), followed, apart, pipe.bstate.x)
        assert dets == ["sensor_bias:P25:-5sigma"], dets
        assert followed > 350 and apart == 0  # the change at 41.5 s of 75
    np.testing.assert_array_equal(runs[True][1], runs[False][1])
    np.testing.assert_array_equal(runs[True][4], runs[False][4])


def test_the_model_in_force_is_recentred_at_its_size_estimate():
    """A -6 % HPC flow change, three times the bank's -2 %: once it is in force and settled,
    its filter is moved to its size estimate (``Pipeline._recentre``), in the compiled
    loop and in the step path alike. The records' scale stays in the hypothesis' size
    (about 3), the filter in force fits within noise to the end (the sized -2 % filter
    misfitted at idle, 11 s later, and the change was declared unexplained), and it is
    declared once."""
    from independent_engine import stand_run

    dt, t_on = 0.015, 42.08
    us, ys = stand_run(75.0, dt, 861283, change=("health", "hpc_flow", -6.0, t_on))
    U, k = us.reshape(-1, 1), np.arange(len(us))
    runs = {}
    for fused in (True, False):
        pipe = Pipeline(ENGINE, ENGINE.default_hypotheses(), fused=fused)
        blks = [pipe.run(k[a:a + 2000], k[a:a + 2000] * dt, U[a:a + 2000], ys[a:a + 2000], keep=True)
                for a in range(0, len(k), 2000)]
        cat = {f: np.concatenate([getattr(b, f) for b in blks]) for f in ("ll", "nis", "f", "act")}
        dets = [d.to for b in blks for _, d in b.detections]
        assert dets == ["health:hpc_flow:-2%"], dets
        assert pipe.counts["recentred"] >= 1
        c = pipe.bank.names.index("health:hpc_flow:-2%")
        late = k * dt > t_on + 5.0
        assert (cat["act"][late, 0] == c).all() and not cat["act"][late, 1].any()
        assert np.all(np.abs(cat["f"][late, 0] - 3.0) < 0.3), cat["f"][late, 0].min()
        # the filter in force, at its size: its normalized innovations' squared norm is about
        # the number of outputs (8) on average over the run's second half, in every second of it
        nis = cat["nis"][late, c]
        per_s = nis[: len(nis) // 67 * 67].reshape(-1, 67).mean(axis=1)
        assert per_s.max() < 16.0, per_s.max()
        runs[fused] = cat, pipe.bstate.x, pipe.counts
    for f in runs[True][0]:
        np.testing.assert_array_equal(runs[True][0][f], runs[False][0][f], err_msg=f)
    np.testing.assert_array_equal(runs[True][1], runs[False][1])
    assert runs[True][2] == runs[False][2]
