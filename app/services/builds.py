"""Build recipes: a source dataset → chained crowd stages → a dataset in the original release's format.

A recipe is data (stages with their kind, redundancy and merge); `advance` moves a build to its next
stage once every task of the current stage is complete, consolidating on the way. It runs after each
completed task and whenever a build is read, under a row lock, so any process may call it.
"""
from __future__ import annotations

import secrets
import shutil
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Callable

from sqlalchemy import func, select
from sqlalchemy.orm import Session

import exports
import exports._io
from annotation_tasks import coco_a_actions, get_kind
from annotation_tasks import media as media_names
from app.db import read_only_bind
from app.jobs import faults
from app.models import Build, Project, Task
from app.services import consolidate, projects
from app.services import results as results_store
from app.services.errors import Invalid, NotFound
from app.services.gold import DEFAULT_MIN_GOLD_ANSWERS
from app.statuses import BuildStatus, TaskStatus
from exports.errors import read_json


@dataclass(frozen=True)
class StageSpec:
    name: str
    kind: str
    redundancy: int
    method: str
    params: dict[str, Any] = field(default_factory=dict)
    adaptive: dict[str, Any] | None = None


@dataclass(frozen=True)
class RecipeParam:
    """A build parameter a recipe takes: its default (None: unset, or each stage's own) and what it changes;
    `crowdset build --help` and `GET /recipes` list them from here."""
    name: str
    default: Any
    help: str


# Every recipe takes these.
COMMON_PARAMS = (
    RecipeParam("name", None, "project name prefix (default: the recipe's name)"),
    RecipeParam("votes", None, "votes per task in every stage (default: each stage's redundancy)"),
    RecipeParam("lease_seconds", 900, "seconds a worker holds a task before it goes back"),
    RecipeParam("gold", None, "JSON file beside the source, {task external id: answer}: stage 1's gold tasks"),
    RecipeParam("gold_rate", None, "share of a worker's leases that are gold tasks"),
    RecipeParam("gold_min_accuracy", None, "block a worker whose gold accuracy falls below this"),
    RecipeParam("gold_min_answers", None, "gold answers a worker gives before their accuracy is judged "
                                          f"(default {DEFAULT_MIN_GOLD_ANSWERS})"),
)
_SEED = RecipeParam("seed", 0, "seed of what the build draws at random: pairs, shown orders, a source without "
                              "a split's train/test split")
_ADAPTIVE = (
    RecipeParam("min_risk", 0.02, "stop asking for votes on a task when its risk of a wrong label is at most this"),
    RecipeParam("min_votes", 2, "never stop a task before this many votes"),
    RecipeParam("max_votes", 5, "never give a task more votes"),
)


@dataclass(frozen=True)
class Recipe:
    name: str
    stages: tuple[StageSpec, ...]
    export_format: str
    description: str
    params: tuple[RecipeParam, ...] = ()

    @property
    def all_params(self) -> tuple[RecipeParam, ...]:
        return self.params + COMMON_PARAMS

    def param(self, params: dict, name: str) -> Any:
        """A build's value of a parameter, else the recipe's default for it."""
        default = next(p.default for p in self.all_params if p.name == name)
        return params.get(name, default)


RECIPES: dict[str, Recipe] = {
    "coco-a": Recipe("coco-a", (
        StageSpec("interactions", "coco_a_interactions", 5, "kofn", {"k": 3}),
        StageSpec("actions", "coco_a_actions", 3, "agreement_levels"),
    ), "cocoa", "COCO-a: who interacts with whom (5 votes, 3 of 5), then visual actions (3 votes, levels 1-3)", (
        RecipeParam("min_area", 1600, "persons of at most this many pixels are not subjects"),
        RecipeParam("k", 3, "votes an interaction needs to be kept (k of the stage's votes)"),
    )),
    "lsp-relative": Recipe("lsp-relative", (
        StageSpec("depth", "pairwise_depth", 5, "online", {},
                  adaptive={p.name: p.default for p in _ADAPTIVE}),
    ), "lsp_relative", "LSP relative depth: keypoint pairs, adaptive 2-5 votes merged by the online model", (
        RecipeParam("pairs_per_pose", 5, "keypoint pairs asked of each pose"),
        RecipeParam("require_visible", True, "pair only keypoints that the source marks visible"),
        _SEED, *_ADAPTIVE,
    )),
    "lsp-orientation": Recipe("lsp-orientation", (
        StageSpec("orientation", "orientation", 3, "circular"),
    ), "co_lsp", "LSP orientation: torso pan angle, 3 votes, circular mean and spread", (_SEED,)),
    "cmdp-reorder": Recipe("cmdp-reorder", (
        StageSpec("reorder", "portrait_reorder", 5, "kemeny"),
    ), "cmdp", "CMDP: reorder 7 portraits by distance, 5 votes, Kemeny consensus", (_SEED,)),
}


def _invalid(field_name: str, message: str) -> Invalid:
    return Invalid([{"loc": ["body", field_name], "msg": message, "type": "value_error"}])


def get_recipe(name: str) -> Recipe:
    if name not in RECIPES:
        raise _invalid("recipe", f"unknown recipe {name!r}; choose one of {', '.join(sorted(RECIPES))}")
    return RECIPES[name]


# -- sources ------------------------------------------------------------------------------------

def _load_poses(source: Path, images: Path | None) -> tuple[list[dict], list[str], dict | None]:
    """Pose records of any supported pose source, the joint names, and a CO_LSP release's header
    (None for other sources)."""
    if source.suffix.lower() == ".mat":
        poses = exports.load_lsp_joints_mat(source, images_dir=images)
        return poses, list(exports.LSP_JOINT_NAMES), None
    if source.suffix.lower() == ".json":
        data = read_json(source)
        if isinstance(data, dict) and "categories" in data and "annotations" in data and "images" in data:
            poses = exports.poses_from_coco(exports.load_coco(source))
            return poses, list(poses[0]["keypoint_names"]) if poses else [], None
        if exports.sources.is_co_lsp(data):
            poses, header = exports.sources.poses_from_co_lsp(source, images_dir=images)
            return poses, list(header["keypoints"]), header
    poses = exports.load_keypoints(source)
    return poses, list(poses[0]["keypoint_names"]) if poses else [], None


def _pose_meta(index: int, pose: dict, seed: int) -> dict:
    """What the LSP exports need of a pose: `im_file` under `images/` as the releases write it, the
    image id (the source's, else the pose's 0-based position), the source's split or a seeded one,
    and what a CO_LSP release carries beyond the pose."""
    file_name = pose["image"]["file_name"]
    image_id = pose["image"].get("id")
    is_train = pose.get("is_train")
    if is_train is None:
        is_train = exports.lsp_relative.seeded_is_train(file_name, seed)
    meta = {"im_file": file_name if file_name.startswith("images/") else f"images/{file_name}",
            "file_name": file_name, "keypoints": [v for xy in pose["keypoints"] for v in xy],
            "visibility": list(pose["visibility"]), "is_train": bool(is_train), "ann_id": pose.get("ann_id"),
            "image_id": image_id if isinstance(image_id, int) and not isinstance(image_id, bool) else index}
    if pose.get("co_lsp") is not None:
        meta["co_lsp"] = dict(pose["co_lsp"])
    return meta


MEDIA_PLACEHOLDER = "__crowdset_media_set__"  # the media folder of payloads made before it is known


def _copy_media(files: list[str], src_root: Path, media_root: Path,
                on_copied: Callable[[int, int], None] | None = None) -> tuple[str, dict[str, str]]:
    """Copy the images a build shows into the media root (tasks must not depend on the source staying
    put); the name of their folder there, `sets/<digest>`, and each source path's opaque name in it.

    Opaque names: a file is stored as the SHA-256 of its bytes (and its suffix), so no URL a worker sees
    carries the source's file name, which may hold the answer (CMDP's `s001_d090.jpg` is the distance).

    Content-addressed: the folder is written under a temporary name and renamed once whole, so a build
    that fails leaves no folder a later build could reuse, and two builds share a folder only if they
    show the same bytes (a build id reused after a failure cannot show old images).

    An image is looked up at its path under the source folder, else by file name anywhere below it
    (datasets such as Human3.6M keep frames in per-sequence folders but name them by file only)."""
    import hashlib
    import os
    import uuid

    src_root = src_root.resolve()
    sets = (media_root / "sets").resolve()
    sets.mkdir(parents=True, exist_ok=True)
    tmp = sets / f".partial-{os.getpid()}-{uuid.uuid4().hex}"
    tmp.mkdir()
    by_name: dict[str, list[Path]] | None = None
    opaque: dict[str, str] = {}
    wanted = sorted(set(files))
    try:
        for copied, rel in enumerate(wanted, 1):
            src = (src_root / rel).resolve()
            if not src.is_relative_to(src_root):
                raise _invalid("source", f"image path {rel!r} escapes the source folder")
            if not src.is_file():
                if by_name is None:
                    by_name = {}
                    for path in src_root.rglob("*"):
                        if path.is_file():
                            by_name.setdefault(path.name, []).append(path)
                found = by_name.get(Path(rel).name, [])
                if len(found) != 1:
                    raise _invalid("source", f"image {rel!r} not found in {src_root}" if not found else
                                   f"image {rel!r} is ambiguous: {len(found)} files of that name under {src_root}")
                src = found[0].resolve()
                if not src.is_relative_to(src_root):
                    raise _invalid("source", f"image {rel!r} links out of the source folder")
            part = tmp / ".copying"
            file_digest = hashlib.sha256()
            with open(src, "rb") as fin, open(part, "wb") as fout:
                while block := fin.read(1 << 20):
                    file_digest.update(block)
                    fout.write(block)
            stored = media_names.stored_name(file_digest.hexdigest(), rel)
            part.replace(tmp / stored)  # the same bytes twice: one file
            opaque[rel] = stored
            if on_copied is not None:
                on_copied(copied, len(wanted))
        digest = hashlib.sha256("".join(f"{n}\n" for n in sorted(set(opaque.values()))).encode())
        name = f"sets/{digest.hexdigest()[:40]}"
        final = media_root.resolve() / name
        if final.is_dir():
            shutil.rmtree(tmp)  # the same bytes, already stored whole
        else:
            try:
                tmp.rename(final)
            except OSError:  # another build stored the same set meanwhile
                shutil.rmtree(tmp)
        return name, opaque
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _in_media_set(payloads: list[dict], name: str, opaque: dict[str, str]) -> list[dict]:
    """The payloads with their media urls pointing at the opaque names of the stored set."""
    prefix = f"/media/{MEDIA_PLACEHOLDER}/"

    def rewrite(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: rewrite(v) for k, v in value.items()}
        if isinstance(value, list):
            return [rewrite(v) for v in value]
        if isinstance(value, str) and value.startswith(prefix):
            return f"/media/{name}/{opaque[value[len(prefix):]]}"
        return value

    return rewrite(payloads)


def _stage_payloads(recipe: Recipe, source: Path, images: Path | None, params: dict, media_root: Path,
                    on_copied: Callable[[int, int], None] | None = None) -> tuple[list[dict], dict]:
    """Stage-1 payloads and what the export needs of the source (kept in the build's state)."""
    payloads, meta, (name, opaque) = _payloads_and_media(recipe, source, images, params, MEDIA_PLACEHOLDER,
                                                         media_root, on_copied)
    return _in_media_set(payloads, name, opaque), meta


def _payloads_and_media(recipe: Recipe, source: Path, images: Path | None, params: dict, media_prefix: str,
                        media_root: Path, on_copied: Callable[[int, int], None] | None = None
                        ) -> tuple[list[dict], dict, tuple[str, dict[str, str]]]:
    url = f"/media/{media_prefix}/" + "{file_name}"
    seed = int(params.get("seed", _SEED.default))
    if recipe.name == "coco-a":
        coco = exports.load_coco(source)
        root = images or source.parent
        kind = get_kind("coco_a_interactions")
        payloads = kind.generate_tasks(coco, image_url=url, min_area=float(recipe.param(params, "min_area")))
        used = {p["image"]["url"].split(f"/media/{media_prefix}/", 1)[1] for p in payloads}
        media = _copy_media(sorted(used), root, media_root, on_copied)
        return payloads, {"licenses": list(coco.get("licenses") or [])}, media
    if recipe.name in ("lsp-relative", "lsp-orientation"):
        poses, joint_names, co_lsp_header = _load_poses(source, images)
        if not poses:
            raise _invalid("source", f"{source}: no poses found")
        root = images or source.parent
        name = _copy_media([p["image"]["file_name"] for p in poses], root, media_root, on_copied)
        meta = {"joint_names": joint_names, "poses": [_pose_meta(i, p, seed) for i, p in enumerate(poses)]}
        if co_lsp_header is not None:
            meta["co_lsp_header"] = co_lsp_header
        if recipe.name == "lsp-relative":
            payloads = get_kind("pairwise_depth").generate_tasks(
                poses, pairs_per_pose=int(recipe.param(params, "pairs_per_pose")), seed=seed, image_url=url,
                require_visible=bool(recipe.param(params, "require_visible")))
        else:
            payloads = get_kind("orientation").generate_tasks(poses, image_url=url)
            for i, payload in enumerate(payloads):
                payload["pose_index"] = i
        return payloads, meta, name
    if recipe.name == "cmdp-reorder":
        if source.suffix.lower() == ".mat":  # the release's CMDP-ANNO/dinfo.mat; images under CMDP/ beside it
            series = exports.load_dinfo(source)["subjects"]
            root = images or next((d for d in (source.parent.parent / "CMDP", source.parent) if d.is_dir()))
        else:
            series, root = exports.load_cmdp_series(source), source
        name = _copy_media([p["image"] for s in series for p in s["portraits"]], root, media_root, on_copied)
        series = _with_shown_ids(series)
        shown = [{**s, "portraits": [{**p, "portrait_id": p["shown_id"]} for p in s["portraits"]]} for s in series]
        payloads = get_kind("portrait_reorder").generate_tasks(shown, seed=seed,
                                                               image_url=f"/media/{media_prefix}/" + "{image}")
        return payloads, {"subjects": series}, name
    raise _invalid("recipe", f"recipe {recipe.name!r} has no source loader")  # pragma: no cover


def _with_shown_ids(series: list[dict]) -> list[dict]:
    """Each portrait with a random `shown_id`, the id its task shows and its answers name: a source's id
    may carry the answer (CMDP's `s001_d090` is the distance). The export maps answers back."""
    out = []
    for subject in series:
        used: set[str] = set()
        portraits = []
        for p in subject["portraits"]:
            shown = secrets.token_hex(6)
            while shown in used:  # pragma: no cover - 48 random bits
                shown = secrets.token_hex(6)
            used.add(shown)
            portraits.append({**p, "shown_id": shown})
        out.append({**subject, "portraits": portraits})
    return out


def _external_id(kind_name: str, payload: dict, index: int) -> str:
    """The kind's stable task id for a payload (e.g. "<image>_<subject>"), else the position."""
    import importlib

    make = getattr(importlib.import_module(f"annotation_tasks.{kind_name}"), "external_id", None)
    return make(payload) if make else str(index)


def _create_stage(session: Session, build: Build, stage: StageSpec, payloads: list[dict], params: dict,
                  now: datetime, gold: dict[str, Any] | None = None) -> Project:
    votes = int(params.get("votes", stage.redundancy))
    adaptive = None
    if stage.adaptive is not None:
        adaptive = {**stage.adaptive, **{p.name: params[p.name] for p in _ADAPTIVE if p.name in params}}
    config = {key: float(params[key]) for key in ("gold_rate", "gold_min_accuracy", "gold_min_answers")
              if params.get(key) is not None}
    lease_seconds = int(get_recipe(build.recipe).param(params, "lease_seconds"))
    project = projects.create_project(
        session, name=f"{params.get('name') or build.recipe} #{build.id}: {stage.name}", kind=stage.kind,
        redundancy=votes, lease_seconds=lease_seconds, adaptive=adaptive,
        instructions=None, config=config, now=now, build_id=build.id, stage=stage.name, commit=False)
    gold = gold or {}
    items, seen = [], set()
    for i, payload in enumerate(payloads):
        ext = _external_id(stage.kind, payload, i)
        if ext in seen:
            ext = f"{ext}#{i}"
        seen.add(ext)
        item = {"external_id": ext, "payload": payload}
        if ext in gold:
            item["gold"] = gold[ext]
        items.append(item)
    if items:
        projects.add_tasks(session, project, items, now, commit=False)
    return project


def create_build(session: Session, *, recipe_name: str, source: Path, images: Path | None, params: dict,
                 media_root: Path, now: datetime, on_copied: Callable[[int, int], None] | None = None) -> Build:
    """A build and its first stage's project; `on_copied(done, total)` follows the copy of its images."""
    recipe = get_recipe(recipe_name)
    known = {p.name for p in recipe.all_params}
    unknown = set(params) - known
    if unknown:
        raise _invalid("params", f"unknown parameters {sorted(unknown)} for recipe {recipe.name}; "
                                 f"it takes: {', '.join(sorted(known))}")
    if not source.exists():
        raise _invalid("source", f"source {source} does not exist")
    build = Build(recipe=recipe.name, source=str(source), params=params, status=BuildStatus.RUNNING, state={},
                  created_at=now)
    session.add(build)
    session.flush()
    try:
        payloads, meta = _stage_payloads(recipe, source, images, params, media_root, on_copied)
    except exports.SourceError as exc:
        session.rollback()
        raise _invalid("source", str(exc)) from None
    if not payloads:
        session.rollback()
        raise _invalid("source", f"{source}: the source gives no tasks for recipe {recipe.name}")
    gold = _load_gold(source, params.get("gold"))
    project = _create_stage(session, build, recipe.stages[0], payloads, params, now, gold)
    unknown_gold = sorted(set(gold) - {t.external_id for t in session.scalars(
        select(Task).where(Task.project_id == project.id))})
    if unknown_gold:
        session.rollback()
        raise _invalid("params", f"gold answers name tasks that the build did not create: {unknown_gold[:5]}")
    build.state = {"stage_index": 0, "stages": [{"name": recipe.stages[0].name, "project_id": project.id}],
                   "meta": meta, "exports": [],
                   # what the manifests cite: the source's name and checksum, not this machine's path
                   "source": {"name": source.name, "sha256": exports._io.sha256_source(source)}}
    session.commit()
    return build


def _load_gold(source: Path, name: Any) -> dict[str, Any]:
    """Gold answers of the first stage: a JSON object {task external id: answer} beside the source."""
    if name is None:
        return {}
    if not isinstance(name, str):
        raise _invalid("params", "gold must be the name of a JSON file beside the source")
    from app.paths import resolve_under

    folder = source if source.is_dir() else source.parent
    path = resolve_under(folder, name)
    if path is None:
        raise _invalid("params", f"gold file {name!r} not found beside the source")
    try:
        data = read_json(path)
    except exports.SourceError as exc:
        raise _invalid("params", str(exc)) from None
    if not isinstance(data, dict):
        raise _invalid("params", f"{path.name}: gold answers must be a JSON object of external id → answer")
    return {str(k): v for k, v in data.items()}


def get_build(session: Session, build_id: int) -> Build:
    build = session.get(Build, build_id)
    if build is None:
        raise NotFound(f"build {build_id} not found")
    return build


def _lock_build(session: Session, build_id: int) -> Build:
    stmt = select(Build).where(Build.id == build_id)
    if session.get_bind().dialect.name == "postgresql":
        stmt = stmt.with_for_update()
    build = session.scalars(stmt.execution_options(populate_existing=True)).one()
    return build


def stage_complete(session: Session, project_id: int) -> bool:
    total, done = session.execute(
        select(func.count(), func.count().filter(Task.status == TaskStatus.COMPLETE))
        .where(Task.project_id == project_id)
    ).one()
    return total > 0 and total == done


MAX_ADVANCE_ROUNDS = 5  # fits of one transition whose votes changed under it before it could write


def advance(session: Session, build_id: int, now: datetime) -> Build | None:
    """Consolidate the current stage if it is complete and start the next one (or finish).

    Why in two parts: the consolidation's fit is the long part, and on SQLite a write transaction holds
    the database's one write lock, so every answer of every project waited for it. The fit reads a
    snapshot (a read-only session: on SQLite a deferred transaction, no write lock); then one short
    write, under the build's row lock, checks that what it read still holds (the build at that stage,
    the stage complete, the same votes) and stores the run and the next stage. If the votes changed
    meanwhile (a review, a block), it fits again."""
    for _ in range(MAX_ADVANCE_ROUNDS):
        with Session(bind=read_only_bind(session.get_bind()), expire_on_commit=False) as reader:
            build = reader.get(Build, build_id)
            if build is None or build.status != BuildStatus.RUNNING:
                reader.commit()
                return build
            recipe = RECIPES[build.recipe]
            index = build.state["stage_index"]
            project_id = build.state["stages"][index]["project_id"]
            if not stage_complete(reader, project_id):
                reader.commit()
                return build
            spec = recipe.stages[index]
            params = dict(spec.params)
            if "k" in build.params and spec.method == "kofn":
                params["k"] = int(build.params["k"])
            basis = _votes_basis(reader, project_id)
            method, results = consolidate.fit_results(reader, reader.get(Project, project_id), spec.method, params)
            with consolidate.made(results) as items:
                reader.commit()
                written = _write_advance(session, build_id, index, basis, recipe, method, params, results, items, now)
        if written is _STALE:
            continue
        if written.status == BuildStatus.RUNNING and written.state["stage_index"] != index:
            continue  # the next stage may have nothing to ask (e.g. every subject occluded): on at once
        return written
    raise RuntimeError(f"build {build_id}: the stage's votes kept changing while it was consolidated")


_STALE = object()


def _votes_basis(session: Session, project_id: int) -> tuple:
    """What a consolidation of the project read: its answers and which of them vote (reviews, blocks)."""
    from app.models import Answer, Assignment, Worker
    from app.statuses import counts_as_vote

    return tuple(session.execute(
        select(func.count(Answer.id), func.max(Answer.id),
               func.count().filter(counts_as_vote(Assignment.status, Worker.blocked)))
        .join(Assignment, Assignment.id == Answer.assignment_id).join(Worker, Worker.id == Answer.worker_id)
        .where(Answer.project_id == project_id)).one())


def _write_advance(session: Session, build_id: int, index: int, basis: tuple, recipe: Recipe, method: str,
                   params: dict, results, items, now: datetime):
    """The transition's write, if the snapshot it was fitted on still holds (else `_STALE`, rolled back)."""
    build = _lock_build(session, build_id)
    state = dict(build.state)
    project_id = state["stages"][index]["project_id"]
    if build.status != BuildStatus.RUNNING or state["stage_index"] != index:
        session.commit()
        return build  # another process advanced it meanwhile
    if not stage_complete(session, project_id) or _votes_basis(session, project_id) != basis:
        session.rollback()
        return _STALE
    project = session.get(Project, project_id)
    run = consolidate.store_done(session, project_id, method, params, results, items, now)
    stages = [dict(s) for s in state["stages"]]
    stages[index]["consolidation_id"] = run.id
    if index + 1 < len(recipe.stages):
        nxt = recipe.stages[index + 1]
        payloads = _next_payloads(session, recipe, index, project, run)
        next_project = _create_stage(session, build, nxt, payloads, build.params, now)
        stages.append({"name": nxt.name, "project_id": next_project.id})
        state.update(stage_index=index + 1, stages=stages)
    else:
        state.update(stages=stages, consolidated_at=now.isoformat())
        build.status = BuildStatus.CONSOLIDATED
    state.pop("advance_error", None)
    build.state = state
    faults.point("advance.before_commit")
    session.commit()
    return build


def _next_payloads(session: Session, recipe: Recipe, index: int, project: Project, run) -> list[dict]:
    if recipe.name == "coco-a" and index == 0:
        tasks = consolidate.task_payloads(session, project.id)
        records = []
        for task_id, result in results_store.iterate(session, run.id):  # in task-id order
            if task_id not in tasks:
                continue
            records.append({"payload": tasks[task_id].payload, "object_ids": result["object_ids"],
                            "occluded": result["occluded"]})
        return coco_a_actions.generate_tasks(records)
    return []  # pragma: no cover - other recipes have one stage


def current_stage_project(build: Build) -> int | None:
    stages = build.state.get("stages") or []
    index = build.state.get("stage_index", 0)
    return stages[index]["project_id"] if index < len(stages) else None


def complete_current_stages(session: Session) -> list[int]:
    """The stage projects of running builds that are complete and wait for their transition, for the
    job runner's sweep (a stage completed by a review or by racing answers queued no job)."""
    from app import jobs

    out = []
    for build in session.scalars(select(Build).where(Build.status == BuildStatus.RUNNING)):
        project_id = current_stage_project(build)
        if project_id is None or not stage_complete(session, project_id):
            continue
        job = jobs.job_for(session, jobs.advance_key(project_id))
        if job is None or job.status == jobs.DONE:
            out.append(project_id)
    return out


def request_advance(session: Session, build: Build, delay: float = 0.0) -> int | None:
    """Queue the build's stage transition if its current stage is done (idempotent): the job's id."""
    from app import jobs

    project_id = current_stage_project(build)
    if build.status != BuildStatus.RUNNING or project_id is None or not stage_complete(session, project_id):
        session.commit()
        return None
    job_id = jobs.enqueue(session, "advance", jobs.advance_key(project_id), {"project_id": project_id},
                          requeue_finished=True, delay=delay)
    session.commit()
    return job_id


def record_advance_failure(session: Session, project_id: int, reason: str) -> None:
    project = session.get(Project, project_id)
    if project is not None and project.build_id is not None:
        build = session.get(Build, project.build_id)
        build.state = {**build.state, "advance_error": reason}


def describe(session: Session, build: Build, now: datetime) -> dict:
    stages = []
    for stage in build.state.get("stages", []):
        project = session.get(Project, stage["project_id"])
        stages.append({**stage, "kind": project.kind, "status": project.status,
                       "progress": projects.progress(session, project, now)})
    return {"id": build.id, "recipe": build.recipe, "source": build.source, "params": build.params,
            "status": build.status, "stage_index": build.state.get("stage_index", 0), "stages": stages,
            "project_ids": [s["project_id"] for s in stages], "exports": build.state.get("exports", []),
            "advance_error": build.state.get("advance_error"),
            "created_at": build.created_at.isoformat()}
