"""Detection latency through the real node: time from a sample's publication to the
arrival of the detection it triggers at a subscriber (one zenoh session of this process
publishes and subscribes; the node is a separate `kfbank node` process on loopback,
recording to MCAP as in production, its recorder a process of its own). At 67 Hz and at
1 kHz, with the default bank, on a stream whose N2 sensor bias switches on and off every
1.5 s; then the highest sustained rate (samples published as fast as the BLOCK publisher
allows, counted by the node). The latency percentiles are over the detections of all runs
of a figure pooled (at 1 kHz 23 in quick mode, one run of 30 s, whose p99 is about their
largest; about 110 in full mode), printed with their number and the largest. Ends with one
JSON line. Target (issue 4): p99 under 2 ms at 1 kHz.
"""
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

from _common import ROOT, args, emit, row, verdict

from kfbank import Turbofan
from kfbank._samples import encode_samples
from kfbank.sim import FUEL_VALVE, Change, simulate
from services.zsession import open_session

sys.path.insert(0, str(ROOT / "tests"))
from nodeutil import Proc, free_port, query_json, wait_for  # noqa: E402


def stream(dt: float, seconds: float, stand: str) -> list[bytes]:
    engine = Turbofan()
    hyp = next(h for h in engine.default_hypotheses() if h.name == "sensor_bias:N2:+5sigma")
    # on for 1.5 s, off for 1.5 s, after a 3 s start: a detection every 1.5 s (the return
    # within CHATTER_S of the bias is declared unexplained, then nominal a second later)
    changes = [Change(hyp, 3.0 + 3.0 * i, 4.5 + 3.0 * i) for i in range(int((seconds - 3.0) // 3))]
    K = int(round(seconds / dt)) + 1
    wf = 1.7
    cmd = wf * (1 + 0.01 * np.sign(np.sin(2 * np.pi * 0.7 * np.arange(K) * dt)))[:, None]
    run = simulate(engine, cmd, dt, changes=changes, actuator=FUEL_VALVE, seed=5, x0=engine.equilibrium(wf))
    return [p for _seq, _t, p in encode_samples(run, stand)]


def measure(dt: float, seconds: float, tmp: Path, rate_hz: float | None) -> dict:
    stand = f"lat{int(round(1 / dt))}"
    payloads = stream(dt, seconds, stand)
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    cfg = tmp / f"{stand}.toml"
    cfg.write_text(f'stand = "{stand}"\nlisten = ["{ep}"]\ndt = {dt}\nrecord_dir = "{tmp / stand}"\n')
    node = Proc(["node", "--config", str(cfg)])
    arrivals: dict[int, int] = {}
    sent: dict[int, int] = {}
    try:
        node.wait_line("kfbank node", timeout=60)
        sess = open_session(connect=[ep])
        try:
            sess.declare_subscriber(f"kfbank/{stand}/detections",
                                    lambda s: arrivals.setdefault(json.loads(s.payload.to_bytes())["seq"],
                                                                  time.monotonic_ns()))
            pub = sess.declare_publisher(f"kfbank/{stand}/samples", congestion_control=zenoh.CongestionControl.BLOCK)
            wait_for(lambda: list(sess.liveliness().get(f"kfbank/{stand}/node/*", timeout=1.0)), 20, "node token")
            t0 = time.monotonic()
            for k, p in enumerate(payloads):
                if rate_hz is not None:
                    wait = t0 + k / rate_hz - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                sent[k] = time.monotonic_ns()
                pub.put(p)
            t_pub = time.monotonic() - t0
            def done():
                try:  # a node busy with a backlog may answer late: ask again
                    s = query_json(sess, f"kfbank/{stand}/status")
                except TimeoutError:
                    return None
                return s if s["accepted"] >= len(payloads) else None

            st = wait_for(done, 600, "the node to take every sample")
            t_all = time.monotonic() - t0
        finally:
            sess.close()
    finally:
        node.stop()
    lat = [(arrivals[k] - sent[k]) / 1e6 for k in arrivals if k in sent]
    return {"n": len(payloads), "latencies_ms": lat, "publish_s": t_pub, "done_s": t_all,
            "rate": len(payloads) / t_all, "lag_s": st["lag_s"]}


def main():
    a = args(__doc__)
    secs = 16.0 if a.quick else 60.0
    secs_1k = 30.0 if a.quick else 60.0
    secs_sus = 10.0 if a.quick else 30.0
    print("latency benchmark" + (" (quick)" if a.quick else " (3 runs per figure: latencies pooled, the rest medians)"))
    reps = 1 if a.quick else 3

    def figure(dt, s, rate):  # the machine is shared: the median of repeated runs, figure by figure;
        runs = [measure(dt, s, tmp, rate) for _ in range(reps)]  # the detections' latencies pooled
        out = {k: statistics.median(r[k] for r in runs) for k in runs[0] if k != "latencies_ms"}
        lat = np.array([v for r in runs for v in r["latencies_ms"]])
        out.update(detections=int(lat.size), p50_ms=float(np.percentile(lat, 50)) if lat.size else None,
                   p99_ms=float(np.percentile(lat, 99)) if lat.size else None,
                   max_ms=float(lat.max()) if lat.size else None)
        return out

    with tempfile.TemporaryDirectory(prefix="kfbank-latency-") as d:
        tmp = Path(d)
        r67 = figure(0.015, secs, 1 / 0.015)
        r1k = figure(0.001, secs_1k, 1000.0)
        sus = figure(0.001, secs_sus, None)
    print(f"  {'figure':<44} {'kfbank':>22}   {'target':<26} verdict")
    row("67 Hz: detection latency p50 / p99", f"{r67['p50_ms']:.2f} / {r67['p99_ms']:.2f} ms",
        f"{r67['detections']} detections, max {r67['max_ms']:.2f}", "")
    row("1 kHz: detection latency p50 / p99", f"{r1k['p50_ms']:.2f} / {r1k['p99_ms']:.2f} ms",
        f"p99 < 2 ms ({r1k['detections']} det., max {r1k['max_ms']:.2f})", verdict(r1k["p99_ms"], 2.0, False))
    row("1 kHz: time to take every sample", f"{r1k['done_s']:.1f} s for {r1k['publish_s']:.1f} s", "no backlog",
        verdict(r1k["publish_s"] / r1k["done_s"], 0.95))
    row("highest sustained rate (default bank)", f"{sus['rate']:8.0f} samples/s", "peer: 1 kHz stand", verdict(sus["rate"], 1000))
    emit("latency", {"p50_ms_67hz": r67["p50_ms"], "p99_ms_67hz": r67["p99_ms"], "p50_ms_1khz": r1k["p50_ms"],
                     "p99_ms_1khz": r1k["p99_ms"], "max_ms_1khz": r1k["max_ms"], "detections_1khz": r1k["detections"],
                     "sustained_rate_per_s": sus["rate"], "quick": a.quick})


if __name__ == "__main__":
    main()
