import csv
import json
from itertools import combinations

import numpy as np
import pytest

from simulator.geometry import ALL_JOINTS, LSP14, RELEASE_NAMES, build_body, look_at_camera, torso_angle_deg
from simulator.people import generate_pose_set, pair_truth, write_pose_set
from simulator.portraits import (
    CMDP_DISTANCES_CM,
    EYE_OUTER_CORNERS,
    JAW_EAR_LEVEL,
    NOSE_ALAE,
    generate_series,
    write_portrait_series,
)
from simulator.scenes import generate_scene, load_vvn, write_scenes
from simulator.truth import TruthIndex


def test_pose_sets_are_a_function_of_the_seed():
    a, b = generate_pose_set(3, seed=7), generate_pose_set(3, seed=7)
    assert [s.record for s in a] == [s.record for s in b]
    assert all(np.array_equal(np.asarray(x.image), np.asarray(y.image)) for x, y in zip(a, b))
    assert generate_pose_set(1, seed=8)[0].record != a[0].record
    # item i does not depend on how many items were asked for
    assert generate_pose_set(1, seed=7)[0].record == a[0].record


def test_keypoints_are_the_projection_of_the_3d_truth_and_lie_inside_the_image():
    for s in generate_pose_set(12, seed=3, skeleton="coco"):
        r, cam = s.record, s.record["camera"]
        kp = np.array(r["keypoints"], dtype=float)
        p = np.array(r["truth_3d"])
        assert np.allclose(kp[:, 0], cam["focal_px"] * p[:, 0] / p[:, 2] + cam["cx"], atol=1e-2)
        assert np.allclose(kp[:, 1], cam["focal_px"] * p[:, 1] / p[:, 2] + cam["cy"], atol=1e-2)
        assert (kp[:, 0] >= 0).all() and (kp[:, 0] < r["width"]).all()
        assert (kp[:, 1] >= 0).all() and (kp[:, 1] < r["height"]).all()
        assert set(kp[:, 2]) <= {1, 2}
        x, y, w, h = r["bbox"]
        inside = (kp[:, 0] >= x - 1) & (kp[:, 0] <= x + w + 1) & (kp[:, 1] >= y - 1) & (kp[:, 1] <= y + h + 1)
        assert inside.all()


def test_bones_have_plausible_proportions():
    rng = np.random.default_rng(0)
    for _ in range(20):
        body = build_body(rng)
        thigh = np.linalg.norm(body.joint("left_hip") - body.joint("left_knee"))
        shank = np.linalg.norm(body.joint("left_knee") - body.joint("left_ankle"))
        forearm = np.linalg.norm(body.joint("left_elbow") - body.joint("left_wrist"))
        assert 0.85 < thigh / shank < 1.15
        assert 0.12 < forearm / body.height_cm < 0.17
        assert body.joints[:, 2].min() > -1  # nobody below the ground


def test_depth_truth_follows_the_3d_pose_for_every_pair():
    record = generate_pose_set(1, seed=11)[0].record
    z = np.array(record["truth_3d"])[:, 2]
    for kp0, kp1 in combinations(range(len(LSP14)), 2):
        t = pair_truth(record, kp0, kp1)
        assert t["closer"] == int(z[kp1] < z[kp0])
        assert t["depth_cm"] == pytest.approx([z[kp0], z[kp1]])


@pytest.mark.parametrize("yaw, expected", [(180, 0), (90, 90), (0, 180), (270, 270)])
def test_torso_angle_convention(yaw, expected):
    # Camera looking north: yaw 180 faces it, yaw 90 (east) faces the image's right.
    body = build_body(np.random.default_rng(1), posture="stand", yaw_deg=yaw, position=np.array([0.0, 500.0, 0]))
    cam = look_at_camera(body.joints.mean(axis=0), 500, pan_deg=0, tilt_deg=10, focal_px=300, width=200, height=300)
    angle = torso_angle_deg(body.joints, cam.center, ALL_JOINTS)
    assert min(abs(angle - expected), 360 - abs(angle - expected)) < 25
    uv, z = cam.project(body.joints)
    idx = {n: i for i, n in enumerate(ALL_JOINTS)}
    if expected == 0:  # facing us: the person's left shoulder is on the image's right, not mirrored
        assert uv[idx["left_shoulder"], 0] > uv[idx["right_shoulder"], 0]
        assert z[idx["nose"]] < z[idx["neck"]]
    if expected == 90:  # the nose points to the image's right
        assert uv[idx["nose"], 0] > uv[idx["head_center"], 0]


def test_written_pose_set_has_the_documented_layout(tmp_path):
    path = write_pose_set(tmp_path, 2, seed=1)
    doc = json.loads(path.read_text())
    # LSP's order and names (its head top is "head"), ids the 0-based index, LSP's kind of split
    assert doc["joint_names"] == [RELEASE_NAMES.get(n, n) for n in LSP14]
    assert doc["joint_names"][-1] == "head" and "nose" not in doc["joint_names"]
    assert [(r["id"], r["im_file"], r["is_train"]) for r in doc["images"]] == [
        (0, "images/im0001.jpg", True), (1, "images/im0002.jpg", False)]
    for r in doc["images"]:
        assert (tmp_path / r["im_file"]).exists()
        assert len(r["keypoints"]) == len(r["truth_3d"]) == 14 and 0 <= r["torso_angle_deg"] < 360
    index = TruthIndex.from_sources(tmp_path)
    r = doc["images"][0]
    payload = {"image": {"url": f"/media/x/{r['im_file']}", "width": 1, "height": 1},
               "keypoints": [k[:2] for k in r["keypoints"]], "keypoint_names": doc["joint_names"], "pair": [0, 12]}
    assert index({"kind": "pairwise_depth", "payload": payload}) == pair_truth(r, 0, 12)
    assert index({"kind": "orientation", "payload": payload})["angle_deg"] == r["torso_angle_deg"]


def _portrait_ratios(seed, subject):
    _, portraits = generate_series(subject, seed)
    nose = [np.linalg.norm(p.landmarks[NOSE_ALAE[0]] - p.landmarks[NOSE_ALAE[1]]) for p in portraits]
    jaw = [np.linalg.norm(p.landmarks[JAW_EAR_LEVEL[0]] - p.landmarks[JAW_EAR_LEVEL[1]]) for p in portraits]
    eyes = [np.linalg.norm(p.landmarks[EYE_OUTER_CORNERS[0]] - p.landmarks[EYE_OUTER_CORNERS[1]]) for p in portraits]
    head = [p.landmarks[0, 0] - p.landmarks[14, 0] for p in portraits]
    return np.array(nose) / np.array(jaw), np.array(head) / np.array(eyes), portraits


@pytest.mark.parametrize("subject", range(4))
def test_perspective_distortion_changes_monotonically_with_distance(subject):
    nose_to_face, head_to_eyes, portraits = _portrait_ratios(5, subject)
    assert [p.distance_cm for p in portraits] == list(CMDP_DISTANCES_CM)
    assert (np.diff(nose_to_face) < 0).all(), nose_to_face  # near: bigger nose for the face width
    assert (np.diff(head_to_eyes) > 0).all(), head_to_eyes  # near: the head outline tightens
    faces = [np.ptp(p.landmarks[15:], axis=0) for p in portraits]
    assert np.ptp([f[1] for f in faces]) / np.mean([f[1] for f in faces]) < 0.15  # the zoom frames alike
    for p in portraits:
        assert ((p.landmarks >= 0).all() and (p.landmarks[:, 0] < p.image.width).all()
                and (p.landmarks[:, 1] < p.image.height).all())


def test_portrait_series_layout_and_determinism(tmp_path):
    write_portrait_series(tmp_path / "a", 2, seed=4)
    write_portrait_series(tmp_path / "b", 2, seed=4)
    for subject in ("s001", "s002"):
        assert (tmp_path / "a" / subject / "landmarks.json").read_text() == \
            (tmp_path / "b" / subject / "landmarks.json").read_text()
    rows = list(csv.DictReader((tmp_path / "a" / "distances.csv").open()))
    assert list(rows[0]) == ["subject_id", "portrait_id", "distance_cm", "image"]
    assert len(rows) == 14 and all((tmp_path / "a" / r["subject_id"] / r["image"]).exists() for r in rows)
    for r in rows:
        landmarks = json.loads((tmp_path / "a" / r["subject_id"] / "landmarks.json").read_text())
        assert len(landmarks[r["portrait_id"]]) == 55
    # The series is what the CMDP importer reads.
    from exports import load_cmdp_series

    series = load_cmdp_series(tmp_path / "a")
    assert [len(s["portraits"]) for s in series] == [7, 7]
    assert all(p["landmarks"] is not None for s in series for p in s["portraits"])
    payload = {"subject_id": "s002", "portraits": [{"portrait_id": r["portrait_id"], "url": r["image"]}
                                                   for r in rows if r["subject_id"] == "s002"]}
    truth = TruthIndex.from_sources(tmp_path / "a")({"kind": "portrait_reorder", "payload": payload})
    assert sorted(truth["distances_cm"].values()) == list(CMDP_DISTANCES_CM)


def test_scenes_are_deterministic_and_consistent(vvn_path):
    vvn = load_vvn(vvn_path)
    a, b = generate_scene(2, 9, vvn), generate_scene(2, 9, vvn)
    assert a.annotations == b.annotations and a.actions == b.actions
    ids_known = set(vvn["actions"].values()), set(vvn["adverbs"].values())
    n_interactions = n_occluded = 0
    for i in range(12):
        scene = generate_scene(i, 9, vvn)
        anns = {x["id"]: x for x in scene.annotations}
        for inter in scene.interactions:
            assert anns[inter["subject_id"]]["category_id"] == 1
            assert set(inter["object_ids"]) <= set(anns) - {inter["subject_id"]}
            assert not (inter["occluded"] and inter["object_ids"])
            n_interactions += len(inter["object_ids"])
            n_occluded += inter["occluded"]
        for act in scene.actions:
            assert set(act["visual_actions"]) <= ids_known[0] and set(act["visual_adverbs"]) <= ids_known[1]
            if act["object_id"] == -1:
                assert len(act["visual_adverbs"]) == 1
            else:
                assert act["object_id"] in anns and len(act["visual_adverbs"]) == 2
        for ann in scene.annotations:
            x, y, w, h = ann["bbox"]
            assert 0 <= x and 0 <= y and x + w <= 640 and y + h <= 480 and ann["segmentation"]
            poly = np.array(ann["segmentation"][0]).reshape(-1, 2)
            assert (poly[:, 0] >= x - 1).all() and (poly[:, 0] <= x + w + 1).all()
    assert n_interactions > 5


@pytest.mark.slow  # generates many scenes: ~2 s of CPU
def test_person_pairs_that_talk_face_each_other(vvn_path):
    vvn = load_vvn(vvn_path)
    found = 0
    for i in range(20):
        scene = generate_scene(i, 1, vvn)
        for act in scene.actions:
            if vvn["actions"]["talk"] in act["visual_actions"]:
                found += 1
                assert vvn["adverbs"]["in_front"] in act["visual_adverbs"]
    assert found > 0


def test_written_scenes_are_coco_and_truth_resolves_tasks(tmp_path, vvn_path):
    path = write_scenes(tmp_path, 3, seed=2, vvn_path=vvn_path)
    coco = json.loads(path.read_text())
    assert {"images", "annotations", "categories"} <= set(coco)
    names = {c["id"]: c["name"] for c in coco["categories"]}
    assert names[1] == "person" and names[37] == "sports ball" and names[47] == "cup"
    truth = json.loads((tmp_path / "truth.json").read_text())
    index = TruthIndex.from_sources(tmp_path)
    inter = truth["interactions"][0]
    task = {"kind": "coco_a_interactions", "payload": {"subject": {"ann_id": inter["subject_id"]}, "candidates": []}}
    assert index(task) == {"occluded": inter["occluded"], "interactions": inter["object_ids"]}
    act = truth["actions"][0]
    obj = None if act["object_id"] == -1 else {"ann_id": act["object_id"]}
    got = index({"kind": "coco_a_actions", "payload": {"subject": {"ann_id": act["subject_id"]}, "object": obj}})
    assert got == {"visual_actions": act["visual_actions"], "adverbs": act["visual_adverbs"]}
