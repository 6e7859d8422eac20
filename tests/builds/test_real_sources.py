"""Builds on real sample data: Human3.6M frames (COCO person_keypoints with 3D joints) for both LSP recipes."""
from __future__ import annotations

import json
import shutil

from builds_support import answer_all, export_and_wait, sources_root
from support import SHARED_DATA, settle_jobs

H36M = SHARED_DATA / "h36m_sample"


def copy_h36m(builder):
    dest = sources_root(builder) / "h36m"
    shutil.copytree(H36M, dest)
    return json.loads((dest / "h36m_coco.json").read_text())


def test_lsp_relative_on_h36m_frames_matches_the_3d_truth(builder):
    coco = copy_h36m(builder)
    depth = {a["id"]: a["keypoints_3d"][2::4] for a in coco["annotations"]}  # camera-frame z per joint
    r = builder.admin.post("/api/v1/builds", json={
        "recipe": "lsp-relative", "source": "h36m/h36m_coco.json",
        "params": {"pairs_per_pose": 4, "require_visible": False, "votes": 3, "min_votes": 3, "max_votes": 3}})
    assert r.status_code == 201, r.text
    build = r.json()
    pid = build["stages"][0]["project_id"]

    def truthful(w, task):
        p = task["payload"]
        z = depth[p["ann_id"]]
        kp0, kp1 = p["pair"]
        return {"closer": 1 if z[kp1] < z[kp0] else 0}

    assert answer_all(builder, pid, truthful, workers=3) == 3 * 4 * len(coco["annotations"])
    settle_jobs(builder.app)  # the last tasks' adaptive decisions are the refit job's
    assert builder.admin.get(f"/api/v1/builds/{build['id']}").json()["status"] == "consolidated"
    export = export_and_wait(builder, pid)
    from pathlib import Path

    import exports

    data = exports.load_lsp_relative(Path(builder.settings.exports_root) / f"project-{pid}" / "lsp_relative-v1"
                                     / "relative_depth_lsp_v1.json")
    assert data["joint_names"][0] == "root (pelvis)" and len(data["images"]) == len(coco["images"])
    ann_of_image = {a["image_id"]: a["id"] for a in coco["annotations"]}
    for image in data["images"]:
        z = depth[ann_of_image[image["image_id"]]]
        for ann in image["anns"]:
            assert ann["label"] == (1 if z[ann["kp1"]] < z[ann["kp0"]] else 0)
            assert ann["risk"] < 0.1
    assert export["manifest"]["counts"]["pairs"] == 4 * len(coco["annotations"])


def test_build_gold_answers_from_a_file_beside_the_source(builder):
    coco = copy_h36m(builder)
    gold = {}
    # Orientation tasks are keyed by "<image>_<ann_id>" style external ids; take them from a dry build first.
    r = builder.admin.post("/api/v1/builds", json={"recipe": "lsp-orientation", "source": "h36m/h36m_coco.json"})
    tasks = builder.admin.get(f"/api/v1/projects/{r.json()['stages'][0]['project_id']}/tasks").json()["tasks"]
    gold = {tasks[0]["external_id"]: {"angle_deg": 90.0}}
    (sources_root(builder) / "h36m" / "gold.json").write_text(json.dumps(gold))
    r = builder.admin.post("/api/v1/builds", json={"recipe": "lsp-orientation", "source": "h36m/h36m_coco.json",
                                                   "params": {"gold": "gold.json"}})
    assert r.status_code == 201, r.text
    tasks = builder.admin.get(f"/api/v1/projects/{r.json()['stages'][0]['project_id']}/tasks").json()["tasks"]
    assert [t["is_gold"] for t in tasks] == [True] + [False] * (len(coco["annotations"]) - 1)
    (sources_root(builder) / "h36m" / "bad_gold.json").write_text(json.dumps({"nope": {"angle_deg": 1}}))
    r = builder.admin.post("/api/v1/builds", json={"recipe": "lsp-orientation", "source": "h36m/h36m_coco.json",
                                                   "params": {"gold": "bad_gold.json"}})
    assert r.status_code == 422 and "nope" in r.text
    (sources_root(builder) / "h36m" / "worse_gold.json").write_text(json.dumps({tasks[0]["external_id"]:
                                                                                {"angle_deg": 400}}))
    r = builder.admin.post("/api/v1/builds", json={"recipe": "lsp-orientation", "source": "h36m/h36m_coco.json",
                                                   "params": {"gold": "worse_gold.json"}})
    assert r.status_code == 422 and "angle_deg" in r.text
