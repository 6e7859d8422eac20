"""An answer as an HTML form: how the console asks an author for a correction or a gold answer.

A kind describes its answer as `FormField`s (a select of labels, an angle, checkboxes of ids, a table of
keypoints, an order); `answer_from_form` turns what the browser posted back into the answer dict that the
kind's own schema then checks (`TaskKind.parse_answer`), so no rule of an answer is written twice. Nothing
here knows the web layer: posted values come in as `{name: [value, ...]}`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

from annotation_tasks.base import AnswerInvalid

WIDGETS = ("select", "number", "checkboxes", "checkbox", "order", "keypoints")
#: The visibility codes a keypoints row offers (COCO's coding).
VISIBILITY_OPTIONS: tuple[tuple[str, str], ...] = (("2", "visible"), ("1", "occluded"), ("0", "not in the image"))

FormValues = Mapping[str, Sequence[str]]


@dataclass(frozen=True)
class FormField:
    """One input of an answer form. `name` is the answer's field; fields that share a name with
    `as_list` add their values to one list (a pair's location and distance adverbs are both `adverbs`).
    `value`: the current value as the form shows it (a str, a list of str, a bool, or `[x, y, v]` rows)."""

    name: str
    label: str
    widget: str
    options: tuple[tuple[str, str], ...] = ()
    value: Any = None
    cast: str = "int"  # what each posted value becomes: "int", "float" or "str"
    as_list: bool = False
    minimum: float | None = None
    maximum: float | None = None
    rows: tuple[str, ...] = ()  # the keypoints widget: one row per part

    def __post_init__(self) -> None:
        if self.widget not in WIDGETS:
            raise ValueError(f"unknown widget {self.widget!r}; known: {', '.join(WIDGETS)}")


def _cast(field: FormField, raw: str, what: str) -> Any:
    text = raw.strip()
    try:
        if field.cast == "int":
            return int(text)
        if field.cast == "float":
            value = float(text)
            if not math.isfinite(value):
                raise ValueError(text)
            return value
    except ValueError:
        raise AnswerInvalid(f"{what}: {raw[:40]!r} is not a {'whole ' if field.cast == 'int' else ''}number",
                            field.name) from None
    return text


def _first(values: FormValues, key: str) -> str:
    found = list(values.get(key) or ())
    return found[0] if found else ""


def _keypoints(field: FormField, values: FormValues) -> list[list[float]]:
    rows = []
    for i, part in enumerate(field.rows):
        v_text = _first(values, f"{field.name}.{i}.v").strip()
        if not v_text:
            raise AnswerInvalid(f"{part}: choose visible, occluded or not in the image", f"{field.name}[{i}]")
        v = _cast(FormField(field.name, part, "number", cast="int"), v_text, f"{part} visibility")
        if v == 0:  # not in the image: COCO writes 0, 0 whatever the boxes hold
            rows.append([0.0, 0.0, 0])
            continue
        x_text, y_text = _first(values, f"{field.name}.{i}.x"), _first(values, f"{field.name}.{i}.y")
        if not x_text.strip() or not y_text.strip():
            raise AnswerInvalid(f"{part} is marked {'visible' if v == 2 else 'occluded'}: give its x and y",
                                f"{field.name}[{i}]")
        coordinate = FormField(field.name, part, "number", cast="float")
        rows.append([_cast(coordinate, x_text, f"{part} x"), _cast(coordinate, y_text, f"{part} y"), v])
    return rows


def answer_from_form(fields: Sequence[FormField], values: FormValues) -> dict[str, Any]:
    """The answer the posted form describes, before the kind's schema checks it. Raises `AnswerInvalid`
    for what the schema cannot word well: a missing choice, text where a number belongs."""
    answer: dict[str, Any] = {}
    done: set[str] = set()
    for field in fields:
        if field.name in done:
            continue
        done.add(field.name)
        posted = [v for v in (values.get(field.name) or ()) if v != ""]
        if field.widget == "keypoints":
            answer[field.name] = _keypoints(field, values)
        elif field.widget == "checkbox":
            answer[field.name] = bool(posted)
        elif field.widget in ("checkboxes", "order") or field.as_list:
            answer[field.name] = [_cast(field, v, field.label) for v in posted]
        else:
            if not posted:
                raise AnswerInvalid(f"{field.label}: choose a value", field.name)
            answer[field.name] = _cast(field, posted[0], field.label)
    return answer


def number_text(value: Any) -> str:
    """A number as an input's value (two decimals at most): no trailing zeros or point, no exponent."""
    if value is None:
        return ""
    text = f"{float(value):.2f}".rstrip("0").rstrip(".")  # "53." is no number to a browser's input
    return "0" if text in ("", "-0") else text
