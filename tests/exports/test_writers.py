"""lsp_relative, cmdp, votes and manifest: schemas, round trips, streaming, byte identity."""
from __future__ import annotations

import csv
import datetime as dt
import hashlib
import json
import random

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from exports import (
    CMDP_DISTANCES_CM,
    LSP_JOINT_NAMES,
    SourceError,
    load_cmdp,
    load_lsp_relative,
    load_votes,
    verify_manifest,
    write_cmdp,
    write_lsp_relative,
    write_manifest,
    write_votes,
    zip_export,
)

FIXTURE_OK = [HealthCheck.function_scoped_fixture]


@st.composite
def lsp_images(draw):
    n = len(LSP_JOINT_NAMES)
    files = draw(st.lists(st.integers(1, 2000), unique=True, max_size=6))
    images = []
    for f in files:
        pairs = draw(st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)).filter(lambda p: p[0] != p[1]),
                              unique=True, min_size=1, max_size=6))
        images.append({
            "image_id": f - 1, "im_file": f"images/im{f:04d}.jpg",  # the 0-based LSP index
            "keypoints": draw(st.lists(st.floats(-1e4, 1e4), min_size=2 * n, max_size=2 * n)),
            "occluded": draw(st.lists(st.sampled_from([0, 1]), min_size=n, max_size=n)),
            "is_train": draw(st.booleans()),
            "anns": sorted(({"kp0": a, "kp1": b, "label": draw(st.sampled_from([0, 1])), "prob": draw(st.floats(0, 1))}
                            for a, b in pairs), key=lambda x: (x["kp0"], x["kp1"])),
        })
    return images


@settings(max_examples=40, suppress_health_check=FIXTURE_OK)
@given(lsp_images())
def test_lsp_relative_round_trip_risk_and_original_id(tmp_path_factory, images):
    out = tmp_path_factory.mktemp("lsp")
    counts = write_lsp_relative(images, out)
    assert counts == {"images": len(images), "pairs": sum(len(i["anns"]) for i in images)}
    data = json.loads((out / "relative_depth_lsp_v1.json").read_text())
    assert data["joint_names"] == list(LSP_JOINT_NAMES)
    back = load_lsp_relative(out / "relative_depth_lsp_v1.json")["images"]
    assert [b["im_file"] for b in back] == sorted(i["im_file"] for i in images)
    for src, img, raw in zip(sorted(images, key=lambda i: i["im_file"]), back, data["images"]):
        assert set(raw) == {"im_file", "keypoints", "occluded", "is_train", "anns"}
        assert img["image_id"] == src["image_id"]
        for a, b in zip(src["anns"], img["anns"]):
            assert {k: b[k] for k in a} == a
            assert b["risk"] == pytest.approx(a["prob"] * (1 - a["label"]) + (1 - a["prob"]) * a["label"], abs=1e-12)
            assert b["original_id"] == f"{src['image_id']}_{a['kp0']},{a['kp1']}"
        assert {k: img[k] for k in src if k != "anns"} == {k: v for k, v in src.items() if k != "anns"}


def _image(**anns):
    return {"image_id": 1, "im_file": "images/im0001.jpg", "keypoints": [[0.0, 0.0]] * 14, "occluded": [0] * 14,
            "is_train": True, "anns": [{"kp0": 0, "kp1": 1, "label": 1, "prob": 0.9, **anns}]}


@pytest.mark.parametrize("anns, message", [({"prob": 1.5}, "prob"), ({"label": 2}, "label"),
                                           ({"kp1": 0}, "two different"),
                                           ({"risk": 0.5}, "risk"), ({"original_id": "1_1,0"}, "original_id")])
def test_lsp_relative_refuses_inconsistent_anns(tmp_path, anns, message):
    with pytest.raises(SourceError, match=message):
        write_lsp_relative([_image(**anns)], tmp_path)
    assert not (tmp_path / "relative_depth_lsp_v1.json").exists()


def _subjects(n=5):
    return [{"subject_id": f"s{s:02d}", "split": "train" if s % 2 else "test", "portraits": [
        {"portrait_id": f"s{s:02d}_{d}", "distance_cm": d, "image": f"s{s:02d}/{d}.jpg",
         "landmarks": [[float(d + i), float(i)] for i in range(55)] if s % 3 == 0 else None}
        for d in (60, 90, 120, 180, 240, 360, 480)]} for s in range(n)]


def test_cmdp_round_trip(tmp_path):
    subjects = _subjects()
    reorder = [{"subject_id": s["subject_id"], "consensus_order": [p["portrait_id"] for p in s["portraits"]],
                "position_agreement": [1.0, 0.5, 0.5, 1.0, 0.75, 1.0, 1.0], "n_workers": 4,
                "accuracy_vs_truth": 0.75, "kendall_tau": None} for s in subjects]
    counts = write_cmdp(reversed(subjects), tmp_path, reorder=reversed(reorder))
    assert counts == {"subjects": 5, "portraits": 35, "reorder": 5}
    back = load_cmdp(tmp_path / "cmdp.json")
    assert back == {"distances_cm": list(CMDP_DISTANCES_CM), "subjects": subjects, "reorder": reorder}
    assert sorted(json.loads((tmp_path / "cmdp.json").read_text())) == ["distances_cm", "reorder", "subjects"]


def _votes(n, seed=0):
    rng = random.Random(seed)
    base = dt.datetime(2024, 5, 1, 12, 0, 0)
    return [
        {"project_id": rng.randint(1, 3), "task_id": rng.randint(1, n), "task_external_id": f"t{i}",
         "worker_id": f"w{rng.randint(1, 50)}",
         "worker_source": "mturk", "answer": {"closer": rng.randint(0, 1)},
         "started_at": base + dt.timedelta(seconds=i),
         "submitted_at": (base + dt.timedelta(seconds=i + rng.randint(1, 99))).isoformat(),
         "active_ms": rng.randint(100, 9000),
         "assignment_id": None if i % 7 == 0 else f"a{i}", "status": "accepted", "task_kind": "pairwise_depth"}
        for i in range(n)
    ]


def test_votes_round_trip_keep_the_release_coding(tmp_path):
    votes = _votes(200)
    assert write_votes(votes, tmp_path) == {"votes": 200}
    back = load_votes(tmp_path / "votes.jsonl")
    expected = sorted(
        ({**{k: v for k, v in vote.items() if k != "task_kind"}, "started_at": vote["started_at"].isoformat(),
          "kp0,kp1": -1 if vote["answer"]["closer"] == 0 else 1} for vote in votes),
        key=lambda v: (v["project_id"], v["task_id"], v["submitted_at"], v["worker_id"], v["assignment_id"] or ""),
    )
    assert back == expected
    with open(tmp_path / "votes.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [json.loads(r["answer"]) for r in rows] == [v["answer"] for v in back]
    assert [int(r["kp0,kp1"]) for r in rows] == [v["kp0,kp1"] for v in back]


def test_votes_stream_through_disk_with_identical_bytes(tmp_path):
    votes = _votes(5000, seed=1)
    write_votes(votes, tmp_path / "memory")
    random.Random(2).shuffle(votes)
    write_votes(iter(votes), tmp_path / "spilled", chunk_size=300)
    for name in ("votes.jsonl", "votes.csv"):
        assert (tmp_path / "memory" / name).read_bytes() == (tmp_path / "spilled" / name).read_bytes()


def test_votes_refuse_unknown_fields_and_bad_depth_answers(tmp_path):
    with pytest.raises(SourceError, match="unknown fields"):
        write_votes([{**_votes(1)[0], "extra": 1}], tmp_path)
    with pytest.raises(SourceError, match="closer"):
        write_votes([{**_votes(1)[0], "answer": {"closer": 3}}], tmp_path)
    assert not list(tmp_path.iterdir())


def test_manifest_hashes_every_file_and_is_reproducible(tmp_path):
    for d in ("a", "b"):
        write_cmdp(_subjects(2), tmp_path / d)
        write_votes(_votes(10), tmp_path / d)
        m = write_manifest(tmp_path / d, format="cmdp", created_at="2024-05-01T00:00:00+00:00", source="cmdp-folder",
                           project_ids=[2, 1], method="kemeny", params={"max_exact": 8}, counts={"subjects": 2})
    assert m["files"] == {n: hashlib.sha256((tmp_path / "b" / n).read_bytes()).hexdigest()
                          for n in ("CMDP-ANNO/dinfo.mat", "cmdp.json", "votes.csv", "votes.jsonl")}
    assert set(m) == {"manifest_version", "format", "format_version", "created_at", "source", "project_ids",
                      "consolidation", "counts",
                      "files"}
    assert m["project_ids"] == [1, 2] and m["consolidation"] == {"method": "kemeny", "params": {"max_exact": 8}}
    assert (tmp_path / "a" / "manifest.json").read_bytes() == (tmp_path / "b" / "manifest.json").read_bytes()
    assert verify_manifest(tmp_path / "a") == []
    (tmp_path / "a" / "votes.csv").write_text("tampered")
    assert verify_manifest(tmp_path / "a") == ["votes.csv"]
    zip_export(tmp_path / "b", tmp_path / "b1.zip")
    zip_export(tmp_path / "b", tmp_path / "b2.zip")
    assert (tmp_path / "b1.zip").read_bytes() == (tmp_path / "b2.zip").read_bytes()
