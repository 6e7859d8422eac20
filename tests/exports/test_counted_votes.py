"""Counted votes are read in keyset batches into compact columns, and say what one plain read says.

The consolidation of an export reads every counted vote of a project (10^6 at the bench's scale),
so `counted_votes` keeps a few bytes a vote (int64 task ids, int32 worker codes, the extracted label)
and never the answers themselves; the models fit on worker codes that sort as the worker names do.
"""
from __future__ import annotations

import tracemalloc
from collections import Counter
from datetime import datetime, timedelta, timezone
from unittest import mock

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sqlalchemy import create_engine, insert, select, update
from sqlalchemy.orm import Session
from sqlalchemy.pool import StaticPool
from support import insert_blank_tasks, insert_project_and_workers, insert_votes

import consolidation as cons
from app.models import Answer, Assignment, Base, Project, Task, Worker
from app.services import consolidate
from app.services.errors import Invalid

T0 = datetime(2026, 1, 5, 9, 0, 0, tzinfo=timezone.utc)
STATUSES = ("submitted", "approved", "rejected", "leased", "expired")
# Names whose string order is neither their row order nor their order of first answer ("w10" < "w9").
NAMES = [("local", "w9"), ("local", "w10"), ("mturk", "A7"), ("local", "W1"), ("mturk", "a"), ("local", "w100"),
         ("prolific", "5f"), ("local", "ä")]


def _engine():
    engine = create_engine("sqlite://", poolclass=StaticPool, connect_args={"check_same_thread": False})
    Base.metadata.create_all(engine)
    return engine


def _seeded(workers: list[tuple[str, str, bool]], answers: list[tuple[int, int, int, str, dict]], n_tasks: int):
    """A fresh in-memory database with two projects of `n_tasks` tasks each and these answers: (project,
    task, worker index, assignment status, answer) in answer-id order."""
    engine = _engine()
    with engine.begin() as conn:
        for pid in (1, 2):
            conn.execute(insert(Project).values(id=pid, name=f"p{pid}", kind="pairwise_depth", redundancy=3,
                                                lease_seconds=900, adaptive=None, instructions="", config={},
                                                status="active", created_at=T0))
        conn.execute(insert(Worker), [dict(id=10 + 7 * i, source=s, external_id=e, blocked=b, flagged=False, skill={},
                                           created_at=T0) for i, (s, e, b) in enumerate(workers)])
        conn.execute(insert(Task), [dict(id=t, project_id=1 if t <= n_tasks else 2, external_id=f"t{t}",
                                         status="open", required_answers=3, answers_count=0, is_gold=False,
                                         created_at=T0, payload={}) for t in range(1, 2 * n_tasks + 1)])
        for i, (pid, task, w, status, answer) in enumerate(answers):
            task_id = task if pid == 1 else n_tasks + task
            conn.execute(update(Task).where(Task.id == task_id).values(answers_count=Task.answers_count + 1))
            conn.execute(insert(Assignment).values(
                id=f"{i:032x}", project_id=pid, task_id=task_id, worker_id=10 + 7 * w, status=status,
                submit_token_hash=f"{i:064x}", leased_at=T0, expires_at=T0 + timedelta(hours=1), submitted_at=T0))
            conn.execute(insert(Answer).values(
                assignment_id=f"{i:032x}", project_id=pid, task_id=task_id, worker_id=10 + 7 * w, answer=answer,
                started_at=T0, submitted_at=T0))
    return engine


def _plain_read(session: Session, project_id: int) -> tuple[list[int], list[str], list[dict]]:
    """What a consolidation counts, as one unbatched query of whole rows (the reference)."""
    rows = session.execute(
        select(Answer.task_id, Worker.source, Worker.external_id, Answer.answer)
        .join(Worker, Worker.id == Answer.worker_id)
        .join(Assignment, Assignment.id == Answer.assignment_id)
        .where(Answer.project_id == project_id, Assignment.status.in_(("submitted", "approved")),
               Worker.blocked.is_(False))
        .order_by(Answer.id)
    ).all()
    return [r[0] for r in rows], [f"{r[1]}:{r[2]}" for r in rows], [r[3] for r in rows]


@st.composite
def crowds(draw):
    n_workers = draw(st.integers(1, len(NAMES)))
    workers = [(*NAMES[i], draw(st.booleans()) and draw(st.booleans())) for i in range(n_workers)]
    n_tasks = draw(st.integers(1, 6))
    pairs = draw(st.lists(st.tuples(st.sampled_from((1, 2)), st.integers(1, n_tasks), st.integers(0, n_workers - 1)),
                          unique=True, max_size=40))
    answers = [(pid, task, w, draw(st.sampled_from(STATUSES)), {"closer": draw(st.integers(0, 1))})
               for pid, task, w in pairs]
    return workers, answers, n_tasks


def _names(votes: consolidate.Votes) -> list[str]:
    return [votes.worker_names[c] for c in votes.worker_codes.tolist()]


def _list_answer(answer_type: str, rng) -> dict:
    """A random answer of a list-valued kind: a ranking, or sets of ids for the COCO-a stages."""
    if answer_type == "ranking":
        return {"order": rng.sample(["a", "b", "c", "d"], rng.randint(1, 4))}
    if answer_type == "binary":
        return {"closer": rng.randint(0, 1)}
    if answer_type == "angle":
        return {"angle_deg": rng.choice([0.0, 90.0, 359.5, rng.uniform(0, 360)])}
    ids = [rng.choice([3, 5, 8, 10**12]) for _ in range(rng.randint(0, 3))]
    return {"interactions": ids, "occluded": rng.random() < 0.5, "visual_actions": ids, "adverbs": ids[:1]}


def _counting_reads(sizes: list[int]):
    """`(counted_votes, a stand-in for it that appends the number of votes of each read to `sizes`)`."""
    counted_votes = consolidate.counted_votes

    def spy(*args, **kwargs):
        votes = counted_votes(*args, **kwargs)
        sizes.append(len(votes))
        return votes

    return counted_votes, spy


def _compute_in_ranges(engine, kind: str, run, method: str, params: dict | None, **ranges):
    """Project 1 made a `kind` project: its counted votes for `run` in one plain read, then `compute`'s
    results and skills with consolidate's range sizes patched to `ranges` (TASK_RANGE=..., VOTE_RANGE=...),
    and the number of votes of each read `compute` made."""
    read_sizes: list[int] = []
    counted_votes, spy = _counting_reads(read_sizes)
    with Session(engine) as session:
        session.execute(update(Project).values(kind=kind))
        everything = counted_votes(session, 1, run.reads(kind))
        with mock.patch.object(consolidate.methods, "counted_votes", spy), \
                mock.patch.multiple(consolidate.votes, **ranges):
            _, results, skills = consolidate.compute(session, session.get(Project, 1), method, params)
    engine.dispose()
    return everything, results, skills, read_sizes


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(crowds(), st.integers(1, 45))
def test_batched_reads_give_the_votes_of_one_plain_read_as_compact_columns(crowd, batch):
    workers, answers, n_tasks = crowd
    engine = _seeded(workers, answers, n_tasks)
    label = consolidate.label_column("pairwise_depth")
    with Session(engine) as session:
        for pid in (1, 2):
            tasks, names, raw = _plain_read(session, pid)
            votes = consolidate.counted_votes(session, pid, {"label": label}, batch=batch)
            assert votes.task_ids.dtype == np.int64 and votes.worker_codes.dtype == np.int32
            assert votes.task_ids.tolist() == tasks
            assert _names(votes) == names
            assert list(votes.worker_names) == sorted(set(names))  # codes sort as the names do
            assert set(votes.columns) == {"label"}  # what was asked for, not the answers
            if tasks:
                assert isinstance(votes["label"], np.ndarray) and votes["label"].dtype == np.int64
            assert list(votes["label"]) == [label(a) for a in raw]
            whole = consolidate.counted_votes(session, pid, batch=batch)
            assert whole.answers == raw and whole.task_ids.tolist() == tasks and _names(whole) == names
    engine.dispose()


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(crowds(), st.sampled_from(["mv"]))
def test_models_fitted_on_worker_codes_give_the_results_of_a_fit_on_worker_names(crowd, method):
    workers, answers, n_tasks = crowd
    engine = _seeded(workers, answers, n_tasks)
    with Session(engine) as session:
        tasks, names, raw = _plain_read(session, 1)
        _, results, skills = consolidate.compute(session, session.get(Project, 1), method, None)
    engine.dispose()
    if not tasks:
        assert results == {} and skills == {}
        return
    labels = [int(a["closer"]) for a in raw]
    model = cons.MajorityVote().fit(tasks, names, labels)
    assert list(results) == [int(t) for t in np.asarray(model.tasks_).tolist()]
    assert [r["label"] for r in results.values()] == np.asarray(model.labels_).tolist()
    expected = {str(w): (None if np.isnan(s) else float(s))
                for w, s in zip(np.asarray(model.workers_).tolist(), np.asarray(model.skills_, float).tolist())}
    assert list(skills.items()) == list(expected.items())  # same workers, same order, same numbers


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(crowds(), st.integers(1, 3), st.integers(1, 8), st.sampled_from(["online", "ds", "ds1"]))
def test_yes_no_em_models_fitted_on_votes_spilled_range_by_range_give_the_fit_on_all_votes(
        crowd, max_tasks, max_votes, method):
    """The service fits the online model (LSP depth) and Dawid–Skene on one range of tasks' votes at
    a time, spilled to a file: the same EM as one fit on the names, equal but for rounding (float32
    arithmetic for Dawid–Skene), in task-id order."""
    workers, answers, n_tasks = crowd
    engine = _seeded(workers, answers, n_tasks)
    read_sizes: list[int] = []
    _, spy = _counting_reads(read_sizes)
    with Session(engine) as session:
        tasks, names, raw = _plain_read(session, 1)
        with mock.patch.object(consolidate.votes, "TASK_RANGE", max_tasks), \
                mock.patch.object(consolidate.votes, "VOTE_RANGE", max_votes), \
                mock.patch.object(consolidate.methods, "counted_votes", spy):
            # Dawid–Skene for a fixed number of iterations: float32 rounding may move a stop at `tol`.
            params = None if method == "online" else {"n_iter": 20, "tol": 0.0}
            _, results, skills = consolidate.compute(session, session.get(Project, 1), method, params)
    engine.dispose()
    if not tasks:
        assert results == {} and skills == {}
        return
    assert max(read_sizes) <= max(max_votes, max(Counter(tasks).values()))  # a range's votes, not all of them
    labels = [int(a["closer"]) for a in raw]
    factory = {"online": cons.OnlineBinary, "ds": consolidate.methods._bayesian_ds,
               "ds1": cons.OneCoinDawidSkene}[method]
    model = factory(**(params or {})).fit(tasks, names, labels)
    tol = 1e-12 if method == "online" else 1e-5
    index = {int(t): i for i, t in enumerate(np.asarray(model.tasks_).tolist())}
    assert list(results) == sorted(index)
    # Dawid–Skene on all the votes knows only the labels voted; spilled, a yes/no fit has both.
    both = method == "online" or len(set(labels)) == 2
    for task, record in results.items():
        i = index[task]
        fields = ["label", "confidence", "prob", "risk"] + (["n_votes"] if method == "online" else [])
        assert list(record) == fields
        if not both:
            assert record["label"] == labels[0] and record["risk"] < 0.5
            continue
        prob = float(model.proba_[i, 1])
        assert record["prob"] == pytest.approx(prob, abs=tol)
        assert record["risk"] == pytest.approx(min(prob, 1 - prob), abs=tol)
        if abs(prob - 0.5) > 1e-4:  # not a tie that rounding may break either way
            assert record["label"] == int(model.labels_[i])
        if method == "online":
            assert record["n_votes"] == int(model.n_votes_[i])
    workers = np.asarray(model.workers_).tolist()
    assert list(skills) == sorted(str(w) for w in workers)  # every worker, by name
    if method == "online":
        for w, a, b in zip(workers, model.tpr_, model.tnr_):
            assert (skills[str(w)]["tpr"], skills[str(w)]["tnr"]) == pytest.approx((a, b), abs=tol)
    elif both:
        for w, skill in zip(workers, model.skills_):
            assert skills[str(w)] == pytest.approx(float(skill), abs=tol)


def test_columns_fall_back_to_lists_when_values_are_not_one_plain_scalar_type():
    col = consolidate.votes._Column()
    col.add([1, 2])
    col.add([3])
    assert col.finish().tolist() == [1, 2, 3]
    col = consolidate.votes._Column()
    col.add([1, 2])
    col.add([True])  # ints then bools: np.asarray of the whole list would make objects, so a list
    out = col.finish()
    assert out == [1, 2, True] and [type(v) for v in out] == [int, int, bool]
    col = consolidate.votes._Column()
    col.add([2 ** 70])
    assert col.finish() == [2 ** 70]
    col = consolidate.votes._Column()
    col.add([[1], []])
    assert col.finish() == [[1], []]


def test_reading_many_votes_holds_a_few_bytes_a_vote_not_the_answers():
    """A regression to keeping every answer dict (or a Python list per column) fails this: the
    answers alone are ~250 B a vote; the columns are 20 B a vote (task, worker code, label)."""
    n_votes, n_workers = 20_000, 50
    n_tasks = n_votes // 5
    engine = _engine()
    with engine.begin() as conn:
        insert_project_and_workers(conn, kind="pairwise_depth", redundancy=5, n_workers=n_workers,
                                   created_at=T0, name="p")
        insert_blank_tasks(conn, n_tasks, T0)
        # Vote i: task i mod n_tasks, by one of 5 different workers per task.
        votes = [(i, i % n_tasks + 1, (i // n_tasks * 11) % n_workers + 1) for i in range(n_votes)]
        insert_votes(conn, votes, lambda i, t, w: {"closer": i % 2, "note": "x" * 40}, T0, spaced=False)
        del votes
    label = consolidate.label_column("pairwise_depth")
    with Session(engine) as session:
        consolidate.counted_votes(session, 1, {"label": label}, batch=500)  # warm: compiled statements, caches
        tracemalloc.start()
        try:
            before = tracemalloc.get_traced_memory()[0]
            votes = consolidate.counted_votes(session, 1, {"label": label}, batch=500)
            held, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
    engine.dispose()
    assert len(votes) == n_votes
    assert (held - before) / n_votes < 40, f"{(held - before) / n_votes:.0f} B a vote held after the read"
    # At the peak: the columns twice (chunks and their concatenation) and one batch of rows.
    assert peak - before < 60 * n_votes + 2 * 2**20, f"peak {(peak - before) / 2**20:.1f} MB"
    assert votes.task_ids.nbytes + votes.worker_codes.nbytes + votes["label"].nbytes == 20 * n_votes


def test_a_kind_without_a_single_label_is_refused_only_once_there_is_a_vote_to_label():
    # As before the batched reads: a label method on such a kind gives empty results without votes.
    refuse = consolidate.label_column("orientation")
    engine = _seeded([("local", "w1", False)], [(1, 1, 0, "submitted", {"angle_deg": 10.0})], 2)
    with Session(engine) as session:
        assert len(consolidate.counted_votes(session, 2, {"label": refuse})) == 0
        with pytest.raises(Invalid, match="no single-label answer"):
            consolidate.counted_votes(session, 1, {"label": refuse})
    engine.dispose()


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(crowds(), st.integers(1, 45), st.lists(st.lists(st.integers(0, 2**40), max_size=3), min_size=40, max_size=40),
       st.sampled_from([None, "cup", 2**70]))
def test_list_valued_columns_are_ragged_and_say_what_one_plain_read_says(crowd, batch, sets, odd):
    """Set answers are read into a Ragged column (int64 ids) that reads as the answers' lists."""
    from consolidation.ragged import Ragged

    workers, answers, n_tasks = crowd
    answers = [(pid, task, w, status, {"interactions": sets[i] + ([odd] if odd is not None and i % 7 == 3 else [])})
               for i, (pid, task, w, status, _) in enumerate(answers)]
    engine = _seeded(workers, answers, n_tasks)
    field = consolidate.ListValued(lambda a: a.get("interactions", []))
    with Session(engine) as session:
        for pid in (1, 2):
            tasks, names, raw = _plain_read(session, pid)
            column = consolidate.counted_votes(session, pid, {"value": field}, batch=batch)["value"]
            assert isinstance(column, Ragged)
            assert column.tolist() == [a["interactions"] for a in raw] and list(column) == [
                tuple(a["interactions"]) for a in raw]
            ints = odd is None or all(odd not in a["interactions"] for a in raw)
            assert column.values.dtype == (np.int64 if ints else object)
    engine.dispose()


def test_a_list_valued_column_falls_back_to_the_values_when_one_is_not_a_list():
    col = consolidate.votes._RaggedColumn()
    col.add([[1, 2], []])
    col.add([(3,), "abc", None])  # the model says what is wrong with them, as it did before
    assert col.finish() == [[1, 2], [], (3,), "abc", None]  # earlier rows as lists, this batch as it is
    col = consolidate.votes._RaggedColumn()
    col.add([[1, 2], []])
    col.add([("x", 3)])
    out = col.finish()
    assert out.values.dtype == object and list(out) == [(1, 2), (), ("x", 3)]


def test_a_set_kofn_fit_refuses_a_non_list_answer_read_from_the_database():
    engine = _seeded([("local", "w1", False)], [(1, 1, 0, "submitted", {"interactions": [4]}),
                                             (1, 2, 0, "submitted", {"interactions": "4"})], 2)
    with Session(engine) as session:
        votes = consolidate.counted_votes(session, 1, {"interactions": consolidate.ListValued(
            lambda a: a.get("interactions", []))}, batch=1)
    engine.dispose()
    assert votes["interactions"] == [[4], "4"]
    with pytest.raises(ValueError, match="selection 1 must be a collection"):
        cons.SetKofN().fit(votes.task_ids, votes.worker_codes, votes["interactions"])


def test_reading_many_set_answers_holds_a_few_bytes_a_vote_not_a_list_a_vote():
    """The COCO-a stages' columns: a list per vote is ~100 B; the Ragged column is 8 B a vote and 8 B an id."""
    from consolidation.ragged import Ragged

    n_votes, n_workers = 20_000, 50
    n_tasks = n_votes // 5
    votes = [(i, i % n_tasks + 1, (i // n_tasks * 11) % n_workers + 1) for i in range(n_votes)]  # 5 workers a task
    engine = _engine()
    with engine.begin() as conn:
        insert_project_and_workers(conn, kind="coco_a_actions", redundancy=5, n_workers=n_workers,
                                   created_at=T0, name="p")
        insert_blank_tasks(conn, n_tasks, T0)
        insert_votes(conn, votes, lambda i, t, w: {"visual_actions": [100 + i % 9, 120 + i % 5], "adverbs": [7]}, T0,
                     spaced=False)
        del votes
    project = Project(id=1, kind="coco_a_actions")
    reads = consolidate.METHODS["multilabel"]["agreement_levels"].reads(project.kind)
    with Session(engine) as session:
        consolidate.counted_votes(session, 1, reads, batch=500)  # warm: compiled statements, caches
        tracemalloc.start()
        try:
            before = tracemalloc.get_traced_memory()[0]
            votes = consolidate.counted_votes(session, 1, reads, batch=500)
            held = tracemalloc.get_traced_memory()[0]
        finally:
            tracemalloc.stop()
    engine.dispose()
    assert isinstance(votes["visual_actions"], Ragged) and isinstance(votes["adverbs"], Ragged)
    assert votes["visual_actions"][3] == (103, 123) and votes["adverbs"][3] == (7,)
    # task 8 + worker 4 + two columns of (offset 8 + ids 8 a vote): 12 + 24 + 16 = 52 B a vote
    assert (held - before) / n_votes < 64, f"{(held - before) / n_votes:.0f} B a vote held after the read"


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(crowds(), st.sampled_from([("set", "kofn"), ("multilabel", "agreement_levels"), ("ranking", "kemeny"),
                                  ("ranking", "borda")]), st.randoms(use_true_random=False))
def test_list_valued_methods_give_on_ragged_columns_the_results_of_lists(crowd, method, rng):
    answer_type, name = method
    workers, answers, n_tasks = crowd

    answers = [(pid, task, w, status, _list_answer(answer_type, rng)) for pid, task, w, status, _ in answers]
    engine = _seeded(workers, answers, n_tasks)
    run = consolidate.METHODS[answer_type][name]
    with Session(engine) as session:
        votes = consolidate.counted_votes(session, 1, run.reads("any"), batch=4)
    engine.dispose()
    if not len(votes):
        return
    as_lists = consolidate.Votes(votes.task_ids, votes.worker_codes, votes.worker_names,
                                 {k: v.tolist() for k, v in votes.columns.items()})
    (results, skills), (expected, expected_skills) = run.fit("any", votes, {}), run.fit("any", as_lists, {})
    assert list(results.items()) == list(expected.items()) and skills == expected_skills


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(crowds(), st.integers(1, 4), st.integers(1, 6), st.integers(1, 45))
def test_task_ranges_cover_the_tasks_and_their_reads_give_each_tasks_votes_of_one_plain_read(
        crowd, max_tasks, max_votes, batch):
    workers, answers, n_tasks = crowd
    engine = _seeded(workers, answers, n_tasks)
    label = consolidate.label_column("pairwise_depth")
    with Session(engine) as session:
        for pid in (1, 2):
            task_ids = session.scalars(select(Task.id).where(Task.project_id == pid).order_by(Task.id)).all()
            answers_of = dict(session.execute(select(Task.id, Task.answers_count).where(Task.project_id == pid)).all())
            ranges = list(consolidate.votes._task_ranges(session, pid, tasks=max_tasks, votes=max_votes))
            covered = [t for first, last in ranges for t in task_ids if first <= t <= last]
            assert covered == task_ids  # consecutive, disjoint, in id order, every task once
            for first, last in ranges:
                inside = [t for t in task_ids if first <= t <= last]
                assert 1 <= len(inside) <= max_tasks
                assert len(inside) == 1 or sum(answers_of[t] for t in inside) <= max_votes
            tasks, names, raw = _plain_read(session, pid)
            by_task = sorted(range(len(tasks)), key=tasks.__getitem__)  # stable: answer-id order within a task
            read = [consolidate.counted_votes(session, pid, {"label": label}, batch=batch, tasks=r) for r in ranges]
            assert [t for v in read for t in v.task_ids.tolist()] == [tasks[i] for i in by_task]
            assert [n for v in read for n in _names(v)] == [names[i] for i in by_task]
            assert [int(y) for v in read for y in v["label"]] == [label(raw[i]) for i in by_task]
    engine.dispose()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(crowds(), st.sampled_from([("set", "kofn"), ("multilabel", "agreement_levels"), ("ranking", "kemeny"),
                                  ("ranking", "borda"), ("binary", "mv"), ("angle", "circular")]),
       st.integers(1, 3), st.integers(1, 8), st.randoms(use_true_random=False))
def test_per_task_methods_fitted_a_range_of_tasks_at_a_time_give_the_results_of_one_fit(
        crowd, method, max_tasks, max_votes, rng):
    """The COCO-a stages, the rankings, majority vote and the circular mean hold one range's votes, not
    the project's, and say the same."""
    answer_type, name = method
    workers, answers, n_tasks = crowd

    answers = [(pid, task, w, status, _list_answer(answer_type, rng)) for pid, task, w, status, _ in answers]
    engine = _seeded(workers, answers, n_tasks)
    kind = {"set": "coco_a_interactions", "multilabel": "coco_a_actions", "ranking": "portrait_reorder",
            "binary": "pairwise_depth", "angle": "orientation"}[answer_type]
    run = consolidate.METHODS[answer_type][name]
    everything, results, skills, read_sizes = _compute_in_ranges(engine, kind, run, name, None,
                                                                 TASK_RANGE=max_tasks, VOTE_RANGE=max_votes)
    per_task = Counter(everything.task_ids.tolist())
    if not len(everything):
        assert results == {} and skills == {}
        return
    assert max(read_sizes) <= max(max_votes, max(per_task.values()))  # a range's votes, not all of them
    expected, totals = run.fit(kind, everything, {})
    assert list(results.items()) == list(expected.items(by_task=True))
    expected_skills = {w: (s / c if c else None) for w, (s, c) in sorted(totals.items())}
    assert list(skills) == list(expected_skills)  # same workers, in name order
    for w, value in skills.items():  # the sums add up range by range: equal but for rounding
        assert value == (None if expected_skills[w] is None else
                         pytest.approx(expected_skills[w], rel=1e-12, abs=1e-12))


@pytest.mark.parametrize("kind, answer_type, method, params", [
    ("orientation", "angle", "circular", {"estimate_bias": True}),
    ("orientation", "angle", "circular", {"estimate_spread": True}),
    ("pairwise_depth", "binary", "mv", {"tie_break": "random", "random_state": 3}),
])
def test_fits_with_an_estimate_shared_across_tasks_read_all_the_votes_at_once(kind, answer_type, method, params):
    """Worker biases and spreads, and random tie-breaks, depend on every task: no range fits for them."""
    import random

    rng = random.Random(5)
    workers = [(*NAMES[i], False) for i in range(4)]
    answers = [(1, task, w, "submitted", _list_answer(answer_type, rng)) for task in range(1, 7) for w in range(3)]
    engine = _seeded(workers, answers, 6)
    run = consolidate.METHODS[answer_type][method]
    everything, results, skills, read_sizes = _compute_in_ranges(engine, kind, run, method, params, TASK_RANGE=1)
    assert read_sizes == [18]  # one read of every vote
    expected, expected_skills = run.fit(kind, everything, params)
    assert list(results.items()) == list(expected.items()) and skills == expected_skills
    assert run.per_task({}) and not run.per_task(params)  # without the shared estimate: range fits


def test_majority_vote_gives_every_task_a_probability_even_when_only_one_label_was_voted():
    workers = [(*NAMES[i], False) for i in range(3)]
    answers = [(1, task, w, "submitted", {"closer": 1}) for task in (1, 2) for w in range(3)]
    engine = _seeded(workers, answers, 2)
    with Session(engine) as session:
        _, results, _ = consolidate.compute(session, session.get(Project, 1), "mv", None)
    engine.dispose()
    assert results == {t: {"label": 1, "confidence": 1.0, "prob": 1.0, "risk": 0.0} for t in (1, 2)}
