"""The long-running node's memory: a real `kfbank node` on loopback fed hours of stand
time faster than real time, its resident memory (the node's process and its children: the
recorder) read from /proc as the samples go in.

Two nodes, one after the other: one as a test stand runs it (recording to MCAP and the Rerun
dashboard saved to a file, both rotated every 8 MiB so that rotation happens) and a bare
one (no recording, no dashboard), the peer that says which part grows. The stream: the
reference engine steady at 60 % of take-off fuel flow with a 1 % square-wave excitation,
its periodic orbit (ENGINE.md's simulator, noise-free, settled) with fresh test-stand
sensor noise every sample, at 67 Hz stand time, no change, published at 1000 samples/s
(15 times real time: at 2500/s the node with its dashboard fell behind, its input queue
grew, and that is not what this measures; the figures say whether it kept up). Quick
mode: 0.5 stand hours (the bare node 0.125); full: 4 (1).

Figures: resident memory half-way and at the end; the growth over the last half as a
least-squares slope, in MiB per hour of stand time at 67 Hz. Target: at most 1 MiB per
stand hour (24 MiB a day) for the node as a stand runs it, judged in full mode only
(quick mode's half stand hour is too short for a slope of that size; on a loaded machine
it rose faster, docs/benchmarks.md). Beside it, the node's dashboard alone in a process of
its own (the Rerun SDK with it, no bank), the same number of rows at the same pace, to the
same rotated files: the part of the growth the SDK's own allocations account for. Ends
with one JSON line. Linux only (/proc).
"""
import multiprocessing as mp
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from _common import ROOT, args, emit, row, verdict

from kfbank import Turbofan
from kfbank._samples import encode_rows
from kfbank.sim import FUEL_VALVE, simulate
from services.zsession import open_session

sys.path.insert(0, str(ROOT / "tests"))
from nodeutil import Proc, children, free_port, query_json, wait_for  # noqa: E402

DT = 0.015
RATE = 1000.0  # samples/s published (15 times real time at 67 Hz; the dashboard keeps up)
PER_HOUR = 3600.0 / DT  # samples in a stand hour at 67 Hz
PERIOD = 100  # samples of the square-wave excitation's period (1.5 s)
ROWS_PER_S = RATE * DT * 10.0  # dashboard rows a second of wall time in the node (10 Hz of stand time)
SHARES = (0.1, 0.25, 0.5, 0.625, 0.75, 0.875, 1.0)  # of the samples published: where readings are printed
LATE = 0.5  # the growth is the slope over the last half of the stream
TARGET_MIB_PER_H = 1.0


def orbit(engine):
    """One period (PERIOD samples) of the engine's steady response to the square-wave
    excitation, noise-free, after 60 s of settling: measured inputs and true outputs, and
    the simulation (for channel names and recording resolutions)."""
    wf = 0.6 * engine.takeoff_fuel_flow
    K = int(round(60.0 / DT)) // PERIOD * PERIOD + PERIOD
    cmd = wf * (1 + 0.01 * np.where((np.arange(K) // (PERIOD // 2)) % 2 == 0, 1.0, -1.0))[:, None]
    run = simulate(engine, cmd, DT, actuator=FUEL_VALVE, seed=0, x0=engine.equilibrium(wf), noise=False)
    u, y = run.u[0, -PERIOD:], run.y[0, -PERIOD:]
    drift = np.max(np.abs(y - run.y[0, -2 * PERIOD:-PERIOD]) / np.array(list(engine.sensor_sigma.values())))
    assert drift < 0.01, f"the orbit is not periodic yet ({drift:.3g} sigma a period)"
    return u, y, run


def payloads(engine, n: int, stand: str, seed: int = 7):
    """n samples of a nominal stand: the periodic orbit with fresh sensor noise (ENGINE.md's
    test-stand sigmas) every sample, as JSON payloads at the recording resolution, made as
    they are published (any number of stand hours, no state jump from one period to the
    next)."""
    u, y, run = orbit(engine)
    sig = np.array([engine.sensor_sigma[o] for o in run.output_names])
    rng = np.random.default_rng(seed)
    for k0 in range(0, n, 10 * PERIOD):
        kk = np.arange(k0, min(k0 + 10 * PERIOD, n))
        ys = y[kk % PERIOD] + sig * rng.standard_normal((len(kk), len(sig)))
        yield from encode_rows(stand, kk, [round(float(k * DT), 9) for k in kk], u[kk % PERIOD], ys,
                               run.input_names, run.output_names, run.u_resolution, run.y_resolution)


def late_slope(k: np.ndarray, r: np.ndarray, total: int) -> tuple[np.ndarray, float]:
    """The readings of the last half (``LATE``) of ``total`` items (k: items done, r:
    resident bytes) and their least-squares slope in bytes per item (NaN with fewer than 3)."""
    late = k >= (1.0 - LATE) * total
    return late, float(np.polyfit(k[late], r[late], 1)[0]) if late.sum() >= 3 else float("nan")


def rss_bytes(pid: int) -> int:
    """Resident memory (VmRSS) of process pid; a process gone meanwhile counts 0."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    return 0


def rss_split(pid: int) -> tuple[int, int]:
    """Resident memory of pid itself and of its child processes (the node's recorder)."""
    return rss_bytes(pid), sum(rss_bytes(c) for c in children(pid))


STAND = "soak"


def soak(engine, n: int, name: str, tmp: Path, production: bool) -> dict:
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = tmp / f"{name}.toml"
    text = f'stand = "{STAND}"\nlisten = ["{ep}"]\ndt = {DT}\n'
    if production:
        text += f'record_dir = "{tmp / name}"\nrotate_mb = 8.0\nrerun = "save:{tmp / name}.rrd"\n'
    cfg.write_text(text)
    node = Proc(["node", "--config", str(cfg)])
    samples: list[tuple[int, int, int]] = []  # (samples published, resident bytes: node, its children)
    sent = [0]
    stop = threading.Event()

    def sampler():
        while not stop.is_set():
            samples.append((sent[0], *rss_split(node.p.pid)))
            stop.wait(0.25)

    try:
        node.wait_line("kfbank node", timeout=60)
        sess = open_session(connect=[ep])
        th = threading.Thread(target=sampler, daemon=True)
        try:
            pub = sess.declare_publisher(f"kfbank/{STAND}/samples", congestion_control=zenoh.CongestionControl.BLOCK)
            wait_for(lambda: list(sess.liveliness().get(f"kfbank/{STAND}/node/*", timeout=1.0)), 20, "node token")
            th.start()
            t0 = time.monotonic()
            for k, p in enumerate(payloads(engine, n, STAND)):
                wait = t0 + k / RATE - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                pub.put(p)
                sent[0] = k + 1

            def done():
                try:
                    s = query_json(sess, f"kfbank/{STAND}/status")
                except TimeoutError:
                    return None
                return s if s["received"] >= n and s["queue_depth"] == 0 else None

            t_pub = time.monotonic() - t0
            status = wait_for(done, 600, "the node to take every sample")
            t_all = time.monotonic() - t0
            time.sleep(1.0)  # a last reading or two with everything taken
        finally:
            stop.set()
            if th.is_alive():
                th.join(timeout=5)
            sess.close()
    finally:
        node.stop()
    k = np.array([s[0] for s in samples], float)
    own = np.array([s[1] for s in samples], float)
    kids = np.array([s[2] for s in samples], float)
    r = own + kids
    late, slope = late_slope(k, r, n)  # bytes per sample
    files = sorted((tmp / name).glob("*.mcap")) if production else []
    rrds = [f for f in [tmp / f"{name}.rrd", *sorted(tmp.glob(f"{name}-*.rrd"))] if f.exists()]
    disk = {"mcap_mb_per_stand_hour": sum(f.stat().st_size for f in files) / 1e6 / (n / PER_HOUR),
            "rrd_mb_per_stand_hour": sum(f.stat().st_size for f in rrds) / 1e6 / (n / PER_HOUR)}
    idx = [min(int(np.searchsorted(k, q * n)), len(k) - 1) for q in SHARES]  # the readings at these shares
    at = [float(r[i]) / 2**20 for i in idx]
    return {"stand_hours": n / PER_HOUR, "rss_half_mib": float(r[late][0]) / 2**20, "rss_at_mib": at,
            "rss_end_mib": float(r[-1]) / 2**20,
            "rss_at_own_mib": [float(own[i]) / 2**20 for i in idx] + [float(own[-1]) / 2**20],
            "rss_at_children_mib": [float(kids[i]) / 2**20 for i in idx] + [float(kids[-1]) / 2**20],
            "rss_max_mib": float(r.max()) / 2**20, "growth_mib_per_stand_hour": slope * PER_HOUR / 2**20,
            "readings": int(late.sum()), "detections": status.get("detections"), "files": len(files),
            "rrd_files": len(rrds),
            "rejected": status.get("rejected"), "overflow": status.get("overflow"), "publish_s": t_pub,
            "done_s": t_all, **disk}


def dashboard_alone(rows: int, path: str, conn) -> None:
    """In a process of its own (spawned): the node's dashboard, the Rerun SDK with it,
    logging ``rows`` rows of the default bank's size (8 sensors, 8 innovations, 33
    log-posteriors, 33 CUSUMs) at 10 Hz of stand time to a footerless file rotated at
    8 MiB, as the node does, and at the node's pace (``ROWS_PER_S``); sends back (rows
    logged, resident bytes) readings."""
    from types import SimpleNamespace

    from services.dashboard import Dashboard

    engine = Turbofan()
    outs = [c.name for c in engine.outputs]
    names = [h.name for h in engine.default_hypotheses()] + [f"sentinel:{i}" for i in range(4)]
    dash = Dashboard.from_spec(f"save:{path}", names, outs, rotate_mb=8.0)
    rng = np.random.default_rng(3)
    readings = []
    t0 = time.monotonic()
    for k in range(rows):
        wait = t0 + k / ROWS_PER_S - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        v = rng.standard_normal(len(outs) + 2 * len(names))
        rec = {"active": "nominal", "unexplained": False, "nis": float(v[0] ** 2),
               "log_post": v[len(outs):len(outs) + len(names)], "cusum": np.abs(v[len(outs) + len(names):])}
        dash.log(SimpleNamespace(t=k * 0.1, y=dict(zip(outs, v[:len(outs)].tolist()))),
                 SimpleNamespace(record=rec, detection=None, z=v[:len(outs)]))
        if k % max(1, rows // 200) == 0:
            readings.append((k, rss_bytes(os.getpid())))
    dash.close()
    readings.append((rows, rss_bytes(os.getpid())))
    conn.send(readings)


def dashboard_alone_growth(rows: int, tmp: Path) -> dict:
    """``dashboard_alone`` in a spawned process: its growth over the last half, in MiB per
    stand hour (36,000 rows at 10 Hz), the same slope as the node's."""
    ctx = mp.get_context("spawn")
    here, there = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=dashboard_alone, args=(rows, str(tmp / "alone.rrd"), there), daemon=True)
    t0 = time.monotonic()
    proc.start()
    try:
        if not here.poll(1800):
            raise TimeoutError(f"the dashboard alone did not log {rows} rows in 30 minutes")
        readings = here.recv()
    finally:
        proc.join(timeout=30)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=5)
    k = np.array([x[0] for x in readings], float)
    r = np.array([x[1] for x in readings], float)
    late, slope = late_slope(k, r, rows)  # bytes per row
    return {"rows": rows, "rss_start_mib": float(r[0]) / 2**20, "rss_half_mib": float(r[late][0]) / 2**20,
            "rss_end_mib": float(r[-1]) / 2**20, "growth_mib_per_stand_hour": slope * 36_000 / 2**20,
            "seconds": time.monotonic() - t0}


def main():
    a = args(__doc__)
    hours, bare_hours = (0.5, 0.125) if a.quick else (4.0, 1.0)
    n, nb = int(hours * PER_HOUR), int(bare_hours * PER_HOUR)
    print(f"soak benchmark{' (quick)' if a.quick else ''}: the node as a stand runs it {hours:g} stand hours "
          f"({n} samples at 67 Hz), the bare node {bare_hours:g}, published at {RATE:.0f}/s")
    engine = Turbofan()
    with tempfile.TemporaryDirectory(prefix="kfbank-soak-") as d:
        prod = soak(engine, n, "stand", Path(d), True)
        bare = soak(engine, nb, "bare", Path(d), False)
        alone = dashboard_alone_growth(int(round(n * DT * 10.0)), Path(d))
    print(f"  {'figure':<44} {'kfbank':>22}   {'peer':<26} verdict")
    row("resident memory half-way", f"{prod['rss_half_mib']:.1f} MiB", f"bare node {bare['rss_half_mib']:.1f} MiB", "")
    row("resident memory at 10/25/50/62/75/88/100 %", " ".join(f"{v:.0f}" for v in prod["rss_at_mib"]) + " MiB",
        "bare " + " ".join(f"{v:.0f}" for v in bare["rss_at_mib"]), "")
    row("resident memory at the end", f"{prod['rss_end_mib']:.1f} MiB", f"bare node {bare['rss_end_mib']:.1f} MiB", "")
    row("  of it the node's process, the same shares", " ".join(f"{v:.0f}" for v in prod["rss_at_own_mib"][:-1]),
        f"at the end {prod['rss_at_own_mib'][-1]:.1f} MiB", "")
    row("  its recorder process", " ".join(f"{v:.0f}" for v in prod["rss_at_children_mib"][:-1]),
        f"at the end {prod['rss_at_children_mib'][-1]:.1f} MiB", "")
    row("growth over the last half", f"{prod['growth_mib_per_stand_hour']:+.2f} MiB/stand h",
        f"bare node {bare['growth_mib_per_stand_hour']:+.2f}; <= {TARGET_MIB_PER_H}",
        "(quick: no verdict)" if a.quick else verdict(prod["growth_mib_per_stand_hour"], TARGET_MIB_PER_H, False))
    row("the dashboard alone: growth, same rows and pace", f"{alone['growth_mib_per_stand_hour']:+.2f} MiB/stand h",
        f"{alone['rows']} rows, {alone['rss_start_mib']:.0f} -> {alone['rss_end_mib']:.0f} MiB", "")
    row("time to take every sample", f"{prod['done_s']:.1f} s for {prod['publish_s']:.1f} s",
        f"bare node {bare['done_s']:.1f} s for {bare['publish_s']:.1f}", "kept up" if
        prod["done_s"] < 1.05 * prod["publish_s"] + 2.0 else "FELL BEHIND (the growth is its queue)")
    row("files rotated at 8 MiB: MCAP / dashboard", f"{prod['files']} / {prod['rrd_files']}",
        f"detections {prod['detections']} / {bare['detections']}", f"overflow {prod['overflow']} / {bare['overflow']}")
    row("disk per stand hour: MCAP / dashboard", f"{prod['mcap_mb_per_stand_hour']:.0f} / "
        f"{prod['rrd_mb_per_stand_hour']:.0f} MB", "", "")
    emit("soak", {**{f"node_{k}": v for k, v in prod.items()}, **{f"bare_{k}": v for k, v in bare.items()},
                  **{f"dashboard_alone_{k}": v for k, v in alone.items()}, "quick": a.quick})


if __name__ == "__main__":
    main()
