"""The predictions upload parser: what it reads back, and a clear 422 (never another error) for anything else."""
from __future__ import annotations

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.services.errors import Invalid
from app.services.predictions import parse_predictions

_task = st.text(st.characters(blacklist_categories=("Cs", "Cc")), min_size=1, max_size=20)
_rows = st.lists(st.fixed_dictionaries({"task": _task, "answer": st.fixed_dictionaries({"closer": st.integers(0, 1)})},
                                       optional={"score": st.floats(0, 1)}), max_size=20)


@settings(max_examples=150, deadline=None)
@given(_rows)
def test_jsonl_rows_read_back_as_written(rows):
    parsed = parse_predictions("\n".join(json.dumps(r) for r in rows), "jsonl")
    assert [(p["task"], p["answer"], p["score"]) for p in parsed] == [
        (("external", r["task"]), r["answer"], r.get("score")) for r in rows]


@settings(max_examples=150, deadline=None)
@given(_rows)
def test_csv_rows_read_back_as_written(rows):
    import csv
    import io

    out = io.StringIO()
    writer = csv.writer(out)
    writer.writerow(["task", "answer", "score"])
    for r in rows:
        writer.writerow([r["task"], json.dumps(r["answer"]), "" if r.get("score") is None else repr(r["score"])])
    parsed = parse_predictions(out.getvalue(), "csv")
    assert [(p["task"][1], p["answer"], p["score"]) for p in parsed] == [
        (r["task"], r["answer"], r.get("score")) for r in rows]


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=200), st.sampled_from(["jsonl", "csv"]))
def test_any_text_parses_or_is_refused_with_invalid(text, fmt):
    try:
        rows = parse_predictions(text, fmt)
    except Invalid as exc:
        assert exc.detail and all("msg" in d for d in exc.detail)
        return
    assert all(set(r) == {"task", "answer", "score", "line"} for r in rows)


@pytest.mark.parametrize("line, message", [('{"task_id": "3", "answer": {}}', "task_id must be an integer"),
                                           ('{"task": true, "answer": {}}', "or task_id is required"),
                                           ('{"task": "a", "answer": {}, "score": "high"}', "score must be a number"),
                                           ('[1, 2]', "must be a JSON object")])
def test_a_bad_row_says_what_is_wrong(line, message):
    with pytest.raises(Invalid, match=message):
        parse_predictions(line, "jsonl")
