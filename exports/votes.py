"""Raw votes (`votes`): every submitted answer that went into an export, so a merge can be re-run.

`votes.jsonl`, one line per answer: `{project_id, task_id, task_external_id, worker_id,
worker_source, answer, started_at, submitted_at, active_ms, assignment_id, status}`; and
`votes.csv` with the same columns, the answer as a JSON string. Datetimes are written in ISO 8601.
A vote given with `task_kind: "pairwise_depth"` also carries the relative-depth release's coding
under the key `"kp0,kp1"`: −1 = kp0 closer (`closer: 0`), +1 = kp1 closer (`closer: 1`).
Lines are sorted by (project_id, task_id, submitted_at, worker_id, assignment_id), with bounded
memory (chunks spilled to disk), so 10^6 votes stream through.
"""
from __future__ import annotations

import csv
import datetime as dt
import json
import os
from pathlib import Path
from typing import Any, Iterable

from exports._io import DEFAULT_CHUNK, dumps, sort_tag, sorted_records
from exports.errors import Checker, SourceError

VOTE_FIELDS: tuple[str, ...] = (
    "project_id", "task_id", "task_external_id", "worker_id", "worker_source", "answer",
    "started_at", "submitted_at", "active_ms", "assignment_id", "status",
)
REQUIRED = ("project_id", "task_id", "worker_id", "answer")
DEPTH_KEY = "kp0,kp1"
CSV_COLUMNS = VOTE_FIELDS + (DEPTH_KEY,)


def _plain(value: Any) -> Any:
    if isinstance(value, (dt.datetime, dt.date)):
        return value.isoformat()
    return value


def _normalise(votes: Iterable[dict]) -> Iterable[dict]:
    c = Checker("write_votes input")
    for i, vote in enumerate(votes):
        where = f"#{i}"
        c.obj(vote, "a vote", where)
        for key in REQUIRED:
            if vote.get(key) is None:
                c.fail(f"missing field {key!r}", where)
        unknown = set(vote) - set(VOTE_FIELDS) - {"task_kind"}
        if unknown:
            c.fail(f"unknown fields {sorted(unknown)}", where)
        line = {key: _plain(vote.get(key)) for key in VOTE_FIELDS}
        if vote.get("task_kind") == "pairwise_depth":
            closer = line["answer"].get("closer") if isinstance(line["answer"], dict) else None
            if closer not in (0, 1) or isinstance(closer, bool):
                c.fail("a pairwise_depth answer must have closer = 0 or 1", where)
            line[DEPTH_KEY] = -1 if closer == 0 else 1
        try:
            dumps(line)
        except (TypeError, ValueError) as exc:
            c.fail(f"not JSON-serialisable: {exc}", where)
        yield line


def _key(line: dict) -> list:
    return [sort_tag(line[k]) for k in ("project_id", "task_id", "submitted_at", "worker_id", "assignment_id")]


def write_votes(votes: Iterable[dict], directory: str | Path, *, chunk_size: int = DEFAULT_CHUNK) -> dict:
    """Write `votes.jsonl` and `votes.csv` into `directory`; returns counts (votes)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    jsonl, csv_path = directory / "votes.jsonl", directory / "votes.csv"
    parts = [jsonl.with_name(jsonl.name + ".partial"), csv_path.with_name(csv_path.name + ".partial")]
    n = 0
    try:
        with sorted_records(_normalise(votes), _key, chunk_size) as ordered, open(
            parts[0], "w", encoding="utf-8", newline="\n"
        ) as fj, open(parts[1], "w", encoding="utf-8", newline="") as fc:
            writer = csv.writer(fc, lineterminator="\n")
            writer.writerow(CSV_COLUMNS)
            for line in ordered:
                fj.write(dumps(line) + "\n")
                writer.writerow(
                    [dumps(line["answer"]) if k == "answer" else ("" if line.get(k) is None else line[k]) for k in CSV_COLUMNS]
                )
                n += 1
        os.replace(parts[0], jsonl)
        os.replace(parts[1], csv_path)
    finally:
        for part in parts:
            if part.exists():
                part.unlink()
    return {"votes": n}


def load_votes(path: str | Path) -> list[dict]:
    """The votes of a `votes.jsonl`, checked line by line."""
    path = Path(path)
    c = Checker(path)
    out = []
    try:
        with open(path, encoding="utf-8") as fh:
            for number, text in enumerate(fh, start=1):
                where = f"line {number}"
                if not text.strip():
                    continue
                try:
                    vote = json.loads(text)
                except (json.JSONDecodeError, RecursionError) as exc:
                    c.fail(f"not valid JSON: {exc}", where)
                c.obj(vote, "a vote", where)
                missing = [k for k in VOTE_FIELDS if k not in vote]
                if missing:
                    c.fail(f"missing fields {missing}", where)
                for key in REQUIRED:
                    if vote[key] is None:
                        c.fail(f"{key} is null", where)
                if DEPTH_KEY in vote and vote[DEPTH_KEY] not in (-1, 1):
                    c.fail(f"{DEPTH_KEY!r} must be -1 or +1", where)
                out.append(vote)
    except (OSError, UnicodeDecodeError) as exc:
        raise SourceError(path, f"cannot read the file: {exc}") from None
    return out
