"""Per-task consolidation results are rows of `consolidation_results` (app/services/results.py):
they round-trip, a run stores what `compute` makes, the migration moves the old blobs into rows (and
back), and the export reads them a batch at a time with the same bytes as in one batch."""
from __future__ import annotations

import itertools
import json
from datetime import datetime, timezone
from pathlib import Path

import pytest
import sqlalchemy as sa
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from support import insert_depth_tasks, insert_project_and_workers, insert_votes

from app.db import make_engine, make_sessionmaker
from app.migrate import alembic_config, upgrade_to_head
from app.models import Base, Consolidation, Export, Project
from app.services import consolidate, exporting
from app.services import results as results_store

T0 = datetime(2026, 1, 5, 9, 0, 0, tzinfo=timezone.utc)
N_TASKS, VOTES_PER_TASK, N_JOINTS = 23, 3, 14


def _seed(engine, n_tasks: int = N_TASKS) -> None:
    """A pairwise_depth project: task ids 1..n_tasks, 3 votes each (tasks 1 and 2 have none)."""
    with engine.begin() as conn:
        insert_project_and_workers(conn, kind="pairwise_depth", redundancy=VOTES_PER_TASK, n_workers=VOTES_PER_TASK,
                                   created_at=T0, name="depth")
        insert_depth_tasks(conn, n_tasks=n_tasks, per_image=4, n_joints=N_JOINTS, answers=VOTES_PER_TASK, created_at=T0)
        # Tasks answered in a scrambled order, so the model's task order is not the task-id order.
        order = sorted(range(2, n_tasks), key=lambda t: (t * 7) % n_tasks)
        votes = [(v, t + 1, w + 1) for v, (w, t) in enumerate(itertools.product(range(VOTES_PER_TASK), order))]
        insert_votes(conn, votes, lambda v, t, w: {"closer": (t * w) % 2}, T0)


@pytest.fixture
def engine(tmp_path):
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    upgrade_to_head(url)
    engine = make_engine(url)
    _seed(engine)
    yield engine
    engine.dispose()


def _run(session, method: str = "online") -> Consolidation:
    run = consolidate.run_now(session, session.get(Project, 1), method, None, T0)
    session.commit()
    return run


@pytest.mark.parametrize("method", ["online", "mv", "ds"])
def test_a_run_stores_one_row_per_task_with_what_compute_makes(engine, method):
    make_session = make_sessionmaker(engine)
    with make_session() as session:
        _, computed, _ = consolidate.compute(session, session.get(Project, 1), method, None)
        run = _run(session, method)
        run_id = run.id
    assert len(computed) == N_TASKS - 2
    if method == "online":  # fitted on the votes read a range of tasks at a time: task-id order
        assert list(computed) == sorted(computed)
    with make_session() as session:
        stored = list(results_store.iterate(session, run_id))
        assert [t for t, _ in stored] == sorted(computed)  # task-id order
        # Through JSON (as the blob was), record for record, keys in the same order.
        assert [json.dumps(r) for _, r in stored] == [json.dumps(computed[t]) for t in sorted(computed)]
        assert results_store.count(session, run_id) == N_TASKS - 2
        assert session.scalar(sa.select(sa.func.count()).select_from(Consolidation)) == 1


def test_results_round_trip_write_read_iterate_in_batches_and_override(engine):
    make_session = make_sessionmaker(engine)
    records = {t: {"label": t % 2, "confidence": 0.5 + t / 100, "nested": {"k": [t, "é"]}}
               for t in range(1, N_TASKS + 1)}
    with make_session() as session:
        run = Consolidation(project_id=1, method="mv", params={}, status="done", worker_skills={}, created_at=T0)
        session.add(run)
        session.flush()
        other = Consolidation(project_id=1, method="mv", params={}, status="done", worker_skills={}, created_at=T0)
        session.add(other)
        session.flush()
        # Out of order and in batches smaller than the whole (the generator is consumed once).
        written = results_store.write(session, run.id, ((t, records[t]) for t in sorted(records, reverse=True)),
                                      batch=4)
        results_store.write(session, other.id, [(5, {"label": 9})])
        session.commit()
        run_id, other_id = run.id, other.id
    assert written == N_TASKS
    with make_session() as session:
        assert results_store.get(session, run_id, 7) == records[7]
        assert results_store.get(session, run_id, N_TASKS + 1) is None
        assert results_store.get(session, other_id, 5) == {"label": 9}
        for batch in (1, 2, 5, N_TASKS - 1, N_TASKS, N_TASKS + 1):
            chunks = list(results_store.batches(session, run_id, batch=batch))
            assert all(len(c) <= batch for c in chunks)
            assert [r for c in chunks for r in c] == sorted(records.items())
            assert list(results_store.iterate(session, run_id, batch=batch)) == sorted(records.items())
        assert results_store.between(session, run_id, 4, 9) == {t: records[t] for t in range(4, 10)}
        assert results_store.between(session, other_id, 1, 4) == {}
        assert list(results_store.as_dict(session, run_id).items()) == [(str(t), records[t]) for t in sorted(records)]
        assert results_store.counts(session, [run_id, other_id, 999]) == {run_id: N_TASKS, other_id: 1, 999: 0}
        assert results_store.overrides(session, run_id) == {}

        # The API's correction: the fields it replaces, and a note; a second one keeps the note.
        assert results_store.set_override(session, run_id, 8, {"label": 1}, note="seen") == \
            {**records[8], "override": {"label": 1}, "override_note": "seen"}
        results_store.set_override(session, run_id, 3, {"label": 0})
        assert results_store.set_override(session, run_id, 8, {"label": 0}) == \
            {**records[8], "override": {"label": 0}, "override_note": "seen"}
        # The console's: replaces the previous correction's fields, says who made it.
        assert results_store.set_override(session, run_id, 3, {"label": 1}, by="admin", fresh=True) == \
            {**records[3], "override": {"label": 1}, "override_by": "admin"}
        assert results_store.set_override(session, run_id, N_TASKS + 5, {"label": 1}) is None
        session.commit()
    with make_session() as session:
        assert results_store.overrides(session, run_id) == {"3": {"label": 1}, "8": {"label": 0}}
        assert results_store.effective(results_store.get(session, run_id, 8)) == \
            {**records[8], "label": 0, "override": {"label": 0}, "override_note": "seen"}
        assert results_store.clear_override(session, run_id, 8) == records[8]
        assert results_store.clear_override(session, run_id, N_TASKS + 5) is None
        session.commit()
    with make_session() as session:
        assert results_store.overrides(session, run_id) == {"3": {"label": 1}}
        assert results_store.get(session, run_id, 8) == records[8]
        assert results_store.get(session, other_id, 5) == {"label": 9}  # another run's rows untouched


def _export(make_session, root: Path, consolidation_id: int) -> Export:
    with make_session() as session:
        export_id = exporting.start(session, session.get(Project, 1), "lsp_relative", consolidation_id, T0).id
    exporting.execute(make_session, export_id, root)
    with make_session() as session:
        export = session.get(Export, export_id)
    assert export.status == "done", export.error
    return export


def test_the_export_reads_results_a_task_batch_at_a_time_with_the_bytes_of_one_batch(engine, tmp_path, monkeypatch):
    make_session = make_sessionmaker(engine)
    with make_session() as session:
        run = _run(session)
        results_store.set_override(session, run.id, 6, {"label": 1, "prob": 0.75}, note="author")
        session.commit()
        run_id = run.id
    whole = _export(make_session, tmp_path / "whole", run_id)  # 23 tasks: one batch of 2,000

    reads: list[tuple] = []

    @sa.event.listens_for(engine, "before_cursor_execute")
    def _watch(conn, cursor, statement, parameters, context, executemany):
        if statement.lstrip().startswith("SELECT") and "FROM consolidation_results" in statement:
            reads.append(parameters)

    monkeypatch.setattr(exporting, "TASK_BATCH", 5)
    batched = _export(make_session, tmp_path / "batched", run_id)
    sa.event.remove(engine, "before_cursor_execute", _watch)
    # One range read per batch of 5 tasks (23 tasks: 5 batches), plus the corrections' read.
    assert len(reads) == 5 + 1
    for name in ("relative_depth_lsp_v1.json", "votes.jsonl", "votes.csv"):
        assert (Path(batched.path) / name).read_bytes() == (Path(whole.path) / name).read_bytes()
    assert batched.manifest["consolidation"] == whole.manifest["consolidation"]
    assert whole.manifest["consolidation"]["params"]["author_corrections"] == {"6": {"label": 1, "prob": 0.75}}
    assert batched.manifest["counts"] == whole.manifest["counts"]
    data = json.loads((Path(whole.path) / "relative_depth_lsp_v1.json").read_text())
    anns = [a for image in data["images"] for a in image["anns"]]
    assert len(anns) == N_TASKS - 2 and {0.75} <= {a["prob"] for a in anns}


# -- the migration ----------------------------------------------------------------------------------

def _old_blobs() -> dict[int, dict]:
    return {
        1: {"3": {"label": 1, "confidence": 0.9, "prob": 0.9}, "1": {"label": 0, "confidence": 0.6, "prob": 0.4},
            "12": {"label": 1, "override": {"label": 0}, "override_note": "author", "override_by": "admin"}},
        2: {},  # a pending or failed run
        3: {str(t): {"angle_avg": t / 3, "n_votes": t, "unicode": "ü"} for t in range(1, 13)},
    }


def _seed_old(conn) -> None:
    """What a 0002 database holds: runs with their results in the `consolidations.results` blob."""
    conn.execute(sa.text("INSERT INTO projects (id, name, kind, redundancy, lease_seconds, instructions, config, "
                         "status, created_at) VALUES (1, 'p', 'pairwise_depth', 3, 900, '', '{}', 'active', "
                         ":at)"), {"at": T0.replace(tzinfo=None)})
    conn.execute(sa.text("INSERT INTO tasks (id, project_id, payload, status, required_answers, answers_count, "
                         "is_gold, created_at) VALUES (:id, 1, '{}', 'open', 3, 0, false, :at)"),
                 [{"id": t, "at": T0.replace(tzinfo=None)} for t in range(1, 13)])
    for run_id, blob in _old_blobs().items():
        conn.execute(sa.text("INSERT INTO consolidations (id, project_id, method, params, status, results, "
                             "worker_skills, created_at) VALUES (:id, 1, 'mv', '{}', 'done', :results, '{}', :at)"),
                     {"id": run_id, "results": json.dumps(blob), "at": T0.replace(tzinfo=None)})
    # An export that points at a run: the column's removal must not trip that foreign key.
    conn.execute(sa.text("INSERT INTO exports (id, project_id, consolidation_id, format, version, status, progress, "
                         "manifest, created_at) VALUES (1, 1, 1, 'lsp_relative', 1, 'done', 1.0, '{}', :at)"),
                 {"at": T0.replace(tzinfo=None)})


def _blob_columns(engine) -> list[str]:
    return [c["name"] for c in sa.inspect(engine).get_columns("consolidations")]


def test_the_migration_moves_result_blobs_into_rows_and_back(empty_database_url):
    url = empty_database_url
    cfg = alembic_config(url)
    command.upgrade(cfg, "0002")
    engine = make_engine(url)
    try:
        with engine.begin() as conn:
            _seed_old(conn)
        command.upgrade(cfg, "0003")
        assert "results" not in _blob_columns(engine)
        with engine.connect() as conn:
            rows = conn.execute(sa.text("SELECT consolidation_id, task_id, result, overridden FROM "
                                        "consolidation_results ORDER BY consolidation_id, task_id")).all()

        def decode(v):
            return json.loads(v) if isinstance(v, str) else v

        moved: dict[int, dict] = {}
        for run_id, task_id, result, overridden in rows:
            moved.setdefault(run_id, {})[str(task_id)] = decode(result)
            assert bool(overridden) == ("override" in decode(result))
        blobs = _old_blobs()
        assert moved == {k: v for k, v in blobs.items() if v}
        with make_sessionmaker(engine)() as session:  # what the app reads of them
            assert results_store.as_dict(session, 1) == blobs[1]
            assert results_store.as_dict(session, 2) == {}
            assert results_store.overrides(session, 1) == {"12": {"label": 0}}
            assert [t for t, _ in results_store.iterate(session, 3, batch=5)] == list(range(1, 13))

        with engine.connect() as conn:  # the models and the migrated schema agree on these tables
            diffs = compare_metadata(MigrationContext.configure(conn), Base.metadata)
        later = {("consolidation_results", "confidence")}  # added by 0011
        assert [d for d in diffs if "consolidation" in repr(d)
                and not (d[0] == "add_column" and (d[2], d[3].name) in later)] == []

        command.downgrade(cfg, "0002")
        assert "results" in _blob_columns(engine)
        assert "consolidation_results" not in sa.inspect(engine).get_table_names()
        with engine.connect() as conn:
            restored = {run_id: decode(blob) for run_id, blob in
                        conn.execute(sa.text("SELECT id, results FROM consolidations ORDER BY id"))}
        assert restored == blobs
        command.upgrade(cfg, "head")  # and up again
        with make_sessionmaker(engine)() as session:
            assert results_store.as_dict(session, 3) == blobs[3]
    finally:
        engine.dispose()


def test_a_run_read_a_range_of_tasks_at_a_time_stores_what_one_fit_on_all_votes_makes(database_url, monkeypatch):
    """On both databases (PostgreSQL streams each range through a server-side cursor): many small
    ranges of tasks, the online model on their spilled votes, rows equal to a fit on all votes."""
    import numpy as np

    import consolidation as cons

    engine = make_engine(database_url)
    _seed(engine)
    monkeypatch.setattr(consolidate.votes, "TASK_RANGE", 4)
    monkeypatch.setattr(consolidate.votes, "VOTE_RANGE", 7)
    make_session = make_sessionmaker(engine)
    with make_session() as session:
        votes = consolidate.counted_votes(session, 1, {"label": consolidate.label_column("pairwise_depth")})
        model = cons.OnlineBinary().fit(votes.task_ids, votes.names_of(votes.worker_codes), votes["label"])
        ranges = list(consolidate.votes._task_ranges(session, 1))
        run_id = _run(session).id
    with make_session() as session:
        stored = dict(results_store.iterate(session, run_id))
        skills = session.get(Consolidation, run_id).worker_skills
    engine.dispose()
    assert len(ranges) >= 6  # 23 tasks, at most 4 a range, 3 votes each: at most 2 answered tasks a range
    index = {int(t): i for i, t in enumerate(np.asarray(model.tasks_).tolist())}
    assert sorted(stored) == list(stored) == sorted(index)
    for task, record in stored.items():
        assert record["label"] == int(model.labels_[index[task]])
        assert record["prob"] == pytest.approx(float(model.prob_[index[task]]), abs=1e-12)
    assert list(skills) == sorted(str(w) for w in model.workers_)
    for w, tpr in zip(np.asarray(model.workers_).tolist(), model.tpr_):
        assert skills[str(w)]["tpr"] == pytest.approx(float(tpr), abs=1e-12)
