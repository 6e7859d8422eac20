"""Why a request cannot take the common path, the one place of those rules for the single and the batch path
(`leasing.lease_obstacles`, `answering.answer_obstacles`): each rule alone, and the errors they raise.
The PostgreSQL differential tests (test_lease_many.py, test_answer_many.py) check that both paths follow
them; these check the rules themselves, on any database."""
from __future__ import annotations

import dataclasses
from datetime import datetime, timedelta, timezone

import pytest

from app.security import hash_token
from app.services.errors import Forbidden, NotFound, Unauthorized
from app.worker_core.answering import AnswerContext, AnswerObstacle, answer_obstacles
from app.worker_core.leasing import LeaseContext, LeaseObstacle, lease_obstacles
from app.worker_core.requests import AnswerRequest

NOW = datetime(2026, 6, 1, 12, tzinfo=timezone.utc)
SESSION = hash_token("csw_worker")

LEASE = LeaseContext(kind="pairwise_depth", lease_seconds=600, status="active", config={}, worker_id=1,
                     blocked=False, session_id=7, session_project=1, address_cap=None, client_ip="10.0.0.1",
                     holds_lease=False)


@pytest.mark.parametrize(("change", "obstacle"), [
    ({"status": "paused"}, LeaseObstacle.NOT_ACTIVE),
    ({"holds_lease": True}, LeaseObstacle.HOLDS_LEASE),
    ({"config": {"max_tasks_per_worker": 3}}, LeaseObstacle.CAPPED),
    ({"address_cap": 2}, LeaseObstacle.CAPPED),
    ({"config": {"gold_rate": 0.1}}, LeaseObstacle.MIXES_GOLD),
    ({"config": {"lease_order": "risk_first"}}, LeaseObstacle.OWN_ORDER),
    ({"person_id": 4}, LeaseObstacle.LINKED),
    ({"config": {"practice": [{"payload": {}, "answer": {"closer": 1}}], "qualification_min_correct": 1}},
     LeaseObstacle.QUALIFICATION),
])
def test_each_lease_rule_alone(change, obstacle):
    assert lease_obstacles(1, LEASE) == frozenset()
    assert lease_obstacles(1, dataclasses.replace(LEASE, **change)) == {obstacle}


def test_practice_without_a_threshold_or_a_threshold_without_items_is_the_common_path():
    item = {"payload": {}, "answer": {"closer": 1}}
    for config in ({"practice": [item]}, {"practice": [item], "qualification_min_correct": 0},
                   {"qualification_min_correct": 2}, {"practice": [{"payload": {}}], "qualification_min_correct": 1}):
        assert lease_obstacles(1, dataclasses.replace(LEASE, config=config)) == frozenset(), config


def test_a_paused_project_is_nothing_to_lease_whatever_else_applies():
    ctx = dataclasses.replace(LEASE, status="paused", holds_lease=True, config={"gold_rate": 0.5})
    assert lease_obstacles(1, ctx) == {LeaseObstacle.NOT_ACTIVE}


@pytest.mark.parametrize(("change", "error"), [
    ({"kind": None}, NotFound),
    ({"session_id": None}, Unauthorized),
    ({"session_project": 2}, Forbidden),
    ({"blocked": True}, Forbidden),
])
def test_a_lease_that_is_refused_raises_what_the_worker_gets(change, error):
    with pytest.raises(error):
        lease_obstacles(1, dataclasses.replace(LEASE, **change))


ANSWER = AnswerContext(assignment_id="a" * 32, status="leased", token_hash=hash_token("tok"), task_id=3,
                       worker_id=1, project_id=1, leased_at=None, expires_at=NOW + timedelta(minutes=5),
                       blocked=False, flagged=False, payload={}, task_status="open", required=3, answers_count=1,
                       is_gold=False, kind="pairwise_depth", adaptive=False, build_id=None, worker=("local", "w"),
                       session_hash=SESSION)
REQUEST = AnswerRequest("a" * 32, "tok", {"closer": 1}, None, 5000, NOW, 2.0, (SESSION,))


@pytest.mark.parametrize(("change", "ask", "count", "obstacle"), [
    ({"status": "submitted"}, {}, 2, AnswerObstacle.ANSWERED),
    ({"status": "rejected"}, {}, 2, AnswerObstacle.ANSWERED),
    ({"status": "returned"}, {}, 2, AnswerObstacle.RETURNED),
    ({"blocked": True}, {}, 2, AnswerObstacle.BLOCKED),
    ({"status": "expired"}, {}, 2, AnswerObstacle.EXPIRED),
    ({"expires_at": NOW}, {}, 2, AnswerObstacle.EXPIRED),
    ({}, {"active_ms": 300}, 2, AnswerObstacle.NEWLY_TOO_FAST),
    ({"is_gold": True}, {}, 2, AnswerObstacle.GOLD),
    ({"adaptive": True}, {}, 3, AnswerObstacle.ADAPTIVE_COMPLETION),
])
def test_each_answer_rule_alone(change, ask, count, obstacle):
    assert answer_obstacles(ANSWER, REQUEST, 2) == frozenset()
    got = answer_obstacles(dataclasses.replace(ANSWER, **change), dataclasses.replace(REQUEST, **ask), count)
    assert got == {obstacle}


def test_what_is_not_an_obstacle():
    # A worker flagged already is not flagged again; an adaptive task below its required answers, and a
    # fixed one reaching them, complete (or not) by their count alone.
    assert answer_obstacles(dataclasses.replace(ANSWER, flagged=True), dataclasses.replace(REQUEST, active_ms=300),
                            2) == frozenset()
    assert answer_obstacles(dataclasses.replace(ANSWER, adaptive=True), REQUEST, 2) == frozenset()
    assert answer_obstacles(ANSWER, REQUEST, 3) == frozenset()
    no_minimum = dataclasses.replace(REQUEST, min_seconds_on_task=0.0, active_ms=1)
    assert answer_obstacles(ANSWER, no_minimum, 2) == frozenset()


@pytest.mark.parametrize(("ask", "error"), [
    ({"credential_hash": ()}, Unauthorized),
    ({"credential_hash": (hash_token("csw_other"),)}, Forbidden),
    ({"submit_token": "wrong"}, Forbidden),
])
def test_an_answer_by_someone_else_raises_what_they_get(ask, error):
    with pytest.raises(error):
        answer_obstacles(ANSWER, dataclasses.replace(REQUEST, **ask), 2)
