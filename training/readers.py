"""Readers of export directories, written against docs/formats.md only.

The training hooks must run on a downloaded dataset without the service, so nothing here imports
`exports/` or `app/`: each reader parses the file layout that formats.md defines and raises
`ExportFormatError` (a `ValueError`) naming the file and the field when the layout is not met.

Every loader takes an export directory, a zip of one, or the dataset file itself.
"""
from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "CmdpDataset",
    "CmdpPortrait",
    "CmdpSubject",
    "CocoaDataset",
    "CoLspDataset",
    "ExportFormatError",
    "ExportSource",
    "RelativeDepthDataset",
    "RelativeDepthImage",
    "load_cmdp",
    "load_coco_object_categories",
    "load_cocoa",
    "load_co_lsp",
    "load_lsp_relative",
    "load_truth_3d",
]


class ExportFormatError(ValueError):
    """The export does not follow docs/formats.md."""


class ExportSource:
    """Uniform read access to an export given as a directory, a zip, or a single dataset file."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            raise ExportFormatError(f"export not found: {self.path}")
        self._zip: zipfile.ZipFile | None = None
        self._prefix = ""
        if self.path.is_file() and zipfile.is_zipfile(self.path):
            self._zip = zipfile.ZipFile(self.path)
            names = self._zip.namelist()
            # A zip of a directory usually has one top folder; read the files inside it.
            tops = {n.split("/", 1)[0] for n in names if "/" in n}
            if not any("/" not in n for n in names) and len(tops) == 1:
                self._prefix = tops.pop() + "/"

    @property
    def is_single_file(self) -> bool:
        return self._zip is None and self.path.is_file()

    def names(self) -> list[str]:
        if self._zip is not None:
            return sorted(n[len(self._prefix):] for n in self._zip.namelist()
                          if n.startswith(self._prefix) and not n.endswith("/"))
        if self.path.is_file():
            return [self.path.name]
        return sorted(p.name for p in self.path.iterdir() if p.is_file())

    def has(self, name: str) -> bool:
        return name in self.names()

    def read_text(self, name: str) -> str:
        if self._zip is not None:
            return self._zip.read(self._prefix + name).decode("utf-8")
        if self.path.is_file():
            if name != self.path.name:
                raise ExportFormatError(f"{self.path} is a single file; {name} is not beside it")
            return self.path.read_text(encoding="utf-8")
        return (self.path / name).read_text(encoding="utf-8")

    def read_json(self, name: str) -> Any:
        try:
            return json.loads(self.read_text(name))
        except json.JSONDecodeError as exc:
            raise ExportFormatError(f"{self.path}/{name}: not valid JSON ({exc})") from None

    def manifest(self) -> dict | None:
        return self.read_json("manifest.json") if self.has("manifest.json") else None

    def dataset_file(self, fmt: str, preferred: list[str], pattern_prefix: str | None = None) -> str:
        """Name of the dataset file: the single file given, the manifest's, a known name, or a prefix match."""
        names = self.names()
        if self.is_single_file:
            return names[0]
        manifest = self.manifest()
        if manifest is not None:
            if manifest.get("format") not in (None, fmt):
                raise ExportFormatError(
                    f"{self.path}: manifest says format {manifest.get('format')!r}, expected {fmt!r}")
            listed = [n for n in (manifest.get("files") or {}) if n.endswith(".json")
                      and n not in ("manifest.json", "visual_verbnet.json", "interactions.json")]
            for name in preferred:
                if name in listed and name in names:
                    return name
            if len(listed) == 1 and listed[0] in names:
                return listed[0]
        for name in preferred:
            if name in names:
                return name
        if pattern_prefix is not None:
            matches = [n for n in names if n.startswith(pattern_prefix) and n.endswith(".json")]
            if len(matches) == 1:
                return matches[0]
        raise ExportFormatError(
            f"{self.path}: no {fmt} dataset file found (looked for {', '.join(preferred)}); files: {names}")


def _require(record: dict, key: str, where: str) -> Any:
    if not isinstance(record, dict):
        raise ExportFormatError(f"{where}: expected an object, got {type(record).__name__}")
    if key not in record:
        raise ExportFormatError(f"{where}: missing field {key!r}")
    return record[key]


# --------------------------------------------------------------------------------------------- CMDP

@dataclass
class CmdpPortrait:
    portrait_id: str
    distance_cm: float
    image: str
    landmarks: np.ndarray | None  # (55, 2) or None


@dataclass
class CmdpSubject:
    subject_id: str
    split: str
    portraits: list[CmdpPortrait]


@dataclass
class CmdpDataset:
    distances_cm: list[float]
    subjects: list[CmdpSubject]
    reorder: list[dict] = field(default_factory=list)


def load_cmdp(path: str | Path) -> CmdpDataset:
    src = ExportSource(path)
    name = src.dataset_file("cmdp", ["cmdp.json"])
    data = src.read_json(name)
    where = f"{src.path}/{name}"
    distances = [float(d) for d in _require(data, "distances_cm", where)]
    subjects = []
    n_points = None
    for i, subj in enumerate(_require(data, "subjects", where)):
        sw = f"{where}: subjects[{i}]"
        split = _require(subj, "split", sw)
        if split not in ("train", "test"):
            raise ExportFormatError(f"{sw}: split must be 'train' or 'test', got {split!r}")
        portraits = []
        for j, p in enumerate(_require(subj, "portraits", sw)):
            pw = f"{sw}.portraits[{j}]"
            raw = _require(p, "landmarks", pw)
            landmarks = None
            if raw is not None:
                landmarks = np.asarray(raw, dtype=float)
                if landmarks.ndim != 2 or landmarks.shape[1] != 2:
                    raise ExportFormatError(f"{pw}: landmarks must be [[x, y], ...], got shape {landmarks.shape}")
                if n_points is None:
                    n_points = landmarks.shape[0]
                elif landmarks.shape[0] != n_points:
                    raise ExportFormatError(
                        f"{pw}: {landmarks.shape[0]} landmarks where earlier portraits have {n_points}")
            portraits.append(CmdpPortrait(str(_require(p, "portrait_id", pw)),
                                          float(_require(p, "distance_cm", pw)),
                                          str(p.get("image", "")), landmarks))
        subjects.append(CmdpSubject(str(_require(subj, "subject_id", sw)), split, portraits))
    return CmdpDataset(distances, subjects, list(data.get("reorder", [])))


# ------------------------------------------------------------------------------------ LSP relative

@dataclass
class RelativeDepthImage:
    im_file: str
    keypoints: np.ndarray  # (J, 2)
    occluded: np.ndarray  # (J,) bool
    is_train: bool
    pairs: np.ndarray  # (P, 2) int: kp0, kp1
    labels: np.ndarray  # (P,) int: 1 = kp1 closer to the camera than kp0
    probs: np.ndarray  # (P,) float: P(label = 1)
    risks: np.ndarray  # (P,) float


@dataclass
class RelativeDepthDataset:
    joint_names: list[str]
    images: list[RelativeDepthImage]


def load_lsp_relative(path: str | Path) -> RelativeDepthDataset:
    src = ExportSource(path)
    name = src.dataset_file("lsp_relative", ["relative_depth_lsp_v1.json", "relative_depth.json"],
                            pattern_prefix="relative_depth")
    data = src.read_json(name)
    where = f"{src.path}/{name}"
    joint_names = [str(n) for n in _require(data, "joint_names", where)]
    n_joints = len(joint_names)
    if n_joints < 2:
        raise ExportFormatError(f"{where}: joint_names must list at least 2 joints")
    images = []
    for i, im in enumerate(_require(data, "images", where)):
        iw = f"{where}: images[{i}]"
        kps = np.asarray(_require(im, "keypoints", iw), dtype=float)
        if kps.shape != (2 * n_joints,):
            raise ExportFormatError(f"{iw}: keypoints must be {2 * n_joints} numbers (x0, y0, ...), "
                                    f"got shape {kps.shape}")
        occluded = np.asarray(im.get("occluded", [0] * n_joints), dtype=bool)
        if occluded.shape != (n_joints,):
            raise ExportFormatError(f"{iw}: occluded must have {n_joints} flags")
        anns = _require(im, "anns", iw)
        pairs = np.zeros((len(anns), 2), dtype=int)
        labels = np.zeros(len(anns), dtype=int)
        probs = np.zeros(len(anns))
        risks = np.zeros(len(anns))
        for k, ann in enumerate(anns):
            aw = f"{iw}.anns[{k}]"
            kp0, kp1 = int(_require(ann, "kp0", aw)), int(_require(ann, "kp1", aw))
            if not (0 <= kp0 < n_joints and 0 <= kp1 < n_joints) or kp0 == kp1:
                raise ExportFormatError(f"{aw}: kp0={kp0}, kp1={kp1} must be two different joints in "
                                        f"0..{n_joints - 1}")
            label = int(_require(ann, "label", aw))
            if label not in (0, 1):
                raise ExportFormatError(f"{aw}: label must be 0 or 1, got {label}")
            pairs[k] = kp0, kp1
            labels[k] = label
            probs[k] = float(ann.get("prob", label))
            risks[k] = float(ann.get("risk", 0.0))
        images.append(RelativeDepthImage(str(_require(im, "im_file", iw)), kps.reshape(n_joints, 2),
                                         occluded, bool(im.get("is_train", True)), pairs, labels, probs,
                                         risks))
    return RelativeDepthDataset(joint_names, images)


def load_truth_3d(path: str | Path) -> dict[str, np.ndarray]:
    """3D truth per image: JSON `{im_file: [[x, y, z], ...]}` or .npz with `im_file` and `joints_3d`.

    In an .npz, the names may also be under `imgname` and the joints under `S` (Human3.6M layout,
    where a fourth column is a confidence and is dropped).
    """
    path = Path(path)
    if not path.exists():
        raise ExportFormatError(f"3D truth file not found: {path}")
    if path.suffix == ".npz":
        data = np.load(path, allow_pickle=False)
        names_key = next((k for k in ("im_file", "imgname", "names") if k in data.files), None)
        joints_key = next((k for k in ("joints_3d", "S", "keypoints_3d") if k in data.files), None)
        if names_key is None or joints_key is None:
            raise ExportFormatError(f"{path}: .npz needs arrays 'im_file' and 'joints_3d'; has {data.files}")
        joints = np.asarray(data[joints_key], dtype=float)[..., :3]
        return {str(n): joints[i] for i, n in enumerate(data[names_key])}
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ExportFormatError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(raw, dict):
        raise ExportFormatError(f"{path}: expected {{im_file: [[x, y, z], ...]}}")
    out = {}
    for name, joints in raw.items():
        arr = np.asarray(joints, dtype=float)
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise ExportFormatError(f"{path}: {name!r} must be [[x, y, z], ...], got shape {arr.shape}")
        out[str(name)] = arr
    return out


# ------------------------------------------------------------------------------------------ CO_LSP

@dataclass
class CoLspDataset:
    keypoint_names: list[str]
    skeleton: list[tuple[int, int]]
    ids: np.ndarray  # (N,)
    images: list[str]
    keypoints_2d: np.ndarray  # (N, J, 2)
    keypoints_3d: np.ndarray | None  # (N, J, 3) when every annotation has them
    visibility: np.ndarray  # (N, J)
    angle_avg: np.ndarray  # (N,) degrees in [0, 360)
    angle_dev: np.ndarray  # (N,)
    activity: list[str]


def load_co_lsp(path: str | Path) -> CoLspDataset:
    src = ExportSource(path)
    name = src.dataset_file("co_lsp", ["CO_LSP_train2016.json", "co_lsp.json"], pattern_prefix="CO_LSP")
    data = src.read_json(name)
    where = f"{src.path}/{name}"
    names = [str(n) for n in _require(data, "keypoints", where)]
    n_joints = len(names)
    skeleton = [(int(a), int(b)) for a, b in data.get("skeleton", [])]
    anns = _require(data, "annotations", where)
    if not anns:
        raise ExportFormatError(f"{where}: no annotations")
    kp2, kp3, vis, ids, ims, avg, dev, act = [], [], [], [], [], [], [], []
    for i, ann in enumerate(anns):
        aw = f"{where}: annotations[{i}]"
        k2 = np.asarray(_require(ann, "2d_keypoints", aw), dtype=float)
        if k2.shape != (2 * n_joints,):
            raise ExportFormatError(f"{aw}: 2d_keypoints must be {2 * n_joints} numbers, got {k2.shape}")
        kp2.append(k2.reshape(n_joints, 2))
        k3 = np.asarray(ann.get("3d_keypoints", []), dtype=float)
        if k3.size not in (0, 3 * n_joints):
            raise ExportFormatError(f"{aw}: 3d_keypoints must be empty or {3 * n_joints} numbers")
        kp3.append(k3.reshape(n_joints, 3) if k3.size else None)
        v = np.asarray(ann.get("visibility", [1] * n_joints), dtype=float)
        vis.append(v if v.shape == (n_joints,) else np.ones(n_joints))
        ids.append(ann.get("id", i))
        ims.append(str(ann.get("image", "")))
        avg.append(float(_require(ann, "angle_avg", aw)) % 360.0)
        dev.append(float(ann.get("angle_dev", 0.0)))
        act.append(str(ann.get("activity", "") or ""))
    has_3d = all(k is not None for k in kp3)
    return CoLspDataset(names, skeleton, np.asarray(ids), ims, np.stack(kp2),
                        np.stack(kp3) if has_3d else None, np.stack(vis), np.asarray(avg),
                        np.asarray(dev), act)


# ------------------------------------------------------------------------------------------ COCO-a

@dataclass
class CocoaDataset:
    levels: dict[int, list[dict]]  # agreement level k -> records chosen by at least k workers
    actions: dict[int, dict]  # Visual VerbNet action id -> {id, name, category}
    adverbs: dict[int, dict]
    interactions: Any | None


def load_cocoa(path: str | Path) -> CocoaDataset:
    src = ExportSource(path)
    name = src.dataset_file("cocoa", ["cocoa.json"], pattern_prefix="cocoa")
    data = src.read_json(name)
    where = f"{src.path}/{name}"
    levels: dict[int, list[dict]] = {}
    for key, records in _require(data, "annotations", where).items():
        try:
            level = int(key)
        except ValueError:
            raise ExportFormatError(f"{where}: annotation level keys must be '1', '2', '3'; got {key!r}") from None
        parsed = []
        for i, rec in enumerate(records):
            rw = f"{where}: annotations[{key!r}][{i}]"
            parsed.append({
                "id": int(_require(rec, "id", rw)),
                "image_id": int(_require(rec, "image_id", rw)),
                "subject_id": int(_require(rec, "subject_id", rw)),
                "object_id": int(_require(rec, "object_id", rw)),
                "visual_actions": [int(a) for a in _require(rec, "visual_actions", rw)],
                "visual_adverbs": [int(a) for a in _require(rec, "visual_adverbs", rw)],
            })
        levels[level] = parsed
    if not src.has("visual_verbnet.json"):
        raise ExportFormatError(f"{src.path}: visual_verbnet.json must ship beside {name}")
    vvn = src.read_json("visual_verbnet.json")
    actions = {int(a["id"]): a for a in _require(vvn, "visual_actions", "visual_verbnet.json")}
    adverbs = {int(a["id"]): a for a in _require(vvn, "visual_adverbs", "visual_verbnet.json")}
    interactions = src.read_json("interactions.json") if src.has("interactions.json") else None
    return CocoaDataset(levels, actions, adverbs, interactions)


def load_coco_object_categories(path: str | Path) -> dict[int, str]:
    """COCO annotation id -> category name, from a COCO instances file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ExportFormatError(f"cannot read COCO instances file {path}: {exc}") from None
    names = {int(c["id"]): str(c["name"]) for c in _require(data, "categories", str(path))}
    return {int(a["id"]): names.get(int(a["category_id"]), str(a["category_id"]))
            for a in _require(data, "annotations", str(path))}
