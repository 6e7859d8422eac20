"""The lease order of a project: which open task a worker gets next (docs/machine-worker.md).

`config.lease_order`:
- "answers_first" (default, the old order): the task with the most answers first, then the oldest,
  so that tasks finish one after the other;
- "risk_first": the task whose combined posterior (people and machine votes, `tasks.risk`) is least
  certain first, after a fairness floor: a task with fewer than `config.lease_floor` (default 1)
  counted answers goes before any other, so that no task waits for ever behind riskier ones. A task
  not scored yet (no risk) counts as the riskiest. Ties: fewer answers, then the older task.

The lease query (worker_sql.candidates_sql) takes its ORDER BY from `order_by`; a project with an order
of its own is a `LeaseObstacle.OWN_ORDER` (leased by `lease_in`, never by the batched `lease_many`). The
SQL is built from validated integers only. Pure: no database, no service.
"""
from __future__ import annotations

from typing import Any, Mapping

ANSWERS_FIRST = "answers_first"
RISK_FIRST = "risk_first"
POLICIES = (ANSWERS_FIRST, RISK_FIRST)
MAX_FLOOR = 100

_GOLD = {"gold_first": "t.is_gold DESC, ", "gold_last": "t.is_gold ASC, ", "plain": ""}


def check_config(config: Mapping[str, Any] | None) -> list[dict]:
    """The errors (FastAPI's shape) of a project config's lease settings; empty when they are fine."""
    config = config or {}
    errors = []
    order = config.get("lease_order", ANSWERS_FIRST)
    if order not in POLICIES:
        errors.append({"loc": ["body", "config", "lease_order"], "type": "value_error",
                       "msg": f"lease_order must be one of {', '.join(POLICIES)}, got {order!r}"})
    floor = config.get("lease_floor", 1)
    if isinstance(floor, bool) or not isinstance(floor, int) or not 0 <= floor <= MAX_FLOOR:
        errors.append({"loc": ["body", "config", "lease_floor"], "type": "value_error",
                       "msg": f"lease_floor must be an integer from 0 to {MAX_FLOOR}, got {floor!r}"})
    return errors


def orders_key(config: Mapping[str, Any] | None, gold_key: str) -> str:
    """The lease query's cache key: the gold ordering (`gold_first`, `gold_last`, `plain`) and the policy."""
    config = config or {}
    if config.get("lease_order") != RISK_FIRST or check_config(config):
        return gold_key
    return f"{gold_key}:{RISK_FIRST}:{int(config.get('lease_floor', 1))}"


def is_default(config: Mapping[str, Any] | None) -> bool:
    """The old order: the batched lease path (`lease_many`) may place this project's leases."""
    return orders_key(config, "plain") == "plain"


def order_by(key: str) -> str:
    """The ORDER BY of the lease query for a key of `orders_key`."""
    gold_key, _, rest = key.partition(":")
    gold = _GOLD[gold_key]
    if not rest:
        return f"{gold}t.answers_count DESC, t.id"
    policy, _, floor = rest.partition(":")
    if policy != RISK_FIRST:
        raise ValueError(f"unknown lease order {policy!r}")
    return (f"{gold}CASE WHEN t.answers_count < {int(floor)} THEN 0 ELSE 1 END, "
            "COALESCE(t.risk, 1.0) DESC, t.answers_count ASC, t.id")
