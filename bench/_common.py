"""Shared helpers of the benchmarks: timing medians, the quick flag, the JSON line."""
import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services._threads import limit_blas_threads  # noqa: E402,F401  (bank and detection run as
# `kfbank replay` does, services/cli.py: one BLAS thread)


def args(description: str) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--quick", action="store_true", help="small sizes, for CI")
    p.add_argument("--no-resync", action="store_true", help="(detection) filters do not restart from the model in force")
    return p.parse_args()


def median_time(fn, repeats: int) -> float:
    """Median wall time of ``fn()`` over ``repeats`` runs (shared, noisy machines)."""
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def paired_times(fa, fb, repeats: int) -> tuple[float, float, float]:
    """(median time of fa, of fb, median of the ratios time fb / time fa): fa and fb run in
    turn, each ratio from one adjacent pair, so a slow spell of the shared machine falls
    on both sides of a ratio rather than on one side of it."""
    ta, tb = [], []
    for _ in range(repeats):
        for fn, ts in ((fa, ta), (fb, tb)):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
    return statistics.median(ta), statistics.median(tb), statistics.median(b / a for a, b in zip(ta, tb))


def row(name: str, ours: str, peer: str = "", note: str = "") -> None:
    print(f"  {name:<44} {ours:>22}   {peer:<26} {note}")


def verdict(value: float, target: float, higher_is_better: bool = True) -> str:
    ok = value >= target if higher_is_better else value <= target
    return "meets target" if ok else "MISSES target"


def emit(name: str, figures: dict) -> None:
    print(json.dumps({"bench": name, **figures}, sort_keys=True))
