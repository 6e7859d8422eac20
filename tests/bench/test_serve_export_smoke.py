"""The serving and export benchmarks keep running: their --tiny modes, once each (not timed tests)."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def run_tiny(*argv: str) -> str:
    proc = subprocess.run([sys.executable, *argv, "--tiny"], cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def table_rows(stdout: str, first_header: str) -> list[list[str]]:
    """The body rows of the Markdown table whose first column is `first_header`."""
    lines = stdout.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"| {first_header} "))
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip("|").split("|")])
    return rows


@pytest.mark.slow  # starts four server processes: ~15 s, more on a busy machine
def test_serve_tiny_prints_ceiling_and_lease_answer_tables_with_answers_served():
    # Two server processes: the path that splits clients over two ports is the one that can break.
    out = run_tiny("bench/serve.py", "--processes", "2")
    ceiling = table_rows(out, "processes")
    assert [row[0] for row in ceiling] == ["2"]
    assert float(ceiling[0][1]) > 0, "the trivial endpoint served nothing"
    pairs = table_rows(out, "db")
    # PostgreSQL joins when the suite runs with the throw-away cluster (make test).
    backends = ["sqlite"] + (["postgres"] if os.environ.get("CROWDSET_TEST_POSTGRES_URL") else [])
    assert [(row[0], row[1]) for row in pairs] == [(b, "2") for b in backends]
    assert float(pairs[0][2]) > 0, "no lease → answer pair completed in the window"
    assert pairs[0][11] == "0", f"requests failed: {out}"


@pytest.mark.slow  # ten subprocesses: ~15 s
def test_export_tiny_prints_every_step_at_both_sizes_with_files_written():
    out = run_tiny("bench/export.py")
    rows = table_rows(out, "step")
    steps = {row[0] for row in rows}
    assert steps == {"votes", "cocoa", "lsp_relative", "zip(votes)", "service: lsp_relative",
                     "service: lsp_relative again"}
    assert len(rows) == 2 * len(steps)
    by_step = {(row[0], row[1]): row for row in rows}
    assert "votes.jsonl" in by_step[("votes", "3,000")][6]
    assert "cocoa.json" in by_step[("cocoa", "3,000")][6]
    assert "lsp_relative.json" in by_step[("service: lsp_relative", "3,000")][6]
