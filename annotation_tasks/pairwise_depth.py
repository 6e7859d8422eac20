"""`pairwise_depth`: which of two body parts is closer to the camera (relative-depth study)."""
from __future__ import annotations

import dataclasses
from typing import Literal

from pydantic import Field, model_validator

from annotation_tasks.base import AnswerInvalid, Image, PayloadModel, StrictModel, TaskKind
from annotation_tasks.forms import FormField
from annotation_tasks.review import GREEN, PINK, json_summary

INSTRUCTIONS = (
    "Imagine you are holding the camera. Select which body part in the target image is closer "
    "to you."
)


class PairwiseDepthPayload(PayloadModel):
    image: Image
    keypoints: list[tuple[float, float]] = Field(min_length=2, max_length=200)
    keypoint_names: list[str] = Field(min_length=2, max_length=200)
    pair: tuple[int, int]

    @model_validator(mode="after")
    def _pair_indexes_keypoints(self) -> "PairwiseDepthPayload":
        if len(self.keypoint_names) != len(self.keypoints):
            raise ValueError("keypoint_names and keypoints must have the same length")
        a, b = self.pair
        n = len(self.keypoints)
        if not (0 <= a < n and 0 <= b < n):
            raise ValueError(f"pair indexes must be in [0, {n})")
        if a == b:
            raise ValueError("pair must name two different keypoints")
        return self


class PairwiseDepthAnswer(StrictModel):
    closer: Literal[0, 1] = Field(description="0: pair[0] is closer; 1: pair[1] is closer")


def check_answer(payload: PairwiseDepthPayload, answer: PairwiseDepthAnswer) -> None:
    # The schema already limits `closer` to {0, 1}; nothing in the payload narrows it further.
    if answer.closer not in (0, 1):  # pragma: no cover - guarded by the schema
        raise AnswerInvalid("closer must be 0 or 1", "closer")


def binary_label(answer: dict) -> int:
    """The vote as consolidation sees it: 1 when the second keypoint of the pair is closer."""
    return int(answer["closer"])


def _part_name(payload: dict | None, which: int) -> str:
    names = (payload or {}).get("keypoint_names") or []
    pair = (payload or {}).get("pair") or [0, 1]
    if which in (0, 1) and len(pair) == 2 and len(names) > max(pair):
        return names[pair[which]].replace("_", " ")
    return f"part {which + 1}"


def summarize_answer(answer: dict, payload: dict | None) -> str:
    return f"{_part_name(payload, binary_label(answer))} closer" if "closer" in answer else json_summary(answer)


def summarize_result(record: dict, payload: dict | None) -> str:
    if record.get("label") is None:
        return json_summary(record)
    return f"{_part_name(payload, int(record['label']))} closer"


def result_confidence(record: dict) -> float | None:
    return None if record.get("risk") is None else 1.0 - float(record["risk"])


def review_scene(scene: dict, payload: dict, answers: list[dict], record: dict) -> None:
    """The pair's two parts, each ringed in its colour (thicker: the consolidated one) with its votes."""
    points = payload.get("keypoints", [])
    names = payload.get("keypoint_names", [])
    pair = payload.get("pair", [0, 1])
    scale, n = scene["scale"], len(answers)
    votes = [sum(1 for a in answers if binary_label(a) == i) for i in (0, 1)]
    for i, colour in zip((0, 1), (GREEN, PINK)):
        x, y = points[pair[i]]
        chosen = record.get("label") == i
        scene["circles"].append({"x": x, "y": y, "r": 11 * scale, "stroke": colour, "fill": "none",
                                 "width": (5 if chosen else 3) * scale})
        scene["texts"].append({"x": x + 12 * scale, "y": y + 4 * scale, "size": 16 * scale, "fill": colour,
                               "text": f"{votes[i]}/{n}"})
        label = names[pair[i]].replace("_", " ") if len(names) > pair[i] else f"part {i + 1}"
        scene["legend"].append({"colour": colour, "text": f"{label}: {votes[i]} of {n} votes"
                                + (" — consolidated" if chosen else "")})


def answer_form(payload: dict, answer: dict | None) -> list[FormField]:
    options = tuple((str(i), f"{_part_name(payload, i)} closer") for i in (0, 1))
    value = str(binary_label(answer)) if answer and "closer" in answer else None
    return [FormField("closer", "Which part is closer to the camera", "select", options, value)]


def result_as_answer(record: dict, payload: dict) -> dict | None:
    return None if record.get("label") is None else {"closer": int(record["label"])}


def correction_fields(answer: dict, payload: dict, record: dict) -> dict:
    """The author is sure: the label, its probability (of the second part being closer) and no risk."""
    label = binary_label(answer)
    return {"label": label, "prob": float(label), "risk": 0.0}


def agreement_units(tasks: list, votes: list, payloads: dict) -> tuple[list, list, str]:
    """Units: the tasks; values: the part chosen as closer."""
    return list(tasks), [int(v) for v in votes], "nominal"


KIND = TaskKind(
    name="pairwise_depth",
    title="Which body part is closer to the camera?",
    payload_model=PairwiseDepthPayload,
    answer_model=PairwiseDepthAnswer,
    check_answer=check_answer,
    template="tasks/pairwise_depth.html",
    default_method="online",
    answer_type="binary",
    instructions=INSTRUCTIONS,
    vote=binary_label,
    export_format="lsp_relative",
    summarize_answer=summarize_answer,
    summarize_result=summarize_result,
    result_confidence=result_confidence,
    review_scene=review_scene,
    agreement_units=agreement_units,
    agreement_note="units: tasks; values: the part chosen as closer",
    plots=("votes", "risk", "skills"),
    override_hint='{"label": 1}',
    answer_form=answer_form,
    result_as_answer=result_as_answer,
    correction_fields=correction_fields,
)


def generate_tasks(
    poses,
    *,
    pairs_per_pose: int = 5,
    seed: int = 0,
    image_url="{file_name}",
    require_visible: bool = True,
) -> list[dict]:
    """Up to `pairs_per_pose` distinct keypoint pairs per pose, both keypoints labelled (and visible
    unless `require_visible=False`); which one is `kp0` is drawn too, so that the first button is not
    always the lower index.

    The draw for pose i depends only on (seed, i), so adding poses at the end keeps earlier tasks.
    """
    import itertools
    import random

    from annotation_tasks.base import image_payload, labelled_indexes

    if pairs_per_pose < 1:
        raise ValueError("pairs_per_pose must be >= 1")
    payloads = []
    for index, pose in enumerate(poses):
        eligible = labelled_indexes(pose, require_visible)
        candidates = list(itertools.combinations(eligible, 2))
        if not candidates:
            continue
        rng = random.Random(f"pairwise_depth/{seed}/{index}")
        chosen = rng.sample(candidates, min(pairs_per_pose, len(candidates)))
        image = image_payload(pose["image"], image_url)
        keypoints = [[float(x), float(y)] for x, y in pose["keypoints"]]
        for a, b in chosen:
            pair = [a, b] if rng.random() < 0.5 else [b, a]
            payload = {
                "image": image,
                "keypoints": keypoints,
                "keypoint_names": list(pose["keypoint_names"]),
                "pair": pair,
                "visibility": list(pose["visibility"]),
                "pose_index": index,  # the export joins the pair to its pose (and image id, split) by it
            }
            if pose.get("bbox") is not None:
                payload["bbox"] = [float(v) for v in pose["bbox"]]
            if pose.get("ann_id") is not None:
                payload["ann_id"] = pose["ann_id"]
            payloads.append(payload)
    return payloads


def external_id(payload: dict) -> str:
    """"<image id>_<kp0>,<kp1>", the relative-depth release's `original_id`."""
    image = payload["image"].get("coco_image_id", payload["image"]["url"])
    subject = f"_{payload['ann_id']}" if payload.get("ann_id") is not None else ""
    return f"{image}{subject}_{payload['pair'][0]},{payload['pair'][1]}"


# The kind was declared above the generator; attach it without touching the contract fields.
KIND = dataclasses.replace(KIND, generate_tasks=generate_tasks)
