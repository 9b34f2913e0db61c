"""`kfbank demo`: the embedded default. A node and a test stand on loopback (two processes
talking zenoh), a scripted fault, the detection with its delay, the recording."""
from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from kfbank.sim import get_scenario

from .zsession import open_session


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_demo(out_dir: Path, *, scenario: str = "sensor-bias", window: float = 25.0, speed: float = 5.0) -> int:
    sc = get_scenario(scenario)
    t_fault = min([c.t_on for c in sc.changes] + [t.t_on for t in sc.terms] + [sc.duration / 2])
    start, stop = max(0.0, t_fault - window / 2), min(sc.duration, t_fault + window / 2)
    out_dir.mkdir(parents=True, exist_ok=True)
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    stand = "demo-1"
    rrd = out_dir / "dashboard.rrd"
    print(f"kfbank demo: scenario {scenario} ({sc.summary})")
    print(f"  node and test stand on {ep}; publishing t = {start:.1f} .. {stop:.1f} s at {speed:g}x real rate")
    node = subprocess.Popen([sys.executable, "-m", "services.cli", "node", "--stand", stand, "--listen", ep,
                             "--record", str(out_dir), "--rerun", f"save:{rrd}"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    got: list[dict] = []
    arrived = threading.Event()
    sess = None
    lines: list[str] = []
    up = threading.Event()

    def read_node() -> None:  # the node's output, collected; `up` once it takes samples
        for line in node.stdout:
            lines.append(line)
            if line.startswith("kfbank node"):
                up.set()
        up.set()  # it exited

    reader = threading.Thread(target=read_node, daemon=True)
    reader.start()
    try:
        print("  waiting for the node (the first run compiles its kernels, then they are cached)")
        if not up.wait(timeout=600) or node.poll() is not None:
            print("".join(lines), file=sys.stderr)
            print("  the node did not start", file=sys.stderr)
            return 1
        sess = open_session(connect=[ep])

        def on_det(sample: zenoh.Sample) -> None:
            got.append(json.loads(sample.payload.to_bytes()))
            arrived.set()

        sess.declare_subscriber(f"kfbank/{stand}/detections", on_det)
        stand_proc = subprocess.run(
            [sys.executable, "-m", "services.cli", "teststand", "--scenario", scenario, "--stand", stand,
             "--connect", ep, "--speed", str(speed), "--start", str(start), "--stop", str(stop)],
            capture_output=True, text=True, timeout=300)
        if stand_proc.returncode != 0:
            print(stand_proc.stdout + stand_proc.stderr, file=sys.stderr)
            return 1
        print("  " + stand_proc.stdout.strip().splitlines()[-1])
        arrived.wait(timeout=10.0)
        time.sleep(0.5)
        status = None
        for reply in sess.get(f"kfbank/{stand}/status", timeout=5.0):
            if reply.ok is not None:
                status = json.loads(reply.ok.payload.to_bytes())
    finally:
        if sess is not None:
            sess.close()
        node.send_signal(signal.SIGTERM)
        try:
            node.wait(timeout=30)
        except subprocess.TimeoutExpired:
            node.kill()
            node.wait()
        reader.join(timeout=10)
    truth = [(c.t_on, c.hypothesis.name) for c in sc.changes]
    if not got:
        print("  no detection arrived")
    for d in got:
        lag = [t for t, _ in truth if t <= d["t_detect"]]
        true_delay = f", {1000 * (d['t_detect'] - lag[-1]):.0f} ms after the true change" if lag else ""
        print(f"  DETECTION  t = {d['t_detect']:.3f} s: {d['from']} -> {d['to']}  "
              f"(onset estimate {d['t_onset']:.3f} s{true_delay}; llr {d['llr']:.1f} >= {d['threshold']:.1f} nats "
              f"at {d['false_alarm_rate_per_hour']} false alarms/h)")
    for t, name in truth:
        print(f"  truth:     t = {t:.3f} s: {name}")
    if status:
        print(f"  node status: received {status['received']}, accepted {status['accepted']}, "
              f"rejected {status['rejected']}, in force: {status['active']}")
    recs = sorted(out_dir.glob(f"{stand}-*.mcap"))
    for r in recs:
        print(f"  recording: {r}")
    if rrd.exists():
        print(f"  dashboard: {rrd}  (open with: rerun {rrd})")
    print(f"  node exit status {node.returncode}")
    ok = bool(got) and node.returncode == 0
    return 0 if ok else 1
