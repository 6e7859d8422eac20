"""`coco_a_actions`: what is this person doing, alone or with this object (COCO-a step 4).

Allowed Visual VerbNet categories for each setting are decided in `annotation_tasks.vvn`:
subject alone → posture, solo, communication, perception actions and exactly one emotion adverb;
pair → communication, contact, nutrition, objects, perception, social actions, exactly one
relative-location adverb (where the object is with respect to the subject, as the subject would
say it) and exactly one relative-distance adverb. An empty action list is a valid answer (nothing
in the vocabulary fits); agreement across workers decides what is kept.
"""
from __future__ import annotations

from functools import lru_cache
from typing import Any, Iterable, Mapping

from pydantic import Field

from annotation_tasks import vvn
from annotation_tasks.base import (
    AnnotatedRegion,
    AnswerInvalid,
    CategorizedRegion,
    Image,
    PayloadModel,
    StrictModel,
    TaskKind,
    first_duplicate,
)
from annotation_tasks.forms import FormField
from annotation_tasks.review import BLUE, GREEN, draw_region, vote_shares_confidence

INSTRUCTIONS = (
    "Select every action the person in blue is doing (with the object in green, when there is "
    "one), then the adverbs: the person's emotion when alone; where the object is with respect "
    "to the person, as the person would say it, and how close it is, for a pair."
)
MAX_IDS = 200


class CocoAActionsPayload(PayloadModel):
    image: Image
    subject: AnnotatedRegion
    object: CategorizedRegion | None = None


class CocoAActionsAnswer(StrictModel):
    visual_actions: list[int] = Field(default_factory=list, max_length=MAX_IDS)
    adverbs: list[int] = Field(default_factory=list, max_length=MAX_IDS)


def _required_adverbs(with_object: bool) -> tuple[str, ...]:
    return ("location", "distance") if with_object else ("emotion",)


def check_answer(payload: CocoAActionsPayload, answer: CocoAActionsAnswer) -> None:
    with_object = payload.object is not None
    setting = "a subject-object pair" if with_object else "a subject alone"
    for field, ids in (("visual_actions", answer.visual_actions), ("adverbs", answer.adverbs)):
        dup = first_duplicate(ids)
        if dup is not None:
            raise AnswerInvalid(f"id {dup} is listed twice", field)

    known_actions = vvn.actions_by_id()
    unknown = [i for i in answer.visual_actions if i not in known_actions]
    if unknown:
        raise AnswerInvalid(f"{unknown} are not Visual VerbNet action ids", "visual_actions")
    allowed = vvn.allowed_action_ids(with_object)
    refused = [i for i in answer.visual_actions if i not in allowed]
    if refused:
        cats = sorted({known_actions[i].category for i in refused})
        raise AnswerInvalid(
            f"actions {refused} ({', '.join(cats)}) are not asked for {setting}", "visual_actions"
        )

    known_adverbs = vvn.adverbs_by_id()
    unknown = [i for i in answer.adverbs if i not in known_adverbs]
    if unknown:
        raise AnswerInvalid(f"{unknown} are not Visual VerbNet adverb ids", "adverbs")
    required = _required_adverbs(with_object)
    by_category: dict[str, list[int]] = {}
    for i in answer.adverbs:
        by_category.setdefault(known_adverbs[i].category, []).append(i)
    extra = sorted(set(by_category) - set(required))
    if extra:
        raise AnswerInvalid(
            f"{'/'.join(extra)} adverbs are not asked for {setting} (expected one "
            f"{' and one '.join(required)} adverb)",
            "adverbs",
        )
    for category in required:
        n = len(by_category.get(category, []))
        if n != 1:
            raise AnswerInvalid(
                f"{setting} needs exactly one {category} adverb, got {n}", "adverbs"
            )


def tasks_for_subject(
    payload: Mapping[str, Any], object_ids: Iterable[int], occluded: bool = False
) -> list[dict]:
    """Stage-2 payloads of one consolidated stage-1 task: the subject alone, then each kept pair.

    `payload` is the subject's `coco_a_interactions` payload; `object_ids` the candidates kept
    by the merge. An occluded subject gives no tasks.
    """
    if occluded:
        return []
    candidates = {c["ann_id"]: c for c in payload["candidates"]}
    kept = sorted(set(object_ids))
    missing = [i for i in kept if i not in candidates]
    if missing:
        raise ValueError(
            f"object ids {missing} are not candidates of subject {payload['subject']['ann_id']}"
        )
    base = {"image": payload["image"], "subject": payload["subject"]}
    return [{**base, "object": None}] + [{**base, "object": candidates[i]} for i in kept]


def generate_tasks(interactions: Iterable[Mapping[str, Any]]) -> list[dict]:
    """Stage-2 payloads from consolidated interactions.

    Each record is `{"payload": <coco_a_interactions payload>, "object_ids": [ann_id, ...],
    "occluded": bool}` (the merge's result for one subject).
    """
    out: list[dict] = []
    for record in interactions:
        out.extend(
            tasks_for_subject(record["payload"], record.get("object_ids", ()), bool(record.get("occluded", False)))
        )
    return out


def external_id(payload: Mapping[str, Any]) -> str:
    """"<coco image id>_<subject id>_<object id or -1>", the COCO-a release's record key."""
    obj = payload.get("object")
    image = payload["image"].get("coco_image_id", payload["image"]["url"])
    return f"{image}_{payload['subject']['ann_id']}_{obj['ann_id'] if obj else -1}"


def action_vote(answer: dict) -> list:
    """The visual actions a worker chose (their adverbs are read by the agreement method itself)."""
    return answer.get("visual_actions", [])


def _action_names(ids) -> list[str]:
    names = vvn.actions_by_id()
    return [names[a].name if a in names else str(a) for a in ids]


def summarize_answer(answer: dict, payload: dict | None) -> str:
    return ", ".join(_action_names(action_vote(answer))) or "no action"


def summarize_result(record: dict, payload: dict | None) -> str:
    n = record.get("n_votes") or 0
    kept = [int(a) for a, c in (record.get("action_votes") or {}).items() if n and c * 2 > n]
    return ", ".join(_action_names(kept)) or "no majority action"


def result_confidence(record: dict) -> float | None:
    return vote_shares_confidence(record.get("action_votes"), record.get("n_votes"))


def review_scene(scene: dict, payload: dict, answers: list[dict], record: dict) -> None:
    """The subject in blue and the object (if any) in green."""
    subject = payload.get("subject")
    if subject:
        draw_region(scene, subject, stroke=BLUE, fill=BLUE, opacity=0.45, width=3)
        scene["legend"].append({"colour": BLUE, "text": f"subject {subject.get('ann_id')}"})
    obj = payload.get("object")
    if obj:
        draw_region(scene, obj, stroke=GREEN, fill=GREEN, opacity=0.3, width=2)
        scene["legend"].append({"colour": GREEN, "text": f"object: {obj.get('category', obj.get('ann_id'))}"})


def answer_form(payload: dict, answer: dict | None) -> list[FormField]:
    """Checkboxes of the actions asked for the setting, and one select per adverb it needs."""
    answer = answer or {}
    with_object = payload.get("object") is not None
    allowed = vvn.allowed_action_ids(with_object)
    actions = tuple((str(a.id), f"{a.name} ({category})") for category, group in vvn.action_groups()
                    for a in group if a.id in allowed)
    chosen = {int(a) for a in answer.get("adverbs", [])}
    fields = [FormField("visual_actions", "Actions", "checkboxes", actions,
                        [str(a) for a in action_vote(answer)])]
    for category in _required_adverbs(with_object):
        adverbs = [a for a in vvn.adverbs() if a.category == category]
        value = next((str(a.id) for a in adverbs if a.id in chosen), None)
        fields.append(FormField("adverbs", f"{category.capitalize()} adverb", "select",
                                tuple((str(a.id), a.name) for a in adverbs), value, as_list=True))
    return fields


def result_as_answer(record: dict, payload: dict) -> dict | None:
    """The majority's actions, and the most voted adverb of each category the setting needs."""
    if "action_votes" not in record:
        return None
    n = record.get("n_votes") or 0
    actions = sorted(int(a) for a, c in (record.get("action_votes") or {}).items() if n and c * 2 > n)
    by_id = vvn.adverbs_by_id()
    best: dict[str, tuple[int, int]] = {}
    for a, c in (record.get("adverb_votes") or {}).items():
        entry = by_id.get(int(a))
        if entry is not None and c > best.get(entry.category, (-1, 0))[1]:
            best[entry.category] = (entry.id, c)
    return {"visual_actions": actions, "adverbs": sorted(a for a, _ in best.values())}


def correction_fields(answer: dict, payload: dict, record: dict) -> dict:
    """The author's actions and adverbs as unanimous votes of the task's voters (so a majority keeps each)."""
    n = max(int(record.get("n_votes") or 0), 1)
    return {"action_votes": {str(a): n for a in sorted(action_vote(answer))},
            "adverb_votes": {str(a): n for a in sorted(answer.get("adverbs", []))}, "n_votes": n}


def agreement_units(tasks: list, votes: list, payloads: dict) -> tuple[list, list, str]:
    """Units: (task, action chosen by anyone); values: chosen or not."""
    offered: dict[Any, set] = {}
    for task, actions in zip(tasks, votes):
        offered.setdefault(task, set()).update(actions)
    units: list = []
    values: list = []
    for task, actions in zip(tasks, votes):
        chosen = set(actions)
        for action in sorted(offered[task]):
            units.append((task, action))
            values.append(int(action in chosen))
    return units, values, "nominal"


VVN_CATEGORY_LABELS = {
    "posture": "Posture", "solo": "Solo actions", "communication": "Communication", "perception": "Perception",
    "contact": "Contact", "social": "Social", "objects": "With objects", "nutrition": "Nutrition",
}


def _label(name: str) -> str:
    return name.replace("_", " ")


@lru_cache(maxsize=1)
def visual_verbnet() -> dict[str, Any]:
    """Actions in their 8 groups and adverbs by kind, with the groups each setting may use."""
    groups = [
        {
            "category": category,
            "label": VVN_CATEGORY_LABELS.get(category, category.title()),
            "actions": [{"id": a.id, "name": a.name, "label": _label(a.name)} for a in members],
        }
        for category, members in vvn.action_groups()
    ]
    adverbs: dict[str, list[dict[str, Any]]] = {c: [] for c in vvn.ADVERB_CATEGORIES}
    for adverb in vvn.adverbs():
        adverbs.setdefault(adverb.category, []).append(
            {"id": adverb.id, "name": adverb.name, "label": _label(adverb.name)})
    return {
        "groups": groups,
        "adverbs": adverbs,
        "solo_categories": sorted(vvn.SUBJECT_ALONE_CATEGORIES),
        "pair_categories": sorted(vvn.PAIR_CATEGORIES),
    }


def page_context() -> dict[str, Any]:
    """The page offers Visual VerbNet's actions in their groups and its adverbs."""
    return {"vvn": visual_verbnet()}


KIND = TaskKind(
    name="coco_a_actions",
    title="What is this person doing?",
    payload_model=CocoAActionsPayload,
    answer_model=CocoAActionsAnswer,
    check_answer=check_answer,
    template="tasks/coco_a_actions.html",
    default_method="agreement_levels",
    answer_type="multilabel",
    instructions=INSTRUCTIONS,
    generate_tasks=generate_tasks,
    vote=action_vote,
    export_format="cocoa",
    summarize_answer=summarize_answer,
    summarize_result=summarize_result,
    result_confidence=result_confidence,
    review_scene=review_scene,
    agreement_units=agreement_units,
    agreement_note="units: (task, action chosen by anyone); values: chosen or not",
    plots=("kofn", "actions"),
    override_hint='{"action_votes": {"18": 3}}',
    answer_form=answer_form,
    result_as_answer=result_as_answer,
    correction_fields=correction_fields,
    export_stage="actions",
    page_context=page_context,
)
