"""`coco_a_interactions`: who or what does the highlighted person interact with (COCO-a step 3)."""
from __future__ import annotations

from typing import Any, Mapping

from pydantic import Field, model_validator

from annotation_tasks.base import (
    AnnotatedRegion,
    AnswerInvalid,
    CategorizedRegion,
    Image,
    ImageUrl,
    PayloadModel,
    StrictModel,
    TaskKind,
    first_duplicate,
    image_payload,
)
from annotation_tasks.forms import FormField
from annotation_tasks.review import BLUE, GREEN, WHITE, YELLOW, draw_region, vote_shares_confidence

INSTRUCTIONS = (
    "Please click on all the objects (or other people) that the highlighted person is interacting "
    "with. Tick the box when the person is mostly occluded or invisible."
)
MIN_SUBJECT_AREA = 1600.0
MAX_CANDIDATES = 1000


class CocoAInteractionsPayload(PayloadModel):
    image: Image
    subject: AnnotatedRegion
    candidates: list[CategorizedRegion] = Field(default_factory=list, max_length=MAX_CANDIDATES)

    @model_validator(mode="after")
    def _candidates_are_distinct_others(self) -> "CocoAInteractionsPayload":
        ids = [c.ann_id for c in self.candidates]
        dup = first_duplicate(ids)
        if dup is not None:
            raise ValueError(f"candidate ann_id {dup} appears twice")
        if self.subject.ann_id in ids:
            raise ValueError("the subject cannot be one of its own candidates")
        return self


class CocoAInteractionsAnswer(StrictModel):
    occluded: bool = False
    interactions: list[int] = Field(default_factory=list, max_length=MAX_CANDIDATES)


def check_answer(payload: CocoAInteractionsPayload, answer: CocoAInteractionsAnswer) -> None:
    if answer.occluded and answer.interactions:
        raise AnswerInvalid(
            "an occluded subject has no interactions: send an empty list with occluded=true",
            "interactions",
        )
    dup = first_duplicate(answer.interactions)
    if dup is not None:
        raise AnswerInvalid(f"annotation {dup} is listed twice", "interactions")
    offered = {c.ann_id for c in payload.candidates}
    unknown = [i for i in answer.interactions if i not in offered]
    if unknown:
        raise AnswerInvalid(
            f"annotation ids {unknown} are not among this task's candidates", "interactions"
        )


def _region(ann: Mapping[str, Any]) -> dict:
    region: dict[str, Any] = {"ann_id": int(ann["id"]), "bbox": [float(v) for v in ann["bbox"]]}
    seg = ann.get("segmentation")
    # RLE masks (crowd regions) are not polygons; the page falls back to the box.
    if isinstance(seg, list) and seg and all(isinstance(p, list) and len(p) >= 6 for p in seg):
        region["segmentation"] = [[float(v) for v in poly] for poly in seg]
    return region


def generate_tasks(
    coco: Mapping[str, Any],
    *,
    image_url: ImageUrl = "{file_name}",
    min_area: float = MIN_SUBJECT_AREA,
    person_category: str = "person",
) -> list[dict]:
    """Stage-1 payloads of COCO-a: one per person worth asking about.

    `coco` is a COCO instances dict (`images`, `annotations`, `categories`, as `exports.load_coco`
    returns). Subjects are the non-crowd persons with `area > min_area` (small people are too hard
    to judge); candidates are every other annotation of the image (people and objects, crowd
    regions included), sorted by id. Payloads come sorted by (image id, subject id).
    """
    names = {c["id"]: c["name"] for c in coco.get("categories", [])}
    images = {img["id"]: img for img in coco.get("images", [])}
    by_image: dict[Any, list[Mapping[str, Any]]] = {}
    for ann in coco.get("annotations", []):
        by_image.setdefault(ann["image_id"], []).append(ann)
    payloads = []
    for image_id in sorted(by_image):
        if image_id not in images:
            raise ValueError(f"annotations refer to image {image_id}, which is not in images")
        anns = sorted(by_image[image_id], key=lambda a: a["id"])
        image = image_payload(images[image_id], image_url)
        for subject in anns:
            if names.get(subject["category_id"]) != person_category:
                continue
            if subject.get("iscrowd", 0) or not float(subject.get("area", 0)) > min_area:
                continue
            candidates = [
                {**_region(a), "category": names.get(a["category_id"], str(a["category_id"]))}
                for a in anns
                if a["id"] != subject["id"]
            ]
            payloads.append({"image": image, "subject": _region(subject), "candidates": candidates})
    return payloads


def external_id(payload: Mapping[str, Any]) -> str:
    """A stable task id: "<coco image id>_<subject ann id>"."""
    return f"{payload['image'].get('coco_image_id', payload['image']['url'])}_{payload['subject']['ann_id']}"


def interaction_vote(answer: dict) -> list:
    """The candidates a worker chose (an occluded subject chose none)."""
    return answer.get("interactions", [])


def summarize_answer(answer: dict, payload: dict | None) -> str:
    if answer.get("occluded"):
        return "occluded"
    return "objects " + ", ".join(map(str, answer["interactions"])) if answer.get("interactions") else "none"


def summarize_result(record: dict, payload: dict | None) -> str:
    if record.get("occluded"):
        return "occluded"
    objects = record.get("object_ids", [])
    return ("objects " + ", ".join(map(str, objects))) if objects else "no interaction"


def result_confidence(record: dict) -> float | None:
    return vote_shares_confidence(record.get("votes"), record.get("n_votes"))


def review_scene(scene: dict, payload: dict, answers: list[dict], record: dict) -> None:
    """The subject in blue; each candidate filled by its share of clicks, green when kept."""
    scale, n = scene["scale"], len(answers)
    subject = payload.get("subject")
    if subject:
        draw_region(scene, subject, stroke=BLUE, fill=BLUE, opacity=0.45, width=3)
        scene["legend"].append({"colour": BLUE, "text": f"subject {subject.get('ann_id')}"})
    kept = set(record.get("object_ids", []))
    for cand in payload.get("candidates", []):
        clicks = sum(1 for a in answers if cand["ann_id"] in interaction_vote(a))
        colour = GREEN if cand["ann_id"] in kept else WHITE
        draw_region(scene, cand, stroke=colour, fill=GREEN if clicks else "none",
                    opacity=0.12 + 0.5 * clicks / max(n, 1) if clicks else 0, width=3 if colour == GREEN else 1.5)
        x, y = cand["bbox"][0], cand["bbox"][1]
        scene["texts"].append({"x": x + 3 * scale, "y": y + 14 * scale, "size": 15 * scale, "fill": YELLOW,
                               "text": f"{cand.get('category', '')} {clicks}/{n}"})
    scene["legend"].append({"colour": GREEN, "text": "kept by the consolidation (fill: share of clicks)"})
    scene["legend"].append({"colour": WHITE, "text": "candidate not kept"})


def answer_form(payload: dict, answer: dict | None) -> list[FormField]:
    answer = answer or {}
    options = tuple((str(c["ann_id"]), f"{c.get('category', 'object')} #{c['ann_id']}")
                    for c in payload.get("candidates", []))
    return [FormField("occluded", "The person is mostly occluded or invisible", "checkbox",
                      value=bool(answer.get("occluded"))),
            FormField("interactions", "Interacts with", "checkboxes", options,
                      [str(i) for i in interaction_vote(answer)])]


def result_as_answer(record: dict, payload: dict) -> dict | None:
    if "object_ids" not in record:
        return None
    return {"occluded": bool(record.get("occluded")), "interactions": [int(i) for i in record["object_ids"]]}


def correction_fields(answer: dict, payload: dict, record: dict) -> dict:
    return {"object_ids": sorted(int(i) for i in interaction_vote(answer)), "occluded": bool(answer.get("occluded"))}


def agreement_units(tasks: list, votes: list, payloads: dict) -> tuple[list, list, str]:
    """Each candidate of a task is a yes/no question every worker of that task answered."""
    units: list = []
    values: list = []
    for task, interactions in zip(tasks, votes):
        chosen = set(interactions)
        for cand in payloads.get(task, {}).get("candidates", []):
            units.append((task, cand["ann_id"]))
            values.append(int(cand["ann_id"] in chosen))
    return units, values, "nominal"


KIND = TaskKind(
    name="coco_a_interactions",
    title="Who or what is this person interacting with?",
    payload_model=CocoAInteractionsPayload,
    answer_model=CocoAInteractionsAnswer,
    check_answer=check_answer,
    template="tasks/coco_a_interactions.html",
    default_method="kofn",
    answer_type="set",
    instructions=INSTRUCTIONS,
    generate_tasks=generate_tasks,
    vote=interaction_vote,
    export_format="cocoa",
    summarize_answer=summarize_answer,
    summarize_result=summarize_result,
    result_confidence=result_confidence,
    review_scene=review_scene,
    agreement_units=agreement_units,
    agreement_note="units: (task, candidate); values: clicked or not",
    agreement_reads_payloads=True,
    plots=("kofn",),
    export_stage="interactions",
    override_hint='{"object_ids": [12, 34], "occluded": false}',
    answer_form=answer_form,
    result_as_answer=result_as_answer,
    correction_fields=correction_fields,
)
