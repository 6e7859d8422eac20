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
