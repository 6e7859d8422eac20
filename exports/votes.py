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


def _float_text(value: float) -> str:
    if not -_INF < value < _INF:
        raise ValueError("not a finite float")
    return float.__repr__(value)


# `dumps` of an exact scalar, by type; a type not here (or a non-finite float) takes the slow path.
_SCALAR_TEXT: dict[type, Callable[[Any], str]] = {
    str: encode_basestring, int: int.__repr__, float: _float_text, bool: lambda v: "true" if v else "false",
    type(None): lambda v: "null",
}
# `sort_tag` of an exact scalar, as a tuple.
_SCALAR_TAG: dict[type, Callable[[Any], tuple]] = {
    str: lambda v: (2, v), int: lambda v: (1, v), float: lambda v: (1, v), bool: lambda v: (1, int(v)),
    type(None): lambda v: (0, 0),
}
_ANSWER = VOTE_FIELDS.index("answer")
_KEY_INDEX = tuple(VOTE_FIELDS.index(k) for k in _KEY_FIELDS)
_REQUIRED_INDEX = tuple(VOTE_FIELDS.index(k) for k in REQUIRED)
# (prefix "key": , index in the values) in the canonical line's key order (sort_keys), without
# and with the depth coding (which comes last in the values).
_LINE_PLAN = tuple(
    tuple((encode_basestring(k) + ": ", columns.index(k)) for k in sorted(columns))
    for columns in (VOTE_FIELDS, CSV_COLUMNS)
)


def _tagged(value: Any) -> tuple:
    """`sort_tag` as a tuple."""
    tag = _SCALAR_TAG.get(type(value))
    return tag(value) if tag is not None else tuple(sort_tag(value))


def _key(line: dict) -> tuple:
    """The sort key of a vote as read back from its line, flattened: (tag, value) per field."""
    return tuple(x for k in _KEY_FIELDS for x in _tagged(line[k]))


class _Echo:
    """A file for `csv.writer` whose `write` returns the text, so `writerow` gives the row."""

    def write(self, text: str) -> str:
        return text


def _csv_rows() -> Callable[[Iterable], str]:
    return csv.writer(_Echo(), lineterminator="\n").writerow


def _items(votes: Iterable[dict]) -> Iterator[tuple]:
    """Each vote checked and encoded once: (sort key, canonical line, CSV row).

    The line and the row are what the vote reads back as from its JSON (what a JSON file of the
    votes gives); for exact scalars and a plain answer that is the vote itself, so the line is
    assembled from its encoded fields and nothing is decoded again. Anything else (tuples, dates
    elsewhere than in scalars, non-str keys) goes through `dumps` and `json.loads` as it is."""
    c = Checker("write_votes input")
    csv_row = _csv_rows()
    allowed = frozenset(VOTE_FIELDS) | {"task_kind"}
    scalars, scalar_text, scalar_tag = _SCALARS, _SCALAR_TEXT, _SCALAR_TAG
    answer_at = _ANSWER
    p, t, s, w, a = _KEY_INDEX
    for i, vote in enumerate(votes):
        if not isinstance(vote, dict):
            c.obj(vote, "a vote", f"#{i}")
        values = [v if type(v) in scalars else _plain(v) for v in map(vote.get, VOTE_FIELDS)]
        for j, key in zip(_REQUIRED_INDEX, REQUIRED):
            if values[j] is None:
                c.fail(f"missing field {key!r}", f"#{i}")
        if not allowed.issuperset(vote):
            c.fail(f"unknown fields {sorted(set(vote) - allowed)}", f"#{i}")
        answer = values[answer_at]
        pairwise = vote.get("task_kind") == "pairwise_depth"
        if pairwise:
            closer = answer.get("closer") if isinstance(answer, dict) else None
            if closer not in (0, 1) or isinstance(closer, bool):
                c.fail("a pairwise_depth answer must have closer = 0 or 1", f"#{i}")
            values.append(-1 if closer == 0 else 1)
        try:
            if not _is_plain(answer):
                raise TypeError("not plain JSON")
            answer_text = _ENCODER.encode(answer)
            values[answer_at] = None
            texts = [scalar_text[type(v)](v) for v in values]
            texts[answer_at] = answer_text
            values[answer_at] = answer
            line = "{" + ", ".join([prefix + texts[j] for prefix, j in _LINE_PLAN[pairwise]]) + "}"
            key = (*scalar_tag[type(values[p])](values[p]), *scalar_tag[type(values[t])](values[t]),
                   *scalar_tag[type(values[s])](values[s]), *scalar_tag[type(values[w])](values[w]),
                   *scalar_tag[type(values[a])](values[a]), line)
        except (KeyError, TypeError, ValueError):
            values[answer_at] = answer
            yield _slow_item(dict(zip(CSV_COLUMNS, values)), csv_row, c, f"#{i}")
            continue
        row = ["" if v is None else v for v in values]
        row[answer_at] = answer_text
        if not pairwise:
            row.append("")
        yield key, line, csv_row(row)


def _slow_item(line: dict, csv_row: Callable, c: Checker, where: str) -> tuple:
    """The item of a vote that is not plain: sorted as its canonical JSON, written as read back."""
    try:
        text = dumps(line)
    except (TypeError, ValueError) as exc:
        c.fail(f"not JSON-serialisable: {exc}", where)
    back = json.loads(text)
    row = [dumps(back["answer"]) if k == "answer" else ("" if back.get(k) is None else back[k]) for k in CSV_COLUMNS]
    return _key(back) + (text,), dumps(back), csv_row(row)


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
