"""What the admin console shows about a project: pace and ETA, agreement, gold curves and plots.

Statistics come from `consolidation/` over the project's counted votes (the votes a consolidation
would use); plots are matplotlib figures rendered to SVG on the server (Agg, no pyplot state, so
concurrent requests do not share a figure).
"""
from __future__ import annotations

import io
import math
from collections import Counter
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any, Callable

import matplotlib
import numpy as np

matplotlib.use("Agg")
from matplotlib.figure import Figure  # noqa: E402
from sqlalchemy import func, select  # noqa: E402
from sqlalchemy.orm import Session  # noqa: E402

import consolidation as cons  # noqa: E402
from annotation_tasks import TaskKind, get_kind  # noqa: E402
from app.models import Answer, Assignment, Consolidation, GoldAnswer, Project, Task  # noqa: E402
from app.services import consolidate  # noqa: E402
from app.services import projects as project_svc  # noqa: E402
from app.services import results as results_store  # noqa: E402
from app.services.consolidate import Votes, counted_votes, vote_column  # noqa: E402
from app.statuses import TaskStatus, fills_a_slot  # noqa: E402

PACE_WINDOW = timedelta(hours=1)
LOW_CONFIDENCE = 0.8
ACCENT = "#2f6db5"
ACCENT_2 = "#d9534f"
GREY = "#8a96a3"


# ---------------------------------------------------------------- progress and pace

def project_pace(session: Session, project: Project, now: datetime) -> dict[str, Any]:
    """Progress plus answers still needed and the ETA at the rate of the last hour (or since the start)."""
    stats = project_svc.progress(session, project, now)
    remaining = session.scalar(
        select(func.coalesce(func.sum(Task.required_answers - Task.answers_count), 0))
        .where(Task.project_id == project.id, Task.status == TaskStatus.OPEN,
               Task.answers_count < Task.required_answers)
    ) or 0
    recent = session.scalar(
        select(func.count()).select_from(Answer).join(Assignment, Assignment.id == Answer.assignment_id)
        .where(Answer.project_id == project.id, fills_a_slot(Assignment.status),
               Answer.submitted_at > now - PACE_WINDOW)) or 0
    rate = recent / PACE_WINDOW.total_seconds()
    if rate == 0 and stats["answers_submitted"]:
        first = session.scalar(select(func.min(Answer.submitted_at)).where(Answer.project_id == project.id))
        elapsed = (now - first).total_seconds() if first else 0
        rate = stats["answers_submitted"] / elapsed if elapsed > 0 else 0.0
    eta = remaining / rate if rate > 0 and remaining else (0.0 if not remaining else None)
    total = stats["tasks_total"]
    return {**stats, "answers_remaining": int(remaining), "answers_per_hour": rate * 3600,
            "eta_seconds": eta, "percent_complete": 100.0 * stats["tasks_complete"] / total if total else 0.0}


def format_duration(seconds: float | None) -> str:
    if seconds is None:
        return "no answers yet"
    if seconds <= 0:
        return "done"
    minutes = seconds / 60
    if minutes < 1:
        return "under a minute"
    if minutes < 90:
        return f"{minutes:.0f} min"
    hours = minutes / 60
    if hours < 48:
        return f"{hours:.1f} h"
    return f"{hours / 24:.1f} days"


def redundancy_policy(project: Project) -> str:
    if project.adaptive:
        a = project.adaptive
        return (f"adaptive: stop at risk ≤ {a.get('min_risk', 0.02)}, "
                f"{a.get('min_votes', 2)} to {a.get('max_votes', 5)} votes")
    return f"fixed: {project.redundancy} answers per task"


# ---------------------------------------------------------------- votes and agreement

def latest_consolidation(session: Session, project_id: int) -> Consolidation | None:
    return consolidate.latest(session, project_id)


def gold_answers(session: Session, project_id: int) -> dict[int, dict]:
    rows = session.execute(select(GoldAnswer.task_id, GoldAnswer.answer).join(Task, Task.id == GoldAnswer.task_id)
                           .where(Task.project_id == project_id)).all()
    return {int(t): a for t, a in rows}


def votes_for(session: Session, project: Project) -> Votes:
    """The project's counted votes with what each answer votes (`Votes["value"]`, the kind's
    `TaskKind.vote`; list votes read as tuples): the one field the console reads of an answer."""
    return counted_votes(session, project.id, vote_column(project.kind))


def _values(votes: Votes) -> list:
    value = votes.columns.get("value", [None] * len(votes))
    return value.tolist() if isinstance(value, np.ndarray) else value


def agreement(session: Session, project: Project, votes: Votes | None = None) -> dict[str, Any]:
    """Fleiss' kappa and Krippendorff's alpha of the counted votes, with what the units are (the kind's
    `agreement_units`); for circular votes, the median spread of the tasks' angles instead."""
    votes = votes if votes is not None else votes_for(session, project)
    kind = get_kind(project.kind)
    out: dict[str, Any] = {"n_votes": len(votes), "n_tasks": len(np.unique(votes.task_ids)),
                           "fleiss_kappa": None, "krippendorff_alpha": None, "level": None, "note": kind.agreement_note}
    if kind.vote_spread is not None:
        spreads = angle_spreads(votes, kind)
        if spreads:
            out["median_angle_spread"] = float(sorted(spreads)[len(spreads) // 2])
        return out
    if kind.agreement_units is None:
        out["level"] = ""
        return out
    payloads = {t.id: t.payload for t in session.scalars(select(Task).where(Task.project_id == project.id))} \
        if kind.agreement_reads_payloads else {}
    units, values, level = kind.agreement_units(votes.task_ids.tolist(), _values(votes), payloads)
    out["level"] = level
    if not units:
        return out
    for name, compute in (("fleiss_kappa", lambda: cons.fleiss_kappa(units, values) if level == "nominal" else None),
                          ("krippendorff_alpha", lambda: cons.krippendorff_alpha(units, values, level=level))):
        try:
            value = compute()
        except ValueError:
            value = None
        out[name] = None if value is None or (isinstance(value, float) and math.isnan(value)) else float(value)
    return out


def at_or_below_chance(stats: dict[str, Any]) -> list[str]:
    """The agreement figures of `agreement(...)` that are at or below chance (κ or α ≤ 0): workers agree no
    more than random answers would, so the votes (or the instructions) need a look before any result."""
    return [name for name in ("fleiss_kappa", "krippendorff_alpha")
            if stats.get(name) is not None and stats[name] <= 0]


#: What a scalar skill of each method is worth for a worker who answers at random: 0.5 for a yes/no
#: accuracy (Dawid–Skene's, the agreement with the majority), 0 for a reliability or correlation
#: (GLAD's alpha, KOS, the circular mean's mean cosine, the rankings' Kendall tau). Methods whose scalar
#: has no fixed chance level (Jaccard with the kept set, MACE's competence) are not listed: no flag.
CHANCE_SKILL: dict[str, float] = {
    "mv": 0.5, "wawa": 0.5, "zbs": 0.5, "ds": 0.5, "bds": 0.5, "ds_ml": 0.5, "ds1": 0.5,
    "glad": 0.0, "kos": 0.0, "circular": 0.0, "kemeny": 0.0, "borda": 0.0,
}


def skill_below_chance(skill: Any, method: str | None) -> bool:
    """Whether a worker's estimated skill is no better than random answers: on or under the diagonal
    tpr + tnr = 1 for rates (the skill scatter's dotted line), at or under the method's `CHANCE_SKILL`."""
    if isinstance(skill, dict):
        tpr, tnr = skill.get("tpr"), skill.get("tnr")
        return tpr is not None and tnr is not None and float(tpr) + float(tnr) <= 1.0
    if isinstance(skill, (int, float)) and not isinstance(skill, bool) and method in CHANCE_SKILL:
        return math.isfinite(skill) and float(skill) <= CHANCE_SKILL[method]
    return False


def angle_spreads(votes: Votes, kind: TaskKind | None = None) -> list[float]:
    """The spread (`TaskKind.vote_spread`, degrees) of each task's votes, tasks with two or more."""
    spread = (kind.vote_spread if kind is not None else None) or _circular_std
    by_task: dict[int, list[float]] = {}
    for task, angle in zip(votes.task_ids.tolist(), _values(votes)):
        if angle is not None:
            by_task.setdefault(task, []).append(float(angle))
    return [spread(a) for a in by_task.values() if len(a) >= 2]


def _circular_std(angles: list) -> float:
    return cons.circular_std(angles)


def disagreement(kind: str, answers: list[dict]) -> float:
    """Share of a task's answers that differ from its most common answer (0 = unanimous)."""
    return get_kind(kind).disagreement(answers)


# ---------------------------------------------------------------- plots

@dataclass(frozen=True)
class Plot:
    name: str
    title: str
    caption: str


PLOTS = {plot.name: plot for plot in (
    Plot("kofn", "k-of-n rule against gold",
         "Precision and recall of keeping an item chosen by at least k workers, on gold tasks."),
    Plot("votes", "Votes used per task", "Counted answers per task (the online model stops early)."),
    Plot("risk", "Risk per task", "Risk of the consolidated label, from the last consolidation."),
    Plot("skills", "Worker skill", "True-positive vs true-negative rate of each worker, from the last consolidation."),
    Plot("spread", "Angle spread", "Circular standard deviation of each task's angles."),
    Plot("actions", "Visual actions (heavy tail)",
         "How often each visual action was chosen, most frequent first (log scale)."),
)}


def available_plots(project: Project) -> list[Plot]:
    """The kind's plots (`TaskKind.plots`), and the votes and risks of every adaptive project."""
    names = set(get_kind(project.kind).plots) | ({"votes", "risk"} if project.adaptive else set())
    return [plot for name, plot in PLOTS.items() if name in names]


def _figure(width: float = 5.6, height: float = 3.4) -> Figure:
    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    return fig


def _axes(fig: Figure, title: str, xlabel: str, ylabel: str):
    ax = fig.add_subplot()
    ax.set_title(title, fontsize=11)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.spines[["top", "right"]].set_visible(False)
    ax.grid(True, alpha=0.25)
    return ax


def _empty(ax, message: str) -> None:
    ax.text(0.5, 0.5, message, ha="center", va="center", transform=ax.transAxes, color=GREY)
    ax.set_xticks([])
    ax.set_yticks([])


def _svg(fig: Figure) -> str:
    buf = io.StringIO()
    with matplotlib.rc_context({"svg.fonttype": "none", "svg.hashsalt": "crowdset"}):
        fig.savefig(buf, format="svg", metadata={"Date": None})
    return buf.getvalue()


def kofn_curve(session: Session, project: Project, votes: Votes | None = None) -> list[dict]:
    votes = votes if votes is not None else votes_for(session, project)
    gold = gold_answers(session, project.id)
    vote = get_kind(project.kind).vote
    if vote is None:
        return []
    truth = {t: vote(a) for t, a in gold.items()}
    pairs = [(t, chosen) for t, chosen in zip(votes.task_ids.tolist(), _values(votes)) if t in truth]
    if not pairs:
        return []
    return cons.set_kofn_precision_recall([t for t, _ in pairs], [s for _, s in pairs], truth)


def _plot_kofn(session, project, votes) -> Figure:
    fig = _figure()
    ax = _axes(fig, "k-of-n against gold", "k (workers who chose the item)", "")
    rows = kofn_curve(session, project, votes)
    if not rows:
        _empty(ax, "no gold tasks with answers yet")
        return fig
    ks = [r["k"] for r in rows]
    ax.plot(ks, [r["precision"] for r in rows], "o-", color=ACCENT, label="precision")
    ax.plot(ks, [r["recall"] for r in rows], "s-", color=ACCENT_2, label="recall")
    run = latest_consolidation(session, project.id)
    chosen = int((run.params or {}).get("k", 3)) if run else 3
    if chosen in ks:
        ax.axvline(chosen, color=GREY, linestyle="--", linewidth=1)
        ax.text(chosen, 0.03, f" k = {chosen}", color=GREY)
    ax.set_ylim(0, 1.05)
    ax.set_xticks(ks)
    ax.legend(frameon=False, loc="lower left")
    return fig


def _plot_votes(session, project, votes) -> Figure:
    fig = _figure()
    ax = _axes(fig, "Votes used per task", "counted answers", "tasks")
    counts = Counter(votes.task_ids.tolist())
    if not counts:
        _empty(ax, "no answers yet")
        return fig
    values = list(counts.values())
    bins = [x - 0.5 for x in range(1, max(values) + 2)]
    ax.hist(values, bins=bins, color=ACCENT, edgecolor="white")
    ax.set_xticks(range(1, max(values) + 1))
    return fig


def _plot_risk(session, project, votes) -> Figure:
    fig = _figure()
    ax = _axes(fig, "Risk of the consolidated label", "risk", "tasks")
    run = latest_consolidation(session, project.id)
    risks = [_risk(r) for _, r in (results_store.iterate(session, run.id) if run else []) if r.get("risk") is not None]
    if not risks:
        _empty(ax, "no consolidation with risks yet")
        return fig
    ax.hist(risks, bins=20, range=(0, 0.5), color=ACCENT, edgecolor="white")
    if project.adaptive and project.adaptive.get("min_risk") is not None:
        ax.axvline(float(project.adaptive["min_risk"]), color=ACCENT_2, linestyle="--", linewidth=1,
                   label="min_risk")
        ax.legend(frameon=False)
    return fig


def _risk(record: dict) -> float:
    """A record's risk: a label's, or the least sure part's of a keypoints record (a list, one a part)."""
    risk = record["risk"]
    if isinstance(risk, list):
        return float(max(risk)) if risk else 0.0
    return float(risk)


def _plot_skills(session, project, votes) -> Figure:
    fig = _figure(4.6, 4.2)
    ax = _axes(fig, "Worker skill", "true-negative rate", "true-positive rate")
    run = latest_consolidation(session, project.id)
    points = [(s["tnr"], s["tpr"]) for s in (run.worker_skills.values() if run else [])
              if isinstance(s, dict) and s.get("tpr") is not None and s.get("tnr") is not None]
    if not points:
        _empty(ax, "no consolidation with worker rates yet")
        return fig
    ax.plot([0, 1], [1, 0], color=GREY, linewidth=1, linestyle=":")
    ax.scatter([p[0] for p in points], [p[1] for p in points], s=28, color=ACCENT, alpha=0.8, edgecolors="white")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_aspect("equal")
    ax.text(0.02, 0.05, "dotted: random guessing", color=GREY, fontsize=8, transform=ax.transAxes)
    return fig


def _plot_spread(session, project, votes) -> Figure:
    fig = _figure()
    ax = _axes(fig, "Angle spread per task", "circular std (degrees)", "tasks")
    spreads = angle_spreads(votes, get_kind(project.kind))
    if not spreads:
        _empty(ax, "no task with two answers yet")
        return fig
    ax.hist(spreads, bins=18, range=(0, max(90.0, max(spreads))), color=ACCENT, edgecolor="white")
    return fig


def action_frequencies(votes: Votes) -> list[tuple[int, int]]:
    counts = Counter(a for actions in _values(votes) for a in actions)  # multilabel: the visual actions
    return sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))


def _plot_actions(session, project, votes) -> Figure:
    from matplotlib.ticker import ScalarFormatter

    from annotation_tasks import vvn

    fig = _figure(6.4, 3.8)
    ax = _axes(fig, "Visual actions, most frequent first", "", "times chosen (log scale)")
    freq = action_frequencies(votes)
    if not freq:
        _empty(ax, "no answers yet")
        return fig
    names = vvn.actions_by_id()
    ranks = list(range(1, len(freq) + 1))
    ax.bar(ranks, [c for _, c in freq], color=ACCENT, width=0.8)
    ax.set_yscale("log")
    ax.set_ylim(bottom=0.8, top=max(c for _, c in freq) * 1.5)
    ax.yaxis.set_major_formatter(ScalarFormatter())
    ax.grid(False, axis="x")
    if len(freq) <= 40:
        ax.set_xticks(ranks, [names[a].name if a in names else str(a) for a, _ in freq], rotation=60,
                      ha="right", fontsize=8)
    else:
        ax.set_xlabel(f"rank of the {len(freq)} actions chosen")
    return fig


PLOTTERS: dict[str, Callable[[Session, Project, Votes], Figure]] = {
    "kofn": _plot_kofn, "votes": _plot_votes, "risk": _plot_risk, "skills": _plot_skills,
    "spread": _plot_spread, "actions": _plot_actions,
}


def plot_svg(session: Session, project: Project, name: str) -> str | None:
    """The SVG text of one of the project's plots, or None when the project has no such plot."""
    if name not in {p.name for p in available_plots(project)}:
        return None
    return _svg(PLOTTERS[name](session, project, votes_for(session, project)))
