"""Nothing a worker receives reveals the answer: per build kind, the task page, the lease and every media
URL are scanned for the source's truth (CMDP names its portraits by distance, `s001_d090`; the pose sets
carry 3D depths and torso angles) and for the source's file names."""
from __future__ import annotations

import json
import re
import shutil

import pytest
from builds_support import sources_root
from support import SHARED_DATA

MEDIA_URL = re.compile(r"/media/[^\"'\s<>]*")
OPAQUE_URL = re.compile(r"/media/sets/[0-9a-f]{40}/[0-9a-f]{32}\.(png|jpg|jpeg)")


def _received(svc, project_id: int) -> str:
    """The page's HTML and the first lease as a worker gets them, as one text."""
    page = svc.anon.get(f"/annotate/{project_id}", params={"worker_id": "scanner"})
    assert page.status_code == 200, page.text
    lease = svc.anon.post(f"/api/v1/projects/{project_id}/assignments", json={"worker_id": "scanner"})
    assert lease.status_code == 201, lease.text
    return page.text + "\n" + lease.text


def _assert_opaque_media(text: str) -> None:
    urls = MEDIA_URL.findall(text)
    assert urls, "the worker got no image"
    for url in urls:
        assert OPAQUE_URL.fullmatch(url), url


def _build(svc, recipe: str, source: str) -> int:
    r = svc.admin.post("/api/v1/builds", json={"recipe": recipe, "source": source})
    assert r.status_code == 201, r.text
    return r.json()["stages"][0]["project_id"]


def test_cmdp_reorder_shows_neither_distances_nor_source_ids(builder):
    from simulator.portraits import write_portrait_series

    write_portrait_series(sources_root(builder) / "cmdp", 1, seed=3)
    pid = _build(builder, "cmdp-reorder", "cmdp")
    text = _received(builder, pid)
    _assert_opaque_media(text)
    rows = (sources_root(builder) / "cmdp" / "distances.csv").read_text().splitlines()[1:]
    for row in rows:
        _subject, portrait_id, distance, image = row.split(",")
        assert portrait_id not in text and image not in text
        assert not re.search(rf"(?<![0-9.]){re.escape(distance)}(?![0-9])", text), distance
    assert not re.search(r"_d[0-9]{3}", text)
    lease = json.loads(text.rsplit("\n", 1)[-1])
    shown = [p["portrait_id"] for p in lease["task"]["payload"]["portraits"]]
    assert all(re.fullmatch(r"[0-9a-f]{12}", p) for p in shown)
    # The simulator still knows the truth: it recognises each image by its bytes.
    from simulator.truth import TruthIndex

    truth = TruthIndex.from_sources(sources_root(builder) / "cmdp")(lease["task"])
    assert sorted(truth["distances_cm"]) == sorted(shown)
    assert sorted(truth["distances_cm"].values()) == sorted(float(r.split(",")[2]) for r in rows)


@pytest.mark.parametrize("recipe", ["lsp-relative", "lsp-orientation"])
def test_pose_builds_show_neither_depths_nor_angles_nor_file_names(builder, recipe):
    from simulator.people import write_pose_set

    path = write_pose_set(sources_root(builder) / "poses", 2, seed=4)
    pid = _build(builder, recipe, "poses/keypoints.json")
    text = _received(builder, pid)
    _assert_opaque_media(text)
    for record in json.loads(path.read_text())["images"]:
        assert record["im_file"] not in text and record["im_file"].split("/")[-1] not in text
        assert f"{record['torso_angle_deg']}" not in text
        for _x, _y, z in record["truth_3d"]:
            assert not re.search(rf"(?<![0-9.]){re.escape(str(z))}(?![0-9])", text), z
    lease = text.rsplit("\n", 1)[-1]
    for field in ("truth_3d", "torso_angle_deg", "camera", "posture", "angle"):
        assert f'"{field}"' not in lease
    from simulator.truth import TruthIndex  # the simulator recognises the image by its bytes

    assert TruthIndex.from_sources(sources_root(builder) / "poses")(json.loads(lease)["task"]) is not None


def test_coco_a_interactions_show_no_file_names(builder):
    src = sources_root(builder) / "coco"
    src.mkdir()
    for f in (SHARED_DATA / "coco_sample").iterdir():
        shutil.copy(f, src / f.name)
    pid = _build(builder, "coco-a", "coco/test_coco.json")
    text = _received(builder, pid)
    _assert_opaque_media(text)
    for image in json.loads((src / "test_coco.json").read_text())["images"]:
        assert image["file_name"] not in text


def _numbers(value) -> list[list[float]]:
    """Every list of numbers in a JSON value (flattened where lists nest), to find coordinate pairs in."""
    found: list[list[float]] = []
    if isinstance(value, dict):
        for v in value.values():
            found += _numbers(v)
    elif isinstance(value, list):
        flat = [v for v in value if isinstance(v, (int, float)) and not isinstance(v, bool)]
        if flat:
            found.append([float(v) for v in flat])
        for v in value:
            if isinstance(v, (dict, list)):
                found += _numbers(v)
        pairs = [v for v in value if isinstance(v, list) and len(v) >= 2]
        if pairs:
            found.append([float(c) for v in pairs for c in v[:2] if isinstance(c, (int, float))])
    return found


def _page_data(html: str) -> dict:
    return json.loads(html.split('id="crowdset-data">', 1)[1].split("</script>", 1)[0])


def _scenes(builder, n: int = 2, seed: int = 7) -> tuple[dict, dict]:
    from simulator.scenes import write_scenes

    path = write_scenes(sources_root(builder) / "scenes", n, seed=seed)
    return json.loads(path.read_text()), json.loads((path.parent.parent / "truth.json").read_text())


def test_keypoints_tasks_send_no_truth_coordinates(builder):
    """Truth, for a keypoints task, is what the worker is asked to produce: the source annotation's part
    coordinates and visibility flags, and `num_keypoints` (which parts are labelled). None of it may reach
    the worker, for the leased person or any other. The payload does keep the annotation's box and polygon
    (the task's input: which person to click) and, for the export, COCO's image fields and `ann_id`: they name
    the image the task shows, which a worker could find in a public dataset anyway, so a human-accuracy
    baseline needs images whose keypoints are not public (docs/annotator-pages.md)."""
    from annotation_tasks.keypoints import generate_tasks, persons_from_coco

    coco, _ = _scenes(builder)
    persons = persons_from_coco(coco)
    payloads = generate_tasks(persons, image_url="/media/scenes/{file_name}")
    assert payloads and all("keypoints" not in p for p in payloads)
    r = builder.admin.post("/api/v1/projects", json={"name": "kp", "kind": "keypoints", "redundancy": 1})
    pid = r.json()["id"]
    r = builder.admin.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": [
        {"external_id": f"kp-{p['ann_id']}", "payload": p} for p in payloads]})
    assert r.status_code == 201, r.text
    truth = {a["id"]: a["keypoints"] for a in coco["annotations"] if a.get("keypoints")}
    truth_pairs = {(float(kp[i]), float(kp[i + 1])) for kp in truth.values() for i in range(0, len(kp), 3)
                   if kp[i + 2] > 0}
    page = builder.anon.get(f"/annotate/{pid}", params={"worker_id": "scanner"})
    assert page.status_code == 200
    seen = 0
    while True:  # every task this worker can get
        lease = builder.anon.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": "scanner"})
        if lease.status_code == 204:
            break
        assert lease.status_code == 201, lease.text
        body = lease.json()
        payload = body["task"]["payload"]
        assert set(payload) <= {"image", "bbox", "segmentation", "ann_id", "keypoint_names", "skeleton"}, payload
        assert "num_keypoints" not in lease.text and '"keypoints"' not in json.dumps(payload)
        for numbers in _numbers(body) + _numbers(_page_data(page.text)):
            pairs = set(zip(numbers[0::2], numbers[1::2])) | set(zip(numbers[1::2], numbers[2::2]))
            assert not pairs & truth_pairs, sorted(pairs & truth_pairs)[:3]
        r = builder.anon.post(f"/api/v1/assignments/{body['assignment_id']}/answer", json={
            "submit_token": body["submit_token"], "answer": {"keypoints": [[0, 0, 0]] * 17}})
        assert r.status_code == 200, r.text
        seen += 1
    assert seen == len(payloads)


def test_coco_a_actions_send_only_the_pair_asked_about(builder):
    """Stage 2 of COCO-a is made of stage 1's consolidated interactions. What a worker needs is the subject and
    the one object of the task; what must not reach them is the rest of stage 1 (other workers' votes, the
    candidates that were not kept, the vote counts, the occlusion flags) and the truth of stage 2 (the
    source's actions and adverbs)."""
    from builds_support import answer_all

    _, truth = _scenes(builder)
    r = builder.admin.post("/api/v1/builds", json={"recipe": "coco-a", "source": "scenes/annotations/instances.json",
                                                   "images": "scenes/images"})
    assert r.status_code == 201, r.text
    build = r.json()
    stage1 = build["stages"][0]["project_id"]
    kept = {int(r["subject_id"]): set(r["object_ids"]) for r in truth["interactions"]}
    decoys: dict[int, int] = {}  # subject -> a candidate two of five workers click, which stage 1 drops

    def interactions(w: int, task: dict) -> dict:
        subject = task["payload"]["subject"]["ann_id"]
        if not kept[subject] and truth_occluded(subject):
            return {"occluded": True, "interactions": []}
        others = sorted(c["ann_id"] for c in task["payload"]["candidates"] if c["ann_id"] not in kept[subject])
        clicked = sorted(kept[subject])
        if others and w < 2:
            decoys[subject] = others[0]
            clicked = sorted(clicked + [others[0]])
        return {"occluded": False, "interactions": clicked}

    def truth_occluded(subject: int) -> bool:
        return next(r["occluded"] for r in truth["interactions"] if int(r["subject_id"]) == subject)

    answer_all(builder, stage1, interactions, workers=5)
    build = builder.admin.get(f"/api/v1/builds/{build['id']}").json()
    assert build["stage_index"] == 1, build
    stage2 = build["stages"][1]["project_id"]
    assert decoys, "the scenes gave no subject a candidate to drop: the test would check nothing"

    page = builder.anon.get(f"/annotate/{stage2}", params={"worker_id": "scanner"})
    assert page.status_code == 200
    leases = []
    while True:
        lease = builder.anon.post(f"/api/v1/projects/{stage2}/assignments", json={"worker_id": "scanner"})
        if lease.status_code == 204:
            break
        assert lease.status_code == 201, lease.text
        body = lease.json()
        leases.append(lease.text)
        payload = body["task"]["payload"]
        assert set(payload) == {"image", "subject", "object"}, payload
        subject, obj = payload["subject"], payload["object"]
        assert set(subject) <= {"ann_id", "bbox", "segmentation"}
        assert obj is None or (set(obj) <= {"ann_id", "bbox", "segmentation", "category"}
                               and obj["ann_id"] in kept[subject["ann_id"]])
        named = {int(m) for m in re.findall(r'"ann_id":\s*(-?[0-9]+)', lease.text)}
        assert named == {subject["ann_id"]} | ({obj["ann_id"]} if obj else set()), named
        for field in ("candidates", "votes", "n_votes", "object_ids", "occluded", "visual_actions", "adverbs",
                      "visual_adverbs", "interactions", "external_id"):
            assert f'"{field}"' not in lease.text, field
        answer = ({"visual_actions": [109], "adverbs": [4]} if obj is None
                  else {"visual_actions": [29], "adverbs": [15, 10]})
        r = builder.anon.post(f"/api/v1/assignments/{body['assignment_id']}/answer",
                              json={"submit_token": body["submit_token"], "answer": answer})
        assert r.status_code == 200, r.text
    tasks = builder.admin.get(f"/api/v1/projects/{stage2}/tasks", params={"limit": 1000}).json()["tasks"]
    assert len(leases) == len(tasks) > 0
    text = page.text + "\n".join(leases)
    _assert_opaque_media(text)
    source = json.loads((sources_root(builder) / "scenes" / "annotations" / "instances.json").read_text())
    for image in source["images"]:
        assert image["file_name"] not in text
    from simulator.truth import TruthIndex  # the simulator still knows the truth, from the subject and object ids

    assert TruthIndex.from_sources(sources_root(builder) / "scenes")(json.loads(leases[0])["task"]) is not None


def test_the_lease_never_carries_the_admins_external_id(builder):
    """An admin's task ids may carry the answer (a file name, "img3_closer_left"): workers never get them; the
    admin API and the exports keep them."""
    from support import depth_payload

    r = builder.admin.post("/api/v1/projects", json={"name": "ids", "kind": "pairwise_depth", "redundancy": 1})
    pid = r.json()["id"]
    builder.admin.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": [
        {"external_id": f"answer-is-closer-{i % 2}", "payload": depth_payload(i)} for i in range(2)]})
    lease = builder.anon.post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": "w"})
    assert lease.status_code == 201 and "external_id" not in lease.text and "answer-is" not in lease.text
    body = lease.json()
    answered = builder.anon.post(f"/api/v1/assignments/{body['assignment_id']}/answer", json={
        "submit_token": body["submit_token"], "answer": {"closer": 1}, "lease_next": True})
    assert answered.status_code == 200 and answered.json()["next"] is not None
    assert "external_id" not in answered.text and "answer-is" not in answered.text  # the next lease either
    listed = builder.admin.get(f"/api/v1/projects/{pid}/tasks").json()["tasks"]
    assert sorted(t["external_id"] for t in listed) == ["answer-is-closer-0", "answer-is-closer-1"]
    votes = [json.loads(line) for line in builder.admin.get(f"/api/v1/projects/{pid}/answers").text.splitlines()]
    assert [v["task_external_id"] for v in votes] == [next(t["external_id"] for t in listed
                                                          if t["id"] == body["task"]["id"])]
