"""CMDP (`cmdp`), Caltech Multi-Distance Portraits, mirroring the fields of the release's `dinfo.mat`.

`cmdp.json` = `{"distances_cm": [...], "subjects": [...], "reorder": [...]}`:

- subject: `{subject_id, split: "train"|"test", portraits: [{portrait_id, distance_cm, image,
  landmarks: [[x, y] * 55] | null}]}` (what `load_cmdp_series` returns), sorted by subject_id,
  portraits nearest first;
- reorder: `{subject_id, consensus_order: [portrait_id, ...], position_agreement: [float, ...],
  n_workers, accuracy_vs_truth: float | null, kendall_tau: float | null}`, the crowd's consensus
  ranking per subject (from consolidation), sorted by subject_id.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable

from exports._io import DEFAULT_CHUNK, Stream, sort_tag, sorted_records, write_json
from exports.errors import Checker, read_json

CMDP_DISTANCES_CM: tuple[int, ...] = (60, 90, 120, 180, 240, 360, 480)


def _subject(rec: Any, c: Checker, where: str) -> dict:
    c.obj(rec, "a subject", where)
    split = c.get(rec, "split", "str", where)
    if split not in ("train", "test"):
        c.fail(f"split must be 'train' or 'test', got {split!r}", where)
    portraits = []
    for j, p in enumerate(c.get(rec, "portraits", "list", where)):
        pw = f"{where} portrait {j}"
        c.obj(p, "a portrait", pw)
        landmarks = c.get(p, "landmarks", "list", pw, optional=True, nullable=True)
        if landmarks is not None:
            for point in landmarks:
                c.numbers(point, "each landmark", pw, length=2)
            landmarks = [[float(x), float(y)] for x, y in landmarks]
        distance = c.get(p, "distance_cm", "number", pw)
        if distance <= 0:
            c.fail("distance_cm must be > 0", pw)
        portraits.append(
            {"portrait_id": c.get(p, "portrait_id", "str", pw), "distance_cm": distance,
             "image": c.get(p, "image", "str", pw), "landmarks": landmarks}
        )
    portraits.sort(key=lambda p: (p["distance_cm"], p["portrait_id"]))
    ids = [p["portrait_id"] for p in portraits]
    if len(set(ids)) != len(ids):
        c.fail("a portrait_id appears twice", where)
    return {"subject_id": c.get(rec, "subject_id", "str", where), "split": split, "portraits": portraits}


def _reorder(rec: Any, c: Checker, where: str) -> dict:
    c.obj(rec, "a reorder record", where)
    order = c.get(rec, "consensus_order", "list", where)
    if not all(isinstance(p, str) for p in order) or len(set(order)) != len(order):
        c.fail("consensus_order must be distinct portrait ids", where)
    agreement = c.numbers(c.get(rec, "position_agreement", "list", where), "position_agreement", where, length=len(order))
    if any(not 0.0 <= a <= 1.0 for a in agreement):
        c.fail("position_agreement values must be in [0, 1]", where)
    n_workers = c.get(rec, "n_workers", "int", where)
    if n_workers < 0:
        c.fail("n_workers must be >= 0", where)
    accuracy = c.get(rec, "accuracy_vs_truth", "number", where, optional=True, nullable=True)
    tau = c.get(rec, "kendall_tau", "number", where, optional=True, nullable=True)
    if accuracy is not None and not 0.0 <= accuracy <= 1.0:
        c.fail("accuracy_vs_truth must be in [0, 1]", where)
    if tau is not None and not -1.0 <= tau <= 1.0:
        c.fail("kendall_tau must be in [-1, 1]", where)
    return {
        "subject_id": c.get(rec, "subject_id", "str", where), "consensus_order": list(order),
        "position_agreement": [float(a) for a in agreement], "n_workers": n_workers,
        "accuracy_vs_truth": None if accuracy is None else float(accuracy),
        "kendall_tau": None if tau is None else float(tau),
    }


def _unique(records: Iterable[dict], c: Checker, what: str, counts: dict) -> Iterable[dict]:
    previous = None
    for rec in records:
        if rec["subject_id"] == previous:
            c.fail(f"subject {previous!r} has two {what} records")
        previous = rec["subject_id"]
        counts[what] += 1
        yield rec


def write_cmdp(
    subjects: Iterable[dict],
    directory: str | Path,
    *,
    reorder: Iterable[dict] = (),
    distances_cm: Iterable[float] = CMDP_DISTANCES_CM,
    chunk_size: int = DEFAULT_CHUNK,
) -> dict:
    """Write `cmdp.json` into `directory`; returns counts (subjects, portraits, reorder)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    c = Checker("write_cmdp input")
    distances = c.numbers(list(distances_cm), "distances_cm")
    counts = {"subjects": 0, "reorder": 0, "portraits": 0}

    def subjects_checked() -> Iterable[dict]:
        for i, rec in enumerate(subjects):
            out = _subject(rec, c, f"subjects #{i}")
            counts["portraits"] += len(out["portraits"])
            yield out

    key = lambda r: [sort_tag(r["subject_id"])]  # noqa: E731
    with sorted_records(subjects_checked(), key, chunk_size) as subj, sorted_records(
        (_reorder(r, c, f"reorder #{i}") for i, r in enumerate(reorder)), key, chunk_size
    ) as ranks:
        write_json(
            directory / "cmdp.json",
            {"distances_cm": distances, "subjects": Stream(_unique(subj, c, "subjects", counts)),
             "reorder": Stream(_unique(ranks, c, "reorder", counts))},
        )
    return counts


def load_cmdp(path: str | Path) -> dict:
    """`{"distances_cm", "subjects", "reorder"}` of a `cmdp.json`, checked."""
    path = Path(path)
    c = Checker(path)
    data = c.obj(read_json(path), "the file")
    return {
        "distances_cm": c.numbers(c.get(data, "distances_cm", "list"), "distances_cm"),
        "subjects": [_subject(s, c, f"subjects[{i}]") for i, s in enumerate(c.get(data, "subjects", "list"))],
        "reorder": [_reorder(r, c, f"reorder[{i}]") for i, r in enumerate(c.get(data, "reorder", "list"))],
    }
