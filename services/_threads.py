"""One BLAS thread for the offline replay.

The bank's matrices are small (a few states and outputs per hypothesis, 33 filters):
a BLAS thread pool costs more to wake than it saves on them, and on a shared machine its
spinning threads contend with everything else. Measured (`bench/bank.py` prints both in
the same run): with a test suite busy on the other of 2 cores, a 16,001-sample replay
(its gain solves call ``scipy.linalg.expm`` and ``solve_discrete_are``) took 431 ms with
OpenBLAS's default pool and 132 ms with one thread (``expm`` of one 6 x 6 matrix: 2.4 ms
-> 20 us); on an otherwise idle machine 1604x and 1679x real time (1.05x; CI's quick run
1789x and 1800x). ``kfbank replay`` (``services.cli.ONE_BLAS_THREAD``) and the bank's
offline benchmarks call :func:`limit_blas_threads` first. ``kfbank node`` does not: with
one thread its 1 kHz detection latency's p99 (the largest of 5 detections in quick mode)
went over 2 ms in 4 of 6 quick runs of bench/latency.py, with the pool in none of 5; but
CI's next run, with the pool, gave 6.3 ms: that tail is noisy either way, and no effect
of the thread count on the node was established. ``kfbank msd`` keeps the pool (its cross products are large); a user who
sets a thread count keeps it.
"""
from __future__ import annotations

import os

__all__ = ["THREAD_ENV", "limit_blas_threads"]

THREAD_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS")


def limit_blas_threads(limit: int = 1):
    """Limit every loaded BLAS library to ``limit`` threads (threadpoolctl), unless the
    environment sets a thread count (``THREAD_ENV``). numpy's and scipy's BLAS are loaded
    first (``scipy.linalg``): a library loaded after the call would keep its pool. Returns
    threadpoolctl's limiter (``restore_original_limits()`` undoes it), or None when the
    environment decides."""
    if any(os.environ.get(v) for v in THREAD_ENV):
        return None
    import numpy  # noqa: F401  (its BLAS)
    import scipy.linalg  # noqa: F401  (scipy's own BLAS, which expm and the DARE use)
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=limit, user_api="blas")
