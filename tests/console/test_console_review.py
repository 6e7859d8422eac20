"""The console finds bad workers and lets an admin act on them (issue #30 item 9, #26 items 3 and 6): the
workers table's flags and sorting, ids shown escaped, the suspicious groups, the labelled skill scatter, the
warning on agreement at or below chance, approve / reject, gold editing."""
from __future__ import annotations

import html
import json
import re

import pytest
from sqlalchemy import select, update

from app.models import Answer, Worker
from app.services import quality


def _depth_project(svc, helpers, *, n_tasks: int, redundancy: int, workers: dict, gold: dict | None = None,
                   config: dict | None = None) -> tuple[int, list[int]]:
    body = {"name": "review depth", "kind": "pairwise_depth", "redundancy": redundancy,
            **({"config": config} if config else {})}
    res = svc.admin.post("/api/v1/projects", json=body)
    assert res.status_code == 201, res.text
    pid = res.json()["id"]
    tasks = [{"payload": helpers.depth_payload(i), **({"gold": gold[i]} if gold and i in gold else {})}
             for i in range(n_tasks)]
    res = svc.admin.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": tasks})
    assert res.status_code == 201, res.text
    ids = res.json()["task_ids"]
    helpers.answer_all(svc.admin, pid, {name: (lambda t, f=f: f(ids.index(t["id"]))) for name, f in workers.items()},
                       rounds=n_tasks + 2)
    return pid, ids


def _truthful_and_contrary(svc, helpers, **kw) -> tuple[int, list[int]]:
    """Three workers give the truth (the second part is closer on odd tasks); dave always the opposite."""
    truth = {name: (lambda i: {"closer": i % 2}) for name in ("alice", "bob", "carol")}
    return _depth_project(svc, helpers, n_tasks=8, redundancy=4,
                          workers={**truth, "dave": lambda i: {"closer": 1 - i % 2}}, **kw)


def _rows(text: str) -> list[tuple[str, set[str]]]:
    """(worker id, its flags) of each row of the workers table, in the order shown."""
    return [(html.unescape(name), set(re.findall(r'data-flag="(\w+)"', body)))
            for name, body in re.findall(r'<tr data-worker="([^"]*)"(.*?)</tr>', text, flags=re.S)]


def test_the_workers_table_flags_below_chance_gold_failures_and_too_fast(console, helpers):
    svc, client = console
    # Gold on four tasks says the truth but for task 3, where it says what dave says: dave fails 3 of 4.
    gold = {i: {"closer": i % 2} for i in range(3)} | {3: {"closer": 0}}
    pid, ids = _truthful_and_contrary(svc, helpers, gold=gold)
    helpers.consolidate_now(svc, pid)
    with svc.app.state.sessionmaker() as session:  # one of bob's answers came in under the kind's minimum time
        bob = session.scalars(select(Worker.id).where(Worker.external_id == "bob")).one()
        first = session.scalars(select(Answer.id).where(Answer.worker_id == bob).order_by(Answer.id)).first()
        session.execute(update(Answer).where(Answer.id == first).values(flagged_fast=True))
        session.commit()

    text = client.get(f"/admin/projects/{pid}/workers").text
    flags = dict(_rows(text))
    api = {w["worker_id"]: w for w in svc.admin.get(f"/api/v1/projects/{pid}/workers").json()}
    for name, w in api.items():  # the flag is the rule applied to the skill the API reports
        tpr_tnr = w["skill"]["tpr"] + w["skill"]["tnr"]
        assert ("below_chance" in flags[name]) == (tpr_tnr <= 1), (name, w["skill"])
        wrong_gold = w["gold_answers"] - w["gold_correct"]
        assert ("gold" in flags[name]) == (w["gold_accuracy"] < 0.7), (name, wrong_gold)
    assert "below_chance" in flags["dave"] and "below_chance" not in flags["alice"]
    assert "gold" in flags["dave"] and "gold" not in flags["carol"]
    assert "too_fast" in flags["bob"] and "too_fast" not in flags["alice"]
    assert "3 of 4 gold answers wrong" in text and "1 answer flagged by the too-fast rule" in text
    assert "under the kind's" not in text  # the median rule is off where the too-fast rule is (tests: 0 s)
    with svc.app.state.sessionmaker() as session:  # on: test clients answer in milliseconds, all too fast
        from app.models import Project
        from app.services import console_views

        rows = console_views.worker_rows(session, session.get(Project, pid), min_seconds_on_task=5.0)
        assert all(any(f["key"] == "too_fast" and "under the kind's 5 s" in f["title"] for f in r["flags"])
                   for r in rows)

    # The per-worker flag and the scatter: dave's point is the one on the chance side of the diagonal.
    quality_page = client.get(f"/admin/projects/{pid}/quality").text
    below = re.findall(r'<tr data-number="(\d+)" class="below-chance">.*?<code class="worker-id">([^<]*)</code>',
                       quality_page, flags=re.S)
    assert [name for _, name in below] == ["dave"]


def test_the_workers_table_sorts_on_the_server_by_any_column(console, helpers):
    svc, client = console
    pid, _ = _truthful_and_contrary(svc, helpers, gold={0: {"closer": 0}, 1: {"closer": 0}, 2: {"closer": 0}})
    helpers.consolidate_now(svc, pid)
    url = f"/admin/projects/{pid}/workers"
    by_name = [n for n, _ in _rows(client.get(url, params={"sort": "worker", "dir": "asc"}).text)]
    assert by_name == sorted(by_name) == ["alice", "bob", "carol", "dave"]
    assert [n for n, _ in _rows(client.get(url, params={"sort": "worker", "dir": "desc"}).text)] == by_name[::-1]
    api = {w["worker_id"]: w for w in svc.admin.get(f"/api/v1/projects/{pid}/workers").json()}
    by_skill = [n for n, _ in _rows(client.get(url, params={"sort": "skill", "dir": "asc"}).text)]
    sums = [api[n]["skill"]["tpr"] + api[n]["skill"]["tnr"] for n in by_skill]
    assert sums == sorted(sums) and by_skill[0] == "dave"
    by_flags = _rows(client.get(url, params={"sort": "flags"}).text)  # first click: most flags first
    counts = [len(f) for _, f in by_flags]
    assert counts == sorted(counts, reverse=True)
    page = client.get(url, params={"sort": "gold_accuracy", "dir": "asc"}).text
    assert re.search(r'aria-sort="ascending">\s*<a href="\?sort=gold_accuracy&amp;dir=desc"', page)
    assert client.get(url, params={"sort": "password"}).status_code == 422


def test_worker_ids_are_shown_escaped_so_look_alikes_differ(console, helpers):
    svc, client = console
    pid, _ = _depth_project(svc, helpers, n_tasks=2, redundancy=3, workers={
        "alice": lambda i: {"closer": 0}, "bob": lambda i: {"closer": 0}, "carol": lambda i: {"closer": 1}})
    # Ids stored before normalisation (or by an importer): a Cyrillic look-alike and markup.
    with svc.app.state.sessionmaker() as session:
        session.execute(update(Worker).where(Worker.external_id == "bob").values(external_id="\u0430lice"))
        session.execute(update(Worker).where(Worker.external_id == "carol").values(external_id="<b>x</b>\\u{0061}"))
        session.commit()
    text = client.get(f"/admin/projects/{pid}/workers").text
    ids = re.findall(r'<code class="worker-id">(.*?)</code>', text)
    assert '<span class="esc" title="not a plain ASCII character">\\u{0430}</span>lice' in ids
    assert "alice" in ids  # the Latin one, plainly
    assert "\u0430" not in re.sub(r'data-worker="[^"]*"', "", text).split("<main>")[1]  # never shown raw
    assert "<b>x</b>" not in text and "&lt;b&gt;x&lt;/b&gt;" in text  # autoescaped, never marked safe
    assert '<span class="esc" title="not a plain ASCII character">\\u{005c}</span>u{0061}' in text  # no fake escape
    bob = svc.admin.get(f"/api/v1/projects/{pid}/workers").json()
    bob_id = next(w["id"] for w in bob if w["worker_id"] == "\u0430lice")
    worker_page = client.get(f"/admin/workers/{bob_id}").text
    assert "<title>Worker \\u{0430}lice · crowdset</title>" in worker_page


def test_the_suspicious_groups_are_the_apis(console, helpers):
    svc, client = console
    pid, _ = _truthful_and_contrary(svc, helpers)
    found = svc.admin.get(f"/api/v1/projects/{pid}/quality/suspicious").json()
    assert found["shared_address"], "the test clients share one address"
    text = client.get(f"/admin/projects/{pid}/workers").text
    section = text[text.index('id="suspicious"'):]
    table = section[section.index('id="suspicious-shared_address"'):]
    table = table[:table.index("</table>")]
    listed = sorted(int(i) for i in re.findall(r'data-worker-id="(\d+)"', table))
    assert listed == sorted(w["id"] for g in found["shared_address"] for w in g["workers"])
    pairs = section[section.index('id="suspicious-pairs"'):] if found["fast_agreeing_pairs"] else ""
    assert bool(pairs) == bool(found["fast_agreeing_pairs"])
    # Each worker the API lists carries the suspicious flag in the table, and no other does.
    rows = re.findall(r'<tr data-worker="[^"]*" data-id="(\d+)"(.*?)</tr>', text, flags=re.S)
    flagged = sorted(int(i) for i, body in rows if 'data-flag="suspicious"' in body)
    assert flagged == found["worker_ids"]


def test_agreement_at_or_below_chance_is_a_warning(console, helpers):
    svc, client = console
    split, _ = _depth_project(svc, helpers, n_tasks=6, redundancy=2, workers={
        "yes": lambda i: {"closer": 0}, "no": lambda i: {"closer": 1}})
    agreeing, _ = _depth_project(svc, helpers, n_tasks=6, redundancy=3,
                                 workers={n: (lambda i: {"closer": i % 2}) for n in ("alice", "bob", "carol")})
    for pid, warned in ((split, True), (agreeing, False)):
        text = client.get(f"/admin/projects/{pid}/quality").text
        kappa = float(re.search(r'data-figure="fleiss_kappa">([^<]+)<', text).group(1))
        assert (kappa <= 0) == warned
        assert ('id="chance-warning"' in text) == warned, pid
    warning = client.get(f"/admin/projects/{split}/quality").text
    assert "Agreement at or below chance" in warning and 'role="alert"' in warning


@pytest.mark.parametrize("stats, below", [
    ({"fleiss_kappa": -0.11, "krippendorff_alpha": 0.2}, ["fleiss_kappa"]),
    ({"fleiss_kappa": 0.0, "krippendorff_alpha": None}, ["fleiss_kappa"]),
    ({"fleiss_kappa": None, "krippendorff_alpha": 0.01}, []),
])
def test_chance_is_zero_kappa_or_alpha(stats, below):
    assert quality.at_or_below_chance(stats) == below


@pytest.mark.parametrize("skill, method, below", [
    ({"tpr": 0.3, "tnr": 0.7}, "online", True), ({"tpr": 0.9, "tnr": 0.2}, "online", False),
    (0.5, "ds", True), (0.51, "ds", False), (-0.2, "glad", True), (0.4, "kofn", False), (None, "ds", False),
])
def test_a_skill_is_below_chance_by_its_methods_chance_level(skill, method, below):
    assert quality.skill_below_chance(skill, method) is below


def test_approve_and_reject_from_the_task_page_call_the_review_rules(console, helpers):
    svc, client = console
    pid = helpers.seed_depth_project(svc, n_tasks=2, redundancy=3, gold_tasks=0)
    task_id = svc.admin.get(f"/api/v1/projects/{pid}/tasks").json()["tasks"][0]["id"]
    url = f"/admin/projects/{pid}/tasks/{task_id}"
    text = client.get(url).text
    assignment = re.findall(r'<tr class="[^"]*" data-assignment="(\w+)">', text)[0]
    csrf = helpers.page_csrf(text)
    review = f"/admin/assignments/{assignment}/review"

    def status() -> str:
        rows = [json.loads(r) for r in svc.admin.get(f"/api/v1/projects/{pid}/answers").text.splitlines()]
        return next(r["status"] for r in rows if r["assignment_id"] == assignment)

    assert client.post(review, data={"decision": "reject", "next": url}, follow_redirects=False).status_code == 403
    wrong = client.post(review, data={"csrf_token": csrf, "decision": "delete"}, follow_redirects=False)
    assert wrong.status_code == 422
    res = client.post(review, data={"csrf_token": csrf, "decision": "reject", "next": url}, follow_redirects=False)
    assert res.status_code == 303 and res.headers["location"] == url
    assert status() == "rejected"
    task = next(t for t in svc.admin.get(f"/api/v1/projects/{pid}/tasks").json()["tasks"] if t["id"] == task_id)
    assert task["answers_count"] == 2 and task["status"] == "open"  # the slot is free again
    text = client.get(url).text
    assert re.search(rf'data-assignment="{assignment}">.*?status-rejected.*?value="approve"', text, flags=re.S)
    client.post(review, data={"csrf_token": csrf, "decision": "approve", "next": url}, follow_redirects=False)
    assert status() == "approved"
    # A rejection the slot can no longer take back is the API's 409, with its message.
    client.post(review, data={"csrf_token": csrf, "decision": "reject"}, follow_redirects=False)
    assert svc.anon.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": "erin"}).status_code == 201
    again = client.post(review, data={"csrf_token": csrf, "decision": "approve"}, follow_redirects=False)
    assert again.status_code == 409 and "given to another worker" in again.text
    unknown = client.post("/admin/assignments/nope/review", data={"csrf_token": csrf, "decision": "approve"})
    assert unknown.status_code == 404
    # The worker's page has the same buttons.
    worker = next(w for w in svc.admin.get(f"/api/v1/projects/{pid}/workers").json() if w["answers"])
    assert 'value="reject"' in client.get(f"/admin/workers/{worker['id']}?project={pid}").text


def test_gold_is_marked_and_removed_from_the_task_page(console, helpers):
    svc, client = console
    pid = helpers.seed_depth_project(svc, n_tasks=3, redundancy=3, gold_tasks=0)
    task_id = svc.admin.get(f"/api/v1/projects/{pid}/tasks").json()["tasks"][1]["id"]
    url = f"/admin/projects/{pid}/tasks/{task_id}"
    text = client.get(url).text
    assert 'id="gold-form"' in text and "Mark as gold" in text and 'id="gold-remove"' not in text
    csrf = helpers.page_csrf(text)

    def is_gold() -> bool:
        return next(t for t in svc.admin.get(f"/api/v1/projects/{pid}/tasks").json()["tasks"]
                    if t["id"] == task_id)["is_gold"]

    bad = client.post(f"{url}/gold", data={"csrf_token": csrf, "closer": "2"}, follow_redirects=False)
    assert bad.status_code == 422 and "closer" in bad.text and not is_gold()
    empty = client.post(f"{url}/gold", data={"csrf_token": csrf}, follow_redirects=False)
    assert empty.status_code == 422 and "choose a value" in empty.text
    res = client.post(f"{url}/gold", data={"csrf_token": csrf, "closer": "1"}, follow_redirects=False)
    assert res.status_code == 303 and is_gold()
    text = client.get(url).text
    assert 'id="gold-summary">left ankle closer' in text and 'id="gold-remove"' in text
    # Workers' gold accuracy now counts the task: carol said part 2 on odd tasks, the others part 1.
    workers = {w["worker_id"]: w for w in svc.admin.get(f"/api/v1/projects/{pid}/workers").json()}
    assert workers["alice"]["gold_answers"] == 1 and workers["alice"]["gold_correct"] == 0
    assert workers["carol"]["gold_correct"] == 1
    client.post(f"{url}/gold", data={"csrf_token": csrf, "action": "remove"}, follow_redirects=False)
    assert not is_gold() and "Mark as gold" in client.get(url).text
    # The API removes gold the same way.
    svc.admin.put(f"/api/v1/projects/{pid}/tasks/{task_id}/gold", json={"answer": {"closer": 0}})
    assert is_gold()
    assert svc.admin.delete(f"/api/v1/projects/{pid}/tasks/{task_id}/gold").json() == {"task_id": task_id,
                                                                                     "was_gold": True}
    assert not is_gold()
    assert svc.admin.delete(f"/api/v1/projects/{pid}/tasks/999999/gold").status_code == 404


def test_the_review_tools_work_on_both_databases(service, helpers):
    """Flags (a grouped count), the scatter, a correction, gold and a rejection on SQLite and PostgreSQL."""
    svc, client = service, service.anon
    assert helpers.login(client, svc.token).status_code == 303
    pid = helpers.seed_depth_project(svc, n_tasks=4, redundancy=3, gold_tasks=3)
    helpers.consolidate_now(svc, pid)
    flags = dict(_rows(client.get(f"/admin/projects/{pid}/workers", params={"sort": "flags"}).text))
    assert "gold" in flags["carol"] and "gold" not in flags["alice"]  # carol flips on the odd gold task
    assert 'id="skill-scatter"' in client.get(f"/admin/projects/{pid}/quality").text
    task = svc.admin.get(f"/api/v1/projects/{pid}/tasks").json()["tasks"][3]["id"]
    url = f"/admin/projects/{pid}/tasks/{task}"
    text = client.get(url).text
    csrf = helpers.page_csrf(text)
    for path, data in (("correction", {"closer": "1"}), ("gold", {"closer": "1"}), ("gold", {"action": "remove"})):
        res = client.post(f"{url}/{path}", data={"csrf_token": csrf, **data}, follow_redirects=False)
        assert res.status_code == 303, (path, res.text)
    assignment = re.findall(r'data-assignment="(\w+)"', text)[0]
    res = client.post(f"/admin/assignments/{assignment}/review", data={"csrf_token": csrf, "decision": "reject"},
                      follow_redirects=False)
    assert res.status_code == 303
    assert 'status-rejected' in client.get(url).text
