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
from json.encoder import encode_basestring
from typing import Any, Callable, Iterable, Iterator

from exports._io import DEFAULT_CHUNK, DEFAULT_CHUNK_BYTES, dumps, sort_tag, sorted_items
from exports.errors import Checker, SourceError

VOTE_FIELDS: tuple[str, ...] = (
    "project_id", "task_id", "task_external_id", "worker_id", "worker_source", "answer",
    "started_at", "submitted_at", "active_ms", "assignment_id", "status",
)
REQUIRED = ("project_id", "task_id", "worker_id", "answer")
DEPTH_KEY = "kp0,kp1"
CSV_COLUMNS = VOTE_FIELDS + (DEPTH_KEY,)


_KEY_FIELDS = ("project_id", "task_id", "submitted_at", "worker_id", "assignment_id")
_ENCODER = json.JSONEncoder(sort_keys=True, ensure_ascii=False, allow_nan=False, separators=(", ", ": "))
_SCALARS = frozenset({str, int, float, bool, type(None)})
_LITERALS = {None: "null", True: "true", False: "false"}
_LINE_ORDER = tuple(sorted(CSV_COLUMNS))  # the canonical line's key order (sort_keys)
_KEY_TEXT = {k: encode_basestring(k) + ": " for k in CSV_COLUMNS}
_INF = float("inf")


def _plain(value: Any) -> Any:
    if isinstance(value, (dt.datetime, dt.date)):
        return value.isoformat()
    return value


def _is_plain(value: Any) -> bool:
    """JSON that reads back as the same types and key order after `dumps`: `loads(dumps(v))`
    would be `v` again (no tuples, no non-str keys, no subclasses)."""
    kind = type(value)
    if kind in _SCALARS:
        return True
    if kind is dict:
        return all(type(k) is str and _is_plain(v) for k, v in value.items())
    if kind is list:
        return all(map(_is_plain, value))
    return False


def _scalar_text(value: Any) -> str | None:
    """`dumps(value)` for an exact str/int/bool/None or finite float; None for anything else."""
    kind = type(value)
    if kind is str:
        return encode_basestring(value)
    if kind is int:
        return int.__repr__(value)
    if kind is float:
        return float.__repr__(value) if -_INF < value < _INF else None
    if value is None or kind is bool:
        return _LITERALS[value]
    return None


def _tagged(value: Any) -> tuple:
    """`sort_tag` as a tuple."""
    kind = type(value)
    if kind is str:
        return 2, value
    if kind is int or kind is float:
        return 1, value
    return tuple(sort_tag(value))


def _key(line: dict) -> tuple:
    """The sort key of a vote as read back from its line, flattened: (tag, value) per field."""
    return tuple(x for k in _KEY_FIELDS for x in _tagged(line[k]))


class _Echo:
    """A file for `csv.writer` whose `write` returns the text, so `writerow` gives the row."""

    def write(self, text: str) -> str:
        return text


def _csv_rows() -> Callable[[Iterable], str]:
    return csv.writer(_Echo(), lineterminator="\n").writerow


def _csv_row(csv_row: Callable, line: dict, answer_text: str) -> str:
    return csv_row([answer_text if k == "answer" else ("" if line.get(k) is None else line[k]) for k in CSV_COLUMNS])


def _items(votes: Iterable[dict]) -> Iterator[tuple]:
    """Each vote checked and encoded once: (sort key, canonical line, CSV row).

    The line and the row are what the vote reads back as from its JSON (as a JSON file of the votes
    would give them); for plain values that is the vote itself, so nothing is decoded again."""
    c = Checker("write_votes input")
    csv_row = _csv_rows()
    allowed = frozenset(VOTE_FIELDS) | {"task_kind"}
    for i, vote in enumerate(votes):
        if not isinstance(vote, dict):
            c.obj(vote, "a vote", f"#{i}")
        for key in REQUIRED:
            if vote.get(key) is None:
                c.fail(f"missing field {key!r}", f"#{i}")
        if not allowed.issuperset(vote):
            c.fail(f"unknown fields {sorted(set(vote) - allowed)}", f"#{i}")
        line = {key: _plain(vote.get(key)) for key in VOTE_FIELDS}
        if vote.get("task_kind") == "pairwise_depth":
            closer = line["answer"].get("closer") if isinstance(line["answer"], dict) else None
            if closer not in (0, 1) or isinstance(closer, bool):
                c.fail("a pairwise_depth answer must have closer = 0 or 1", f"#{i}")
            line[DEPTH_KEY] = -1 if closer == 0 else 1
        item = _fast_item(line, csv_row)
        if item is None:
            try:
                text = dumps(line)
            except (TypeError, ValueError) as exc:
                c.fail(f"not JSON-serialisable: {exc}", f"#{i}")
            back = json.loads(text)
            out = dumps(back)
            item = (_key(back) + (text,), out, _csv_row(csv_row, back, dumps(back["answer"])))
        yield item


def _fast_item(line: dict, csv_row: Callable) -> tuple | None:
    """The item of a vote whose fields are exact scalars and whose answer is plain JSON, with the
    line assembled from the encoded fields (the same text as `dumps(line)`); None otherwise."""
    answer = line["answer"]
    if not _is_plain(answer):
        return None
    parts = []
    for k in _LINE_ORDER:
        if k == "answer":
            try:
                text = answer_text = _ENCODER.encode(answer)
            except (TypeError, ValueError):
                return None
        elif k in line:
            text = _scalar_text(line[k])
            if text is None:
                return None
        else:
            continue
        parts.append(_KEY_TEXT[k] + text)
    text = "{" + ", ".join(parts) + "}"
    key = []
    for k in _KEY_FIELDS:
        key += _tagged(line[k])
    key.append(text)
    return tuple(key), text, _csv_row(csv_row, line, answer_text)


def write_votes(
    votes: Iterable[dict], directory: str | Path, *, chunk_size: int | None = DEFAULT_CHUNK,
    chunk_bytes: int = DEFAULT_CHUNK_BYTES,
) -> dict:
    """Write `votes.jsonl` and `votes.csv` into `directory`; returns counts (votes)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    jsonl, csv_path = directory / "votes.jsonl", directory / "votes.csv"
    parts = [jsonl.with_name(jsonl.name + ".partial"), csv_path.with_name(csv_path.name + ".partial")]
    n = 0
    try:
        with sorted_items(_items(votes), chunk_size, chunk_bytes) as ordered, open(
            parts[0], "w", encoding="utf-8", newline="\n"
        ) as fj, open(parts[1], "w", encoding="utf-8", newline="") as fc:
            fc.write(_csv_rows()(CSV_COLUMNS))
            for _, line, row in ordered:
                fj.write(line)
                fj.write("\n")
                fc.write(row)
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
