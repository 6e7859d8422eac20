"""The console's task page lists a task's machine votes apart from the people's answers, marked as machine."""
from __future__ import annotations

import json


def test_task_page_marks_machine_votes(console, helpers):
    svc, client = console
    pid = helpers.seed_depth_project(svc, n_tasks=2)
    tasks = svc.admin.get(f"/api/v1/projects/{pid}/tasks").json()["tasks"]
    r = svc.admin.post(f"/api/v1/projects/{pid}/predictions", json={
        "predictor": "depth-net", "data": json.dumps({"task_id": tasks[0]["id"], "answer": {"closer": 1},
                                                      "score": 0.875})})
    assert r.status_code == 201, r.text
    page = client.get(f"/admin/projects/{pid}/tasks/{tasks[0]['id']}").text
    assert 'id="task-machine-votes"' in page and "machine:depth-net" in page and "0.88" in page
    answers_table = page.split('id="task-answers"')[1].split("</table>")[0]
    assert "machine:depth-net" not in answers_table
    other = client.get(f"/admin/projects/{pid}/tasks/{tasks[1]['id']}").text
    assert 'id="task-machine-votes"' not in other
