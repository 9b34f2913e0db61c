"""`kfbank simulate`: write a simulated test-stand run as an MCAP recording."""
from __future__ import annotations

from pathlib import Path

from kfbank import Turbofan
from kfbank._samples import encode_samples
from kfbank.models import check_dt, hypotheses_to_data
from kfbank.sim import get_scenario, run_scenario

from ._progress import Progress
from .recording import McapRecorder, versions

__all__ = ["write_scenario"]


def write_scenario(name: str, out: str | Path, *, seed: int | None = None, dt: float = 0.015,
                   stand: str = "sim-1", progress: bool | None = None, noise: str | None = None) -> dict:
    """Simulate scenario ``name`` and write it to ``out``; returns a summary dict.
    ``noise``: the stand's sensor noise profile (default: the scenario's, test-stand)."""
    sc = get_scenario(name)
    dt = check_dt(dt)
    seed = sc.seed if seed is None else int(seed)
    engine = Turbofan(noise=noise or sc.noise)
    bar = Progress(f"simulate {name}", enabled=progress)
    with McapRecorder(out, topics=("/samples", "/truth")) as rec:  # fails early on a bad path
        run = run_scenario(sc, dt=dt, seed=seed, model=engine, progress=bar)
        rec.metadata("kfbank", {
            "versions": {k: v for k, v in versions().items() if k != "python"},
            "scenario": sc.name, "summary": sc.summary, "seed": str(seed), "dt": repr(dt),
            "stand": stand, "model": engine.describe(), "model_digest": engine.digest(),
            "hypotheses": hypotheses_to_data(engine.default_hypotheses()),
            "source": "kfbank simulate",
        })
        for ev in run.truth:
            rec.write("/truth", ev, t=ev["t"])
        for _seq, t, payload in encode_samples(run, stand):
            rec.write("/samples", payload, t=t)
        n = rec.counts["/samples"]
    return {"scenario": sc.name, "seed": seed, "dt": dt, "noise": engine.noise, "samples": n, "duration_s": float(run.t[-1]),
            "truth": run.truth, "out": str(out)}


def summary_text(s: dict) -> str:
    lines = [f"wrote {s['out']}: scenario {s['scenario']}, seed {s['seed']}, dt {s['dt']} s, {s['noise']} noise, "
             f"{s['samples']} samples over {s['duration_s']:.1f} s"]
    if not s["truth"]:
        lines.append("  ground truth: no change")
    for ev in s["truth"]:
        lines.append(f"  ground truth: {ev['kind']} {ev['name']} at t = {ev['t']:.2f} s")
    return "\n".join(lines)

