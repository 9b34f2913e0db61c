"""The streaming node, end to end: real processes, real zenoh sessions on loopback, real
MCAP files."""
import base64
import json
import os
import signal
import threading

import pytest

from services.recording import RecordingError, read_recording, recover
from services.replay import replay
from services.teststand import scenario_payloads
from services.zsession import open_session

from nodeutil import Proc, free_port, node, query_json, stand_publisher, wait_for, wait_gone

STAND = "t-1"


def _stand_through_node(tmp_path, scenario, start, stop, *node_args, stand_args=(), logs=None):
    """The test stand plays ``scenario`` from ``start`` to ``stop`` s (6x real time; with
    ``stand_args`` given to ``kfbank teststand``) into a node started with ``node_args``, a
    subscriber collecting its detections. Returns (detections, the node's status once it
    has taken every sample, its hypotheses, the recording directory); the node has stopped
    cleanly, and its output lines are appended to ``logs`` if given."""
    got, arrived = [], threading.Event()
    n = sum(1 for t, _ in scenario_payloads(scenario, stand=STAND) if start <= t <= stop)
    with node(tmp_path, *node_args, stand=STAND) as (proc, ep, rec_dir):
        sess = open_session(connect=[ep])
        try:
            def on_det(s):
                got.append(json.loads(s.payload.to_bytes()))
                arrived.set()

            sess.declare_subscriber(f"kfbank/{STAND}/detections", on_det)
            ts = Proc(["teststand", "--scenario", scenario, "--stand", STAND, "--connect", ep,
                       "--speed", "6", "--start", str(start), "--stop", str(stop), *stand_args])
            try:
                assert ts.p.wait(timeout=120) == 0, "".join(ts.all)
            finally:
                ts.stop()
            assert arrived.wait(timeout=20), "no detection arrived"
            status = wait_for(lambda: (s := query_json(sess, f"kfbank/{STAND}/status"))["accepted"] >= n and s,
                              30, "node to process every sample")
            hyps = query_json(sess, f"kfbank/{STAND}/hypotheses")
        finally:
            sess.close()
        assert proc.stop() == 0
        if logs is not None:
            logs.extend(proc.all)
    return got, status, hyps, rec_dir


def test_teststand_to_node_to_subscriber_and_replay_agrees(tmp_path):
    got, status, hyps, rec_dir = _stand_through_node(tmp_path, "fault-and-recover", 75, 90)
    assert [(d["from"], d["to"]) for d in got] == [("nominal", "sensor_bias:N2:+5sigma")]
    assert 80.17 <= got[0]["t_detect"] < 80.67 and got[0]["stand"] == STAND
    assert status["received"] == 1001 and status["rejected"] == 0 and status["hypotheses"] == 29
    assert status["active"] == "sensor_bias:N2:+5sigma" and len(status["config_digest"]) == 16
    assert status["unexplained"] is False  # the bank explains the data
    assert status["gains"]["entries"] >= 36 and status["gains"]["solved_in_stream"] == 0  # solved ahead
    assert len(hyps["hypotheses"]) == 29
    files = sorted(rec_dir.glob("*.mcap"))
    assert len(files) == 1
    rec = read_recording(files[0])
    sent = [p for t, p in scenario_payloads("fault-and-recover", stand=STAND) if 75 <= t <= 90]
    recorded = [m for m in rec.messages["/samples"]]
    assert [json.dumps(m[2], separators=(",", ":")).encode() for m in recorded] == sent
    assert len(rec.messages["/bank"]) == len(sent)
    assert rec.topic("/detections") == got
    # replaying the node's own recording gives the same detections, field for field
    assert replay(files[0])["detections"] == got


def test_replay_of_a_node_recording_made_without_sentinels_runs_without_them(tmp_path):
    """A node started with --no-sentinels records its setting; replaying its recording runs
    the same 29 filters and gives its detections (the hidden power extraction declared as
    the closest hypothesis); replayed with the sentinels asked for, the same file gives
    "unexplained" instead."""
    got, _status, _hyps, rec_dir = _stand_through_node(tmp_path, "hidden-power-extraction", 40, 52,
                                                      "--no-sentinels")
    assert got and got[0]["from"] == "nominal" and got[0]["to"].startswith("health:"), got
    files = sorted(rec_dir.glob("*.mcap"))
    rep = replay(files[0])
    assert rep["metrics"]["sentinels"] is False and len(rep["hypotheses"]) == 29
    assert rep["detections"] == got
    with_sentinels = replay(files[0], sentinels=True)
    assert len(with_sentinels["hypotheses"]) == 33
    assert [d["to"] for d in with_sentinels["detections"]][:1] == ["unexplained"], with_sentinels["detections"]


def test_a_node_warns_when_the_stands_noise_is_not_its_profile_and_runs_right_when_told(tmp_path):
    """A control-grade stand into a node at its default (test-stand) profile: after 2000
    samples the node says so, on its output and in its status, naming the profile that
    fits. Told `--noise control-grade`, the node declares the scenario's health change
    once and right, its status without a warning; its recording carries the profile, and
    replay (no flag) runs with it and gives the node's detections."""
    cg = ("--noise", "control-grade")
    logs: list = []
    _got, status, _hyps, _rec = _stand_through_node(tmp_path / "wrong", "health-change", 60, 105,
                                                    stand_args=cg, logs=logs)
    nz = status["noise"]
    assert nz["samples"] == 2000 and nz["profile"] == "test-stand" and nz["best"] == "control-grade", nz
    assert {"N1", "N2", "T5"} <= set(nz["mismatched"]) and "Fn" not in nz["mismatched"]
    assert any(line.startswith("warning: the sensor noise measured on 2000 samples is not the test-stand")
               and "(--noise control-grade)" in line for line in logs), logs
    got, status, _hyps, rec_dir = _stand_through_node(tmp_path / "right", "health-change", 60, 105, *cg,
                                                      stand_args=cg)
    assert [(d["from"], d["to"]) for d in got] == [("nominal", "health:hpc_eta:-2%")], got
    assert 97.31 <= got[0]["t_detect"] < 99.0
    assert status["noise"]["profile"] == "control-grade" and status["noise"]["warning"] is None
    from kfbank import Turbofan

    assert status["model_digest"] == Turbofan(noise="control-grade").digest()
    rep = replay(sorted(rec_dir.glob("*.mcap"))[0])
    assert rep["metrics"]["noise"]["source"] == "recording" and rep["model"]["noise"] == "control-grade"
    assert rep["detections"] == got


MALFORMED = [
    (b"{not json", "not JSON"),
    (b"[1, 2, 3]", "must be a JSON object"),
    (b'{"stand": "t-1", "seq": "7", "t": 1.0, "u": {"Wf": 1.0}, "y": {}}', "'seq' must be a non-negative integer"),
    (b'{"stand": "t-1", "seq": 7, "t": NaN, "u": {"Wf": 1.0}, "y": {}}', "not JSON"),
    (b'{"stand": "t-1", "seq": 7, "t": 1.0, "u": {"Wf": Infinity}, "y": {}}', "not JSON"),
    (b'{"stand": "t-1", "seq": 7, "t": 1.0, "u": {"Wf": 1e999}, "y": {}}', "'u.Wf' is not finite"),
    (b'{"stand": "t-1", "seq": 7, "t": 1.0, "u": {"Wf": 1.0}, "y": {"N9": 3.0}}', "unknown channel 'y.N9'"),
    (b'{"stand": "t-1", "seq": 7, "t": 1.0, "u": {"Wf": true}, "y": {}}', "'u.Wf' must be a number or null"),
    (b'{"stand": "cell-9", "seq": 7, "t": 1.0, "u": {"Wf": 1.0}, "y": {}}', "is not this node's stand"),
    (b'{"stand": "t-1", "seq": 7, "t": 1.0, "u": {"Wf": 1.0}}', "missing field 'y'"),
    (b'{"stand": "t-1", "seq": 7, "t": 1.0, "u": 5, "y": {}}', "'u' must be an object"),
    (b'{"x": "' + b"a" * 2_000_000 + b'"}', "exceeds"),
    (b"\xff\xfe\x00garbage", "not JSON"),
]


def test_malformed_payloads_are_rejected_recorded_and_the_node_stays_up(tmp_path):
    good = [p for t, p in scenario_payloads("sensor-bias", stand=STAND)][:3]
    with node(tmp_path, stand=STAND) as (proc, ep, rec_dir):
        sess = open_session(connect=[ep])
        try:
            pub = stand_publisher(sess, STAND)
            pub.put(good[0])
            for raw, _ in MALFORMED:
                pub.put(raw)
            pub.put(good[1])
            pub.put(good[1])  # a duplicate
            pub.put(good[2])
            st = wait_for(lambda: (s := query_json(sess, f"kfbank/{STAND}/status"))["received"] == len(MALFORMED) + 4
                          and s["accepted"] + s["rejected"] == s["received"] and s, 30, "every payload handled")
        finally:
            sess.close()
        assert proc.p.poll() is None  # still running
        assert proc.stop() == 0
    assert st["accepted"] == 3 and st["rejected"] == len(MALFORMED) + 1 and st["duplicates"] == 1
    rec = read_recording(sorted(rec_dir.glob("*.mcap"))[0])
    rejects = rec.topic("/rejects")
    assert len(rejects) == len(MALFORMED) + 1
    for (raw, reason), r in zip(MALFORMED, rejects[: len(MALFORMED)]):
        assert reason in r["reason"], (reason, r)
        assert r["size"] == len(raw)
        # every payload comes back byte for byte
        back = base64.b64decode(r["raw_base64"]) if "raw_base64" in r else r["raw"].encode("utf-8")
        assert back == raw
    assert "duplicate seq 1" in rejects[-1]["reason"]
    assert len(rec.samples) == 3


def _stream_400(ep):
    payloads = [p for t, p in scenario_payloads("sensor-bias", stand=STAND)][:400]
    sess = open_session(connect=[ep])
    try:
        pub = stand_publisher(sess, STAND)
        for p in payloads:  # BLOCK: losing samples is worse than slowing down
            pub.put(p)
        wait_for(lambda: query_json(sess, f"kfbank/{STAND}/status")["accepted"] == 400, 30, "400 accepted")
        # the writer flushes about once a second: wait for two flush periods
        threading.Event().wait(2.5)
    finally:
        sess.close()
    return payloads


def _readable(path):
    try:
        return read_recording(path)
    except Exception:  # noqa: BLE001 (not finished yet)
        return None


def test_kill_9_the_node_and_its_recorder_process_still_finishes_the_file(tmp_path):
    """The recorder is a process of its own: when the node dies (kill -9) it reads what the
    node had sent to its end and finishes the file (summary and all): every sample is in it."""
    with node(tmp_path, stand=STAND) as (proc, ep, rec_dir):
        payloads = _stream_400(ep)
        assert len(proc.children()) == 1  # the recorder process
        proc.stop(sig=signal.SIGKILL)
    path = sorted(rec_dir.glob("*.mcap"))[0]
    wait_for(lambda: _readable(path) is not None, 30, "the recording finished")
    rec = read_recording(path)
    assert [json.dumps(s, separators=(",", ":")).encode() for s in rec.samples] == payloads
    assert len(rec.topic("/bank")) == 400
    assert rec.metadata["kfbank"]["source"] == "kfbank node"


def test_kill_9_node_and_recorder_then_recover_gets_every_flushed_sample_back(tmp_path):
    """Both killed (a power cut): the file has no summary; `recover` gets back every
    sample flushed (about once a second)."""
    with node(tmp_path, stand=STAND) as (proc, ep, rec_dir):
        payloads = _stream_400(ep)
        for pid in proc.children():
            os.kill(pid, signal.SIGKILL)
        proc.stop(sig=signal.SIGKILL)
    path = sorted(rec_dir.glob("*.mcap"))[0]
    with pytest.raises(Exception):
        read_recording(path)  # no footer: the plain reader gives up
    out = tmp_path / "recovered.mcap"
    recover(path, out)
    rec = read_recording(out)
    assert [json.dumps(s, separators=(",", ":")).encode() for s in rec.samples] == payloads
    assert rec.metadata["kfbank"]["source"] == "kfbank node"


def _rotating_node(tmp_path, payloads, extra: str = "", after_first=None) -> tuple[dict, list[str]]:
    """A node recording to tmp_path/rec with ``rotate_s = 1`` (and the TOML lines ``extra``)
    takes ``payloads``, 100 at a time 1.2 s apart (over more than one rotation period);
    ``after_first()``, if given, runs once the node has accepted the first 100. Returns its
    status once it has accepted them all, and its output lines. The node has stopped
    cleanly."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = tmp_path / "node.toml"
    cfg.write_text(f'stand = "{STAND}"\nlisten = ["{ep}"]\nrecord_dir = "{tmp_path / "rec"}"\nrotate_s = 1.0\n'
                   + extra)
    proc = Proc(["node", "--config", str(cfg)])
    try:
        proc.wait_line("kfbank node", timeout=60)
        sess = open_session(connect=[ep])
        try:
            pub = stand_publisher(sess, STAND)
            for i, p in enumerate(payloads):
                pub.put(p)
                if i == 99 and after_first is not None:
                    wait_for(lambda: query_json(sess, f"kfbank/{STAND}/status")["accepted"] == 100, 30,
                             "100 accepted")
                    after_first()
                if i % 100 == 99:
                    threading.Event().wait(1.2)
            st = wait_for(lambda: (s := query_json(sess, f"kfbank/{STAND}/status"))["accepted"] == len(payloads)
                          and s, 30, f"{len(payloads)} accepted")
        finally:
            sess.close()
    finally:
        assert proc.stop() == 0, "".join(proc.all)
    return st, list(proc.all)


def test_recording_rotates_and_loses_nothing_across_files(tmp_path):
    payloads = [p for t, p in scenario_payloads("sensor-bias", stand=STAND)][:300]
    _rotating_node(tmp_path, payloads)
    files = sorted((tmp_path / "rec").glob("*.mcap"))
    assert len(files) >= 2
    got = [json.dumps(s, separators=(",", ":")).encode() for f in files for s in read_recording(f).samples]
    assert got == payloads
    assert all(read_recording(f).metadata["kfbank"]["source"] == "kfbank node" for f in files)


def _rrd(path):
    """What a dashboard .rrd holds: its recording ids, blueprint count, the static entities,
    each entity's stand times (s) and the texts of /events."""
    import warnings

    import rerun as rr

    with warnings.catch_warnings():  # the node writes no footer, on purpose (flat memory)
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        reader = rr.chunk.RrdReader(path)
    static, times, texts = set(), {}, []
    for c in reader.stream():
        batch = c.to_record_batch()
        if c.is_static:
            static.add(c.entity_path)
            continue
        times.setdefault(c.entity_path, []).extend(t.total_seconds() for t in batch.column("stand_time").to_pylist())
        if c.entity_path == "/events":
            texts += [row[0] for row in batch.column("TextLog:text").to_pylist()]
    return [r.recording_id for r in reader.recordings()], len(reader.blueprints()), static, times, texts


def test_the_dashboard_file_rotates_with_the_recording_and_each_file_opens_on_its_own(tmp_path):
    """``rerun = "save:..."`` with ``rotate_s``: the .rrd rotates like the MCAP files. Each
    file has the series names and the model in force, the first the blueprint (only it: a
    blueprint per file leaks in the SDK); all are one recording; together they hold every
    dashboard row, in order, none twice; the status names them."""
    payloads = [p for t, p in scenario_payloads("sensor-bias", stand=STAND)][:300]
    rrd = tmp_path / "dash" / "live.rrd"  # a directory that does not exist yet
    st, _ = _rotating_node(tmp_path, payloads, f'rerun = "save:{rrd}"\n')
    files = [rrd] + sorted(rrd.parent.glob("live-*.rrd"))
    assert len(files) >= 2 and sorted(rrd.parent.iterdir()) == sorted(files)
    assert st["dashboard"] == {"files": [str(f) for f in files], "error": None}
    # the rows a dashboard at 10 Hz of stand time logs, from the samples' own times
    ticks, next_t = [], -1.0
    for p in payloads:
        t = json.loads(p)["t"]
        if t >= next_t:
            ticks.append(t)
            next_t = t + 0.1
    ids, rows = set(), []
    for i, f in enumerate(files):
        rec_ids, blueprints, static, times, texts = _rrd(f)
        assert len(rec_ids) == 1 and blueprints == (i == 0), (f, rec_ids, blueprints)
        ids.update(rec_ids)
        assert {"/innovations", "/log_posterior", "/cusum"} <= static, (f, static)
        rows += times.get("/log_posterior", [])
        if times.get("/log_posterior"):  # a file with data says which model is in force
            assert texts and texts[0] == "in force: nominal", (f, texts)
    assert len(ids) == 1
    assert rows == pytest.approx(ticks, abs=1e-9)


def test_a_dashboard_that_cannot_open_its_next_file_stops_and_the_node_goes_on(tmp_path):
    """The .rrd's directory replaced by a plain file mid-run: the next rotation cannot open
    its file. The node says so (a warning line, the status' ``dashboard.error``), stops the
    dashboard and goes on: every sample accepted and recorded, exit 0."""
    import shutil

    payloads = [p for t, p in scenario_payloads("sensor-bias", stand=STAND)][:300]
    dash = tmp_path / "dash"

    def break_the_directory():
        shutil.rmtree(dash)  # the open file goes with it (its sink writes on into the unlinked file)
        dash.write_text("not a directory")  # past rotate_s (the next 1.2 s): the next row rotates

    st, lines = _rotating_node(tmp_path, payloads, f'rerun = "save:{dash / "live.rrd"}"\n', break_the_directory)
    assert st["rejected"] == 0 and st["dashboard"]["error"], st["dashboard"]
    assert str(dash) in st["dashboard"]["error"], st["dashboard"]  # the path it could not open
    assert any(line.startswith("warning: the dashboard stopped") for line in lines), lines
    got = [json.dumps(s, separators=(",", ":")).encode() for f in sorted((tmp_path / "rec").glob("*.mcap"))
           for s in read_recording(f).samples]
    assert got == payloads


@pytest.mark.parametrize("wait_s", [0.0, 2.5])
def test_a_recorder_process_that_dies_is_replaced_and_nothing_is_lost(tmp_path, wait_s):
    """kill -9 of the recorder process alone, before it flushed the first samples or after:
    the node starts another (a new file) within 2 s and sends it what the dead
    one had not flushed; the files hold every sample (that second may be in both), the
    status counts the restart."""
    payloads = [p for t, p in scenario_payloads("sensor-bias", stand=STAND)][:300]
    with node(tmp_path, stand=STAND) as (proc, ep, rec_dir):
        sess = open_session(connect=[ep])
        try:
            pub = stand_publisher(sess, STAND)
            for p in payloads[:150]:
                pub.put(p)
            wait_for(lambda: query_json(sess, f"kfbank/{STAND}/status")["accepted"] == 150, 30, "150 accepted")
            st = query_json(sess, f"kfbank/{STAND}/status")
            assert {k: st["recorder"][k] for k in ("error", "restarts", "lost")} == {
                "error": None, "restarts": 0, "lost": 0}, st
            threading.Event().wait(wait_s)  # 2.5 s: flushed (about once a second), in the first file
            (old,) = proc.children()
            os.kill(old, signal.SIGKILL)
            wait_gone(old, 10)
            for p in payloads[150:]:
                pub.put(p)
            wait_for(lambda: query_json(sess, f"kfbank/{STAND}/status")["accepted"] == 300, 30, "300 accepted")
            st = wait_for(lambda: (s := query_json(sess, f"kfbank/{STAND}/status"))["recorder"]["restarts"] == 1
                          and s, 20, "the recorder replaced")
            assert {k: st["recorder"][k] for k in ("error", "restarts", "lost")} == {
                "error": None, "restarts": 1, "lost": 0}, st
            assert len(st["recording"]) == 2, st
        finally:
            sess.close()
        assert proc.stop() == 0
    assert any("recorder process ended" in line for line in proc.all), proc.all
    first, second = sorted(rec_dir.glob("*.mcap"))
    with pytest.raises(Exception):
        read_recording(first)  # killed: no footer
    files = [second]
    try:
        recover(first, tmp_path / "first.mcap")
        files.insert(0, tmp_path / "first.mcap")
    except RecordingError as exc:  # killed before its first flush: the second has them all
        assert wait_s == 0.0 and "no complete chunk" in str(exc)
    got = [json.dumps(s, separators=(",", ":")).encode() for f in files for s in read_recording(f).samples]
    assert list(dict.fromkeys(got)) == payloads  # every sample, in order (a second may be in both)
    assert read_recording(second).metadata["kfbank"]["source"] == "kfbank node"


def test_a_fault_past_the_pipeline_is_counted_and_the_worker_takes_the_next_sample():
    """Fault injection at the edge: detection and state publishers whose every put raises.
    The worker counts each fault in ``errors``, prints one warning, and takes every sample
    of the run, its detections included (before, the first fault ended the worker
    thread)."""
    import time as _time

    from services.config import NodeConfig
    from services.node import Node

    class Failing:
        def put(self, _payload):
            raise RuntimeError("publisher gone")

    lines = []
    nd = Node(NodeConfig(stand=STAND), out=lines.append)
    payloads = [p for t, p in scenario_payloads("sensor-bias", stand=STAND)]
    for p in payloads:
        nd.q.put((_time.time_ns(), p))
    nd.stop.set()  # the worker drains the queue, then ends
    worker = threading.Thread(target=nd._worker, args=({"det": Failing(), "state": Failing(), "state_t": -1e9},))
    worker.start()
    worker.join(timeout=120)
    assert not worker.is_alive()
    st = nd.status()
    assert st["accepted"] == len(payloads) and st["detections"] >= 1 and nd.counts["published"] == 0, st
    assert st["errors"] >= st["detections"] + 1, st  # each detection's publication, and the state's
    assert sum(line.startswith("warning: handling a sample failed") for line in lines) == 1, lines


def test_the_cli_docs_table_names_every_status_key_and_no_other():
    """docs/cli.md's status table against the keys a node's status has."""
    import re

    from nodeutil import ROOT
    from services.config import NodeConfig
    from services.node import Node

    keys = set(Node(NodeConfig(stand=STAND), out=lambda *_: None).status())
    doc = (ROOT / "docs" / "cli.md").read_text()
    table = doc[doc.index("The status (one JSON object)"):doc.index("## `kfbank teststand")]
    cells = re.findall(r"^\| ([^|]+) \|", table, re.M)
    documented = {k.strip().strip("`") for cell in cells[1:] for k in cell.split(",")}  # past the header
    assert documented == keys, (keys - documented, documented - keys)
