"""`orientation`: the pan angle of a person's torso with respect to the camera (movemes study).

Convention (viewed from above, counter-clockwise): 0 = facing the camera, 90 = facing the image's
right, 180 = facing away, 270 = facing the image's left. Angles are in [0, 360).
"""
from __future__ import annotations

import math
from typing import Any, Iterable, Mapping

from pydantic import Field, model_validator

from annotation_tasks.base import (
    AnswerInvalid,
    Image,
    ImageUrl,
    PayloadModel,
    StrictModel,
    TaskKind,
    image_payload,
    labelled_indexes,
)
from annotation_tasks.forms import FormField, number_text
from annotation_tasks.review import BLUE, draw_region, json_summary

INSTRUCTIONS = (
    "Turn the dial until the little figure faces the same way as the person's torso: 0 is facing "
    "you (the camera), 90 facing the image's right, 180 facing away, 270 facing the image's left."
)


class OrientationPayload(PayloadModel):
    image: Image
    bbox: tuple[float, float, float, float] | None = None
    keypoints: list[tuple[float, float]] | None = Field(default=None, max_length=200)
    keypoint_names: list[str] | None = Field(default=None, max_length=200)

    @model_validator(mode="after")
    def _names_match(self) -> "OrientationPayload":
        if self.bbox is not None and not all(math.isfinite(v) for v in self.bbox):
            raise ValueError("bbox must be finite numbers")
        if self.keypoint_names is not None and (
            self.keypoints is None or len(self.keypoints) != len(self.keypoint_names)
        ):
            raise ValueError("keypoint_names and keypoints must have the same length")
        return self


class OrientationAnswer(StrictModel):
    angle_deg: float


def check_answer(payload: OrientationPayload, answer: OrientationAnswer) -> None:
    angle = answer.angle_deg
    if not math.isfinite(angle):
        raise AnswerInvalid("angle_deg must be a finite number", "angle_deg")
    if not 0.0 <= angle < 360.0:
        raise AnswerInvalid(f"angle_deg must be in [0, 360), got {angle!r}", "angle_deg")


def generate_tasks(
    poses: Iterable[Mapping[str, Any]],
    *,
    image_url: ImageUrl = "{file_name}",
    margin: float = 0.1,
) -> list[dict]:
    """One payload per pose: its labelled keypoints and a box (the pose's own, or the keypoints'
    tight box grown by `margin` of its size on each side) so that the page can say which person."""
    payloads = []
    for pose in poses:
        idx = labelled_indexes(pose, require_visible=False)
        payload: dict[str, Any] = {"image": image_payload(pose["image"], image_url)}
        if idx:
            payload["keypoints"] = [[float(pose["keypoints"][i][0]), float(pose["keypoints"][i][1])] for i in idx]
            payload["keypoint_names"] = [pose["keypoint_names"][i] for i in idx]
        if pose.get("bbox") is not None:
            payload["bbox"] = [float(v) for v in pose["bbox"]]
        elif idx:
            xs = [p[0] for p in payload["keypoints"]]
            ys = [p[1] for p in payload["keypoints"]]
            w, h = max(xs) - min(xs), max(ys) - min(ys)
            payload["bbox"] = [min(xs) - margin * w, min(ys) - margin * h, (1 + 2 * margin) * w, (1 + 2 * margin) * h]
        if pose.get("ann_id") is not None:
            payload["ann_id"] = pose["ann_id"]
        payloads.append(payload)
    return payloads


#: A gold angle is matched when the answer is within this many degrees (circularly).
GOLD_TOLERANCE_DEG = 22.5


def answers_agree(answer: dict, gold: dict) -> bool:
    diff = abs(float(answer["angle_deg"]) - float(gold["angle_deg"])) % 360.0
    return min(diff, 360.0 - diff) <= GOLD_TOLERANCE_DEG


def angle_vote(answer: dict) -> float:
    return float(answer["angle_deg"])


def vote_spread(angles: list) -> float:
    """Circular standard deviation (degrees) of one task's angles."""
    from consolidation import circular_std

    return circular_std([float(a) for a in angles])


def summarize_answer(answer: dict, payload: dict | None) -> str:
    return f"{angle_vote(answer):.0f}°" if "angle_deg" in answer else json_summary(answer)


def summarize_result(record: dict, payload: dict | None) -> str:
    if record.get("angle_avg") is None:
        return json_summary(record)
    return f"{record['angle_avg']:.0f}° ± {record.get('angle_dev', 0):.0f}°"


def result_confidence(record: dict) -> float | None:
    return None if record.get("angle_dev") is None else max(0.0, 1.0 - float(record["angle_dev"]) / 90.0)


def _ray(angle: float, length: float) -> tuple[float, float]:
    # 0 = facing the camera (down on the dial, towards the viewer), 90 = facing the image's right.
    rad = math.radians(angle)
    return 100 + length * math.sin(rad), 100 + length * math.cos(rad)


def review_scene(scene: dict, payload: dict, answers: list[dict], record: dict) -> None:
    """The person's box, and a dial with every worker's angle and the consolidated mean."""
    if payload.get("bbox"):
        draw_region(scene, {"bbox": payload["bbox"]}, stroke=BLUE, fill="none", opacity=0, width=2)
    dial: dict[str, Any] = {"rays": [], "mean": None}
    for a in answers:
        if "angle_deg" in a:
            x, y = _ray(angle_vote(a), 80)
            dial["rays"].append({"x": x, "y": y, "text": f"{angle_vote(a):.0f}°"})
    if record.get("angle_avg") is not None:
        x, y = _ray(float(record["angle_avg"]), 88)
        dial["mean"] = {"x": x, "y": y, "text": f"{record['angle_avg']:.0f}°"}
    scene["dial"] = dial


def answer_form(payload: dict, answer: dict | None) -> list[FormField]:
    # Two decimals, and 359.996 shown as 0, not as 360 (outside [0, 360)).
    value = number_text(round(float(answer["angle_deg"]), 2) % 360.0) if answer and "angle_deg" in answer else None
    return [FormField("angle_deg", "Angle of the torso (degrees: 0 facing the camera, 90 the image's right, "
                      "180 away, 270 the image's left)", "number", value=value, cast="float",
                      minimum=0, maximum=359.99)]


def result_as_answer(record: dict, payload: dict) -> dict | None:
    return None if record.get("angle_avg") is None else {"angle_deg": float(record["angle_avg"]) % 360.0}


def correction_fields(answer: dict, payload: dict, record: dict) -> dict:
    """The mean angle; the workers' spread (`angle_dev`) stays what they gave."""
    return {"angle_avg": angle_vote(answer)}


KIND = TaskKind(
    name="orientation",
    title="Which way is this person facing?",
    payload_model=OrientationPayload,
    answer_model=OrientationAnswer,
    check_answer=check_answer,
    template="tasks/orientation.html",
    default_method="circular",
    answer_type="angle",
    instructions=INSTRUCTIONS,
    generate_tasks=generate_tasks,
    answers_agree=answers_agree,
    vote=angle_vote,
    export_format="co_lsp",
    summarize_answer=summarize_answer,
    summarize_result=summarize_result,
    result_confidence=result_confidence,
    review_scene=review_scene,
    vote_spread=vote_spread,
    vote_field="angle_deg",
    agreement_note="angles are circular: agreement is the spread of each task's angles (below)",
    plots=("spread",),
    override_hint='{"angle_avg": 90.0}',
    answer_form=answer_form,
    result_as_answer=result_as_answer,
    correction_fields=correction_fields,
)
