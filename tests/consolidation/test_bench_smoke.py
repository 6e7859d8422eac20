"""The consolidation benchmarks keep running: their --tiny modes, once each."""
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("script", ["bench/consolidate.py", "bench/adaptive.py"])
def test_tiny_benchmark_runs_and_prints_its_table(script):
    proc = subprocess.run([sys.executable, script, "--tiny"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "s4_dog" in proc.stdout
    assert "error" not in proc.stdout
