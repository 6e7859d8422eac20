"""The practice round's rules, written once for the lease check (`leasing.lease_obstacles`) and the practice
routes (app/services/practice.py).

A project's `config.practice` lists items with known answers (`{"payload", "answer", "explanation"?}`); with
`config.qualification_min_correct` set, a worker leases real tasks only once that many of their first answers
to the items were right. The server keeps each worker's first answer per item (`practice_answers`), so
neither a page that re-sends answers nor a script that skips the round can change the score. An item is
named by a digest of its payload and expected answer: an item the admin edits is a new item, asked again.
"""
from __future__ import annotations

import hashlib
import json
from typing import Any

from app.services.errors import Forbidden

MAX_ITEMS = 20


def items(config: dict[str, Any]) -> list[dict]:
    """The practice items of a project's config; entries that are not `{"payload": {…}, "answer": {…}}` are left
    out, and so is everything past the first MAX_ITEMS."""
    found = config.get("practice")
    if not isinstance(found, list):
        return []
    return [i for i in found[:MAX_ITEMS]
            if isinstance(i, dict) and isinstance(i.get("payload"), dict) and isinstance(i.get("answer"), dict)]


def min_correct(config: dict[str, Any], n_items: int) -> int:
    """`qualification_min_correct`, at most the number of items (0: no qualification)."""
    try:
        wanted = int(config.get("qualification_min_correct") or 0)
    except (TypeError, ValueError):
        wanted = 0
    return max(0, min(wanted, n_items))


def qualifies(config: dict[str, Any]) -> bool:
    """Whether the project leases only to workers who passed its practice round. A dict lookup for a project
    without `qualification_min_correct`: the common lease path pays nothing."""
    return bool(config.get("qualification_min_correct")) and min_correct(config, len(items(config))) > 0


def item_key(item: dict) -> str:
    body = json.dumps({"payload": item["payload"], "answer": item["answer"]}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(body.encode()).hexdigest()[:32]


def score(config: dict[str, Any], stored: dict[str, bool]) -> tuple[int, int]:
    """(items answered, items answered right) of the current items, from the stored first answers
    (`{item_key: correct}`); answers to items since edited or removed do not count."""
    keys = [item_key(i) for i in items(config)]
    answered = [stored[k] for k in keys if k in stored]
    return len(answered), sum(answered)


def refuse_unqualified(project_id: int, config: dict[str, Any], stored: dict[str, bool]) -> None:
    """Raises 403 unless the stored first answers reach the project's threshold."""
    n_items = len(items(config))
    needed = min_correct(config, n_items)
    answered, right = score(config, stored)
    if right >= needed:
        return
    if answered < n_items:
        raise Forbidden(f"complete the practice round first: this project gives tasks to workers who answer at least "
                        f"{needed} of its {n_items} practice items right (the task page starts with them; API "
                        f"clients: POST /annotate/{project_id}/practice); {answered} answered so far")
    raise Forbidden(f"this project has no tasks for you: {right} of its {n_items} practice items were answered "
                    f"right and {needed} were needed")
