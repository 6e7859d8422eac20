"""`visual-actions`: statistics of a COCO-a export (Ronchi & Perona, BMVC 2015).

Counts of records per visual action, per action category, per object category and per agreement
level; the heavy tail of the action frequencies (power-law exponent of the distribution of the
per-action counts, by maximum likelihood and by a log-log fit, and the rank-frequency slope); and
`query`, which finds the records of a rare combination (action x emotion x location x distance).

Emotions are adverbs of the subject-alone record (object_id = -1); locations and distances are
adverbs of the subject-object records. A query therefore joins, per (image_id, subject_id), the
subject's emotions onto each of its records.
"""
from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from training.common import plt, save_figure, to_jsonable, write_metrics
from training.readers import CocoaDataset, ExportFormatError, load_coco_object_categories, load_cocoa

NAME = "visual-actions"
HELP = "COCO-a statistics: counts, heavy-tail fit of action frequencies, rare-combination queries"
EXAMPLE_EXPORT = "var/exports/project-1/cocoa-v1"  # the folder `crowdset export` prints
ADVERB_FACETS = ("emotion", "location", "distance")


# ----------------------------------------------------------------------------------- heavy tail

def power_law_exponent(counts: Iterable[float], x_min: float | None = None) -> dict:
    """Exponent alpha of p(x) ~ x^-alpha for the counts >= x_min (continuous MLE, Clauset et al. 2009)."""
    x = np.asarray([c for c in counts if c > 0], dtype=float)
    if x_min is None:
        x_min = float(x.min()) if len(x) else 1.0
    tail = x[x >= x_min]
    if len(tail) < 2 or np.all(tail == x_min):
        return {"alpha": float("nan"), "alpha_stderr": float("nan"), "x_min": x_min, "n_tail": int(len(tail))}
    alpha = 1.0 + len(tail) / np.sum(np.log(tail / x_min))
    return {"alpha": float(alpha), "alpha_stderr": float((alpha - 1) / np.sqrt(len(tail))), "x_min": float(x_min),
            "n_tail": int(len(tail))}


def loglog_histogram_slope(counts: Iterable[float], n_bins: int = 12) -> dict:
    """Least-squares slope of log density vs log count over logarithmic bins (the plot's straight line)."""
    x = np.asarray([c for c in counts if c > 0], dtype=float)
    if len(x) < 3 or x.max() <= x.min():
        return {"slope": float("nan"), "intercept": float("nan"), "centres": [], "density": []}
    edges = np.logspace(np.log10(x.min()), np.log10(x.max() * 1.0001), n_bins + 1)
    hist, _ = np.histogram(x, bins=edges)
    density = hist / np.diff(edges) / len(x)
    centres = np.sqrt(edges[:-1] * edges[1:])
    ok = density > 0
    if ok.sum() < 2:
        return {"slope": float("nan"), "intercept": float("nan"), "centres": [], "density": []}
    slope, intercept = np.polyfit(np.log10(centres[ok]), np.log10(density[ok]), 1)
    return {"slope": float(slope), "intercept": float(intercept), "centres": centres[ok].tolist(),
            "density": density[ok].tolist()}


def rank_frequency_slope(counts: Iterable[float]) -> float:
    x = np.sort(np.asarray([c for c in counts if c > 0], dtype=float))[::-1]
    if len(x) < 2:
        return float("nan")
    return float(np.polyfit(np.log10(np.arange(1, len(x) + 1)), np.log10(x), 1)[0])


# ------------------------------------------------------------------------------------- counting

def object_categories(data: CocoaDataset, coco_file: str | None) -> dict[int, str]:
    """COCO annotation id -> category name, from --coco or from category fields in interactions.json."""
    if coco_file:
        return load_coco_object_categories(coco_file)
    found: dict[int, str] = {}

    def walk(node: Any) -> None:
        if isinstance(node, dict):
            oid = node.get("object_id", node.get("id"))
            cat = node.get("category_name", node.get("category", node.get("object_category")))
            if isinstance(oid, int) and isinstance(cat, (str, int)) and not isinstance(cat, bool):
                found[oid] = str(cat)
            for value in node.values():
                walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)

    walk(data.interactions)
    return found


def count_statistics(data: CocoaDataset, categories: dict[int, str], level: int) -> dict:
    if level not in data.levels:
        raise ExportFormatError(f"agreement level {level} not in the export (has {sorted(data.levels)})")
    records = data.levels[level]
    action_counts = Counter(a for r in records for a in set(r["visual_actions"]))
    adverb_counts = Counter(a for r in records for a in set(r["visual_adverbs"]))
    unknown = sorted(set(action_counts) - set(data.actions))
    if unknown:
        raise ExportFormatError(f"action ids {unknown[:10]} are not in visual_verbnet.json")
    per_action = {data.actions[a]["name"]: action_counts.get(a, 0) for a in sorted(data.actions)}
    per_category = Counter()
    for a, c in action_counts.items():
        per_category[data.actions[a].get("category", "")] += c
    per_adverb = {data.adverbs[a]["name"]: adverb_counts.get(a, 0) for a in sorted(data.adverbs)}
    per_object = Counter()
    for r in records:
        if r["object_id"] == -1:
            per_object["(none: subject alone)"] += 1
        else:
            per_object[categories.get(r["object_id"], "(unknown category)")] += 1
    per_level = {str(k): {"records": len(v), "subjects": len({(r["image_id"], r["subject_id"]) for r in v}),
                          "images": len({r["image_id"] for r in v}),
                          "interactions": sum(1 for r in v if r["object_id"] != -1),
                          "mean_actions_per_record": float(np.mean([len(r["visual_actions"]) for r in v]))
                          if v else 0.0}
                 for k, v in sorted(data.levels.items())}
    return {"per_action": per_action, "per_action_category": dict(sorted(per_category.items())),
            "per_adverb": per_adverb, "per_object_category": dict(sorted(per_object.items())),
            "per_agreement_level": per_level, "n_records": len(records)}


# ---------------------------------------------------------------------------------------- query

def _ids(names: Iterable[str] | None, vocabulary: dict[int, dict], facet: str | None = None) -> set[int]:
    if not names:
        return set()
    by_name = {v["name"]: k for k, v in vocabulary.items()}
    out = set()
    for name in names:
        if isinstance(name, int) or (isinstance(name, str) and name.isdigit()):
            out.add(int(name))
        elif name in by_name:
            out.add(by_name[name])
        else:
            raise ValueError(f"unknown {facet or 'action'} {name!r}; known: {', '.join(sorted(by_name))}")
    if facet:
        wrong = [vocabulary[i]["name"] for i in out if vocabulary.get(i, {}).get("category") != facet]
        if wrong:
            raise ValueError(f"{wrong} are not {facet} adverbs")
    return out


def query(data: CocoaDataset, *, actions: Iterable[str] | None = None, emotion: Iterable[str] | None = None,
          location: Iterable[str] | None = None, distance: Iterable[str] | None = None, level: int = 1,
          include_solo: bool = True) -> list[dict]:
    """Records (at an agreement level) that have all the given actions and, per facet, one of the
    given adverbs. Each returned record carries `subject_emotions`, joined from the subject-alone record."""
    records = data.levels.get(level)
    if records is None:
        raise ValueError(f"agreement level {level} not in the export (has {sorted(data.levels)})")
    want_actions = _ids(actions, data.actions)
    want = {f: _ids(v, data.adverbs, f) for f, v in (("emotion", emotion), ("location", location),
                                                        ("distance", distance))}
    emotion_ids = {k for k, v in data.adverbs.items() if v.get("category") == "emotion"}
    emotions_of = {}
    for r in records:
        if r["object_id"] == -1:
            emotions_of[(r["image_id"], r["subject_id"])] = set(r["visual_adverbs"]) & emotion_ids
    matches = []
    for r in records:
        if r["object_id"] == -1 and not include_solo:
            continue
        emotions = emotions_of.get((r["image_id"], r["subject_id"]), set())
        adverbs = set(r["visual_adverbs"])
        if not want_actions <= set(r["visual_actions"]):
            continue
        if want["emotion"] and not (want["emotion"] & emotions):
            continue
        if want["location"] and not (want["location"] & adverbs):
            continue
        if want["distance"] and not (want["distance"] & adverbs):
            continue
        matches.append({**r, "subject_emotions": sorted(emotions)})
    return sorted(matches, key=lambda m: m["id"])


def combination_counts(data: CocoaDataset, level: int = 1) -> Counter:
    """Occurrences of (action, emotion, location, distance) names, one per subject-object record
    and per choice of each (missing facets are None)."""
    counts: Counter = Counter()
    records = data.levels.get(level, [])
    facet_of = {k: v.get("category") for k, v in data.adverbs.items()}
    name = {k: v["name"] for k, v in data.adverbs.items()}
    emotions_of = {(r["image_id"], r["subject_id"]): [name[a] for a in r["visual_adverbs"]
                                                      if facet_of.get(a) == "emotion"]
                   for r in records if r["object_id"] == -1}
    for r in records:
        if r["object_id"] == -1:
            continue
        emotions = emotions_of.get((r["image_id"], r["subject_id"])) or [None]
        locations = [name[a] for a in r["visual_adverbs"] if facet_of.get(a) == "location"] or [None]
        distances = [name[a] for a in r["visual_adverbs"] if facet_of.get(a) == "distance"] or [None]
        for a in r["visual_actions"]:
            for e in emotions:
                for loc in locations:
                    for dist in distances:
                        counts[(data.actions[a]["name"], e, loc, dist)] += 1
    return counts


# ---------------------------------------------------------------------------------------- hook

def make_plots(stats: dict, tail: dict, out: Path) -> list[str]:
    plots = []
    counts = sorted(((c, n) for n, c in stats["per_action"].items() if c > 0), reverse=True)
    if counts:
        fig, ax = plt.subplots(figsize=(8, 3.5))
        ax.bar(range(len(counts)), [c for c, _ in counts])
        ax.set(yscale="log", xlabel="visual action (by frequency)", ylabel="records", title="actions")
        step = max(1, len(counts) // 30)
        ax.set_xticks(range(0, len(counts), step), [n for _, n in counts][::step], rotation=90, fontsize=6)
        plots.append(save_figure(fig, out, "action_counts.png"))
        fig, ax = plt.subplots(figsize=(4.5, 3.5))
        hist = tail["loglog_histogram"]
        if hist["centres"]:
            ax.loglog(hist["centres"], hist["density"], "o", label="actions")
            xs = np.array([min(hist["centres"]), max(hist["centres"])])
            ax.loglog(xs, 10 ** hist["intercept"] * xs ** hist["slope"], "k--",
                      label=f"slope {hist['slope']:.2f}")
            ax.legend(fontsize=7)
        ax.set(xlabel="occurrences of an action", ylabel="density of actions", title="heavy tail")
        plots.append(save_figure(fig, out, "heavy_tail.png"))
    for key, title, name in (("per_action_category", "actions per category", "category_counts.png"),
                             ("per_object_category", "records per object category", "object_counts.png"),
                             ("per_adverb", "adverbs", "adverb_counts.png")):
        items = sorted(stats[key].items(), key=lambda kv: -kv[1])[:40]
        if items:
            fig, ax = plt.subplots(figsize=(6, 3.5))
            ax.bar([k for k, _ in items], [v for _, v in items])
            ax.set_title(title)
            ax.tick_params(axis="x", rotation=90, labelsize=6)
            plots.append(save_figure(fig, out, name))
    levels = stats["per_agreement_level"]
    fig, ax = plt.subplots(figsize=(4, 3))
    ax.bar(list(levels), [v["records"] for v in levels.values()])
    ax.set(xlabel="workers agreeing (at least)", ylabel="records", title="agreement levels")
    plots.append(save_figure(fig, out, "agreement_levels.png"))
    return plots


def _names(value: str | None) -> list[str] | None:
    return [v for v in value.split(",") if v] if value else None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--coco", default=None, help="COCO instances file (object categories of object_id)")
    parser.add_argument("--level", type=int, default=1, help="agreement level for the counts (1, 2 or 3)")
    parser.add_argument("--x-min", type=float, default=None, help="lower cut-off of the power-law fit")
    parser.add_argument("--rare-max", type=int, default=1, help="combinations seen at most this often are rare")
    parser.add_argument("--query-actions", default=None, help="comma-separated action names (all must be present)")
    parser.add_argument("--query-emotion", default=None, help="comma-separated emotions (any)")
    parser.add_argument("--query-location", default=None, help="comma-separated locations (any)")
    parser.add_argument("--query-distance", default=None, help="comma-separated distances (any)")


def run(args: argparse.Namespace) -> dict:
    data = load_cocoa(args.export)
    categories = object_categories(data, args.coco)
    stats = count_statistics(data, categories, args.level)
    freqs = [c for c in stats["per_action"].values() if c > 0]
    tail = {"mle": power_law_exponent(freqs, args.x_min), "loglog_histogram": loglog_histogram_slope(freqs),
            "rank_frequency_slope": rank_frequency_slope(freqs),
            "n_actions_over_100": int(sum(c > 100 for c in freqs)), "n_actions_seen": len(freqs)}
    combos = combination_counts(data, args.level)
    rare = sorted((k for k, c in combos.items() if c <= args.rare_max), key=lambda k: tuple(str(x) for x in k))
    metrics: dict = {"hook": NAME, "level": args.level, "counts": stats, "heavy_tail": tail,
                     "combinations": {"n_distinct": len(combos), "n_rare": len(rare), "rare_max": args.rare_max,
                                      "rare_examples": [list(k) for k in rare[:50]]},
                     "object_categories_known": len(categories)}
    out = Path(args.out)
    if any((args.query_actions, args.query_emotion, args.query_location, args.query_distance)):
        found = query(data, actions=_names(args.query_actions), emotion=_names(args.query_emotion),
                      location=_names(args.query_location), distance=_names(args.query_distance), level=args.level)
        out.mkdir(parents=True, exist_ok=True)
        (out / "query.json").write_text(json.dumps(to_jsonable(found), indent=1, sort_keys=True), encoding="utf-8")
        metrics["query"] = {"n_matches": len(found), "file": "query.json"}
    metrics["plots"] = make_plots(stats, tail, out)
    metrics["summary"] = {"records": stats["n_records"], "power_law_alpha": tail["mle"]["alpha"],
                          "loglog_density_slope": tail["loglog_histogram"]["slope"],
                          "rank_frequency_slope": tail["rank_frequency_slope"],
                          "n_actions_over_100": tail["n_actions_over_100"]}
    write_metrics(out, metrics)
    return metrics
