"""`keypoints`: click every body part of one person, in order, and say whether each is visible.

Answers use COCO's coding so that they merge and export without translation: `[x, y, v]` per
part with v = 0 (not in the image; x = y = 0), 1 (in the image but occluded: click the best
guess), 2 (visible). The skeleton, the part names and the left/right flip are COCO's unless a
payload names its own.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

from pydantic import Field, field_validator, model_validator

from annotation_tasks.base import AnswerInvalid, Image, PayloadModel, StrictModel, TaskKind
from annotation_tasks.forms import VISIBILITY_OPTIONS, FormField, number_text
from annotation_tasks.review import BLUE, GREEN, WHITE, draw_region, json_summary

COCO_KEYPOINT_NAMES: tuple[str, ...] = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hip", "right_hip", "left_knee",
    "right_knee", "left_ankle", "right_ankle",
)
#: Limbs as COCO's `person` category writes them: pairs of 1-based keypoint indexes.
COCO_SKELETON: tuple[tuple[int, int], ...] = (
    (16, 14), (14, 12), (17, 15), (15, 13), (12, 13), (6, 12), (7, 13), (6, 7), (6, 8), (7, 9),
    (8, 10), (9, 11), (2, 3), (1, 2), (1, 3), (2, 4), (3, 5), (4, 6), (5, 7),
)
#: Per-keypoint OKS constants of the COCO keypoint challenge (sigma, not 2·sigma).
COCO_SIGMAS: tuple[float, ...] = (
    .026, .025, .025, .035, .035, .079, .079, .072, .072, .062, .062, .107, .107, .087, .087, .089, .089,
)

NOT_IN_IMAGE, OCCLUDED, VISIBLE = 0, 1, 2
#: The fields of a COCO image record that a task keeps beside its url, so that the export writes the
#: image as COCO does (coco-analyze reads `coco_url`).
COCO_IMAGE_FIELDS: tuple[str, ...] = ("file_name", "coco_url", "flickr_url", "license", "date_captured")

INSTRUCTIONS = (
    "Click each body part of the highlighted person, in the order asked. If the part is hidden "
    "(behind an object, another person or the person's own body) but you can tell where it is, "
    "mark it occluded and click your best guess. If it is outside the photo, skip it. Drag a "
    "point to correct it. 'Left' and 'right' are the person's own left and right."
)


def flip_index(names: list[str] | tuple[str, ...]) -> list[int]:
    """For each part, the index of its mirror part (left_x <-> right_x; itself when unpaired)."""
    position = {name: i for i, name in enumerate(names)}
    out = []
    for i, name in enumerate(names):
        if name.startswith("left_"):
            mirror = "right_" + name[5:]
        elif name.startswith("right_"):
            mirror = "left_" + name[6:]
        else:
            mirror = name
        out.append(position.get(mirror, i))
    return out


class KeypointsPayload(PayloadModel):
    image: Image
    bbox: tuple[float, float, float, float]
    segmentation: list[list[float]] | None = None
    keypoint_names: list[str] | None = Field(default=None, min_length=1, max_length=100)
    #: pairs of 1-based indexes into keypoint_names (COCO's convention); None: COCO's skeleton
    skeleton: list[tuple[int, int]] | None = Field(default=None, max_length=500)
    ann_id: int | None = None

    @field_validator("bbox")
    @classmethod
    def _bbox_is_a_box(cls, bbox):
        if not all(math.isfinite(v) for v in bbox):
            raise ValueError("bbox must be finite numbers")
        if bbox[2] <= 0 or bbox[3] <= 0:
            raise ValueError("bbox width and height must be > 0")
        return bbox

    @field_validator("segmentation")
    @classmethod
    def _polygons(cls, polygons):
        for poly in polygons or []:
            if len(poly) < 6 or len(poly) % 2 or not all(math.isfinite(v) for v in poly):
                raise ValueError("each polygon needs an even number (>= 6) of finite coordinates")
        return polygons

    @model_validator(mode="after")
    def _skeleton_names_parts(self) -> "KeypointsPayload":
        names = self.names()
        if len(set(names)) != len(names):
            raise ValueError("keypoint_names must be distinct")
        if self.skeleton is not None:
            for a, b in self.skeleton:
                if not (1 <= a <= len(names) and 1 <= b <= len(names)) or a == b:
                    raise ValueError(f"skeleton pairs must be two different 1-based indexes in [1, {len(names)}]")
        elif self.keypoint_names is not None and list(self.keypoint_names) != list(COCO_KEYPOINT_NAMES):
            raise ValueError("a payload with its own keypoint_names must give its skeleton too")
        return self

    def names(self) -> list[str]:
        return list(self.keypoint_names) if self.keypoint_names is not None else list(COCO_KEYPOINT_NAMES)

    def limbs(self) -> list[tuple[int, int]]:
        return [(a, b) for a, b in self.skeleton] if self.skeleton is not None else list(COCO_SKELETON)


class KeypointsAnswer(StrictModel):
    #: one [x, y, v] per part, in the payload's order
    keypoints: list[tuple[float, float, int]] = Field(max_length=100)

    @field_validator("keypoints")
    @classmethod
    def _finite(cls, points):
        for i, (x, y, _) in enumerate(points):
            if not (math.isfinite(x) and math.isfinite(y)):
                raise ValueError(f"keypoint {i} has a coordinate that is not a finite number")
        return points


def check_answer(payload: KeypointsPayload, answer: KeypointsAnswer) -> None:
    names = payload.names()
    if len(answer.keypoints) != len(names):
        raise AnswerInvalid(f"keypoints must have one [x, y, v] per part: {len(names)}, got "
                            f"{len(answer.keypoints)}", "keypoints")
    width, height = payload.image.width, payload.image.height
    for i, (x, y, v) in enumerate(answer.keypoints):
        field = f"keypoints[{i}]"
        if v not in (NOT_IN_IMAGE, OCCLUDED, VISIBLE):
            raise AnswerInvalid(f"{names[i]}: v must be 0 (not in the image), 1 (occluded) or 2 (visible), "
                                f"got {v}", field)
        if v == NOT_IN_IMAGE and (x != 0 or y != 0):
            raise AnswerInvalid(f"{names[i]} is marked not in the image (v = 0) so x, y must be 0, 0", field)
        if v != NOT_IN_IMAGE and not (0 <= x <= width and 0 <= y <= height):
            raise AnswerInvalid(f"{names[i]} at ({x:g}, {y:g}) is outside the {width}x{height} image", field)


def summarize_answer(answer: dict, payload: dict | None) -> str:
    points = answer.get("keypoints") or []
    return f"{sum(1 for p in points if len(p) == 3 and p[2] > 0)} of {len(points)} parts placed"


def summarize_result(record: dict, payload: dict | None) -> str:
    if "keypoints" not in record:
        return json_summary(record)
    placed = summarize_answer(record, payload)
    return placed + ("" if record.get("max_risk") is None else f", worst part's risk {record['max_risk']:.2f}")


def result_confidence(record: dict) -> float | None:
    """1 − the risk of the least sure part (a per-part `risk` list is no one number)."""
    if record.get("max_risk") is not None:
        return max(0.0, 1.0 - float(record["max_risk"]))
    risk = record.get("risk")
    if isinstance(risk, list) and risk:
        return max(0.0, 1.0 - max(float(r) for r in risk))
    return None


def review_scene(scene: dict, payload: dict, answers: list[dict], record: dict) -> None:
    """The person's box, every worker's clicks (small, white) and the consolidated parts (green)."""
    scale = scene["scale"]
    if payload.get("bbox"):
        draw_region(scene, {"bbox": payload["bbox"]}, stroke=BLUE, fill="none", opacity=0, width=2)
    for a in answers:
        for x, y, v in a.get("keypoints") or []:
            if v > 0:
                scene["circles"].append({"x": x, "y": y, "r": 2.5 * scale, "stroke": WHITE, "fill": "none",
                                         "width": 1 * scale})
    for x, y, v in record.get("keypoints") or []:
        if v > 0:
            scene["circles"].append({"x": x, "y": y, "r": 4 * scale, "stroke": GREEN, "fill": GREEN,
                                     "width": 1 * scale})
    if answers:
        scene["legend"].append({"colour": WHITE, "text": "a worker's click"})
    if record.get("keypoints"):
        scene["legend"].append({"colour": GREEN, "text": "consolidated part"})


def _part_names(payload: dict) -> list[str]:
    return list(payload.get("keypoint_names") or COCO_KEYPOINT_NAMES)


def answer_form(payload: dict, answer: dict | None) -> list[FormField]:
    """A table: each part's x and y (image pixels) and whether it is visible, occluded or not in the image."""
    names = _part_names(payload)
    points = (answer or {}).get("keypoints") or []
    rows = [[number_text(p[0]), number_text(p[1]), str(int(p[2]))] if int(p[2]) else ["", "", "0"]
            for p in points[:len(names)]]
    rows += [["", "", "0"]] * (len(names) - len(rows))
    image = payload.get("image") or {}
    return [FormField("keypoints", f"Parts (x from 0 to {image.get('width')}, y from 0 to {image.get('height')})",
                      "keypoints", VISIBILITY_OPTIONS, rows, cast="float", minimum=0,
                      rows=tuple(n.replace("_", " ") for n in names))]


def result_as_answer(record: dict, payload: dict) -> dict | None:
    points = record.get("keypoints")
    return {"keypoints": [[float(x), float(y), int(v)] for x, y, v in points]} if points else None


def correction_fields(answer: dict, payload: dict, record: dict) -> dict:
    """The author's points (the export then drops the crowd's per-part risk, which says nothing of them)."""
    return {"keypoints": [[float(x), float(y), int(v)] for x, y, v in answer["keypoints"]]}


KIND = TaskKind(
    name="keypoints",
    title="Click the body parts of this person",
    payload_model=KeypointsPayload,
    answer_model=KeypointsAnswer,
    check_answer=check_answer,
    template="tasks/keypoints.html",
    default_method="part_clicks",
    answer_type="keypoints",
    instructions=INSTRUCTIONS,
    export_format="coco_keypoints",
    summarize_answer=summarize_answer,
    summarize_result=summarize_result,
    result_confidence=result_confidence,
    review_scene=review_scene,
    override_hint='{"keypoints": [[120.0, 80.0, 2], [0, 0, 0]]}',
    answer_form=answer_form,
    result_as_answer=result_as_answer,
    correction_fields=correction_fields,
    risk_per_part=True,
    diagnoses_pose_errors=True,
    ordered_fields=("keypoints",),
)


def generate_tasks(persons, *, image_url="{file_name}", min_area: float = 32 ** 2,
                   keypoint_names=None, skeleton=None) -> list[dict]:
    """One task per person record (`{"image", "bbox", "segmentation"?, "ann_id"?, "area"?}`: COCO
    annotations joined with their image, or pose records). Persons smaller than `min_area` (the box
    area unless the record has `area`) are left out: COCO does not label keypoints on them."""
    from annotation_tasks.base import image_payload

    payloads = []
    for person in persons:
        bbox = [float(v) for v in person["bbox"]]
        area = float(person.get("area") or bbox[2] * bbox[3])
        if area < min_area or bbox[2] <= 0 or bbox[3] <= 0:
            continue
        payload: dict[str, Any] = {"image": {**image_payload(person["image"], image_url),
                             **{k: person["image"][k] for k in COCO_IMAGE_FIELDS if k in person["image"]}},
                   "bbox": bbox}
        seg = person.get("segmentation")
        if isinstance(seg, list) and seg:  # polygons only; RLE crowd masks are not persons to click
            payload["segmentation"] = [[float(v) for v in poly] for poly in seg]
        if person.get("ann_id") is not None:
            payload["ann_id"] = int(person["ann_id"])
        if keypoint_names is not None:
            payload["keypoint_names"] = list(keypoint_names)
            payload["skeleton"] = [list(p) for p in skeleton]
        KeypointsPayload.model_validate(payload)
        payloads.append(payload)
    return payloads


def persons_from_coco(coco: dict, *, category: str = "person") -> list[dict]:
    """Person records of a COCO file (non-crowd annotations of `category`), by (image id, ann id)."""
    images = {img["id"]: img for img in coco["images"]}
    cat_ids = {c["id"] for c in coco.get("categories", []) if c.get("name") == category}
    out = []
    for ann in sorted(coco["annotations"], key=lambda a: (a["image_id"], a["id"])):
        if ann.get("category_id") in cat_ids and not ann.get("iscrowd"):
            out.append({"image": dict(images[ann["image_id"]]), "bbox": ann["bbox"], "area": ann.get("area"),
                        "segmentation": ann.get("segmentation"), "ann_id": ann["id"]})
    return out


def external_id(payload: dict) -> str:
    """"<image id>_<ann id>": one task per person."""
    image = payload["image"].get("coco_image_id", payload["image"]["url"])
    subject = payload.get("ann_id")
    if subject is None:
        subject = ",".join(f"{v:g}" for v in payload["bbox"])
    return f"{image}_{subject}"


#: Gold keypoints are matched when the answer's mean part agreement (OKS-style, COCO sigmas on the
#: box's scale, visibility required to agree) reaches this value.
GOLD_MIN_AGREEMENT = 0.5


def answers_agree(answer: dict, gold: dict, scale: float | None = None) -> bool:
    """Part-by-part agreement of a worker's clicks with gold: a part counts when both mark it absent, or
    both place it and the click is close on the scale of the person (COCO's per-part sigmas)."""
    import math

    given, truth = answer["keypoints"], gold["keypoints"]
    if len(given) != len(truth):
        return False
    placed = [(x, y) for x, y, v in truth if v > 0]
    if scale is None:
        if len(placed) >= 2:
            xs, ys = [p[0] for p in placed], [p[1] for p in placed]
            scale = max(math.hypot(max(xs) - min(xs), max(ys) - min(ys)), 1.0)
        else:
            scale = 100.0
    sigmas = COCO_SIGMAS if len(truth) == len(COCO_SIGMAS) else [0.07] * len(truth)
    scores = []
    for (x, y, v), (gx, gy, gv), sigma in zip(given, truth, sigmas):
        if (v > 0) != (gv > 0):
            scores.append(0.0)
        elif gv == 0:
            scores.append(1.0)
        else:
            d2 = (x - gx) ** 2 + (y - gy) ** 2
            scores.append(math.exp(-d2 / (2 * scale ** 2 * (2 * sigma) ** 2)))
    return sum(scores) / len(scores) >= GOLD_MIN_AGREEMENT


KIND = dataclasses.replace(KIND, generate_tasks=generate_tasks, answers_agree=answers_agree)
