"""The public surface changes only on purpose."""
import numpy as np

import kfbank
from kfbank.models import rk4_predict


def test_public_api_is_pinned():
    assert kfbank.__all__ == sorted([
        "Channel", "ConfigError", "DimensionError", "Hypothesis", "HypothesisError", "KfbankError", "Model",
        "ModelError", "NumericalError", "ScenarioError", "Turbofan", "__version__", "load_hypotheses", "zoh"])
    for name in kfbank.__all__:
        assert hasattr(kfbank, name)
    # every error a user can cause is a KfbankError and the built-in that fits
    assert issubclass(kfbank.DimensionError, ValueError) and issubclass(kfbank.DimensionError, kfbank.KfbankError)
    assert issubclass(kfbank.ScenarioError, LookupError)


def test_the_library_imports_no_io_package():
    import subprocess
    import sys

    code = ("import sys, kfbank, kfbank.bank, kfbank.detect, kfbank.msd, kfbank.sim, kfbank._pipeline; "
            "bad = [m for m in ('zenoh', 'mcap', 'rerun') if m in sys.modules]; print(bad); sys.exit(bool(bad))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


def test_rk4_predict_for_models_without_a_closed_form():
    f = lambda x, u, p: -x + u  # noqa: E731
    x = np.array([[1.0], [2.0]])
    u = np.zeros((2, 1))
    out = rk4_predict(f, x, u, None, 0.5, 0.01)
    np.testing.assert_allclose(out, x * np.exp(-0.5), rtol=1e-9)


def test_replay_runs_one_blas_thread_unless_the_user_sets_one(tmp_path):
    """`kfbank replay` limits every loaded BLAS library to one thread (small matrices:
    services/_threads.py); msd and the node keep the pool; a thread count in the
    environment is the user's and is kept."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from services._threads import THREAD_ENV

    code = ("import json, sys; from services import cli; from threadpoolctl import threadpool_info; "
            "cli.limit_blas_threads = (lambda f: lambda: (f(), print(json.dumps(sorted({i['num_threads'] "
            "for i in threadpool_info() if i['user_api'] == 'blas'})))))(cli.limit_blas_threads); "
            "cli.main(sys.argv[1:])")
    env = {k: v for k, v in os.environ.items() if k not in THREAD_ENV}
    env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).resolve().parents[1]), env.get("PYTHONPATH", "")])
    r = subprocess.run([sys.executable, "-c", code, "replay", "no-such.mcap"], capture_output=True, text=True,
                       timeout=120, env=env, cwd=tmp_path)
    assert r.stdout.splitlines()[0] == "[1]", r.stdout + r.stderr
    assert "no-such.mcap" in r.stderr  # and the command ran on
    r = subprocess.run([sys.executable, "-c", code, "msd", "no-such.mcap", "--out", "x"], capture_output=True,
                       text=True, timeout=120, env=env, cwd=tmp_path)
    assert r.stdout == "", r.stdout  # not called
    from services._threads import limit_blas_threads
    os.environ["OPENBLAS_NUM_THREADS"] = "2"
    try:
        assert limit_blas_threads() is None
    finally:
        del os.environ["OPENBLAS_NUM_THREADS"]
