"""`kfbank teststand`: publish a simulated run (or a recording) over zenoh at its real rate.

Samples go to ``kfbank/<stand>/samples`` with congestion control BLOCK (losing samples is
worse than slowing down), paced by their stand time ``t`` divided by ``--speed``.
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Iterator

import zenoh

from kfbank import Turbofan
from kfbank._samples import encode_samples
from kfbank.sim import get_scenario, run_scenario

from .recording import iter_messages, read_recording
from .zsession import open_session

__all__ = ["scenario_payloads", "publish"]

REPO_RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"


def scenario_payloads(name: str, *, stand: str, seed: int | None = None, dt: float = 0.015,
                      noise: str | None = None) -> Iterator[tuple[float, bytes]]:
    """(t, payload) of a scenario: the shipped recording where it is the same run (default
    seed, dt and sensor noise profile), else a fresh simulation."""
    sc = get_scenario(name)
    shipped = REPO_RECORDINGS / f"{name}.mcap"
    if seed in (None, sc.seed) and dt == 0.015 and noise in (None, sc.noise) and shipped.exists():
        for _topic, _lt, _pt, data in iter_messages(shipped, ["/samples"]):
            obj = json.loads(data)
            obj["stand"] = stand
            yield obj["t"], json.dumps(obj, separators=(",", ":")).encode()
        return
    run = run_scenario(sc, dt=dt, seed=seed, model=Turbofan(noise=noise or sc.noise))
    for _seq, t, payload in encode_samples(run, stand):
        yield t, payload


def recording_payloads(path: str | Path, *, stand: str) -> Iterator[tuple[float, bytes]]:
    for obj in read_recording(path, ["/samples"]).samples:
        obj["stand"] = stand
        yield obj["t"], json.dumps(obj, separators=(",", ":")).encode()


def publish(payloads, *, stand: str, connect=(), listen=(), speed: float = 1.0, start: float | None = None,
            stop: float | None = None, zenoh_extra: dict | None = None, wait_s: float = 10.0, out=print) -> int:
    """Publish ``(t, payload)`` pairs at their stand-time rate; returns the count sent."""
    session = open_session(listen=listen, connect=connect, extra=zenoh_extra)
    try:
        key = f"kfbank/{stand}/samples"
        pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        # wait (bounded) until a node is there, so the first samples are not published into the void
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            if list(session.liveliness().get(f"kfbank/{stand}/node/*", timeout=1.0)):
                break
            time.sleep(0.1)
        else:
            out(f"teststand: no kfbank node for stand {stand} seen within {wait_s:.0f} s; publishing anyway")
        n = 0
        t0_wall = None
        t0 = None
        for t, payload in payloads:
            if start is not None and t < start:
                continue
            if stop is not None and t > stop:
                break
            if t0 is None:
                t0, t0_wall = t, time.monotonic()
            delay = t0_wall + (t - t0) / speed - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            pub.put(payload)
            n += 1
        time.sleep(0.2)  # let the last messages leave before the session closes
        out(f"teststand: published {n} samples to {key}")
        return n
    finally:
        session.close()
