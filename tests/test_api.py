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
