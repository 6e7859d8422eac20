"""Ground truth of tasks, as the simulated workers (and the report) look it up.

A build registers its truth in one of two ways:
- by external id: `TruthIndex({external_id: truth})` or `index.register(external_id, truth)`; a lease
  carries no external id (an admin's id may carry the answer, so workers never get it), so the crowd
  matches them to task ids through the admin task listing (`link_tasks`, which needs an admin token);
- by what the payload shows, which needs nothing from the build: `TruthIndex.from_sources(dir, ...)`
  reads the generated source folders and recognises a task from its image file name, keypoint
  names, annotation ids or portrait ids. Any `callable(task) -> truth | None` works as well.

Truth objects, per kind (the workers' error models read these fields):
- `pairwise_depth`: `{"closer": 0|1, "depth_cm": [z0, z1], "level_depth_cm": [l0, l1]}` (camera
  depth of the two parts, and their depth along the level viewing direction, which a viewer who
  ignores the camera tilt perceives);
- `orientation`: `{"angle_deg": a}`;
- `coco_a_interactions`: `{"occluded": bool, "interactions": [ann_id, ...]}`;
- `coco_a_actions`: `{"visual_actions": [vvn_id, ...], "adverbs": [vvn_id, ...]}`;
- `portrait_reorder`: `{"distances_cm": {portrait_id: cm}}` (the true order is by distance).
"""
from __future__ import annotations

import csv
import json
from pathlib import Path, PurePosixPath
from typing import Any, Callable, Iterable, Mapping

from simulator.people import POSE_SET_FILE, pair_truth
from simulator.portraits import load_portrait_truth

TruthOf = Callable[[Mapping[str, Any]], Any]


def _basename(url: str) -> str:
    return PurePosixPath(url.split("?")[0]).name


def _by_stored_name(folder: Path, records: Mapping[str, Any]) -> dict[str, Any]:
    """The records by the name a build stores their image under (annotation_tasks.media): builds show
    images under opaque names, so a task is recognised by its image's bytes."""
    from annotation_tasks.media import stored_name_of

    out = {}
    for rel, record in records.items():
        path = folder / rel
        if path.is_file():
            out[stored_name_of(path)] = record
    return out


class TruthIndex:
    """`truth_of(task)`: the truth linked to the task's id first, then each payload resolver in turn; None
    when unknown."""

    def __init__(self, by_external_id: Mapping[str, Any] | None = None):
        self.by_external_id: dict[str, Any] = dict(by_external_id or {})
        self.by_task_id: dict[Any, Any] = {}
        self.resolvers: list[TruthOf] = []

    def register(self, external_id: str, truth: Any) -> None:
        self.by_external_id[str(external_id)] = truth

    def link_tasks(self, tasks: Iterable[tuple[Any, str | None]]) -> None:
        """(task id, external id) pairs as the admin task listing gives them: each task whose external id has
        a truth gets it under its id."""
        for task_id, external_id in tasks:
            if external_id is not None and str(external_id) in self.by_external_id:
                self.by_task_id[task_id] = self.by_external_id[str(external_id)]

    def add_resolver(self, resolver: TruthOf) -> None:
        self.resolvers.append(resolver)

    def __call__(self, task: Mapping[str, Any]) -> Any:
        if task.get("id") in self.by_task_id:
            return self.by_task_id[task["id"]]
        for resolver in self.resolvers:
            truth = resolver(task)
            if truth is not None:
                return truth
        return None

    truth_of = __call__

    # -- sources written by the generators -------------------------------------------------------
    def add_pose_set(self, path: str | Path) -> "TruthIndex":
        path = Path(path)
        doc = json.loads((path / POSE_SET_FILE if path.is_dir() else path).read_text())
        names = doc["joint_names"]
        by_file = {_basename(r["im_file"]): r for r in doc["images"]}
        folder = path if path.is_dir() else path.parent
        by_file.update(_by_stored_name(folder, {r["im_file"]: r for r in doc["images"]}))

        def resolve(task):
            payload = task.get("payload") or {}
            record = by_file.get(_basename((payload.get("image") or {}).get("url", "")))
            if record is None:
                return None
            if task.get("kind") == "orientation":
                return {"angle_deg": record["torso_angle_deg"]}
            if task.get("kind") == "pairwise_depth":
                shown = payload.get("keypoint_names") or names
                kp0, kp1 = (names.index(shown[k]) for k in payload["pair"])
                return pair_truth(record, kp0, kp1)
            return None

        self.add_resolver(resolve)
        return self

    def add_scenes(self, root: str | Path) -> "TruthIndex":
        doc = json.loads((Path(root) / "truth.json").read_text())
        interactions = {int(r["subject_id"]): r for r in doc["interactions"]}
        actions = {(int(r["subject_id"]), int(r["object_id"])): r for r in doc["actions"]}

        def resolve(task):
            payload = task.get("payload") or {}
            subject = int((payload.get("subject") or {}).get("ann_id", -10**9))
            if task.get("kind") == "coco_a_interactions" and subject in interactions:
                r = interactions[subject]
                return {"occluded": r["occluded"], "interactions": list(r["object_ids"])}
            if task.get("kind") == "coco_a_actions":
                obj = payload.get("object")
                r = actions.get((subject, -1 if obj is None else int(obj["ann_id"])))
                if r is not None:
                    return {"visual_actions": list(r["visual_actions"]), "adverbs": list(r["visual_adverbs"])}
            return None

        self.add_resolver(resolve)
        return self

    def add_portraits(self, root: str | Path) -> "TruthIndex":
        truth = load_portrait_truth(root)
        by_image: dict[str, tuple[str, float]] = {}
        with (Path(root) / "distances.csv").open(newline="") as fh:
            for row in csv.DictReader(fh):
                by_image[_basename(row["image"])] = (row["portrait_id"], float(row["distance_cm"]))
                by_image.update(_by_stored_name(Path(root) / row["subject_id"],
                                                {row["image"]: by_image[_basename(row["image"])]}))

        def resolve(task):
            if task.get("kind") != "portrait_reorder":
                return None
            payload = task.get("payload") or {}
            known = truth.get(str(payload.get("subject_id")), {})
            distances = {}
            for p in payload.get("portraits", []):
                pid = str(p["portrait_id"])
                if pid in known:
                    distances[pid] = known[pid]
                elif _basename(p.get("url", "")) in by_image:
                    distances[pid] = by_image[_basename(p["url"])][1]
                else:
                    return None
            return {"distances_cm": distances} if distances else None

        self.add_resolver(resolve)
        return self

    @classmethod
    def from_sources(cls, *roots: str | Path, by_external_id: Mapping[str, Any] | None = None) -> "TruthIndex":
        """Recognise each folder by what the generators write into it."""
        index = cls(by_external_id)
        for root in roots:
            root = Path(root)
            doc = json.loads(root.read_text()) if root.is_file() and root.suffix == ".json" else None
            if (root / POSE_SET_FILE).exists() or (isinstance(doc, dict) and "joint_names" in doc):
                index.add_pose_set(root)
            elif (root / "truth.json").exists():
                index.add_scenes(root)
            elif (root / "distances.csv").exists():
                index.add_portraits(root)
            elif isinstance(doc, dict):
                index.by_external_id.update({str(k): v for k, v in doc.items()})
            else:
                raise ValueError(f"{root}: not a generated source (no {POSE_SET_FILE}, truth.json or "
                                 "distances.csv) nor a JSON truth map {external_id: truth}")
        return index
