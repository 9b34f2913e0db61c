"""MCAP recordings: every topic round-trips; `kfbank simulate` writes the DESIGN.md layout;
the shipped recordings regenerate byte for byte."""
import io
import json

import pytest
from mcap.reader import make_reader

from services.recording import SCHEMAS, McapRecorder, iter_messages, read_metadata, read_recording

from conftest import ROOT, run_cli


def test_every_topic_round_trips(tmp_path):
    path = tmp_path / "all.mcap"
    msgs = {
        "/samples": {"stand": "c1", "seq": 3, "t": 0.045, "u": {"Wf": 1.7}, "y": {"N1": 4349.2, "T5": None}},
        "/rejects": {"raw": "{not json", "reason": "not JSON: Expecting property name", "size": 9},
        "/bank": {"seq": 3, "t": 0.045, "dll": [0.1, -2.0], "active": "nominal"},
        "/detections": {"stand": "c1", "seq": 3, "t_detect": 0.045, "t_onset": 0.01, "from": "nominal",
                        "to": "sensor_bias:T5:+5sigma", "llr": 17.2, "threshold": 16.1,
                        "false_alarm_rate_per_hour": 0.1, "delay_s": 0.035},
        "/truth": {"t": 0.01, "kind": "fault_onset", "name": "sensor_bias:T5:+5sigma", "detail": {"size": 15.5}},
    }
    with McapRecorder(path) as rec:
        rec.metadata("kfbank", {"scenario": "x", "config": {"a": 1}})
        for topic, m in msgs.items():
            rec.write(topic, m, t=0.045, log_time_ns=123)
        rec.close()  # idempotent
    back = read_recording(path)
    for topic, m in msgs.items():
        assert back.messages[topic] == [(123, 45_000_000, m)]
    assert back.metadata["kfbank"]["scenario"] == "x"
    assert json.loads(back.metadata["kfbank"]["config"]) == {"a": 1}
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    encs = {s.name: s.encoding for s in summary.schemas.values()}
    assert set(encs) == {SCHEMAS[t]["title"] for t in SCHEMAS} and set(encs.values()) == {"jsonschema"}
    assert {c.message_encoding for c in summary.channels.values()} == {"json"}
    assert all(ch.compression == "zstd" for ch in summary.chunk_indexes)


def test_records_are_strict_json_with_numpy_values_and_non_finite_numbers_as_null():
    """The node's records hold numpy values; a number that is not finite is written as
    null (JSON has no NaN: other tools' readers refuse it)."""
    import numpy as np

    buf = io.BytesIO()
    rec = McapRecorder(buf, topics=("/bank",))
    rec.write("/bank", {"seq": np.int64(7), "t": np.float64(0.105), "dll": np.array([0.25, -1.5]),
                        "nis": [float("nan"), 1.0], "scale": float("inf"), "unexplained": np.bool_(False)}, t=0.105)
    rec.close()
    buf.seek(0)
    (data,) = [m.data for _, _, m in make_reader(buf).iter_messages()]

    def refuse(c):
        raise ValueError(f"not JSON: {c}")

    assert json.loads(data, parse_constant=refuse) == {"seq": 7, "t": 0.105, "dll": [0.25, -1.5], "nis": [None, 1.0],
                                                       "scale": None, "unexplained": False}


def test_in_memory_round_trip():
    buf = io.BytesIO()
    rec = McapRecorder(buf, topics=("/samples",))
    rec.write("/samples", b'{"stand":"a","seq":0,"t":0,"u":{},"y":{}}', t=0.0)
    rec.close()
    buf.seek(0)
    reader = make_reader(buf)
    assert [m.data for _, _, m in reader.iter_messages()] == [b'{"stand":"a","seq":0,"t":0,"u":{},"y":{}}']


def test_simulate_command_writes_the_layout(tmp_path):
    out = tmp_path / "sb.mcap"
    r = run_cli("simulate", "--scenario", "sensor-bias", "--out", str(out), "--seed", "4", "--dt", "0.02")
    assert r.returncode == 0, r.stderr
    assert "12001 samples" in r.stdout
    rec = read_recording(out)
    s = rec.samples
    assert len(s) == 12001
    assert [x["seq"] for x in s] == list(range(12001))
    assert s[1]["t"] == pytest.approx(0.02) and s[0]["stand"] == "sim-1"
    assert set(s[0]["u"]) == {"Wf"} and set(s[0]["y"]) == {"N1", "N2", "P25", "T25", "Ps3", "T3", "T5", "Fn"}
    pub = [p for _, p, _ in rec.messages["/samples"]]
    assert pub[100] == round(s[100]["t"] * 1e9)
    assert rec.truth == [{"t": 97.31, "kind": "fault_onset", "name": "sensor_bias:T3:+5sigma",
                          "detail": {"name": "sensor_bias:T3:+5sigma", "kind": "sensor_bias", "target": "T3",
                                     "size": 15.0, "unit": "degR", "ramp": False}}]
    meta = rec.metadata["kfbank"]
    assert meta["scenario"] == "sensor-bias" and meta["seed"] == "4" and meta["dt"] == "0.02"
    assert len(meta["model_digest"]) == 16
    assert json.loads(meta["versions"])["mcap"]
    assert len(json.loads(meta["hypotheses"])["hypotheses"]) == 29


@pytest.mark.parametrize("args, msg", [
    (["--scenario", "no-such", "--out", "{tmp}/a.mcap"], "unknown scenario 'no-such'"),
    (["--scenario", "sensor-bias", "--out", "/no/such/dir/a.mcap"], "directory /no/such/dir does not exist"),
    (["--scenario", "sensor-bias", "--out", "{tmp}/a.mcap", "--dt", "-0.01"], "dt must be finite and > 0"),
    (["--scenario", "sensor-bias", "--out", "{tmp}/a.mcap", "--dt", "fast"], "dt must be a number"),
    (["--out", "{tmp}/a.mcap"], "the following arguments are required: --scenario"),
])
def test_simulate_bad_input_one_line_nonzero(tmp_path, args, msg):
    r = run_cli("simulate", *[a.format(tmp=tmp_path) for a in args], timeout=60)
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and msg in lines[0], r.stderr
    assert not (tmp_path / "a.mcap").exists() or "dt" not in msg


def test_scenarios_command_lists_one_line_each():
    from kfbank.sim import SCENARIOS

    r = run_cli("scenarios", timeout=60)
    assert r.returncode == 0
    lines = r.stdout.strip().splitlines()
    assert [ln.split()[0] for ln in lines] == list(SCENARIOS)


def test_shipped_recording_regenerates_byte_for_byte(tmp_path):
    name = "sensor-bias"
    shipped = ROOT / "recordings" / f"{name}.mcap"
    assert shipped.exists(), "run ./dev recordings"
    r = run_cli("recordings", "--out", str(tmp_path), "--only", name)
    assert r.returncode == 0, r.stderr
    fresh = tmp_path / f"{name}.mcap"
    # every message, byte for byte and in order; the metadata too, except the package
    # versions it records (the bench extra's SysIdentPy pins numpy <= 2.3.5, so the same
    # code runs on more than one numpy; the bytes of the whole file are equal when the
    # versions are)
    assert list(iter_messages(fresh)) == list(iter_messages(shipped))
    a, b = read_metadata(fresh), read_metadata(shipped)
    a["kfbank"].pop("versions"), b["kfbank"].pop("versions")
    assert a == b
    if versions_of(shipped) == versions_of(fresh):
        assert fresh.read_bytes() == shipped.read_bytes()


def versions_of(path):
    return read_metadata(path)["kfbank"]["versions"]


def test_shipped_recordings_are_small_and_complete():
    from kfbank.sim import SCENARIOS

    files = {p.stem: p for p in (ROOT / "recordings").glob("*.mcap")}
    assert set(files) == set(SCENARIOS)
    assert sum(p.stat().st_size for p in files.values()) < 15 * 2**20


@pytest.mark.parametrize("args, msg", [
    (["replay", "/no/such.mcap"], "cannot read /no/such.mcap"),
    (["msd", "/no/such.mcap", "--out", "{tmp}/o"], "cannot read /no/such.mcap"),
    (["msd", "{root}/recordings/sensor-bias.mcap", "--out", "/proc/nope/o"], "cannot create /proc/nope/o"),
    (["msd", "{root}/recordings/sensor-bias.mcap", "--out", "{tmp}/o", "--criterion", "cp"],
     "argument --criterion: invalid choice: 'cp'"),
    (["inspect", "{root}/README.md"], "not a readable MCAP file"),
    (["teststand", "--scenario", "sensor-bias", "--speed", "0"], "--speed must be > 0"),
    (["node", "--rerun", "bogus"], "rerun must be off"),
    (["node", "--config", "/no/such.toml"], "cannot read config /no/such.toml"),
])
def test_commands_fail_with_one_line_on_bad_input(tmp_path, args, msg):
    r = run_cli(*[a.format(tmp=tmp_path, root=ROOT) for a in args], timeout=120)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and msg in lines[0], r.stderr


def _by_topic(blocks):
    out = {}
    for b in blocks:
        out.setdefault(b.topic, []).extend((int(b.log_time[k]), b.payload(k)) for k in range(b.start.size))
    return out


def test_bulk_reader_reads_what_the_mcap_reader_reads(tmp_path):
    """Replay's bulk reader against the mcap library's: the same messages per topic, in
    file order, from kfbank's chunked zstd files and from an unchunked uncompressed file
    of another writer; a truncated file is refused with a clear error."""
    from mcap.writer import CompressionType, Writer

    from services.recording import RecordingError, iter_message_blocks

    ours = tmp_path / "ours.mcap"
    with McapRecorder(ours) as rec:
        for k in range(5000):  # several chunks, topics interleaved
            rec.write("/samples", {"stand": "c", "seq": k, "t": k * 0.015, "u": {"Wf": 1.0}, "y": {"N1": k}},
                      t=k * 0.015, log_time_ns=k)
            if k % 700 == 0:
                rec.write("/truth", {"t": k * 0.015, "kind": "x", "name": f"e{k}", "detail": {}}, t=k * 0.015,
                          log_time_ns=k)
    other = tmp_path / "other.mcap"
    with open(other, "wb") as fh:
        w = Writer(fh, use_chunking=False, compression=CompressionType.NONE)
        w.start()
        sid = w.register_schema("s", "jsonschema", b"{}")
        cs = w.register_channel("/samples", "json", sid)
        cb = w.register_channel("/bank", "json", sid)
        for k in range(300):
            w.add_message(cs, k, json.dumps({"seq": k}).encode(), k)
            w.add_message(cb, k, b"{}", k)
        w.finish()
    for path, n in ((ours, 5000), (other, 300)):
        want = {}
        for topic, lt, _pt, data in iter_messages(path, ["/samples", "/truth"]):
            want.setdefault(topic, []).append((lt, data))
        got = _by_topic(iter_message_blocks(path, ["/samples", "/truth"]))
        assert got == want and len(got["/samples"]) == n
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(ours.read_bytes()[:-2000])
    with pytest.raises(RecordingError, match="cut.mcap"):
        list(iter_message_blocks(cut, ["/samples"]))
