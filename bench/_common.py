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


def row(name: str, ours: str, peer: str = "", note: str = "") -> None:
    print(f"  {name:<44} {ours:>22}   {peer:<26} {note}")


def verdict(value: float, target: float, higher_is_better: bool = True) -> str:
    ok = value >= target if higher_is_better else value <= target
    return "meets target" if ok else "MISSES target"


def emit(name: str, figures: dict) -> None:
    print(json.dumps({"bench": name, **figures}, sort_keys=True))
