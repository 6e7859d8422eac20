"""The contract every task kind fulfils: schemas, answer checks against the payload, a page.

A kind is plain data (a `TaskKind`) so that the web layer, the builder and the exporters can
look one up by name without importing anything of the web layer.
"""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Mapping, Sequence

from pydantic import BaseModel, ConfigDict, Field, field_validator

from annotation_tasks.review import canonical, canonical_key, empty_scene, json_summary


class AnswerInvalid(ValueError):
    """An answer that is well-formed JSON but wrong for its payload (an id not offered, ...)."""

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.message = message
        self.field = field


class StrictModel(BaseModel):
    """Unknown fields are refused so that a typo in a client never silently drops data."""

    model_config = ConfigDict(extra="forbid")


class PayloadModel(BaseModel):
    """Payloads accept extra fields: recipes may carry provenance next to the contract fields."""

    model_config = ConfigDict(extra="allow")


class Image(PayloadModel):
    url: str = Field(min_length=1, max_length=2048)
    width: int = Field(gt=0, le=100_000)
    height: int = Field(gt=0, le=100_000)
    coco_image_id: int | None = None


def _finite(values: Sequence[float], what: str) -> None:
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{what} must be finite numbers")


class AnnotatedRegion(PayloadModel):
    """A COCO annotation shown on a page: `bbox` is `[x, y, w, h]`, polygons `[[x1, y1, ...], ...]`."""

    ann_id: int
    bbox: tuple[float, float, float, float]
    segmentation: list[list[float]] | None = None

    @field_validator("bbox")
    @classmethod
    def _bbox_is_a_box(cls, bbox: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        _finite(bbox, "bbox")
        if bbox[2] < 0 or bbox[3] < 0:
            raise ValueError("bbox width and height must be >= 0")
        return bbox

    @field_validator("segmentation")
    @classmethod
    def _polygons(cls, polygons: list[list[float]] | None) -> list[list[float]] | None:
        if polygons is None:
            return None
        for poly in polygons:
            if len(poly) < 6 or len(poly) % 2:
                raise ValueError("each polygon needs an even number (>= 6) of coordinates")
            _finite(poly, "polygon coordinates")
        return polygons


class CategorizedRegion(AnnotatedRegion):
    category: str = Field(min_length=1, max_length=200)


def first_duplicate(values: Iterable[Any]) -> Any | None:
    """The first value seen twice, or None; answers name each id at most once."""
    seen: set[Any] = set()
    for v in values:
        if v in seen:
            return v
        seen.add(v)
    return None


SPREAD_DIGITS = 6  # decimals of the disagreement of circular votes (`TaskKind.disagreement`)


def _no_confidence(result: dict) -> float | None:
    return None


@dataclass(frozen=True)
class TaskKind:
    """One annotation task kind: everything the service knows about it, in one place.

    `check_answer(payload, answer)` raises `AnswerInvalid` when the answer does not fit the
    payload; both arguments are already parsed by `payload_model` / `answer_model`.
    `answer_type` tells consolidation which methods apply: "binary", "categorical", "set",
    "multilabel", "angle", "ranking", "keypoints".
    """

    name: str
    title: str
    payload_model: type[BaseModel]
    answer_model: type[BaseModel]
    check_answer: Callable[[Any, Any], None]
    template: str
    default_method: str
    answer_type: str
    instructions: str = ""
    #: `generate_tasks(records, **params) -> list[payload dict]`, the kind's builder from a source
    #: dataset (plain records in, plain payload dicts out); None when a kind has none.
    generate_tasks: Callable[..., list[dict]] | None = None
    #: `answers_agree(answer, gold) -> bool` for gold checks where exact equality is too strict
    #: (angles, clicks); None compares the answers as sets/values (`agrees`).
    answers_agree: Callable[[dict, dict], bool] | None = None
    #: Answer fields whose lists are sequences, not sets (a ranking; parts by their index): `canonical`
    #: keeps their order, so answers, gold checks and vote keys tell two orders apart.
    ordered_fields: tuple[str, ...] = ()
    #: What one stored answer votes, as consolidation, gold and the console's statistics read it: the
    #: label of a yes/no kind, the list of ids of a set, multi-label or ranking kind, an angle. None
    #: where the vote is the whole answer (keypoints), which nothing reads as one value.
    vote: Callable[[dict], Any] | None = None
    #: The release format a project of this kind exports (`exports/<format>.py`; "votes" fits every kind).
    export_format: str | None = None
    #: One line for the console: `summarize_answer(answer, payload)`, `summarize_result(record, payload)`
    #: (the record with its correction applied).
    summarize_answer: Callable[[dict, dict | None], str] = json_summary
    summarize_result: Callable[[dict, dict | None], str] = json_summary
    #: `result_confidence(record) -> [0, 1] | None` when the method's record has no `confidence` of its own.
    result_confidence: Callable[[dict], float | None] = _no_confidence
    #: `review_scene(scene, payload, answers, record)` draws the payload, the counted answers and the
    #: (corrected) record into `scene` (annotation_tasks/review.py); None shows the image alone.
    review_scene: Callable[[dict, dict, list[dict], dict], None] | None = None
    #: `agreement_units(task ids, votes, payloads) -> (units, values, level)` for Fleiss' kappa and
    #: Krippendorff's alpha (level "nominal" or "interval"); None when the kind has no such units.
    agreement_units: Callable[[list, list, dict], tuple[list, list, str]] | None = None
    agreement_note: str = ""
    #: Whether `agreement_units` needs the tasks' payloads (`{task id: payload}`; else `{}` is passed).
    agreement_reads_payloads: bool = False
    #: `vote_spread(votes of one task) -> degrees`, for circular votes, whose agreement is their spread.
    vote_spread: Callable[[list], float] | None = None
    #: The answer's field that `vote` reads, for queries that compute over the votes in SQL (the console's
    #: disagreement of circular votes, from their angles in degrees).
    vote_field: str | None = None
    #: The console's plots for every project of the kind (app/services/quality.py `PLOTS`).
    plots: tuple[str, ...] = ()
    #: An example correction (the fields of a record an author may replace), shown on the task page.
    override_hint: str = '{"label": 1}'
    #: The console's answer form, for an author's correction or a gold answer (annotation_tasks/forms.py):
    #: `answer_form(payload, answer | None) -> [FormField, ...]`, prefilled from the answer. None: the task
    #: page offers the JSON correction only.
    answer_form: Callable[[dict, dict | None], list] | None = None
    #: `result_as_answer(record, payload) -> answer | None`: a (corrected) record as a worker would have
    #: answered, to prefill the correction form.
    result_as_answer: Callable[[dict, dict], dict | None] | None = None
    #: `correction_fields(answer, payload, record) -> dict`: the record fields an author's (checked) answer
    #: replaces, stored as the result's `override`.
    correction_fields: Callable[[dict, dict, dict], dict] | None = None
    #: Whether adaptive redundancy judges a task by the risk of each of its parts (a click model over the
    #: answers' points) instead of a yes/no label model's risk.
    risk_per_part: bool = False
    #: Whether a worker's gold answers are diagnosed as pose-estimation errors (swaps, jitter, misses;
    #: COCO's OKS constants), shown on the console's worker page.
    diagnoses_pose_errors: bool = False
    #: This kind's stage in its export format's multi-stage release, by the stage's name in a build
    #: (COCO-a: "interactions", then "actions", whose records the release writes); None for one-stage formats.
    export_stage: str | None = None
    #: `page_context() -> dict`: what the kind's template needs besides the task (a vocabulary to offer).
    page_context: Callable[[], dict[str, Any]] | None = None

    def parse_payload(self, data: Any) -> BaseModel:
        return self.payload_model.model_validate(data)

    def parse_answer(self, payload: Any, data: Any) -> BaseModel:
        """Validate an answer against its (raw or parsed) payload; raises ValidationError/AnswerInvalid."""
        if not isinstance(payload, BaseModel):
            payload = self.payload_model.model_validate(payload)
        answer = self.answer_model.model_validate(data)
        self.check_answer(payload, answer)
        return answer

    @property
    def single_label(self) -> bool:
        """Whether the yes/no label methods apply: `vote` is 0 or 1."""
        return self.answer_type == "binary"

    @property
    def votes_are_lists(self) -> bool:
        """Whether `vote` is a list of ids (kept as a ragged column, not a Python list a vote)."""
        return self.answer_type in ("set", "multilabel", "ranking")

    @property
    def votes_are_sets(self) -> bool:
        """Whether `vote` is a set of ids, each a yes/no vote on that item (k-of-n rules apply)."""
        return self.answer_type in ("set", "multilabel")

    def agrees(self, answer: dict, gold: dict) -> bool:
        """Whether a worker's answer matches the gold answer of its task."""
        if self.answers_agree is not None:
            return bool(self.answers_agree(answer, gold))
        return canonical(answer) == canonical(gold)

    def disagreement(self, answers: list[dict]) -> float:
        """Share of a task's answers that differ from its most common answer (0 = unanimous); for
        circular votes, their spread over 90 degrees, to `SPREAD_DIGITS` decimals (equal angles have a
        spread of a few 1e-8 from rounding, which is no disagreement). The console's filter computes the
        same in SQL (app/services/console_views.py `disagreement_sql`)."""
        if len(answers) < 2:
            return 0.0
        if self.circular_votes:
            assert self.vote_spread is not None and self.vote is not None
            return round(min(1.0, self.vote_spread([self.vote(a) for a in answers]) / 90.0), SPREAD_DIGITS)
        keys = Counter(canonical_key(a) for a in answers)
        return 1.0 - keys.most_common(1)[0][1] / len(answers)

    @property
    def circular_votes(self) -> bool:
        """Whether a task's disagreement is the spread of its votes (angles), not a share of them."""
        return self.vote_spread is not None and self.vote is not None

    def answer_summary(self, answer: dict | None, payload: dict | None = None) -> str:
        return "–" if not answer else self.summarize_answer(answer, payload)

    def result_summary(self, record: dict | None, payload: dict | None = None) -> str:
        if not record:
            return "–"
        return self.summarize_result({**record, **record.get("override", {})}, payload)

    def confidence(self, record: dict | None) -> float | None:
        """One number in [0, 1] for "how sure is the consolidated result", whatever the method."""
        if not record:
            return None
        if record.get("confidence") is not None:
            return float(record["confidence"])
        return self.result_confidence(record)

    def scene(self, payload: dict, answers: list[dict], record: dict | None) -> dict[str, Any]:
        """Shapes to draw over the task's image: the payload as shown, the votes, the consolidated result."""
        scene = empty_scene(payload)
        if self.review_scene is not None:
            self.review_scene(scene, payload, answers, {**(record or {}), **((record or {}).get("override") or {})})
        return scene


ImageUrl = str | Callable[[Mapping[str, Any]], str]


def resolve_url(record: Mapping[str, Any], image_url: ImageUrl) -> str:
    """`image_url` is a format string over the record's fields ("/media/lsp/{file_name}") or a callable."""
    if callable(image_url):
        return str(image_url(record))
    try:
        return str(image_url).format(**record)
    except KeyError as exc:
        raise ValueError(f"image_url {image_url!r} names a field the record lacks: {exc}") from None


def image_payload(image: Mapping[str, Any], image_url: ImageUrl) -> dict:
    """The payload `image` of a COCO-style image record (`file_name`, `width`, `height`, `id`)."""
    width, height = image.get("width"), image.get("height")
    if not width or not height:
        raise ValueError(
            f"image {image.get('file_name', image.get('id'))!r} has no width/height; "
            "pass images_dir to the loader so sizes are read from the files"
        )
    out = {"url": resolve_url(image, image_url), "width": int(width), "height": int(height)}
    if isinstance(image.get("id"), int) and not isinstance(image.get("id"), bool):
        out["coco_image_id"] = image["id"]
    return out


# A *pose record* (what `exports.poses_from_coco`, `exports.load_lsp_joints_mat` and
# `exports.load_keypoints` return, and what pose generators take) is a plain dict:
#   {"image": {"file_name", "width", "height", "id"?}, "keypoints": [[x, y], ...],
#    "visibility": [0 | 1 | 2, ...], "keypoint_names": [...], "bbox"?: [x, y, w, h], "ann_id"?: int,
#    "is_train"?: bool, "co_lsp"?: {"activity", "3d_keypoints", "angle_avg", "angle_dev"}}
# with COCO's visibility coding: 0 not labelled, 1 labelled but occluded, 2 labelled and visible.
# For LSP sources `image.id` is the 0-based LSP index and `is_train` LSP's split; `co_lsp` is what a
# CO_LSP release carries beyond the pose (docs/formats.md).


def labelled_indexes(pose: Mapping[str, Any], require_visible: bool) -> list[int]:
    threshold = 2 if require_visible else 1
    return [i for i, v in enumerate(pose["visibility"]) if v >= threshold]
