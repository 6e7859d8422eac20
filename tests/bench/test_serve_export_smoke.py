"""The serving and export benchmarks keep running: their --tiny modes, once each (not timed tests)."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def run_tiny(*argv: str, timeout: int = 180) -> str:
    proc = subprocess.run([sys.executable, *argv, "--tiny"], cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def cells(line: str) -> list[str]:
    return [cell.strip() for cell in line.strip().strip("|").split("|")]


def table_rows(stdout: str, *first_headers: str) -> list[list[str]]:
    """The body rows of the Markdown table whose first columns are `first_headers`."""
    lines = stdout.splitlines()
    start = next(i for i, line in enumerate(lines)
                 if line.startswith("|") and cells(line)[:len(first_headers)] == list(first_headers))
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append(cells(line))
    return rows


@pytest.mark.slow  # starts 12 (24 with PostgreSQL) server processes: ~45 s, more on a busy machine
def test_serve_tiny_prints_ceiling_and_lease_answer_tables_with_answers_served():
    # Two server processes: the path that splits clients over two ports is the one that can break.
    # Two rounds: the per-round ratios and the medians table.
    out = run_tiny("bench/serve.py", "--processes", "2", "--rounds", "2")
    ceiling = table_rows(out, "round", "processes")
    assert [row[:2] for row in ceiling] == [["1", "2"], ["2", "2"]]
    assert all(float(row[2]) > 0 for row in ceiling), "the trivial endpoint served nothing"
    pairs = table_rows(out, "round", "db")
    # PostgreSQL joins when the suite runs with the throw-away cluster (make test).
    backends = ["sqlite"] + (["postgres"] if os.environ.get("CROWDSET_TEST_POSTGRES_URL") else [])
    protocols = ["lease, answer", "answer+next"]
    assert [tuple(row[:4]) for row in pairs] == [(r, b, "2", p) for r in "12" for b in backends for p in protocols]
    for row in pairs:
        pairs_per_s, requests_per_s = float(row[4]), float(row[5])
        assert pairs_per_s > 0, "no lease → answer pair completed in the window"
        assert row[13] == "0", f"requests failed: {out}"
        if row[3] == "lease, answer":
            assert requests_per_s == pytest.approx(2 * pairs_per_s, abs=1)
        else:  # one request a pair, plus the first lease of each client when it falls in the window
            assert pairs_per_s <= requests_per_s <= pairs_per_s + 8 / 1.0 + 1
        # The ratio is to the same round's ceiling.
        ceiling_rps = float(ceiling[int(row[0]) - 1][2])
        assert abs(float(row[6]) - pairs_per_s / ceiling_rps) < 0.01
    medians = table_rows(out, "db", "processes")
    assert [tuple(row[:3]) for row in medians] == [(b, "2", p) for b in backends for p in protocols]
    for row in medians:
        ratios = sorted(float(r[6]) for r in pairs if (r[1], r[3]) == (row[0], row[2]))
        assert float(row[4].split()[0]) == pytest.approx(sum(ratios) / 2, abs=0.011)


@pytest.mark.slow  # twenty subprocesses: ~30 s, minutes on a busy machine
@pytest.mark.timeout(600)
def test_export_tiny_prints_every_step_at_both_sizes_with_files_written():
    out = run_tiny("bench/export.py", timeout=540)
    rows = table_rows(out, "step")
    steps = {row[0] for row in rows}
    assert steps == {"votes", "cocoa", "lsp_relative", "zip(votes)", "service: lsp_relative",
                     "service: lsp_relative again", "service: cocoa", "service: cocoa again"}
    assert len(rows) == 2 * len(steps)
    by_step = {(row[0], row[1]): row for row in rows}
    assert "votes.jsonl" in by_step[("votes", "3,000")][6]
    assert "cocoa_beta2015.json" in by_step[("cocoa", "3,000")][6]
    assert "relative_depth_lsp_v1.json" in by_step[("service: lsp_relative", "3,000")][6]
    # The COCO-a build's export: both stages' files.
    assert "cocoa_beta2015.json" in by_step[("service: cocoa", "3,000")][6]
    assert "interactions.json" in by_step[("service: cocoa", "3,000")][6]
    assert "votes.parquet" in by_step[("service: lsp_relative", "3,000")][6]
    # The answer streams, every row of the seeded project sent.
    streams = table_rows(out, "stream")
    assert [tuple(row[:2]) for row in streams] == [(f"GET /answers?format={fmt}", "3,000") for fmt in ("jsonl", "csv")]
    assert all(float(row[3].replace(",", "")) > 0 for row in streams)
    # Every step against the limit measured after it: a read (database steps) and a write.
    limits = table_rows(out, "step", "votes", "seconds", "CPU s")
    assert len(limits) == 2 * len(steps) + 2
    for row in limits:
        seconds, limit, ratio = float(row[2]), float(row[6]), float(row[7])
        assert (row[4] == "-") == (not row[0].startswith(("service", "answers"))), row
        if limit >= 0.05:  # the printed figures are rounded to 0.01 s
            assert ratio == pytest.approx(seconds / limit, rel=0.25, abs=0.1)


def test_round_trips_prints_the_cost_of_one_statement_for_each_database():
    out = run_tiny("bench/serve.py", "--round-trips")
    rows = table_rows(out, "db", "statements")
    backends = ["sqlite"] + (["postgres"] if os.environ.get("CROWDSET_TEST_POSTGRES_URL") else [])
    assert [row[0] for row in rows] == backends
    for row in rows:
        assert row[1] == "500"
        assert float(row[2]) > 0 and float(row[3]) >= 0
        assert (row[4] == "-") == (row[0] == "sqlite")


@pytest.mark.postgres
def test_pg_statements_says_how_to_preload_the_extension_when_the_server_lacks_it():
    # The suite's cluster is started without pg_stat_statements preloaded.
    from conftest import postgres_base_url

    proc = subprocess.run([sys.executable, "bench/serve.py", "--tiny", "--backends", "postgres", "--pg-statements",
                           "--postgres-url", postgres_base_url()], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "shared_preload_libraries" in proc.stderr


def test_pg_statements_needs_postgresql_among_the_backends():
    proc = subprocess.run([sys.executable, "bench/serve.py", "--tiny", "--backends", "sqlite", "--pg-statements"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "needs PostgreSQL among --backends" in proc.stderr


@pytest.mark.slow  # serves and profiles pairs under cProfile: ~6 s of CPU
def test_profile_prints_the_cost_of_a_pair_with_batches_and_retries_and_a_cprofile_table():
    import re

    out = run_tiny("bench/serve.py", "--profile", "--postgres-url", "")  # SQLite, also under `make test`
    line = next(line for line in out.splitlines() if "ms CPU per pair" in line)
    numbers = re.search(r"([\d.]+) ms wall, ([\d.]+) ms CPU per pair \((\d+) pairs/s\).* ([\d.]+) requests per group "
                        r"commit, ([\d.]+) retries \(RetryLater\) per request", line)
    assert numbers, line
    wall, cpu, rate, per_batch, retries = map(float, numbers.groups())
    assert wall > 0 and cpu > 0 and rate > 0
    assert per_batch >= 1 and retries == 0  # SQLite's leases never wait for a row lock
    written = re.search(r"([\d.]+) KiB a pair written by this process \(WAL, checkpoints\)", out)
    assert written and float(written.group(1)) > 0, out  # every pair writes its lease and answer
    assert "cProfile of the event loop's thread" in out and "ncalls" in out
