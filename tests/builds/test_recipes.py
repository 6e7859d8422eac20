"""Each recipe end to end over HTTP: source → stages → scripted crowd → consolidation → export."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from builds_support import answer_all, export_and_wait, sources_root
from support import SHARED_DATA, settle_jobs

import exports


@pytest.mark.slow  # two stages of crowd work and an export: ~2 s of CPU
def test_coco_a_two_stages_and_cocoa_export(builder):
    src = sources_root(builder) / "coco"
    src.mkdir()
    for f in (SHARED_DATA / "coco_sample").iterdir():
        shutil.copy(f, src / f.name)
    r = builder.admin.post("/api/v1/builds", json={"recipe": "coco-a", "source": "coco/test_coco.json"})
    assert r.status_code == 201, r.text
    build = r.json()
    stage1 = build["stages"][0]["project_id"]
    coco = json.loads((src / "test_coco.json").read_text())
    persons = [a for a in coco["annotations"] if a["category_id"] == 1 and not a["iscrowd"] and a["area"] > 1600]
    tasks = builder.admin.get(f"/api/v1/projects/{stage1}/tasks", params={"limit": 1000}).json()["tasks"]
    assert len(tasks) == len(persons)
    # The lowest-id candidate of each subject is clicked by 3 of 5 workers, another by 2 only; the first subject
    # is flagged occluded by 3 of 5.
    first_subject = min(t["payload"]["subject"]["ann_id"] for t in tasks)

    def interactions(w, task):
        p = task["payload"]
        cands = sorted(c["ann_id"] for c in p["candidates"])
        if p["subject"]["ann_id"] == first_subject and w < 3:
            return {"occluded": True, "interactions": []}
        clicked = [cands[0]] if w < 3 and cands else []
        if w >= 3 and len(cands) > 1:
            clicked = [cands[1]]
        return {"occluded": False, "interactions": clicked}

    assert answer_all(builder, stage1, interactions, workers=5) == 5 * len(tasks)
    build = builder.admin.get(f"/api/v1/builds/{build['id']}").json()
    assert build["stage_index"] == 1 and len(build["stages"]) == 2
    stage2 = build["stages"][1]["project_id"]
    actions = builder.admin.get(f"/api/v1/projects/{stage2}/tasks", params={"limit": 1000}).json()["tasks"]
    # One task for each kept subject alone and one per kept pair (a subject with candidates keeps exactly one).
    kept = [t for t in tasks if t["payload"]["subject"]["ann_id"] != first_subject]
    kept_subjects = len(kept)
    kept_pairs = sum(1 for t in kept if t["payload"]["candidates"])
    assert kept_pairs >= 1
    assert len(actions) == kept_subjects + kept_pairs
    assert all(t["payload"]["subject"]["ann_id"] != first_subject for t in actions)

    def choose(w, task):
        alone = task["payload"]["object"] is None
        if alone:
            return {"visual_actions": [109] + ([156] if w == 0 else []), "adverbs": [4]}
        return {"visual_actions": [29] if w < 2 else [91], "adverbs": [15, 10]}

    answer_all(builder, stage2, choose, workers=3, prefix="a")
    build = builder.admin.get(f"/api/v1/builds/{build['id']}").json()
    assert build["status"] == "consolidated"
    export = export_and_wait(builder, stage2)
    out = Path(export["manifest"] and builder.app.state.settings.exports_root) / f"project-{stage2}" / "cocoa-v1"
    data = json.loads((out / "cocoa_beta2015.json").read_text())
    level1, level2, level3 = (data["annotations"][k] for k in ("1", "2", "3"))
    assert len(level1) == kept_subjects + kept_pairs
    alone = [a for a in level3 if a["object_id"] == -1]
    assert len(alone) == kept_subjects and all(a["visual_actions"] == [109] and a["visual_adverbs"] == [4]
                                               for a in alone)
    pair2 = [a for a in level2 if a["object_id"] != -1]
    assert all(a["visual_actions"] == [29] for a in pair2)
    assert all(set(a["visual_actions"]) == {29, 91} for a in level1 if a["object_id"] != -1)
    interactions_file = json.loads((out / "interactions.json").read_text())["subjects"]
    flagged = [s for s in interactions_file if s["subject_id"] == first_subject]
    assert flagged and flagged[0]["occluded"] is True and flagged[0]["occluded_votes"] == 3
    assert exports.verify_manifest(out) is not False
    assert len(exports.load_cocoa(out / "cocoa_beta2015.json")) == kept_subjects + kept_pairs
    votes = [json.loads(line) for line in (out / "votes.jsonl").read_text().splitlines()]
    assert len(votes) == 5 * len(tasks) + 3 * len(actions)


def test_lsp_relative_adaptive_stops_early_on_agreement(builder):
    from simulator.people import write_pose_set

    write_pose_set(sources_root(builder) / "poses", 4, seed=3)
    r = builder.admin.post("/api/v1/builds", json={"recipe": "lsp-relative", "source": "poses/keypoints.json",
                                                   "params": {"pairs_per_pose": 3, "seed": 1}})
    assert r.status_code == 201, r.text
    build = r.json()
    pid = build["stages"][0]["project_id"]
    tasks = builder.admin.get(f"/api/v1/projects/{pid}/tasks", params={"limit": 1000}).json()["tasks"]
    assert len(tasks) == 12 and all(t["required_answers"] == 2 for t in tasks)
    truth = {t["id"]: t["id"] % 2 for t in tasks}

    # Unanimous workers: the online model is sure after the floor of 2 votes.
    used = answer_all(builder, pid, lambda w, task: {"closer": truth[task["id"]]}, workers=6)
    settle_jobs(builder.app)  # the last tasks' adaptive decisions are the refit job's
    assert used < 5 * len(tasks)
    progress = builder.admin.get(f"/api/v1/projects/{pid}/progress").json()
    assert progress["tasks_complete"] == len(tasks)
    build = builder.admin.get(f"/api/v1/builds/{build['id']}").json()
    assert build["status"] == "consolidated"
    export = export_and_wait(builder, pid)
    out = Path(builder.settings.exports_root) / f"project-{pid}" / "lsp_relative-v1"
    data = exports.load_lsp_relative(out / "relative_depth_lsp_v1.json")
    anns = [a for img in data["images"] for a in img["anns"]]
    assert len(anns) == len(tasks)
    assert all(a["risk"] <= 0.5 and abs(a["risk"] - (a["prob"] * (1 - a["label"]) + (1 - a["prob"]) * a["label"]))
               < 1e-12 for a in anns)
    votes = [json.loads(line) for line in (out / "votes.jsonl").read_text().splitlines()]
    assert all(v["kp0,kp1"] == (1 if v["answer"]["closer"] == 1 else -1) for v in votes)
    assert export["manifest"]["format"] == "lsp_relative"


def test_lsp_orientation_circular_merge_and_co_lsp_export(builder):
    from simulator.people import write_pose_set

    write_pose_set(sources_root(builder) / "poses", 3, seed=5)
    build = builder.admin.post("/api/v1/builds", json={"recipe": "lsp-orientation",
                                                       "source": "poses/keypoints.json"}).json()
    pid = build["stages"][0]["project_id"]
    angles = {0: 350.0, 1: 10.0, 2: 0.0}  # around the wrap: the mean is 0, not 120
    answer_all(builder, pid, lambda w, task: {"angle_deg": angles[w]}, workers=3)
    export_and_wait(builder, pid)
    out = Path(builder.settings.exports_root) / f"project-{pid}" / "co_lsp-v1"
    data = json.loads((out / "CO_LSP_train2016.json").read_text())
    assert set(data) == {"info", "licenses", "keypoints", "skeleton", "annotations"}
    assert len(data["annotations"]) == 3
    for ann in data["annotations"]:
        assert min(ann["angle_avg"], 360 - ann["angle_avg"]) < 1e-6
        assert ann["angle_dev"] == pytest.approx(8.165, abs=0.05)
        assert ann["3d_keypoints"] == [] and ann["activity"] == ""
    # the release's conventions: id = the 0-based image index, `image` its file name, joints in
    # CO_LSP's order with LSP's flag (1 = occluded) copied from the source
    doc = json.loads((sources_root(builder) / "poses" / "keypoints.json").read_text())
    assert [a["id"] for a in data["annotations"]] == [0, 1, 2]
    assert [a["image"] for a in data["annotations"]] == ["im0001.jpg", "im0002.jpg", "im0003.jpg"]
    assert data["keypoints"] == list(exports.co_lsp.CO_LSP_KEYPOINTS)
    for ann, rec in zip(data["annotations"], doc["images"]):
        by_name = dict(zip(doc["joint_names"], rec["keypoints"]))
        assert ann["2d_keypoints"][:2] == pytest.approx(by_name["head"][:2])
        assert ann["visibility"] == [0 if by_name[n][2] == 2 else 1 for n in data["keypoints"]]


def test_cmdp_reorder_consensus_and_human_baseline(builder):
    from simulator.portraits import write_portrait_series

    write_portrait_series(sources_root(builder) / "cmdp", 2, seed=2)
    build = builder.admin.post("/api/v1/builds", json={"recipe": "cmdp-reorder", "source": "cmdp"}).json()
    pid = build["stages"][0]["project_id"]
    series = {s["subject_id"]: [p["portrait_id"] for p in s["portraits"]]
              for s in exports.load_cmdp_series(sources_root(builder) / "cmdp")}
    from app.models import Build

    with builder.app.state.sessionmaker() as session:  # the ids the tasks show, nearest first
        meta = session.get(Build, build["id"]).state["meta"]
    shown = {s["subject_id"]: [p["shown_id"] for p in sorted(s["portraits"], key=lambda p: p["distance_cm"])]
             for s in meta["subjects"]}
    assert all(set(shown[s]).isdisjoint(series[s]) for s in series)

    def order(w, task):
        truth = list(shown[task["payload"]["subject_id"]])
        if w == 4:  # one worker swaps the two farthest
            truth[-1], truth[-2] = truth[-2], truth[-1]
        return {"order": truth}

    answer_all(builder, pid, order, workers=5)
    export_and_wait(builder, pid)
    data = exports.load_cmdp(Path(builder.settings.exports_root) / f"project-{pid}" / "cmdp-v1" / "cmdp.json")
    assert len(data["reorder"]) == 2
    for rec in data["reorder"]:
        assert rec["consensus_order"] == series[rec["subject_id"]]
        assert rec["accuracy_vs_truth"] == 1.0 and rec["kendall_tau"] == 1.0
        assert rec["position_agreement"][-1] == pytest.approx(0.8)
    assert all(p["landmarks"] for s in data["subjects"] for p in s["portraits"])


def test_build_sources_cannot_escape_the_sources_root(builder, tmp_path):
    sources_root(builder)
    for bad in ("../x.json", "/etc/passwd", "nope.json"):
        r = builder.admin.post("/api/v1/builds", json={"recipe": "coco-a", "source": bad})
        assert r.status_code == 422, (bad, r.text)
    r = builder.admin.post("/api/v1/builds", json={"recipe": "no-such", "source": "x"})
    assert r.status_code == 422


def test_malformed_source_is_422_naming_the_problem_and_creates_nothing(builder):
    root = sources_root(builder)
    (root / "bad.json").write_text(json.dumps({"images": [], "annotations": [{"id": 1}], "categories": []}))
    r = builder.admin.post("/api/v1/builds", json={"recipe": "coco-a", "source": "bad.json"})
    assert r.status_code == 422 and "bad.json" in json.dumps(r.json())
    assert builder.admin.get("/api/v1/projects").json() == []


def test_exports_are_versioned_and_byte_identical(builder):
    from simulator.people import write_pose_set

    write_pose_set(sources_root(builder) / "poses", 2, seed=8)
    build = builder.admin.post("/api/v1/builds", json={"recipe": "lsp-orientation",
                                                       "source": "poses/keypoints.json"}).json()
    pid = build["stages"][0]["project_id"]
    answer_all(builder, pid, lambda w, task: {"angle_deg": 90.0 + 5 * w}, workers=3)
    first = export_and_wait(builder, pid)
    second = export_and_wait(builder, pid)
    assert (first["version"], second["version"]) == (1, 2)
    root = Path(builder.settings.exports_root) / f"project-{pid}"
    for name in ("CO_LSP_train2016.json", "votes.jsonl", "votes.csv"):
        assert (root / "co_lsp-v1" / name).read_bytes() == (root / "co_lsp-v2" / name).read_bytes()
    assert first["manifest"]["files"] == second["manifest"]["files"]
    download = builder.admin.get(f"/api/v1/exports/{first['id']}/file")
    assert download.status_code == 200 and download.content[:2] == b"PK"


def test_standalone_depth_project_exports_lsp_relative(builder):
    """A project made over the API, not by a build, still exports in the release format."""
    from support import depth_payload

    pid = builder.admin.post("/api/v1/projects", json={"name": "d", "kind": "pairwise_depth",
                                                       "redundancy": 3}).json()["id"]
    builder.admin.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": [{"payload": depth_payload(i)}
                                                                        for i in range(2)]})
    answer_all(builder, pid, lambda w, task: {"closer": 0}, workers=3)
    export = export_and_wait(builder, pid)
    data = exports.load_lsp_relative(Path(builder.settings.exports_root) / f"project-{pid}" / "lsp_relative-v1"
                                     / "relative_depth_lsp_v1.json")
    assert [len(img["anns"]) for img in data["images"]] == [1, 1]
    assert all(a["label"] == 0 for img in data["images"] for a in img["anns"])
    assert export["manifest"]["counts"]["votes"] == 6
