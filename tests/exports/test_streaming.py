"""The fast writers against straightforward in-memory references: same bytes, bounded memory."""
from __future__ import annotations

import csv
import datetime as dt
import json
import random
import tracemalloc
import zipfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from exports import write_votes, zip_export
from exports._io import dumps, sort_tag, sorted_records
from exports.votes import CSV_COLUMNS, DEPTH_KEY, VOTE_FIELDS

KEY_FIELDS = ("project_id", "task_id", "submitted_at", "worker_id", "assignment_id")


def reference_write_votes(votes: list[dict], directory: Path) -> None:
    """What votes.jsonl / votes.csv mean: each vote as its canonical JSON reads back, sorted by
    (sort_tag of the key fields, canonical JSON), all in memory."""
    keyed = []
    for vote in votes:
        line = {k: v.isoformat() if isinstance(v, (dt.datetime, dt.date)) else v
                for k, v in ((k, vote.get(k)) for k in VOTE_FIELDS)}
        if vote.get("task_kind") == "pairwise_depth":
            line[DEPTH_KEY] = -1 if line["answer"]["closer"] == 0 else 1
        text = dumps(line)
        back = json.loads(text)
        keyed.append(([sort_tag(back[k]) for k in KEY_FIELDS] + [text], back))
    keyed.sort(key=lambda kb: kb[0])
    directory.mkdir(parents=True, exist_ok=True)
    with open(directory / "votes.jsonl", "w", encoding="utf-8", newline="\n") as fj, \
            open(directory / "votes.csv", "w", encoding="utf-8", newline="") as fc:
        writer = csv.writer(fc, lineterminator="\n")
        writer.writerow(CSV_COLUMNS)
        for _, back in keyed:
            fj.write(dumps(back) + "\n")
            writer.writerow([dumps(back["answer"]) if k == "answer" else ("" if back.get(k) is None else back[k])
                             for k in CSV_COLUMNS])


text = st.text(st.characters(blacklist_categories=("Cs",)), max_size=6) | st.sampled_from(["w1", "w2", 'a"b,c\nd'])
scalar = (st.none() | st.booleans() | st.integers(-3, 3) | st.integers()
          | st.floats(allow_nan=False, allow_infinity=False) | text)
json_value = st.recursive(
    scalar,
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(text, inner, max_size=3)
    | st.tuples(inner, inner)  # encoded as a list: reads back as one
    | st.dictionaries(st.integers(-20, 20), inner, min_size=1, max_size=3),  # keys read back as strings
    max_leaves=6,
)
when = st.datetimes(min_value=dt.datetime(2020, 1, 1), max_value=dt.datetime(2030, 1, 1)) | st.sampled_from(
    [dt.datetime(2026, 1, 5, 9, 0, tzinfo=dt.timezone.utc), dt.date(2026, 1, 5)])
# Few distinct key values, so that ties (and identical votes) are common.
key_value = st.sampled_from([1, 2, "1", 2.0, True]) | st.sampled_from(["w1", "w2", None]) | st.tuples(st.integers(0, 2))


@st.composite
def vote(draw) -> dict:
    pairwise = draw(st.booleans())
    answer = ({"closer": draw(st.sampled_from([0, 1, 0.0])), "note": draw(json_value)} if pairwise
              else draw(json_value.filter(lambda v: v is not None)))  # a null answer is refused
    out = {
        "project_id": draw(st.sampled_from([1, 2]) | key_value.filter(lambda v: v is not None)),
        "task_id": draw(st.integers(1, 4) | key_value.filter(lambda v: v is not None)),
        "worker_id": draw(st.sampled_from(["w1", "w2"]) | key_value.filter(lambda v: v is not None)),
        "answer": answer,
    }
    for field in ("task_external_id", "worker_source", "active_ms", "status"):
        if draw(st.booleans()):
            out[field] = draw(scalar | json_value)
    for field in ("started_at", "submitted_at"):
        if draw(st.booleans()):
            out[field] = draw(when | key_value)
    if draw(st.booleans()):
        out["assignment_id"] = draw(key_value | text)
    if pairwise:
        out["task_kind"] = "pairwise_depth"
    elif draw(st.booleans()):
        out["task_kind"] = "orientation"
    return out


@st.composite
def vote_lists(draw) -> list[dict]:
    votes = draw(st.lists(vote(), max_size=25))
    repeats = draw(st.lists(st.integers(0, max(len(votes) - 1, 0)), max_size=5)) if votes else []
    votes += [dict(votes[i]) for i in repeats]  # identical votes must come out identically, in any order
    return draw(st.permutations(votes))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                   HealthCheck.too_slow])
@given(votes=vote_lists(), chunk_size=st.sampled_from([1, 3, 7, None]),
       chunk_bytes=st.sampled_from([1, 2_000, 32 << 20]))
def test_write_votes_equals_the_reference_byte_for_byte(tmp_path_factory, votes, chunk_size, chunk_bytes):
    out = tmp_path_factory.mktemp("fast")
    ref = tmp_path_factory.mktemp("ref")
    counts = write_votes(iter(votes), out, chunk_size=chunk_size, chunk_bytes=chunk_bytes)
    reference_write_votes(votes, ref)
    assert counts == {"votes": len(votes)}
    for name in ("votes.jsonl", "votes.csv"):
        assert (out / name).read_bytes() == (ref / name).read_bytes(), name


def _image_record(i: int, rng: random.Random) -> dict:
    return {"im_file": f"images/im{i:05d}.jpg", "keypoints": [rng.random() for _ in range(2_000)]}


@pytest.mark.slow  # tracemalloc over 12 MB of records: ~9 s of CPU
def test_sorted_records_bounds_a_chunk_by_bytes_not_by_record_count():
    # 300 records of ~40 KB (12 MB of JSON), far below the record-count limit: only the byte
    # budget can keep them from all sitting in memory at once.
    rng = random.Random(0)
    n = 300
    tracemalloc.start()
    try:
        records = (_image_record(i, rng) for i in rng.sample(range(n), n))
        with sorted_records(records, lambda r: [r["im_file"]], chunk_size=100_000, chunk_bytes=1 << 20) as ordered:
            names = [r["im_file"] for r in ordered]
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert names == sorted(f"images/im{i:05d}.jpg" for i in range(n))
    assert ordered.count == n
    assert peak < 6 << 20, f"peak {peak / 2**20:.1f} MB for 12 MB of records and a 1 MB chunk"


def test_sorted_records_iterates_again_after_spilling():
    records = [{"k": (i * 7) % 50, "v": i} for i in range(50)]
    with sorted_records(iter(records), lambda r: [r["k"]], chunk_size=4) as ordered:
        first, second = list(ordered), list(ordered)
    assert first == second == sorted(records, key=lambda r: r["k"])


def _reference_zip(directory: Path, zip_path: Path) -> None:
    with zipfile.ZipFile(zip_path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(directory.rglob("*")):
            if p.is_file():
                info = zipfile.ZipInfo(p.relative_to(directory).as_posix(), date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = 0o644 << 16
                zf.writestr(info, p.read_bytes())


def test_zip_export_is_the_same_bytes_as_zipping_whole_files(tmp_path):
    rng = random.Random(1)
    export = tmp_path / "export"
    (export / "sub").mkdir(parents=True)
    (export / "empty.txt").write_bytes(b"")
    (export / "votes.jsonl").write_text("".join(f'{{"task_id": {rng.randrange(10**6)}}}\n' for _ in range(200_000)))
    (export / "sub" / "noise.bin").write_bytes(rng.randbytes(3 << 20))  # incompressible, several blocks
    zip_export(export, tmp_path / "streamed.zip")
    _reference_zip(export, tmp_path / "whole.zip")
    assert (tmp_path / "streamed.zip").read_bytes() == (tmp_path / "whole.zip").read_bytes()
    with zipfile.ZipFile(tmp_path / "streamed.zip") as zf:
        assert zf.testzip() is None
        assert zf.read("sub/noise.bin") == (export / "sub" / "noise.bin").read_bytes()
