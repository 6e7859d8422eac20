"""The console shows the background jobs: their kind, status, attempts and why one failed."""
from __future__ import annotations

import re


def test_overview_and_export_page_show_their_jobs(sqlite_service, helpers):
    svc = sqlite_service
    pid = helpers.seed_depth_project(svc)
    run = svc.admin.post(f"/api/v1/projects/{pid}/consolidations", json={"method": "mv"}).json()
    bad = svc.admin.post(f"/api/v1/projects/{pid}/consolidations", json={"method": "mv",
                                                                         "params": {"no_such": 1}}).json()
    export = svc.admin.post(f"/api/v1/projects/{pid}/exports", json={"consolidation_id": run["id"]}).json()
    helpers.login(svc.anon, svc.token)
    page = svc.anon.get("/admin/").text
    rows = {int(m.group(1)): m.group(2) for m in re.finditer(r'<tr id="job-(\d+)">(.*?)</tr>', page, re.S)}
    # Besides these, the seed's gold answers queued a gold check per worker.
    assert {job for job, row in rows.items() if "gold" not in row} == {run["job_id"], bad["job_id"],
                                                                      export["job_id"]}
    assert "consolidate" in rows[run["job_id"]] and "status-done" in rows[run["job_id"]]
    assert "status-failed" in rows[bad["job_id"]] and "bad parameters" in rows[bad["job_id"]]
    assert "export" in rows[export["job_id"]] and "1 / 3" in rows[export["job_id"]]
    export_page = svc.anon.get(f"/admin/exports/{export['id']}").text
    assert f"job #{export['job_id']}" in export_page and "status-done" in export_page
