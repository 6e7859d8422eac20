"""Visual VerbNet (beta 2015), the action and adverb vocabulary of COCO-a, shipped in the package.

The ids are those of the COCO-a release, so answers and exports can be compared with it directly.
Which categories a `coco_a_actions` answer may use (decided here, documented in tasks.md terms):

- subject alone (object null): actions of `posture`, `solo`, `communication`, `perception`
  (a person can talk on the phone or look around with nobody else in view), and exactly one
  `emotion` adverb;
- subject–object pair: actions of `communication`, `contact`, `nutrition`, `objects`,
  `perception`, `social` (the interaction categories; `posture` and `solo` describe the subject
  alone and are asked there), exactly one `location` and exactly one `distance` adverb.

`play_<sport>_solo` (solo) and `play_<sport>` (social) are distinct ids on purpose: the release
kept both, one per setting.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache
from importlib import resources
from pathlib import Path

DATA_FILE = "visual_verbnet_beta2015_ids.json"

#: The 8 action groups in the order the page shows them: what a person does alone first, then
#: what needs an object.
ACTION_GROUPS: tuple[str, ...] = (
    "posture",
    "solo",
    "communication",
    "perception",
    "contact",
    "objects",
    "nutrition",
    "social",
)
SUBJECT_ALONE_CATEGORIES: frozenset[str] = frozenset({"posture", "solo", "communication", "perception"})
PAIR_CATEGORIES: frozenset[str] = frozenset(
    {"communication", "contact", "nutrition", "objects", "perception", "social"}
)
ADVERB_CATEGORIES: tuple[str, ...] = ("emotion", "location", "distance")


@dataclass(frozen=True)
class VvnEntry:
    id: int
    name: str
    category: str
    definition: str = ""


def data_path() -> Path:
    """Where the packaged ids file lies, for exporters that ship it beside a dataset."""
    return Path(str(resources.files("annotation_tasks") / "data" / DATA_FILE))


@cache
def raw() -> dict:
    return json.loads(data_path().read_text(encoding="utf-8"))


@cache
def actions() -> tuple[VvnEntry, ...]:
    return tuple(
        VvnEntry(int(a["id"]), a["name"], a["category"], a.get("definition", ""))
        for a in raw()["visual_actions"]
    )


@cache
def adverbs() -> tuple[VvnEntry, ...]:
    return tuple(
        VvnEntry(int(a["id"]), a["name"], a["category"], a.get("definition", ""))
        for a in raw()["visual_adverbs"]
    )


@cache
def actions_by_id() -> dict[int, VvnEntry]:
    return {a.id: a for a in actions()}


@cache
def adverbs_by_id() -> dict[int, VvnEntry]:
    return {a.id: a for a in adverbs()}


@cache
def action_categories() -> tuple[str, ...]:
    """The categories present in the file, in display order (equals ACTION_GROUPS)."""
    present = {a.category for a in actions()}
    return tuple(g for g in ACTION_GROUPS if g in present)


@cache
def action_groups() -> tuple[tuple[str, tuple[VvnEntry, ...]], ...]:
    """(category, actions sorted by name) for the 8 groups, in display order."""
    return tuple(
        (g, tuple(sorted((a for a in actions() if a.category == g), key=lambda a: a.name)))
        for g in ACTION_GROUPS
    )


def allowed_action_ids(with_object: bool) -> frozenset[int]:
    cats = PAIR_CATEGORIES if with_object else SUBJECT_ALONE_CATEGORIES
    return frozenset(a.id for a in actions() if a.category in cats)


def adverb_ids(category: str) -> frozenset[int]:
    if category not in ADVERB_CATEGORIES:
        raise KeyError(f"unknown adverb category {category!r}; known: {', '.join(ADVERB_CATEGORIES)}")
    return frozenset(a.id for a in adverbs() if a.category == category)
