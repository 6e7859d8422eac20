"""Manifest v2: an export says which software made it, from which source (by checksum, not by a path
of this machine), how the crowd worked (stages, workers per platform, answers, dates, gold), under
which licences, and names workers by pseudonyms unless the admin asked for their platform ids."""
from __future__ import annotations

import hashlib
import json
import shutil
import time
from pathlib import Path

from builds_support import answer_all, export_and_wait, sources_root
from support import SHARED_DATA

from app.services.exporting import NO_LICENSE_WARNING


def _coco_build(builder) -> tuple[int, Path]:
    src = sources_root(builder) / "coco"
    src.mkdir()
    for f in (SHARED_DATA / "coco_sample").iterdir():
        shutil.copy(f, src / f.name)
    r = builder.admin.post("/api/v1/builds", json={"recipe": "coco-a", "source": "coco/test_coco.json"})
    assert r.status_code == 201, r.text
    return r.json()["stages"][0]["project_id"], src / "test_coco.json"


def _no_interaction(w, task):
    return {"occluded": w == 0, "interactions": []}


def test_the_manifest_says_what_made_the_export_and_how_the_crowd_worked(builder):
    pid, source = _coco_build(builder)
    n = answer_all(builder, pid, _no_interaction, workers=5, prefix="PROLIFIC-")
    export = export_and_wait(builder, pid, "votes")
    m = export["manifest"]
    assert m["manifest_version"] == 2
    assert m["software"]["crowdset"]["version"] and m["software"]["libraries"]["numpy"]
    assert m["source"]["name"] == "test_coco.json"
    assert m["source"]["sha256"] == hashlib.sha256(source.read_bytes()).hexdigest()
    assert str(sources_root(builder)) not in json.dumps(m)  # no path of this machine
    (stage,) = m["stages"]
    assert (stage["kind"], stage["redundancy"], stage["project_id"]) == ("coco_a_interactions", 5, pid)
    assert m["workers"] == {"count": 5, "by_platform": {"local": 5}, "blocked": 0, "ids": "pseudonym"}
    assert m["answers"]["count"] == n and m["answers"]["by_review_status"] == {"submitted": n}
    assert m["answers"]["first_submitted_at"] <= m["answers"]["last_submitted_at"]
    coco = json.loads(source.read_text())
    assert m["licenses"] == coco["licenses"] and m["warnings"] == []
    out = Path(builder.settings.exports_root) / f"project-{pid}" / "votes-v1"
    workers = {json.loads(line)["worker_id"] for line in (out / "votes.jsonl").read_text().splitlines()}
    assert len(workers) == 5 and not any(w.startswith("PROLIFIC-") for w in workers)
    again = export_and_wait(builder, pid, "votes")
    out2 = Path(builder.settings.exports_root) / f"project-{pid}" / "votes-v2"
    assert (out2 / "votes.jsonl").read_bytes() == (out / "votes.jsonl").read_bytes()  # the same names, every export
    assert again["manifest"]["files"] == m["files"]


def test_raw_worker_ids_only_when_asked_and_recorded(builder):
    pid, _ = _coco_build(builder)
    answer_all(builder, pid, _no_interaction, workers=5, prefix="PROLIFIC-")
    r = builder.admin.post(f"/api/v1/projects/{pid}/exports", json={"format": "votes", "raw_worker_ids": True})
    assert r.status_code == 201 and r.json()["raw_worker_ids"] is True
    for _ in range(2000):
        got = builder.admin.get(f"/api/v1/exports/{r.json()['id']}").json()
        if got["status"] in ("done", "failed"):
            break
        time.sleep(0.05)
    assert got["status"] == "done" and got["manifest"]["workers"]["ids"] == "raw"
    out = Path(builder.settings.exports_root) / f"project-{pid}" / "votes-v1"
    workers = {json.loads(line)["worker_id"] for line in (out / "votes.jsonl").read_text().splitlines()}
    assert workers == {f"PROLIFIC-{w}" for w in range(5)}


def test_a_source_without_licences_is_exported_with_a_warning(builder):
    from simulator.people import write_pose_set

    write_pose_set(sources_root(builder) / "poses", 2, seed=3)
    r = builder.admin.post("/api/v1/builds", json={"recipe": "lsp-relative", "source": "poses/keypoints.json",
                                                   "params": {"pairs_per_pose": 2, "seed": 1, "votes": 1}})
    assert r.status_code == 201, r.text
    pid = r.json()["stages"][0]["project_id"]
    answer_all(builder, pid, lambda w, task: {"closer": 0}, workers=1)
    m = export_and_wait(builder, pid)["manifest"]
    assert m["licenses"] == [] and m["warnings"] == [NO_LICENSE_WARNING]
    assert m["stages"][0]["consolidation"]["method"]
