"""What a task kind shows an admin who reviews it: shared pieces of the kinds' summaries and scenes.

A *scene* is the task's image as the annotator saw it, with shapes over it (the payload's regions, every
counted vote, the consolidated result) that the console's task page draws as SVG. Each kind builds its
own (`TaskKind.scene`); this module holds what they share, so that no kind imports the web layer.
"""
from __future__ import annotations

import functools
import hashlib
import json
from typing import Any

GREEN, PINK, BLUE, WHITE, YELLOW = "#1f9d55", "#e0489b", "#2f6db5", "#ffffff", "#f0b400"


def canonical(value: Any) -> Any:
    """A value with dict keys sorted, and lists sorted where their order means nothing (a set of
    interactions or actions), so that two answers that mean the same compare equal. A list under a key some
    kind names in `TaskKind.ordered_fields` (a ranking, parts by index) keeps its order: two rankings of the
    same portraits are different answers."""
    return _canonical(value, _ordered_fields())


def _canonical(value: Any, ordered: frozenset[str], keep_order: bool = False) -> Any:
    if isinstance(value, dict):
        return {k: _canonical(v, ordered, k in ordered) for k, v in sorted(value.items())}
    if isinstance(value, list):
        items = [_canonical(v, ordered, keep_order) for v in value]  # a sequence's items keep theirs too
        if keep_order:
            return items
        try:
            return sorted(items)
        except TypeError:
            return items
    return value


@functools.cache
def _ordered_fields() -> frozenset[str]:
    """Every kind's ordered answer fields (field names differ between kinds, so one set serves them all)."""
    from annotation_tasks import KINDS

    return frozenset(name for kind in KINDS.values() for name in kind.ordered_fields)


def canonical_key(value: Any) -> str:
    return json.dumps(canonical(value), sort_keys=True)


def vote_key(answer: Any) -> str:
    """A short digest of `canonical_key(answer)`, stored with each answer: two answers that mean the same
    have the same key, so that the share of a task's votes that differ from its most common one
    (`TaskKind.disagreement`) is a query over stored columns."""
    return hashlib.blake2b(canonical_key(answer).encode(), digest_size=8).hexdigest()


def json_summary(record: dict, payload: dict | None = None) -> str:
    """The fallback summary: the record itself, short (a correction's own fields left out)."""
    return json.dumps({k: v for k, v in record.items() if k != "override"}, sort_keys=True)[:120]


def vote_shares_confidence(votes: dict | None, n: int | None) -> float | None:
    """How far each item's vote share is from a coin flip, averaged (k-of-n sets and multi-labels)."""
    if not votes or not n:
        return None
    shares = [c / n for c in votes.values()]
    return float(sum(abs(2 * s - 1) for s in shares) / len(shares)) if shares else 1.0


def media_href(url: str | None) -> str | None:
    """The same rule as the task page: media root paths, or http(s) URLs; nothing else."""
    if not url:
        return None
    if url.startswith(("http://", "https://")):
        return url
    if ":" in url.split("/")[0]:
        return None
    return url if url.startswith("/") else f"/media/{url}"


def polygon_points(region: dict) -> list[str]:
    """SVG `points` of a region's polygons, or of its box when it has none."""
    polys = region.get("segmentation") or []
    if polys:
        return [" ".join(f"{x:.1f},{y:.1f}" for x, y in zip(p[0::2], p[1::2])) for p in polys]
    x, y, w, h = region["bbox"]
    return [f"{x:.1f},{y:.1f} {x + w:.1f},{y:.1f} {x + w:.1f},{y + h:.1f} {x:.1f},{y + h:.1f}"]


def empty_scene(payload: dict) -> dict[str, Any]:
    """The payload's image and nothing over it; `scale` keeps marks about one size on screen."""
    image = payload.get("image") or {}
    width, height = image.get("width", 640), image.get("height", 480)
    return {"width": width, "height": height, "href": media_href(image.get("url")), "scale": max(width, height) / 420.0,
            "polygons": [], "circles": [], "texts": [], "lines": [], "legend": [], "portraits": [], "dial": None}


def draw_region(scene: dict, region: dict, *, stroke: str, fill: str, opacity: float, width: float) -> None:
    for pts in polygon_points(region):
        scene["polygons"].append({"points": pts, "stroke": stroke, "fill": fill, "opacity": opacity,
                                  "width": width * scene["scale"]})
