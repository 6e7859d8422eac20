"""Exports: immutable, versioned directories written from consolidations by the `exports/` writers.

Each export is `<exports_root>/project-<id>/<format>-v<version>/` with the dataset file(s),
`votes.jsonl`/`votes.csv` and `manifest.json`. Dataset files are byte-identical for the same votes and
parameters; the manifest carries the creation time.
"""
from __future__ import annotations

import itertools
import os
import shutil
import uuid
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

from sqlalchemy import func, select
from sqlalchemy.orm import Session

import exports
import exports._io
import exports.card
import exports.manifest
from annotation_tasks import KINDS, get_kind
from app.db import keyset_batches, read_only_bind
from app.models import Answer, Build, Consolidation, Export, Project, Task
from app.services import answer_rows, consolidate, projects, provenance, pseudonyms
from app.services import results as results_store
from app.services.consolidate import exclusion
from app.services.errors import Conflict, Invalid, NotFound, ServiceError
from app.statuses import RunStatus
from consolidation import kendall_tau, position_accuracy

#: Every format an export can write: each kind's release format (`TaskKind.export_format`), and the raw
#: votes, which fit every kind.
FORMATS = {kind.export_format for kind in KINDS.values() if kind.export_format} | {"votes"}


def formats_for(kind_name: str) -> list[str]:
    """The formats a project of the kind can export, its release format first."""
    own = get_kind(kind_name).export_format
    return [own, "votes"] if own else ["votes"]


TASK_BATCH = 2_000  # task rows per query
PROGRESS_EVERY = 20_000  # records between two updates of the export row's progress
DATASET_SHARE = 0.9  # progress when the dataset and the votes are written (the manifest is the rest)
COCOA_RECORDS_STAGE = "actions"  # the COCO-a release writes this stage's records (`TaskKind.export_stage`)


class _Progress:
    """The export row's progress while records stream by: `DATASET_SHARE` × records read / records
    expected, committed every `PROGRESS_EVERY` records in its own short transaction of the writing
    session (the reads go through another session, so no transaction stays open across them)."""

    def __init__(self, session: Session | None = None, export: Export | None = None, total: int = 0,
                 every: int | None = None):
        self.session, self.export, self.total = session, export, max(total, 1)
        self.every = every or PROGRESS_EVERY
        self.done = 0
        self._next = self.every

    def counted(self, records: Iterable[Any]) -> Iterator[Any]:
        for record in records:
            self.done += 1
            if self.done >= self._next:
                self._next += self.every
                self._report()
            yield record

    def _report(self) -> None:
        if self.session is None:
            return
        self.export.progress = round(DATASET_SHARE * min(self.done / self.total, 1.0), 4)
        self.session.commit()


def _task_batches(reader: Session, project_id: int, batch: int = TASK_BATCH) -> Iterator[list[tuple[int, dict]]]:
    """(id, payload) of a project's tasks in id order, in keyset batches of plain rows (no ORM
    objects, so nothing accumulates in the identity map)."""
    yield from keyset_batches(reader, select(Task.id, Task.payload).where(Task.project_id == project_id), Task.id,
                              batch)


def _task_rows(reader: Session, project_id: int, batch: int | None = None) -> Iterator[tuple[int, dict]]:
    for rows in _task_batches(reader, project_id, batch or TASK_BATCH):
        for task_id, payload in rows:
            yield task_id, payload


def _tasks_with_results(reader: Session, project_id: int, run: Consolidation,
                        batch: int | None = None) -> Iterator[tuple[int, dict, dict | None]]:
    """(id, payload, the run's stored record or None) of a project's tasks in id order: each keyset
    batch of tasks is joined with the run's results of the same task-id range (one primary-key range
    query a batch), so only one batch of results is held, never the run's whole results."""
    for rows in _task_batches(reader, project_id, batch or TASK_BATCH):
        found = results_store.between(reader, run.id, rows[0][0], rows[-1][0])
        for task_id, payload in rows:
            yield task_id, payload, found.get(task_id)


def _count_tasks(reader: Session, project_ids: list[int]) -> int:
    return int(reader.scalar(select(func.count(Task.id)).where(Task.project_id.in_(project_ids))) or 0)


def _count_answers(reader: Session, project_ids: list[int]) -> int:
    return int(reader.scalar(select(func.count(Answer.id)).where(Answer.project_id.in_(project_ids))) or 0)


def _votes_for(session: Session, project_ids: list[int], kind_of: dict[int, str], *,
               pseudonymous: bool = False) -> Iterator[dict]:
    """The plain reading of the votes (the reference of `_write_votes_files`' in the tests)."""
    names = pseudonyms.by_worker(session, project_ids) if pseudonymous else {}
    for pid in project_ids:
        for rec in projects.iter_answer_records(session, pid):
            vote = {k: rec[k] for k in exports.votes.VOTE_FIELDS} | {"task_kind": kind_of[pid]}
            if pseudonymous:
                vote["worker_id"] = names[(rec["worker_source"], rec["worker_id"])]
            yield vote


def _write_votes_files(reader: Session, project_ids: list[int], kind_of: dict[int, str], out: Path,
                       progress: _Progress, *, pseudonymous: bool = False) -> dict:
    """votes.jsonl, votes.csv and votes.parquet of the export's projects, written once for all its
    formats from one statement in task order (the bytes of `write_votes` of `_votes_for`). With
    `pseudonymous` the workers' pseudonyms must have been assigned (`pseudonyms.assign`)."""
    rows = answer_rows.vote_rows(reader, project_ids, pseudonymous=pseudonymous)
    return exports.votes.write_vote_rows(progress.counted(rows), out,
                                         kind_of={pid: kind_of[pid] for pid in project_ids})


def _build_of(session: Session, project: Project) -> Build | None:
    return session.get(Build, project.build_id) if project.build_id else None


def _consolidation_for(session: Session, project: Project, consolidation_id: int | None) -> Consolidation:
    if consolidation_id is not None:
        return _require_done(consolidate.get(session, project.id, consolidation_id))
    run = consolidate.current(session, project.id)
    if run is None:
        run = consolidate.run_now(session, project)
    return run


_result = results_store.effective  # a stored record as the exports use it (the override's fields replace the method's)


@dataclass
class _Job:
    """What a format's writer needs: the write session (consolidations it runs, progress), a
    read session for the bulk reads, the project, its consolidation and the output directory."""

    session: Session
    reader: Session
    project: Project
    run: Consolidation
    out: Path
    progress: _Progress

    def tasks(self, project_id: int) -> Iterator[tuple[int, dict]]:
        return self.progress.counted(_task_rows(self.reader, project_id))

    def tasks_with_results(self, project_id: int, run: Consolidation) -> Iterator[tuple[int, dict, dict | None]]:
        """(id, payload, stored record or None) in id order: `_tasks_with_results`, counted."""
        return self.progress.counted(_tasks_with_results(self.reader, project_id, run))


def _plan_cocoa(session: Session, project: Project, run: Consolidation) -> dict:
    """The COCO-a stages' projects and consolidations (run now if missing), before anything streams."""
    build = _build_of(session, project)
    actions_project, interactions_project = project, None
    if build is not None:
        by_stage = {s["name"]: s for s in build.state["stages"]}
        if get_kind(project.kind).export_stage != COCOA_RECORDS_STAGE and COCOA_RECORDS_STAGE in by_stage:
            actions_project = session.get(Project, by_stage[COCOA_RECORDS_STAGE]["project_id"])
        interactions_project = session.get(Project, by_stage["interactions"]["project_id"])
    if get_kind(actions_project.kind).export_stage != COCOA_RECORDS_STAGE:
        raise Invalid("a cocoa export needs the consolidated actions stage of a COCO-a build")
    if actions_project is not project:
        run = _consolidation_for(session, actions_project, None)
    stage1 = _consolidation_for(session, interactions_project, None) if interactions_project is not None else None
    project_ids = [actions_project.id]
    if interactions_project is not None:
        project_ids = [interactions_project.id, actions_project.id]
    return {"actions": (actions_project.id, run), "interactions": (interactions_project.id, stage1) if stage1 else None,
            "project_ids": project_ids}


# -- one writer per format -------------------------------------------------------------------------

def _write_cocoa(job: _Job, plan: dict) -> tuple[dict, list[int]]:
    actions_id, run = plan["actions"]

    def records() -> Iterator[dict]:
        for _task_id, payload, stored in job.tasks_with_results(actions_id, run):
            result = _result(stored)
            obj = payload.get("object")
            yield {
                "image_id": int(payload["image"].get("coco_image_id") or 0),
                "subject_id": int(payload["subject"]["ann_id"]),
                "object_id": int(obj["ann_id"]) if obj else -1,
                "action_votes": (result or {}).get("action_votes", {}),
                "adverb_votes": (result or {}).get("adverb_votes", {}),
            }

    def interactions() -> Iterator[dict]:
        if plan["interactions"] is None:
            return
        stage1_id, stage1 = plan["interactions"]
        for _task_id, payload, stored in job.tasks_with_results(stage1_id, stage1):
            result = _result(stored)
            if result is None:
                continue
            yield {
                "image_id": int(payload["image"].get("coco_image_id") or 0),
                "subject_id": int(payload["subject"]["ann_id"]),
                "object_ids": result["object_ids"], "votes": result["votes"], "occluded": result["occluded"],
                "occluded_votes": result["occluded_votes"], "n_workers": result["n_votes"]}

    counts = exports.write_cocoa(records(), job.out, interactions=interactions())
    return counts, plan["project_ids"]


def _lsp_im_file(payload: dict, build: Build | None) -> str:
    return payload["image"]["url"].rsplit("/media/", 1)[-1].split("/", 2)[-1] if build else payload["image"]["url"]


def _write_lsp_relative(job: _Job, plan: dict):
    """Images are the build's poses plus, for an image without one, the fields of its first task (in
    id order); each task's pair joins its image. Tasks are grouped by image with the bounded sort."""
    build = _build_of(job.reader, job.project)
    run = job.run
    poses: dict[str, dict] = {}
    joint_names = None
    if build is not None:
        joint_names = build.state["meta"]["joint_names"]
        for pose in build.state["meta"]["poses"]:
            poses[pose["im_file"]] = {"im_file": pose["im_file"], "keypoints": pose["keypoints"],
                                      "occluded": [0 if v == 2 else 1 for v in pose["visibility"]],
                                      "is_train": pose["is_train"], "image_id": pose.get("image_id"), "anns": []}
    if not joint_names:
        first = next(_task_rows(job.reader, job.project.id, batch=1), None)
        joint_names = first[1]["keypoint_names"] if first is not None else joint_names

    meta_poses = build.state["meta"]["poses"] if build is not None else []

    def task_records() -> Iterator[dict]:
        for task_id, payload, stored in job.tasks_with_results(job.project.id, run):
            if meta_poses and "pose_index" in payload:  # the pose the build made the pair from
                im_file = meta_poses[payload["pose_index"]]["im_file"]
            else:
                im_file = _lsp_im_file(payload, build)
            result = _result(stored)
            ann = None
            if result is not None:
                kp0, kp1 = payload["pair"]
                ann = {"kp0": kp0, "kp1": kp1, "label": int(result["label"]), "prob": float(result["prob"])}
            image = None
            if im_file not in poses:
                image = {"im_file": im_file, "keypoints": [v for xy in payload["keypoints"] for v in xy],
                         "occluded": [0 if v == 2 else 1 for v in payload.get("visibility",
                                                                                 [2] * len(payload["keypoints"]))],
                         "is_train": exports.lsp_relative.seeded_is_train(im_file),
                         "image_id": payload["image"].get("coco_image_id")}
            yield {"im_file": im_file, "task_id": task_id, "image": image, "ann": ann}

    def with_image_id(image: dict) -> dict:
        if image.get("image_id") is None:  # the release keys pairs by image id; a file stem stands in for one
            image["image_id"] = Path(image["im_file"]).stem.replace("_", "-")
        return image

    def images(grouped: Iterable[dict]) -> Iterator[dict]:
        current = None
        for rec in grouped:
            if current is None or rec["im_file"] != current["im_file"]:
                if current is not None:
                    yield with_image_id(current)
                pose = poses.pop(rec["im_file"], None)
                current = pose if pose is not None else {**rec["image"], "anns": []}
            if rec["ann"] is not None:
                current["anns"].append(rec["ann"])
        if current is not None:
            yield with_image_id(current)
        for pose in poses.values():  # poses no task asks about
            yield with_image_id(pose)

    key = lambda r: [exports._io.sort_tag(r["im_file"]), r["task_id"]]  # noqa: E731
    with exports._io.sorted_records(task_records(), key) as grouped:
        counts = exports.write_lsp_relative(images(grouped), job.out, joint_names=joint_names)
    return counts, [job.project.id]


def _write_co_lsp(job: _Job, plan: dict):
    """One annotation per pose with a merged angle (or, without votes, the angle a CO_LSP source
    carries), in the release's joint order, id and visibility flag; activity and 3D keypoints
    come from a source that has them."""
    build = _build_of(job.reader, job.project)
    run = job.run
    meta = build.state["meta"] if build else {}
    meta_poses = meta.get("poses", [])
    header = meta.get("co_lsp_header")
    names = list(meta.get("joint_names") or [])
    if header is not None:
        target = list(header["keypoints"])
    elif sorted(names) == sorted(exports.co_lsp.CO_LSP_KEYPOINTS):
        target = list(exports.co_lsp.CO_LSP_KEYPOINTS)
    else:
        target = names
    order = [names.index(n) for n in target]

    def annotations() -> Iterator[dict]:
        for n, (_task_id, payload, stored) in enumerate(job.tasks_with_results(job.project.id, run)):
            result = _result(stored)
            pose = meta_poses[payload["pose_index"]] if "pose_index" in payload and meta_poses else None
            carried = (pose or {}).get("co_lsp") or {}
            if result is not None:
                angle_avg, angle_dev = result["angle_avg"], result["angle_dev"]
            elif "angle_avg" in carried:
                angle_avg, angle_dev = carried["angle_avg"], carried["angle_dev"]
            else:
                continue
            if pose is not None:
                xy = list(zip(pose["keypoints"][0::2], pose["keypoints"][1::2]))
                kps = [xy[i] for i in order]
                visibility = [exports.co_lsp.visibility_flag(pose["visibility"][i]) for i in order]
                flat_3d = carried.get("3d_keypoints") or []
                if flat_3d and order != list(range(len(order))):
                    flat_3d = [v for i in order for v in flat_3d[3 * i: 3 * i + 3]]
                yield exports.co_lsp_annotation(
                    pose["image_id"], Path(pose["im_file"]).name, kps, visibility, angle_avg, angle_dev,
                    activity=carried.get("activity", ""), keypoints_3d=flat_3d)
            else:  # a plain project: the payload's labelled keypoints, no occlusion flags to copy
                kps = payload.get("keypoints", [])
                image_id = payload["image"].get("coco_image_id")
                yield exports.co_lsp_annotation(n if image_id is None else image_id, payload["image"]["url"], kps,
                                                [exports.co_lsp.VISIBLE] * len(kps), angle_avg, angle_dev)

    stream = annotations()
    first = next(stream, None)
    n_points = len(first["visibility"]) if first is not None else 14
    target = target or [f"kp{i}" for i in range(n_points)]
    kwargs = {}
    if header is not None:
        kwargs = {"keypoints": header["keypoints"], "skeleton": header["skeleton"], "licenses": header["licenses"]}
        info = header["info"]
    else:
        info = {"description": f"crowdset {job.project.name}", "method": run.method}
        if target != list(exports.co_lsp.CO_LSP_KEYPOINTS):
            kwargs = {"keypoints": target, "skeleton": []}
    counts = exports.write_co_lsp(itertools.chain([first] if first is not None else [], stream), job.out,
                                  info=info, **kwargs)
    return counts, [job.project.id]


def _write_cmdp(job: _Job, plan: dict):
    build = _build_of(job.reader, job.project)
    run = job.run
    subjects = build.state["meta"]["subjects"] if build else []
    truth = {s["subject_id"]: [p["portrait_id"] for p in sorted(s["portraits"], key=lambda p: p["distance_cm"])]
             for s in subjects}
    # Tasks show random ids (builds._with_shown_ids); the release names the source's.
    source_id = {p["shown_id"]: p["portrait_id"] for s in subjects for p in s["portraits"] if "shown_id" in p}
    accuracies: list[float] = []

    def reorder() -> Iterator[dict]:
        for _task_id, payload, stored in job.tasks_with_results(job.project.id, run):
            result = _result(stored)
            if result is None:
                continue
            sid = payload["subject_id"]
            order = [source_id.get(p, p) for p in result["consensus_order"]]
            true_order = truth.get(sid)
            accuracy = position_accuracy(order, true_order) if true_order else None
            if accuracy is not None:
                accuracies.append(accuracy)
            yield {"subject_id": sid, "consensus_order": order,
                   "position_agreement": result["position_agreement"], "n_workers": result["n_workers"],
                   "accuracy_vs_truth": accuracy, "kendall_tau": kendall_tau(order, true_order) if true_order else None}

    records = ({"subject_id": s["subject_id"], "split": s.get("split", "train"),
                "portraits": [{"portrait_id": p["portrait_id"], "distance_cm": p["distance_cm"],
                               "image": p["image"], "landmarks": p.get("landmarks")} for p in s["portraits"]]}
               for s in subjects)
    # the source's own distances (the release's exact 60.96 … 487.68 cm for CMDP itself)
    distances = sorted({p["distance_cm"] for s in subjects for p in s["portraits"]}) or exports.CMDP_DISTANCES_CM
    counts = exports.write_cmdp(records, job.out, reorder=reorder(), distances_cm=distances)
    if accuracies:
        counts["human_position_accuracy"] = sum(accuracies) / len(accuracies)
    return counts, [job.project.id]


def _write_coco_keypoints(job: _Job, plan: dict):
    """Persons with their merged parts; the file's `info.stopping` says how sure each one is, as
    COCO's annotation records have no room for it (each keeps only its `keypoint_risk`).

    Two passes over the tasks: the images and the parts' layout, then the persons (the stopping
    list goes into the file's info, so it is built whole: one small record per person)."""
    from annotation_tasks.keypoints import KeypointsPayload
    from consolidation.part_clicks import PartClicks

    project, run = job.project, job.run
    layouts: set = set()
    image_of_url: dict[str, dict] = {}
    n_tasks = 0
    for _, payload in _task_rows(job.reader, project.id):
        parsed = KeypointsPayload.model_validate(payload)
        layouts.add((tuple(parsed.names()), tuple(parsed.limbs())))
        image_of_url.setdefault(payload["image"]["url"], payload["image"])
        n_tasks += 1
    if len(layouts) > 1:
        raise Invalid("a coco_keypoints export needs one list of parts for the whole project; its tasks name "
                      f"{len(layouts)} different ones")
    names, skeleton = next(iter(layouts)) if layouts else ((), ())
    # COCO ids are numbers: images without a COCO id are numbered after the largest one, by url.
    numbered = [img["coco_image_id"] for img in image_of_url.values() if img.get("coco_image_id") is not None]
    next_id = max(numbered, default=0) + 1
    image_id_of: dict[str, int] = {}
    for url in sorted(image_of_url):
        image = image_of_url[url]
        if image.get("coco_image_id") is not None:
            image_id_of[url] = int(image["coco_image_id"])
        else:
            image_id_of[url], next_id = next_id, next_id + 1
    images = {}
    for url, image in image_of_url.items():
        # COCO's image fields where the task kept them (coco-analyze reads coco_url; the url stands in)
        record = {"id": image_id_of[url], "file_name": image.get("file_name", url),
                  "coco_url": image.get("coco_url", url),
                  "width": image["width"], "height": image["height"]}
        record.update({k: image[k] for k in ("flickr_url", "license", "date_captured") if k in image})
        images.setdefault(image_id_of[url], record)
    del image_of_url
    persons, stopping = [], []
    for task_id, payload, stored in job.tasks_with_results(project.id, run):
        result = _result(stored)
        if result is None:  # COCO keeps a person nobody labelled, with num_keypoints 0
            n_parts = len(payload.get("keypoint_names") or names or exports.coco_keypoints.COCO_KEYPOINT_NAMES)
            persons.append({"id": int(payload.get("ann_id", task_id)), "image_id": image_id_of[payload["image"]["url"]],
                            "keypoints": [[0, 0, 0]] * n_parts, "bbox": list(payload["bbox"]),
                            "segmentation": payload.get("segmentation") or []})
            continue
        override = stored.get("override") or {}
        risk = result.get("risk")
        if "keypoints" in override and "risk" not in override:
            risk = None  # the crowd's risk says nothing about the author's points
        person_id = int(payload.get("ann_id", task_id))
        persons.append({"id": person_id, "image_id": image_id_of[payload["image"]["url"]],
                        "keypoints": result["keypoints"], "bbox": list(payload["bbox"]),
                        "segmentation": payload.get("segmentation") or [], "keypoint_risk": risk})
        stopping.append({"id": person_id, "task_id": task_id, "n_votes": int(result.get("n_votes", 0)),
                         "max_risk": result.get("max_risk") if risk is not None else None,
                         "finished": bool(result.get("finished", False)), "author_corrected": bool(override)})
    min_risk = float(run.params.get("min_risk", PartClicks().min_risk))
    finished = sum(s["finished"] for s in stopping)
    info = {"description": f"crowdset {project.name}", "method": run.method,  # no run id: same votes, same bytes
            "stopping": {"min_risk": min_risk, "adaptive": project.adaptive, "persons_finished": finished,
                         "persons_unfinished": len(stopping) - finished,
                         "persons": sorted(stopping, key=lambda s: s["id"])}}
    counts = exports.write_coco_keypoints(list(images.values()), persons, job.out, keypoint_names=names or
                                          exports.coco_keypoints.COCO_KEYPOINT_NAMES,
                                          skeleton=skeleton or exports.coco_keypoints.COCO_SKELETON, info=info,
                                          licenses=provenance.source_licenses(job.reader, project))
    counts.update({"persons_finished": finished, "persons_unfinished": len(stopping) - finished,
                   "tasks_without_votes": n_tasks - len(stopping)})
    return counts, [project.id]


WRITERS: dict[str, Callable] = {"cocoa": _write_cocoa, "lsp_relative": _write_lsp_relative, "co_lsp": _write_co_lsp,
                                "cmdp": _write_cmdp, "coco_keypoints": _write_coco_keypoints}


# -- the export rows ----------------------------------------------------------------------------------

def job_key(export_id: int) -> str:
    return f"export:{export_id}"


def start(session: Session, project: Project, fmt: str | None, consolidation_id: int | None,
          now: datetime, *, job_delay: float = 0.0, raw_worker_ids: bool = False) -> Export:
    """The export's row and its job (app/jobs), committed together. A consolidation that is not `done`
    (still running, failed) cannot be exported: 409, instead of an export of nothing. Workers are named
    by pseudonyms unless `raw_worker_ids` (app/services/pseudonyms.py)."""
    from app import jobs

    fmt = fmt or get_kind(project.kind).export_format
    if fmt not in FORMATS:
        raise Invalid([{"loc": ["body", "format"], "msg": f"unknown format {fmt!r}; choose one of {sorted(FORMATS)}",
                        "type": "value_error"}])
    if fmt not in formats_for(project.kind):
        raise Invalid([{"loc": ["body", "format"], "msg": f"format {fmt!r} does not fit a {project.kind} project",
                        "type": "value_error"}])
    if consolidation_id is not None:
        _require_done(consolidate.get(session, project.id, consolidation_id))
    version = (session.scalar(select(func.max(Export.version)).where(Export.project_id == project.id,
                                                                      Export.format == fmt)) or 0) + 1
    export = Export(project_id=project.id, build_id=project.build_id, consolidation_id=consolidation_id, format=fmt,
                    version=version, status=RunStatus.PENDING, progress=0.0, manifest={}, created_at=now,
                    raw_worker_ids=raw_worker_ids)
    session.add(export)
    session.flush()
    jobs.enqueue(session, "export", job_key(export.id), {"export_id": export.id}, delay=job_delay)
    session.commit()
    return export


def _require_done(run: Consolidation) -> Consolidation:
    if run.status != RunStatus.DONE:
        reason = f": {run.error}" if run.error else ""
        raise Conflict(f"consolidation {run.id} is {run.status}{reason}; only a done consolidation can be "
                       "exported (wait for it, or run a new one)")
    return run


ROOT_MARK = ".crowdset-database"


def claim_root(session: Session, exports_root: Path) -> Path:
    """The exports root, claimed for this database (its id in `<root>/.crowdset-database`): two databases
    configured with one root would write the same `project-N/` folders, so the second is refused."""
    from app.models import DatabaseIdentity

    root = Path(exports_root)
    root.mkdir(parents=True, exist_ok=True)
    identity = session.scalar(select(DatabaseIdentity.id))
    if identity is None:  # a schema made without the migrations (some tests): name it now
        identity = str(uuid.uuid4())
        session.add(DatabaseIdentity(id=identity))
        session.flush()
    mark = root / ROOT_MARK
    if not mark.exists():
        tmp = root / f"{ROOT_MARK}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
        tmp.write_text(identity + "\n", encoding="utf-8")
        try:
            os.link(tmp, mark)  # fails if another process marked it first: then its mark is read below
        except FileExistsError:
            pass
        finally:
            tmp.unlink()
    owner = mark.read_text(encoding="utf-8").strip()
    if owner != identity:
        raise Conflict(f"the exports root {root} belongs to another database ({owner}); give this database "
                       "its own (--exports-root or CROWDSET_EXPORTS_ROOT)")
    return root


def export_dir(exports_root: Path, export: Export) -> Path:
    return Path(exports_root) / f"project-{export.project_id}" / f"{export.format}-v{export.version}"


def execute(make_session, export_id: int, exports_root: Path) -> None:
    """Write the export, for its job: idempotent (a `done` export is left as it is; what an earlier
    attempt left on disk is removed and written again) and atomic (files under `<dir>.partial`, the
    manifest with each file's sha256 last, then one rename; the zip under a temporary name, then a
    rename; the row `done` only after both). Errors are raised, for the job runner to retry or record.

    The tasks and votes are read in batches through a second, read-only session (on SQLite a
    deferred transaction, which holds no write slot), so the export's own short transactions
    (progress) and the service's writers are not kept waiting behind a long export."""
    from app.jobs import faults

    with make_session() as session:
        export = session.get(Export, export_id)
        if export is None or export.status in (RunStatus.DONE, RunStatus.FAILED):
            session.commit()
            return
        project = session.get(Project, export.project_id)
        if export.consolidation_id is not None:
            _require_done(session.get(Consolidation, export.consolidation_id))
        root = claim_root(session, exports_root)
        export.status, export.error, export.progress = RunStatus.RUNNING, None, 0.0
        session.commit()
        out = export_dir(root, export)
        partial = out.with_name(out.name + ".partial")
        archive = out.with_suffix(".zip")
        for leftover in (partial, out):  # an earlier attempt's: this export's version is its own
            shutil.rmtree(leftover, ignore_errors=True)
        archive.unlink(missing_ok=True)
        try:
            with make_session(bind=read_only_bind(session.get_bind())) as reader:
                counts, method, params, project_ids, runs = _write(session, reader, project, export, partial)
            export.progress = DATASET_SHARE
            session.commit()
            faults.point("export.files_written")
            source = provenance.source_facts(session, project)
            facts = _provenance(session, project, export, project_ids, runs)
            exports.card.write_card(partial, {"format": export.format, "source": source, "counts": counts, **facts},
                                    title=project.name,
                                    dataset_license=str((project.config or {}).get("dataset_license", "other")))
            manifest = exports.write_manifest(
                partial, format=export.format, created_at=export.created_at, source=source,
                project_ids=project_ids, method=method, params=params, counts=counts, provenance=facts)
            _fsync_tree(partial)
            partial.rename(out)
            size, digest = _write_archive(out, archive)
        except BaseException:
            shutil.rmtree(partial, ignore_errors=True)
            session.rollback()
            raise
        faults.point("export.before_commit")
        export.path = str(out)
        export.manifest = manifest
        export.archive_bytes, export.archive_sha256 = size, digest
        export.status = RunStatus.DONE
        export.progress = 1.0
        if project.build_id:
            build = session.get(Build, project.build_id)
            build.state = {**build.state, "exports": [*build.state.get("exports", []), export.id]}
        session.commit()


def run_now(make_session, export_id: int, exports_root: Path) -> None:
    """Write the export here and record a failure on its row (the CLI and benchmarks, without a runner)."""
    try:
        execute(make_session, export_id, exports_root)
    except Exception as exc:  # noqa: BLE001 - recorded for the admin
        from app.jobs import describe_error

        with make_session() as session:
            mark_failed(session, export_id, describe_error(exc))
            session.commit()


def mark_failed(session: Session, export_id: int, reason: str) -> None:
    """The export's final failure, in its job's transaction: nothing of it stays on disk to be served."""
    export = session.get(Export, export_id)
    if export is None or export.status == RunStatus.DONE:
        return
    export.status, export.error = RunStatus.FAILED, reason


def mark_retrying(session: Session, export_id: int, reason: str) -> None:
    export = session.get(Export, export_id)
    if export is not None and export.status != RunStatus.DONE:
        export.status, export.error = RunStatus.PENDING, reason


def _fsync_tree(directory: Path) -> None:
    """The files' bytes on disk before the rename makes them visible (a power cut keeps whole files)."""
    for path in directory.rglob("*"):
        if path.is_file():
            with open(path, "rb") as f:
                os.fsync(f.fileno())


def _write_archive(directory: Path, archive: Path) -> tuple[int, str]:
    """The export's zip under a temporary name of its own, renamed into place: (bytes, sha256)."""
    tmp = archive.with_name(f".{archive.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        exports.zip_export(directory, tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        size, digest = tmp.stat().st_size, exports.manifest.sha256_file(tmp)
        os.replace(tmp, archive)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return size, digest


NO_LICENSE_WARNING = ("the source names no licence for its images: check the images' terms before publishing "
                      "this dataset")


def _provenance(session: Session, project: Project, export: Export, project_ids: list[int],
                runs: dict[int, Consolidation | None]) -> dict:
    """The manifest's provenance fields (exports/manifest.py), read after the files are written."""
    licenses = provenance.source_licenses(session, project)
    return {"software": provenance.software(),
            **provenance.collection(session, project_ids, runs, raw_worker_ids=export.raw_worker_ids),
            "licenses": licenses, "warnings": [] if licenses else [NO_LICENSE_WARNING]}


def _write(session: Session, reader: Session, project: Project, export: Export, out: Path):
    kind_of = {}
    pseudonymous = not export.raw_worker_ids
    if export.format == "votes":
        kind_of[project.id] = project.kind
        if pseudonymous:
            pseudonyms.assign(session, [project.id])
            session.commit()  # before the reader's first read, so that its snapshot has them
        progress = _Progress(session, export, _count_answers(reader, [project.id]))
        counts = _write_votes_files(reader, [project.id], kind_of, out, progress, pseudonymous=pseudonymous)
        return counts, None, None, [project.id], {}
    run = _consolidation_for(session, project, export.consolidation_id)
    plan = _plan_cocoa(session, project, run) if export.format == "cocoa" else {"project_ids": [project.id]}
    project_ids = plan["project_ids"]
    if pseudonymous:
        pseudonyms.assign(session, project_ids)  # committed below, before the reader's first read
    # A consolidation run here is kept even if the export fails: it is a finished run of its own,
    # and an open transaction would hold the write slot for the whole export.
    session.commit()
    for pid in project_ids:
        kind_of[pid] = session.get(Project, pid).kind
    session.commit()
    progress = _Progress(session, export, _count_tasks(reader, project_ids) + _count_answers(reader, project_ids))
    job = _Job(session=session, reader=reader, project=reader.get(Project, project.id), run=run, out=out,
               progress=progress)
    counts, project_ids = WRITERS[export.format](job, plan)
    counts.update(_write_votes_files(reader, project_ids, kind_of, out, progress, pseudonymous=pseudonymous))
    corrections = results_store.overrides(reader, run.id)
    if corrections:
        counts["author_corrections"] = len(corrections)
    params = {**exclusion.for_manifest(session, run.params, raw_worker_ids=export.raw_worker_ids),
              "consolidation_id": run.id}
    if corrections:
        params["author_corrections"] = corrections
    runs = {project.id: run}
    if export.format == "cocoa":
        runs = {pid: stage_run for pid, stage_run in (plan["actions"], plan["interactions"] or (None, None))
                if pid is not None}
    return counts, run.method, params, project_ids, runs


def get(session: Session, export_id: int) -> Export:
    export = session.get(Export, export_id)
    if export is None:
        raise NotFound(f"export {export_id} not found")
    return export


class Gone(ServiceError):
    status_code = 410


def zip_file(export: Export) -> Path:
    """The zip to send, checked: every file of the manifest still there and the zip whole (its size and
    digest as written). Files gone: 410 with what is missing, never an empty or partial zip."""
    if export.status != RunStatus.DONE or not export.path:
        raise Conflict(f"export {export.id} is {export.status}; the file is there once it is done")
    directory = Path(export.path)
    missing = [name for name in (*export.manifest.get("files", {}), exports.manifest.MANIFEST)
               if not (directory / name).is_file()]
    if missing:
        shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise Gone(f"the files of export {export.id} are gone from {directory} (missing: {shown}); "
                   "export again to make a new version")
    target = directory.with_suffix(".zip")
    if export.archive_bytes is not None and target.is_file() and target.stat().st_size == export.archive_bytes:
        return target
    size, digest = _write_archive(directory, target)  # made again from the files, atomically
    if export.archive_sha256 is not None and (size, digest) != (export.archive_bytes, export.archive_sha256):
        target.unlink(missing_ok=True)
        raise Gone(f"the files of export {export.id} in {directory} changed since it was written; export again")
    return target
