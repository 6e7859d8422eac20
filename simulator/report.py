"""How close consolidated results came to the truth: pure functions over results and truth.

Results and truth are mappings keyed alike (task id or external id). The `local_*` merges are the
simplest defaults (majority, circular mean, Borda, k-of-n), used when the service's own
consolidation is not available, so that a simulation always reports a figure.
"""
from __future__ import annotations

from collections import defaultdict
from typing import Any, Iterable, Mapping, Sequence

import numpy as np


def _common(a: Mapping, b: Mapping) -> list:
    keys = [k for k in a if k in b]
    if not keys:
        raise ValueError("results and truth share no keys")
    return keys


def binary_accuracy(labels: Mapping[Any, int], truth: Mapping[Any, int]) -> float:
    """Share of tasks whose merged 0/1 label equals the truth."""
    keys = _common(labels, truth)
    return float(np.mean([int(labels[k]) == int(truth[k]) for k in keys]))


def accuracy_by_margin(labels: Mapping[Any, int], truth: Mapping[Any, int], margins: Mapping[Any, float],
                       edges: Sequence[float] = (0, 10, 20, 40, np.inf)) -> list[dict]:
    """Accuracy per bin of a difficulty margin (e.g. true depth difference in cm)."""
    keys = _common(labels, truth)
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = [k for k in keys if lo <= abs(margins[k]) < hi]
        acc = float(np.mean([int(labels[k]) == int(truth[k]) for k in sel])) if sel else None
        out.append({"low": float(lo), "high": float(hi), "n": len(sel), "accuracy": acc})
    return out


def circular_difference_deg(a, b) -> np.ndarray:
    """Smallest absolute angle between a and b, in [0, 180]."""
    d = (np.asarray(a, dtype=float) - np.asarray(b, dtype=float)) % 360.0
    return np.minimum(d, 360.0 - d)


def circular_error(angles: Mapping[Any, float], truth: Mapping[Any, float], within_deg: float = 22.5) -> dict:
    """Mean and median absolute circular error, and the share within `within_deg`."""
    keys = _common(angles, truth)
    err = circular_difference_deg([angles[k] for k in keys], [truth[k] for k in keys])
    return {"n": len(keys), "mean_deg": float(err.mean()), "median_deg": float(np.median(err)),
            f"within_{within_deg:g}_deg": float((err <= within_deg).mean())}


def kendall_tau(order: Sequence, true_order: Sequence) -> float:
    """Kendall's tau between two orderings of the same items."""
    if set(order) != set(true_order) or len(order) != len(true_order):
        raise ValueError("orders must be permutations of the same items")
    rank = {item: i for i, item in enumerate(order)}
    r = np.array([rank[item] for item in true_order])
    n = len(r)
    if n < 2:
        return 1.0
    s = np.sign(r[None, :] - r[:, None])[np.triu_indices(n, 1)]
    return float(s.sum() / (n * (n - 1) / 2))


def position_accuracy(orders: Mapping[Any, Sequence], true_orders: Mapping[Any, Sequence]) -> dict:
    """Per-position accuracy (share of series with the right item at each position) and mean tau."""
    keys = _common(orders, true_orders)
    length = max(len(true_orders[k]) for k in keys)
    hits, seen = np.zeros(length), np.zeros(length)
    taus = []
    for k in keys:
        o, t = list(orders[k]), list(true_orders[k])
        for i, item in enumerate(t):
            seen[i] += 1
            hits[i] += i < len(o) and o[i] == item
        taus.append(kendall_tau(o, t))
    per = np.divide(hits, seen, out=np.zeros_like(hits), where=seen > 0)
    return {"n": len(keys), "per_position": [float(v) for v in per], "accuracy": float(hits.sum() / seen.sum()),
            "kendall_tau": float(np.mean(taus))}


def set_precision_recall(predicted: Mapping[Any, Iterable], truth: Mapping[Any, Iterable]) -> dict:
    """Micro precision, recall and F1 of predicted id sets against true id sets."""
    keys = _common(predicted, truth)
    tp = fp = fn = 0
    for k in keys:
        p, t = set(predicted[k]), set(truth[k])
        tp += len(p & t)
        fp += len(p - t)
        fn += len(t - p)
    precision = tp / (tp + fp) if tp + fp else 1.0
    recall = tp / (tp + fn) if tp + fn else 1.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {"n": len(keys), "precision": precision, "recall": recall, "f1": f1}


def true_order(truth: Mapping[str, Any]) -> list[str]:
    d = truth["distances_cm"]
    return sorted(d, key=lambda p: (float(d[p]), p))


# -- local merges --------------------------------------------------------------------------------
def local_majority(votes: Iterable[int]) -> int:
    votes = list(votes)
    return int(sum(votes) * 2 > len(votes)) if votes else 0


def local_circular_mean(angles: Iterable[float]) -> float:
    t = np.deg2rad(np.asarray(list(angles), dtype=float))
    return float(np.rad2deg(np.arctan2(np.sin(t).mean(), np.cos(t).mean())) % 360.0)


def local_borda(orders: Iterable[Sequence]) -> list:
    score: dict[Any, float] = defaultdict(float)
    for order in orders:
        for i, item in enumerate(order):
            score[item] += i
    return sorted(score, key=lambda item: (score[item], str(item)))


def local_k_of_n(sets: Iterable[Iterable], k: int) -> set:
    counts: dict[Any, int] = defaultdict(int)
    for s in sets:
        for item in set(s):
            counts[item] += 1
    return {item for item, c in counts.items() if c >= k}


def local_merge(kind: str, answers: Sequence[Mapping[str, Any]]) -> dict:
    """Merge raw answers of one task the simple way, in the shape `extract` reads."""
    if kind == "pairwise_depth":
        return {"label": local_majority(a["closer"] for a in answers)}
    if kind == "orientation":
        return {"angle_avg": local_circular_mean(a["angle_deg"] for a in answers)}
    if kind == "coco_a_interactions":
        k = len(answers) // 2 + 1
        return {"occluded": sum(bool(a["occluded"]) for a in answers) >= k,
                "interactions": sorted(local_k_of_n((a["interactions"] for a in answers), k))}
    if kind == "coco_a_actions":
        k = len(answers) // 2 + 1
        return {"visual_actions": sorted(local_k_of_n((a["visual_actions"] for a in answers), k)),
                "adverbs": sorted(local_k_of_n((a["adverbs"] for a in answers), k))}
    if kind == "portrait_reorder":
        return {"consensus_order": local_borda(a["order"] for a in answers)}
    raise ValueError(f"unknown task kind {kind!r}")


def _first(result: Mapping[str, Any], names: Sequence[str], what: str):
    for name in names:
        if name in result and result[name] is not None:
            return result[name]
    raise KeyError(f"consolidated result has no {what} (looked for {', '.join(names)}; has {', '.join(result)})")


def summarize(kind: str, results: Mapping[Any, Mapping[str, Any]], truths: Mapping[Any, Any]) -> dict:
    """Figures of one project: `results` are per-task consolidated results (the service's or
    `local_merge`'s), `truths` the truth objects of `simulator.truth`, keyed alike."""
    keys = _common(results, truths)
    if kind == "pairwise_depth":
        labels = {k: int(_first(results[k], ("label", "closer"), "label")) for k in keys}
        truth = {k: int(truths[k]["closer"]) for k in keys}
        margins = {k: truths[k]["depth_cm"][0] - truths[k]["depth_cm"][1] for k in keys}
        return {"kind": kind, "n": len(keys), "accuracy": binary_accuracy(labels, truth),
                "by_depth_difference_cm": accuracy_by_margin(labels, truth, margins)}
    if kind == "orientation":
        angles = {k: float(_first(results[k], ("angle_avg", "angle_deg", "mean_deg", "angle"), "angle")) for k in keys}
        return {"kind": kind, **circular_error(angles, {k: float(truths[k]["angle_deg"]) for k in keys})}
    if kind == "coco_a_interactions":
        pred = {k: _first(results[k], ("interactions", "objects", "object_ids"), "interactions") for k in keys}
        occl = binary_accuracy({k: int(bool(results[k].get("occluded", False))) for k in keys},
                               {k: int(bool(truths[k]["occluded"])) for k in keys})
        return {"kind": kind, **set_precision_recall(pred, {k: truths[k]["interactions"] for k in keys}),
                "occluded_accuracy": occl}
    if kind == "coco_a_actions":
        acts = {k: _first(results[k], ("visual_actions",), "visual_actions") for k in keys}
        advs = {k: _first(results[k], ("adverbs", "visual_adverbs"), "adverbs") for k in keys}
        return {"kind": kind, "actions": set_precision_recall(acts, {k: truths[k]["visual_actions"] for k in keys}),
                "adverbs": set_precision_recall(advs, {k: truths[k]["adverbs"] for k in keys})}
    if kind == "portrait_reorder":
        orders = {k: list(_first(results[k], ("consensus_order", "order"), "order")) for k in keys}
        return {"kind": kind, **position_accuracy(orders, {k: true_order(truths[k]) for k in keys})}
    raise ValueError(f"unknown task kind {kind!r}")


def figure_line(f: Mapping[str, Any]) -> str:
    """One line of the demo's summary for a project's figures (`summarize`'s, with its recipe)."""
    if "error" in f:
        return f"{f['recipe']}: project {f.get('project_id')}: {f['error']}"
    kind = f.get("kind")
    if kind == "pairwise_depth":
        return f"{f['recipe']}: depth order right for {f['accuracy']:.1%} of {f['n']} pairs"
    if kind == "coco_a_interactions":
        return (f"{f['recipe']}: interactions precision {f.get('precision', float('nan')):.2f}, "
                f"recall {f.get('recall', float('nan')):.2f}")
    if kind == "coco_a_actions":
        a = f.get("actions", {})
        return (f"{f['recipe']}: actions precision {a.get('precision', float('nan')):.2f}, "
                f"recall {a.get('recall', float('nan')):.2f}")
    if kind in ("portrait_reorder", "orientation"):
        keys = [k for k in f if k not in ("recipe", "kind", "project_id", "merge") and isinstance(f[k], (int, float))]
        return f"{f['recipe']}: " + ", ".join(f"{k} {f[k]:.3g}" for k in keys)
    return str(f)
