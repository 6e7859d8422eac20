"""Every export loads anywhere: HF `datasets.load_dataset(<export dir>, name=<table>)` for each table its
card names, pandas for the votes, pycocotools for the COCO-style file, mlcroissant for `croissant.json`,
and `CITATION.cff` names the original dataset's paper."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pandas as pd
import pytest
import yaml
from builds_support import answer_all, export_and_wait, sources_root
from support import SHARED_DATA

from exports.card import ORIGINAL_DATASETS, tables_of


def _front_matter(readme: Path) -> dict:
    text = readme.read_text(encoding="utf-8")
    assert text.startswith("---\n")
    return yaml.safe_load(text.split("---\n", 2)[1])


def _rows(out: Path, table) -> int:
    """How many rows the table has, read the plain way (the file's JSON, JSON lines or parquet)."""
    path = out / table.file
    if path.suffix == ".parquet":
        return len(pd.read_parquet(path))
    if path.suffix == ".jsonl":
        return len(path.read_text(encoding="utf-8").splitlines())
    return len(json.loads(path.read_text(encoding="utf-8"))[table.field])


def _export_dir(svc, pid: int, fmt: str) -> Path:
    export_and_wait(svc, pid, fmt)
    return Path(svc.settings.exports_root) / f"project-{pid}" / f"{fmt}-v1"


def _lsp_relative(svc) -> Path:
    from simulator.people import write_pose_set

    write_pose_set(sources_root(svc) / "poses", 3, seed=3)
    r = svc.admin.post("/api/v1/builds", json={"recipe": "lsp-relative", "source": "poses/keypoints.json",
                                               "params": {"pairs_per_pose": 2, "seed": 1, "votes": 2}})
    pid = r.json()["stages"][0]["project_id"]
    answer_all(svc, pid, lambda w, task: {"closer": w % 2}, workers=2)
    return _export_dir(svc, pid, "lsp_relative")


def _co_lsp(svc) -> Path:
    from simulator.people import write_pose_set

    write_pose_set(sources_root(svc) / "poses", 3, seed=5)
    r = svc.admin.post("/api/v1/builds", json={"recipe": "lsp-orientation", "source": "poses/keypoints.json",
                                               "params": {"votes": 2}})
    pid = r.json()["stages"][0]["project_id"]
    answer_all(svc, pid, lambda w, task: {"angle_deg": 10.0 * w}, workers=2)
    return _export_dir(svc, pid, "co_lsp")


def _cmdp(svc) -> Path:
    from simulator.portraits import write_portrait_series

    write_portrait_series(sources_root(svc) / "cmdp", 2, seed=2)
    r = svc.admin.post("/api/v1/builds", json={"recipe": "cmdp-reorder", "source": "cmdp", "params": {"votes": 2}})
    pid = r.json()["stages"][0]["project_id"]
    answer_all(svc, pid, lambda w, task: {"order": [p["portrait_id"] for p in task["payload"]["portraits"]]},
               workers=2)
    return _export_dir(svc, pid, "cmdp")


def _coco_keypoints(svc) -> Path:
    from annotation_tasks.keypoints import generate_tasks

    coco = json.loads((SHARED_DATA / "coco_sample" / "test_coco.json").read_text())
    image = coco["images"][0]
    persons = [{"image": image, "bbox": [10.0, 10.0, 60.0, 80.0], "ann_id": 1 + i} for i in range(2)]
    pid = svc.admin.post("/api/v1/projects", json={"name": "persons", "kind": "keypoints", "redundancy": 1,
                                                   "config": {"licenses": coco["licenses"]}}).json()["id"]
    svc.admin.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": [{"payload": p} for p in generate_tasks(
        persons, image_url="/media/coco/{file_name}")]})
    answer_all(svc, pid, lambda w, task: {"keypoints": [[20.0 + j, 20.0 + 2 * j, 2] for j in range(17)]}, workers=1)
    return _export_dir(svc, pid, "coco_keypoints")


def _cocoa(svc) -> Path:
    src = sources_root(svc) / "coco"
    src.mkdir()
    for f in (SHARED_DATA / "coco_sample").iterdir():
        shutil.copy(f, src / f.name)
    build = svc.admin.post("/api/v1/builds", json={"recipe": "coco-a", "source": "coco/test_coco.json",
                                                   "params": {"votes": 1, "k": 1}}).json()
    stage1 = build["stages"][0]["project_id"]
    answer_all(svc, stage1, lambda w, task: {"occluded": False, "interactions": []}, workers=1)
    build = svc.admin.get(f"/api/v1/builds/{build['id']}").json()
    stage2 = build["stages"][1]["project_id"]
    answer_all(svc, stage2, lambda w, task: {"visual_actions": [109], "adverbs": [4]}, workers=3)
    return _export_dir(svc, stage2, "cocoa")


MAKERS = {"lsp_relative": _lsp_relative, "co_lsp": _co_lsp, "cmdp": _cmdp, "coco_keypoints": _coco_keypoints,
          "cocoa": _cocoa}


@pytest.mark.slow
@pytest.mark.parametrize("fmt", list(MAKERS))
def test_every_table_of_an_export_loads_with_hf_datasets_pandas_and_croissant(builder, tmp_path, fmt):
    import datasets
    import mlcroissant

    out = MAKERS[fmt](builder)
    meta = _front_matter(out / "README.md")
    names = [c["config_name"] for c in meta["configs"]]
    assert names == [t.name for t in tables_of(fmt)]
    for table in tables_of(fmt):
        loaded = datasets.load_dataset(str(out), name=table.name, cache_dir=str(tmp_path / "hf"))
        assert len(loaded["train"]) == _rows(out, table) > 0, table
    votes = pd.read_csv(out / "votes.csv")
    assert list(votes.columns)[:3] == ["project_id", "task_id", "task_external_id"]
    assert len(votes) == len(pd.read_parquet(out / "votes.parquet"))
    crate = mlcroissant.Dataset(jsonld=out / "croissant.json")
    assert len(list(crate.records("votes"))) == len(votes)
    listed = {d["name"]: d["sha256"] for d in json.loads((out / "croissant.json").read_text())["distribution"]}
    manifest = json.loads((out / "manifest.json").read_text())
    assert listed == {k: v for k, v in manifest["files"].items() if k in listed}
    assert {"README.md", "CITATION.cff", "croissant.json"} <= set(manifest["files"])
    citation = yaml.safe_load((out / "CITATION.cff").read_text())
    assert citation["cff-version"] == "1.2.0"
    assert citation["preferred-citation"]["title"] == ORIGINAL_DATASETS[fmt]["title"]
    if fmt == "coco_keypoints":
        from pycocotools.coco import COCO

        coco = COCO(str(out / "person_keypoints.json"))
        assert len(coco.getAnnIds()) == 2 and coco.dataset["licenses"]
