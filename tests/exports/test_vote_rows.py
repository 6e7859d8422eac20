"""The votes files and the /answers stream from the columnar reader: the bytes of the plain path, for
every task kind and both databases; votes.parquet as pandas and HF `datasets` read it back."""
from __future__ import annotations

import csv
import io
import json
import random
from datetime import datetime, timedelta, timezone
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sqlalchemy import insert

import exports
from app.db import make_engine, make_sessionmaker, read_only_bind
from app.models import Answer, Assignment, Project, Task, Worker
from app.services import exporting, projects, pseudonyms
from exports.errors import SourceError
from exports.votes import VOTE_FIELDS, answer_columns, write_vote_rows, write_votes

T0 = datetime(2026, 1, 5, 9, 0, 0, tzinfo=timezone.utc)
FILES = ("votes.jsonl", "votes.csv", "votes.parquet")
# One project per kind, with answers as that kind's model takes them (and a few it would not: the
# database holds what it was given).
ANSWERS = {
    "pairwise_depth": lambda r: {"closer": r.randint(0, 1)},
    "orientation": lambda r: {"angle_deg": r.choice([0.0, 12.5, -179.99, 1e-7, 90, 1e300])},
    "coco_a_actions": lambda r: {"visual_actions": r.sample(range(1, 40), r.randint(0, 3)),
                                 "adverbs": [r.randint(1, 9)]},
    "coco_a_interactions": lambda r: {"occluded": r.random() < 0.3, "interactions": [r.randint(1, 99)]},
    "portrait_reorder": lambda r: {"order": r.sample(["p1", "p2", 'p"3', "pé"], 4)},
    "keypoints": lambda r: {"keypoints": [[round(r.uniform(0, 640), 3), r.uniform(0, 480), r.choice([0, 1, 2])]
                                          for _ in range(5)]},
}
ODD_WORKERS = ["w0", "w,1", 'w"2', "wé3", "w\n4", "w 5", "W6", "w7"]
ODD_EXTERNAL = [None, "t,1", 't"2', "tâche", "t\r\n4", "plain"]


def seed(url: str, votes_per_task: int = 4, n_tasks: int = 9) -> dict[int, str]:
    """A project per kind (ids 1..6) with `n_tasks` tasks each, answered by `votes_per_task` odd
    workers: equal submission times (the tie goes to the worker, then the assignment), times with and
    without a fraction, no active_ms, a rejected assignment, the answer inserted out of task order."""
    rng = random.Random(7)
    engine = make_engine(url)
    kind_of = {pid: kind for pid, kind in enumerate(ANSWERS, start=1)}
    with engine.begin() as conn:
        for pid, kind in kind_of.items():
            conn.execute(insert(Project).values(id=pid, name=f"p{pid}", kind=kind, redundancy=votes_per_task,
                                                lease_seconds=900, adaptive=None, instructions="", config={},
                                                status="active", created_at=T0))
        conn.execute(insert(Worker), [dict(id=w + 1, source="mturk" if w % 3 else "local", external_id=name,
                                           blocked=False, flagged=False, skill={}, created_at=T0)
                                      for w, name in enumerate(ODD_WORKERS)])
        tasks, assignments, answers = [], [], []
        for pid in kind_of:
            for t in range(n_tasks):
                tid = pid * 100 + t
                tasks.append(dict(id=tid, project_id=pid, external_id=ODD_EXTERNAL[t % len(ODD_EXTERNAL)] and
                                  f"{ODD_EXTERNAL[t % len(ODD_EXTERNAL)]}-{t}", status="complete",
                                  required_answers=votes_per_task, answers_count=votes_per_task, is_gold=False,
                                  created_at=T0, payload={}))
        vote = 0
        order = [(pid, pid * 100 + t, w) for pid in kind_of for t in range(n_tasks)
                 for w in rng.sample(range(len(ODD_WORKERS)), votes_per_task)]
        rng.shuffle(order)  # answer ids are not in task order
        for pid, tid, w in order:
            aid = f"{rng.getrandbits(128):032x}"
            at = T0 + timedelta(seconds=tid % 3, microseconds=rng.choice([0, 0, 250_000, 1]))
            assignments.append(dict(id=aid, project_id=pid, task_id=tid, worker_id=w + 1,
                                    status="rejected" if vote % 11 == 0 else "submitted",
                                    submit_token_hash=f"{vote:064x}",
                                    leased_at=at, expires_at=at + timedelta(hours=1), submitted_at=at))
            answers.append(dict(assignment_id=aid, project_id=pid, task_id=tid, worker_id=w + 1,
                                answer=ANSWERS[kind_of[pid]](rng), client_submission_id=None,
                                started_at=at - timedelta(seconds=5), submitted_at=at,
                                active_ms=None if vote % 7 == 0 else rng.randrange(100, 9_000),
                                flagged_fast=vote % 5 == 0))
            vote += 1
        conn.execute(insert(Task), tasks)
        conn.execute(insert(Assignment), assignments)
        conn.execute(insert(Answer), answers)
    engine.dispose()
    return kind_of


def write_both(url: str, project_ids: list[int], kind_of: dict[int, str], tmp: Path,
               pseudonymous: bool = False) -> tuple[Path, Path]:
    """The export's votes files (columnar reader, `write_vote_rows`) and the plain path's (ORM-free
    records of `iter_answer_records`, `write_votes` with its external sort)."""
    engine = make_engine(url)
    make_session = make_sessionmaker(engine)
    fast, plain = tmp / "fast", tmp / "plain"
    if pseudonymous:
        with make_session() as session:
            pseudonyms.assign(session, project_ids)
            session.commit()
    with make_session(bind=read_only_bind(engine)) as reader:
        counts = exporting._write_votes_files(reader, project_ids, kind_of, fast, exporting._Progress(),
                                              pseudonymous=pseudonymous)
    with make_session(bind=read_only_bind(engine)) as reader:
        plain_counts = write_votes(exporting._votes_for(reader, project_ids, kind_of, pseudonymous=pseudonymous),
                                   plain, parquet=True, kinds=[kind_of[p] for p in project_ids])
    engine.dispose()
    assert counts == plain_counts
    return fast, plain


@pytest.mark.parametrize("kind", list(ANSWERS))
def test_the_export_writes_the_plain_paths_bytes_for_every_kind(database_url, tmp_path, kind):
    kind_of = seed(database_url)
    pid = next(p for p, k in kind_of.items() if k == kind)
    fast, plain = write_both(database_url, [pid], kind_of, tmp_path)
    for name in FILES:
        assert (fast / name).read_bytes() == (plain / name).read_bytes(), name
    lines = (fast / "votes.jsonl").read_text(encoding="utf-8").splitlines()
    assert len(lines) == 9 * 4


def test_pseudonymous_votes_are_the_plain_paths_bytes_and_hide_every_platform_id(database_url, tmp_path):
    kind_of = seed(database_url)
    fast, plain = write_both(database_url, [4, 3], kind_of, tmp_path, pseudonymous=True)
    for name in FILES:
        assert (fast / name).read_bytes() == (plain / name).read_bytes(), name
    votes = [json.loads(line) for line in (fast / "votes.jsonl").read_text(encoding="utf-8").splitlines()]
    names = {v["worker_id"] for v in votes}
    assert all(n.startswith("w") and len(n) == 21 for n in names)
    assert len(names) == len({(v["worker_source"], v["worker_id"]) for v in votes})
    with open(fast / "votes.csv", newline="", encoding="utf-8") as f:
        csv_names = {row["worker_id"] for row in csv.DictReader(f)}
    parquet_names = set(__import__("pyarrow.parquet", fromlist=["read_table"]).read_table(
        fast / "votes.parquet").column("worker_id").to_pylist())
    assert csv_names == parquet_names == names
    assert not names & set(ODD_WORKERS)
    jsonl = (fast / "votes.jsonl").read_text(encoding="utf-8")
    assert not any(json.dumps(raw) in jsonl for raw in ODD_WORKERS)


def test_the_export_of_two_stages_writes_the_plain_paths_bytes(database_url, tmp_path):
    kind_of = seed(database_url)
    fast, plain = write_both(database_url, [4, 3], kind_of, tmp_path)  # a COCO-a build: interactions, actions
    for name in FILES:
        assert (fast / name).read_bytes() == (plain / name).read_bytes(), name
    table = __import__("pyarrow.parquet", fromlist=["read_table"]).read_table(fast / "votes.parquet")
    assert set(table.column("task_kind").to_pylist()) == {"coco_a_actions", "coco_a_interactions"}


# -- write_vote_rows against write_votes on rows no database would refuse --------------------------

text = st.text(st.characters(blacklist_categories=("Cs",)), max_size=5) | st.sampled_from(["w1", 'a"b,c\nd', "é"])
json_value = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | text,
                          lambda inner: st.lists(inner, max_size=3) | st.dictionaries(text, inner, max_size=3),
                          max_leaves=6)
stamp = st.sampled_from(["2026-01-05T09:00:00+00:00", "2026-01-05T09:00:00.000001+00:00",
                         "2026-01-05T09:00:01+00:00", "2026-01-05T08:59:59.999999+00:00"])


@st.composite
def row(draw, i: int) -> tuple:
    pid = draw(st.sampled_from([1, 2]))
    if pid == 1:  # pairwise_depth: closer 0/1 (0.0 reads as 0), now and then something else the plain path refuses
        answer = {"closer": draw(st.sampled_from([0, 1, 1, 0.0] + [3] * (i % 4 == 3))), "note": draw(json_value)}
    else:
        answer = draw(st.dictionaries(st.sampled_from(["angle_deg", "x"]), json_value, max_size=2) | json_value)
    answer_text = draw(st.sampled_from([json.dumps(answer), json.dumps(answer, sort_keys=True, ensure_ascii=False)]))
    if answer is None or draw(st.integers(0, 30)) == 0:
        answer_text = draw(st.sampled_from(["null", '{"angle_deg": NaN}', '{"big": 123456789012345678901234567890}']))
    return (pid, draw(st.integers(1, 3)), draw(st.none() | text), draw(st.sampled_from(["w1", "w2", "w,3", "wé"])),
            draw(st.sampled_from(["local", "mturk"])), answer_text, draw(stamp), draw(stamp),
            draw(st.none() | st.integers(0, 9_000)), f"a{i:03d}", draw(st.sampled_from(["submitted", "rejected"])))


@st.composite
def rows(draw) -> list[tuple]:
    n = draw(st.integers(0, 20))
    out = [draw(row(i)) for i in range(n)]
    return sorted(out, key=lambda r: (r[0], r[1]))  # the reader's order: by project, then task, no more


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                   HealthCheck.too_slow])
@given(rows=rows(), batch=st.sampled_from([1, 3, 4_096]))
def test_write_vote_rows_equals_write_votes_byte_for_byte(tmp_path_factory, rows, batch):
    kind_of = {1: "pairwise_depth", 2: "orientation"}
    fast, plain = tmp_path_factory.mktemp("fast"), tmp_path_factory.mktemp("plain")
    votes = [dict(zip(VOTE_FIELDS, r)) | {"answer": json.loads(r[5]), "task_kind": kind_of[r[0]]} for r in rows]
    try:
        expected = write_votes(list(reversed(votes)), plain, parquet=True, kinds=kind_of.values())
    except SourceError:
        with pytest.raises(SourceError):
            write_vote_rows(iter(rows), fast, kind_of=kind_of, batch=batch)
        assert not list(fast.iterdir()), "a failed write leaves no file"
        return
    assert write_vote_rows(iter(rows), fast, kind_of=kind_of, batch=batch) == expected
    for name in FILES:
        assert (fast / name).read_bytes() == (plain / name).read_bytes(), name


def test_write_vote_rows_refuses_rows_out_of_task_order(tmp_path):
    row_of = lambda tid: (1, tid, None, "w1", "local", '{"closer": 1}', "2026-01-05T09:00:00+00:00",  # noqa: E731
                          "2026-01-05T09:00:00+00:00", None, f"a{tid}", "submitted")
    with pytest.raises(ValueError, match="order"):
        write_vote_rows([row_of(2), row_of(1)], tmp_path, kind_of={1: "pairwise_depth"})
    assert not list(tmp_path.iterdir())


# -- votes.parquet read back -----------------------------------------------------------------------

def test_every_kind_has_typed_answer_columns():
    import pyarrow as pa

    columns = {c.name: c for c in answer_columns(ANSWERS)}
    assert not [c.name for c in columns.values() if c.as_json]
    assert columns["answer_closer"].type == pa.int64()
    assert columns["answer_angle_deg"].type == pa.float64()
    assert columns["answer_occluded"].type == pa.bool_()
    assert columns["answer_visual_actions"].type == pa.list_(pa.int64())
    assert columns["answer_order"].type == pa.list_(pa.string())
    assert columns["answer_keypoints"].type == pa.list_(pa.list_(pa.float64()))


def test_votes_parquet_reads_back_in_pandas_and_datasets_as_the_jsonl_says(sqlite_url, tmp_path):
    import pandas as pd

    kind_of = seed(sqlite_url)
    fast, _ = write_both(sqlite_url, list(kind_of), kind_of, tmp_path)
    lines = [json.loads(line) for line in (fast / "votes.jsonl").read_text(encoding="utf-8").splitlines()]
    frame = pd.read_parquet(fast / "votes.parquet")
    assert len(frame) == len(lines) == 6 * 9 * 4
    assert list(frame["assignment_id"]) == [v["assignment_id"] for v in lines]
    assert [json.loads(a) for a in frame["answer"]] == [v["answer"] for v in lines]
    assert list(frame["submitted_at"]) == [pd.Timestamp(v["submitted_at"]) for v in lines]
    assert str(frame["submitted_at"].dtype).startswith("datetime64") and "UTC" in str(frame["submitted_at"].dtype)
    assert [None if pd.isna(a) else int(a) for a in frame["active_ms"]] == [v["active_ms"] for v in lines]
    depth = frame[frame["task_kind"] == "pairwise_depth"]
    assert list(depth["answer_closer"]) == [v["answer"]["closer"] for v in lines if v["project_id"] == 1]
    assert list(depth["kp0,kp1"]) == [v["kp0,kp1"] for v in lines if v["project_id"] == 1]
    assert frame[frame["task_kind"] != "pairwise_depth"]["answer_closer"].isna().all()

    from datasets import Dataset

    dataset = Dataset.from_parquet(str(fast / "votes.parquet"), cache_dir=str(tmp_path / "hf-cache"))
    assert dataset.num_rows == len(lines)
    keypoints = [r for r in dataset if r["task_kind"] == "keypoints"]
    assert [r["answer_keypoints"] for r in keypoints] == [v["answer"]["keypoints"] for v in lines
                                                         if v["project_id"] == 6]
    assert [r["answer_order"] for r in dataset if r["task_kind"] == "portrait_reorder"] == \
        [v["answer"]["order"] for v in lines if v["project_id"] == 5]
    assert dataset.features["answer_occluded"].dtype == "bool"


# -- GET /answers ------------------------------------------------------------------------------------

def plain_jsonl(session, project_id: int) -> str:
    """What the route wrote before: json.dumps of each plain record, sorted keys."""
    return "".join(json.dumps(rec, sort_keys=True) + "\n" for rec in projects.iter_answer_records(session, project_id))


def plain_csv(session, project_id: int) -> str:
    columns = ["project_id", "task_id", "task_external_id", "worker_id", "worker_source", "answer", "started_at",
               "submitted_at", "active_ms", "assignment_id", "status"]
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(columns)
    for rec in projects.iter_answer_records(session, project_id):
        writer.writerow([json.dumps(rec[c], sort_keys=True) if c == "answer" else ("" if rec[c] is None else rec[c])
                         for c in columns])
    return buf.getvalue()


def test_the_answers_stream_is_the_plain_records_byte_for_byte(service):
    kind_of = seed(service.settings.database_url)
    with service.app.state.sessionmaker() as session:
        for pid in kind_of:
            jsonl = service.admin.get(f"/api/v1/projects/{pid}/answers")
            assert jsonl.status_code == 200 and jsonl.headers["content-type"].startswith("application/x-ndjson")
            assert jsonl.content.decode() == plain_jsonl(session, pid)
            as_csv = service.admin.get(f"/api/v1/projects/{pid}/answers?format=csv")
            assert as_csv.status_code == 200
            assert as_csv.content.decode() == plain_csv(session, pid)
    assert service.admin.get("/api/v1/projects/99/answers").status_code == 404


# -- two exports of the same data ----------------------------------------------------------------------

def test_two_exports_of_the_same_data_are_the_same_bytes_and_list_votes_parquet(tmp_path):
    from support import insert_depth_tasks, insert_project_and_workers, insert_votes

    from app.migrate import upgrade_to_head

    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    upgrade_to_head(url)
    engine = make_engine(url)
    with engine.begin() as conn:
        insert_project_and_workers(conn, kind="pairwise_depth", redundancy=3, n_workers=3, created_at=T0)
        insert_depth_tasks(conn, n_tasks=30, per_image=5, n_joints=14, answers=3, created_at=T0)
        insert_votes(conn, [(v, v % 30 + 1, v // 30 + 1) for v in range(90)],
                     lambda v, t, w: {"closer": (t * w) % 2}, T0)
    make_session = make_sessionmaker(engine)
    done = []
    for root, fmt in ((tmp_path / "a", "lsp_relative"), (tmp_path / "b", "lsp_relative"), (tmp_path / "c", "votes")):
        with make_session() as session:
            export_id = exporting.start(session, session.get(Project, 1), fmt, None,
                                        T0 + timedelta(days=len(done))).id
        exporting.execute(make_session, export_id, root)
        with make_session() as session:
            export = session.get(exporting.Export, export_id)
            assert export.status == "done", export.error
            done.append(export)
    engine.dispose()
    first, second, votes_only = (Path(e.path) for e in done)
    names = sorted(p.name for p in first.iterdir())
    assert names == ["CITATION.cff", "README.md", "croissant.json", "manifest.json", "relative_depth_lsp_v1.json",
                     "votes.csv", "votes.jsonl", "votes.parquet"]
    for name in names:  # the card too: it holds no time of its own
        if name != "manifest.json":
            assert (first / name).read_bytes() == (second / name).read_bytes(), name
    assert done[0].manifest["files"] == done[1].manifest["files"]
    assert "votes.parquet" in done[0].manifest["files"] and exports.verify_manifest(first) == []
    for name in ("votes.csv", "votes.jsonl", "votes.parquet"):  # the votes format writes the same votes files
        assert (votes_only / name).read_bytes() == (first / name).read_bytes(), name
