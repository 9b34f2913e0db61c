import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def engine():
    from kfbank import Turbofan

    return Turbofan()


def run_cli(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess:
    """Run the `kfbank` command line in a subprocess (the installed console entry)."""
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)
