"""The console's read-outs: pace and ETA, disagreement, the session cookie parser."""
from __future__ import annotations

from datetime import timedelta

import pytest
from hypothesis import given
from hypothesis import strategies as st

from app.console_auth import _parse_cookie, csrf_for
from app.services import quality


def test_eta_is_the_answers_still_needed_at_the_last_hours_rate(sqlite_service, helpers):
    svc = sqlite_service
    pid = helpers.seed_depth_project(svc, n_tasks=4, redundancy=3)
    svc.admin.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": [{"payload": helpers.depth_payload(9)}] * 2})
    from app.models import Project

    with svc.app.state.sessionmaker() as session:
        project = session.get(Project, pid)
        pace = quality.project_pace(session, project, svc.clock())
        assert pace["answers_remaining"] == 2 * 3
        assert pace["answers_per_hour"] == 12  # all 12 answers came in the last hour
        assert pace["eta_seconds"] == pytest.approx(6 / 12 * 3600)
        # Two hours later nothing came in during the last hour: the rate falls back to the whole run.
        later = quality.project_pace(session, project, svc.clock() + timedelta(hours=2))
        assert 0 < later["answers_per_hour"] < 12 and later["eta_seconds"] > pace["eta_seconds"]


def test_format_duration_reads_naturally():
    assert quality.format_duration(None) == "no answers yet"
    assert quality.format_duration(0) == "done"
    assert quality.format_duration(30) == "under a minute"
    assert quality.format_duration(600) == "10 min"
    assert quality.format_duration(5 * 3600) == "5.0 h"
    assert quality.format_duration(3 * 86400) == "3.0 days"


answers = st.lists(st.sampled_from([{"closer": 0}, {"closer": 1}]), min_size=0, max_size=8)


@given(answers)
def test_disagreement_is_zero_exactly_when_the_answers_agree(votes):
    split = quality.disagreement("pairwise_depth", votes)
    assert 0 <= split < 1
    assert (split == 0) == (len({v["closer"] for v in votes}) <= 1)


@given(st.text(max_size=600))
def test_a_session_cookie_of_any_text_parses_or_is_refused_without_error(value):
    parsed = _parse_cookie(value)
    if parsed is not None:
        nonce, token = parsed
        assert f"{nonce}.{token}" == value and nonce and token


@given(st.text(min_size=1, max_size=40), st.text(min_size=1, max_size=40), st.text(min_size=1, max_size=40))
def test_csrf_tokens_differ_between_sessions(token, nonce, other):
    if nonce != other:
        assert csrf_for(token, nonce) != csrf_for(token, other)
