"""The instructions a worker reads are right: every action or adverb an example names is a Visual VerbNet
entry of the file we ship, and examples of a person facing the camera put the person's left parts on the
viewer's right, as the pages' left/right notes say."""
from __future__ import annotations

import json
import re
from html.parser import HTMLParser
from pathlib import Path

import pytest
from reliability.kinds import VALID

import annotation_tasks

VVN_FILE = Path(annotation_tasks.__file__).parent / "data" / "visual_verbnet_beta2015_ids.json"
KEYPOINTS_PAYLOAD = {"image": {"url": "/media/a.png", "width": 640, "height": 480}, "bbox": [10, 10, 100, 200]}


class Examples(HTMLParser):
    """The instructions' examples: for each, its attributes, the parts its circles mark (with their x), the
    named entries of its text, and the <em> it uses."""

    def __init__(self):
        super().__init__()
        self.examples: list[dict] = []
        self.depth = 0  # nesting inside the current example div

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "div" and "example" in (a.get("class") or "").split():
            self.examples.append({"attrs": a, "circles": {}, "named": [], "em": 0, "em_vvn": 0, "vvn": []})
            self.depth = 1
            return
        if not self.depth:
            return
        if tag == "div":
            self.depth += 1
        ex = self.examples[-1]
        if tag == "circle" and a.get("data-part"):
            ex["circles"][a["data-part"]] = float(a["cx"])
        if tag == "em":
            ex["em"] += 1
            ex["em_vvn"] += bool(a.get("data-vvn"))
            if a.get("data-part"):
                ex["named"].append(a["data-part"])
        if a.get("data-vvn"):
            ex["vvn"].append((a.get("class"), a["data-vvn"]))

    def handle_endtag(self, tag):
        if self.depth and tag == "div":
            self.depth -= 1


def _examples(svc, kind: str) -> list[dict]:
    payload = KEYPOINTS_PAYLOAD if kind == "keypoints" else VALID[kind][0]
    r = svc.admin.post("/api/v1/projects", json={"name": kind, "kind": kind})
    pid = r.json()["id"]
    assert svc.admin.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": [{"payload": payload}]}).status_code == 201
    page = svc.anon.get(f"/annotate/{pid}", params={"worker_id": "reader"})
    assert page.status_code == 200, page.text
    parser = Examples()
    parser.feed(page.text)
    return parser.examples


def test_every_action_and_adverb_an_example_names_is_in_visual_verbnet(sqlite_service):
    vvn = json.loads(VVN_FILE.read_text())
    actions = {a["name"] for a in vvn["visual_actions"]}
    adverbs = {a["name"] for a in vvn["visual_adverbs"]}
    examples = _examples(sqlite_service, "coco_a_actions")
    named = [entry for ex in examples for entry in ex["vvn"]]
    assert len(named) >= 5
    for cls, name in named:
        assert name in (actions if cls == "vvn-action" else adverbs), f"{name!r} is not a VVN {cls}"
    for ex in examples:  # an emphasised word in an example is a named VVN entry, never free text
        assert ex["em"] == ex["em_vvn"], ex
    assert "swing" not in " ".join(name for _, name in named)


@pytest.mark.parametrize("kind", ["pairwise_depth", "keypoints"])
def test_examples_of_a_person_facing_the_camera_keep_their_left_on_the_viewers_right(sqlite_service, kind):
    examples = [ex for ex in _examples(sqlite_service, kind) if ex["attrs"].get("data-facing") == "camera"]
    assert examples, "the page shows no left/right example"
    for ex in examples:
        middle = float(ex["attrs"]["data-body-x"])
        assert ex["circles"]
        for part, x in ex["circles"].items():
            side = re.match(r"(left|right)_", part)
            assert side, part
            assert (x > middle) == (side.group(1) == "left"), f"{part} drawn on the wrong side ({x} vs {middle})"
        for part in ex["named"]:
            assert part in ex["circles"], f"the text names {part}, which the drawing does not mark"


@pytest.mark.parametrize("kind", sorted(annotation_tasks.KINDS))
def test_every_kind_has_instructions_with_examples(sqlite_service, kind):
    assert annotation_tasks.get_kind(kind).instructions.strip()
    assert _examples(sqlite_service, kind), f"{kind} shows no example"
