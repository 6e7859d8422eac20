"""The consolidation benchmarks keep running: their --tiny modes, once each."""
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow  # a benchmark in a subprocess: 4-6 s of CPU
@pytest.mark.parametrize("script", ["bench/consolidate.py", "bench/adaptive.py"])
def test_tiny_benchmark_runs_and_prints_its_table(script):
    proc = subprocess.run([sys.executable, script, "--tiny"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "s4_dog" in proc.stdout
    assert "error" not in proc.stdout


@pytest.mark.slow  # a benchmark in a subprocess: ~2 s of CPU
def test_iteration_timing_prints_one_row_per_crowd_in_the_given_order():
    proc = subprocess.run([sys.executable, "bench/consolidate.py", "--iterations", "2e4:40,1e5:200", "--repeats", "2"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    rows = [line.split() for line in proc.stdout.splitlines() if line[:1].isdigit()]
    assert [(r[0], r[1]) for r in rows] == [("20,000", "40"), ("100,000", "200")]
    assert rows[1][-3:] == ["for", "x5", "votes"]  # growth against the first crowd


@pytest.mark.parametrize("spec, message", [("1e6", "expected VOTES:WORKERS"),
                                           ("1e5:3", "at least 5 votes and 5 workers")])
def test_iteration_timing_rejects_a_malformed_crowd(spec, message):
    proc = subprocess.run([sys.executable, "bench/consolidate.py", "--iterations", spec],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert message in proc.stderr


def _bench_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_consolidate", ROOT / "bench" / "consolidate.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_side_s_fits_summarise_to_the_median_time_and_the_highest_peak():
    summarise = _bench_module().summarise
    fits = [{"accuracy": 0.9, "seconds": s, "peak_bytes": p} for s, p in [(3.0, 5), (1.0, 7), (2.0, 6)]]
    assert summarise(fits) == {"accuracy": 0.9, "seconds": 2.0, "all_seconds": [1.0, 2.0, 3.0], "peak_bytes": 7}
    timed_out = {"error": "timed out after 60 s", "timeout": 60}
    assert summarise(fits[:1] + [timed_out]) == timed_out  # a failed fit is not hidden by a good one
    assert summarise([]) is None  # a side that did not run (crowd-kit has no online model)
