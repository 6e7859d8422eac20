"""`portrait_reorder`: sort portraits of one person from nearest to farthest (CMDP study)."""
from __future__ import annotations

import random
from typing import Any, Iterable, Mapping

from pydantic import Field, model_validator

from annotation_tasks.base import (
    AnswerInvalid,
    ImageUrl,
    PayloadModel,
    StrictModel,
    TaskKind,
    first_duplicate,
    resolve_url,
)
from annotation_tasks.forms import FormField
from annotation_tasks.review import json_summary, media_href

INSTRUCTIONS = (
    "These portraits show the same person photographed from different distances. Drag them into "
    "order, from the nearest (left) to the farthest (right)."
)
MIN_PORTRAITS, MAX_PORTRAITS = 2, 12


class Portrait(PayloadModel):
    portrait_id: str = Field(min_length=1, max_length=200)
    url: str = Field(min_length=1, max_length=2048)


class PortraitReorderPayload(PayloadModel):
    subject_id: str = Field(min_length=1, max_length=200)
    portraits: list[Portrait] = Field(min_length=MIN_PORTRAITS, max_length=MAX_PORTRAITS)

    @model_validator(mode="after")
    def _ids_unique(self) -> "PortraitReorderPayload":
        dup = first_duplicate(p.portrait_id for p in self.portraits)
        if dup is not None:
            raise ValueError(f"portrait_id {dup!r} appears twice")
        return self


class PortraitReorderAnswer(StrictModel):
    order: list[str] = Field(max_length=MAX_PORTRAITS)


def check_answer(payload: PortraitReorderPayload, answer: PortraitReorderAnswer) -> None:
    ids = [p.portrait_id for p in payload.portraits]
    offered, placed = set(ids), set(answer.order)
    dup = first_duplicate(answer.order)
    if dup is not None:
        raise AnswerInvalid(f"portrait {dup!r} is placed twice", "order")
    unknown = [p for p in answer.order if p not in offered]
    if unknown:
        raise AnswerInvalid(f"portraits {unknown} are not in this task", "order")
    missing = [p for p in ids if p not in placed]
    if missing:
        raise AnswerInvalid(f"portraits {missing} are missing from the order", "order")


def generate_tasks(
    series: Iterable[Mapping[str, Any]],
    *,
    seed: int = 0,
    image_url: ImageUrl = "{image}",
) -> list[dict]:
    """One payload per subject, portraits shuffled with a seed (never shown already sorted).

    `series` are CMDP subject records (`exports.load_cmdp_series`): `{subject_id, portraits:
    [{portrait_id, image, distance_cm}, ...]}`. Distances stay out of the payload: the page must
    not leak the answer. The shuffle of a subject depends only on (seed, subject_id).
    """
    payloads = []
    for subject in series:
        portraits = list(subject["portraits"])
        if not MIN_PORTRAITS <= len(portraits) <= MAX_PORTRAITS:
            raise ValueError(
                f"subject {subject['subject_id']!r} has {len(portraits)} portraits; "
                f"a task shows {MIN_PORTRAITS} to {MAX_PORTRAITS}"
            )
        truth = [p["portrait_id"] for p in sorted(portraits, key=lambda p: p["distance_cm"])]
        rng = random.Random(f"portrait_reorder/{seed}/{subject['subject_id']}")
        rng.shuffle(portraits)
        if [p["portrait_id"] for p in portraits] == truth:
            portraits = portraits[1:] + portraits[:1]
        payloads.append(
            {
                "subject_id": str(subject["subject_id"]),
                "portraits": [
                    {"portrait_id": str(p["portrait_id"]), "url": resolve_url(p, image_url)} for p in portraits
                ],
            }
        )
    return payloads


def order_vote(answer: dict) -> list:
    return answer.get("order", [])


def summarize_answer(answer: dict, payload: dict | None) -> str:
    return " < ".join(map(str, order_vote(answer)))


def summarize_result(record: dict, payload: dict | None) -> str:
    if not record.get("consensus_order"):
        return json_summary(record)
    return " < ".join(map(str, record["consensus_order"]))


def result_confidence(record: dict) -> float | None:
    agreement = record.get("position_agreement")
    return float(sum(agreement) / len(agreement)) if agreement else None


def review_scene(scene: dict, payload: dict, answers: list[dict], record: dict) -> None:
    """The portraits in the consolidated order (or as shown), each with its position's agreement."""
    order = record.get("consensus_order") or [p["portrait_id"] for p in payload.get("portraits", [])]
    by_id = {str(p["portrait_id"]): p for p in payload.get("portraits", [])}
    agreement = record.get("position_agreement") or []
    for i, pid in enumerate(order):
        p = by_id.get(str(pid), {})
        scene["portraits"].append({"id": pid, "href": media_href(p.get("url")), "position": i + 1,
                                   "agreement": agreement[i] if i < len(agreement) else None})
    scene["href"] = None


def agreement_units(tasks: list, votes: list, payloads: dict) -> tuple[list, list, str]:
    """Units: (task, portrait); values: its position in the order (interval)."""
    units: list = []
    values: list = []
    for task, order in zip(tasks, votes):
        for position, item in enumerate(order):
            units.append((task, item))
            values.append(position)
    return units, values, "interval"


def answer_form(payload: dict, answer: dict | None) -> list[FormField]:
    """One select a position, nearest first: the order as a list that needs no dragging."""
    ids = [str(p["portrait_id"]) for p in payload.get("portraits", [])]
    order = [str(p) for p in order_vote(answer or {})] or ids
    return [FormField("order", "Portraits from nearest (1) to farthest", "order",
                      tuple((i, i) for i in ids), order, cast="str")]


def result_as_answer(record: dict, payload: dict) -> dict | None:
    order = record.get("consensus_order")
    return {"order": [str(p) for p in order]} if order else None


def correction_fields(answer: dict, payload: dict, record: dict) -> dict:
    return {"consensus_order": [str(p) for p in order_vote(answer)]}


KIND = TaskKind(
    name="portrait_reorder",
    title="Sort these portraits from nearest to farthest",
    payload_model=PortraitReorderPayload,
    answer_model=PortraitReorderAnswer,
    check_answer=check_answer,
    template="tasks/portrait_reorder.html",
    default_method="kemeny",
    answer_type="ranking",
    instructions=INSTRUCTIONS,
    generate_tasks=generate_tasks,
    vote=order_vote,
    export_format="cmdp",
    summarize_answer=summarize_answer,
    summarize_result=summarize_result,
    result_confidence=result_confidence,
    review_scene=review_scene,
    agreement_units=agreement_units,
    agreement_note="units: (task, portrait); values: position in the order (interval)",
    override_hint='{"consensus_order": ["p1", "p2"]}',
    answer_form=answer_form,
    result_as_answer=result_as_answer,
    correction_fields=correction_fields,
    ordered_fields=("order",),
)
