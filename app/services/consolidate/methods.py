"""The consolidation methods: a registry of `Method`s by answer type, and the fit of one on a project's votes.

A method says what it reads of each answer (`Method.reads`), whether a fit may run one range of tasks
at a time (`Method.per_task`) or reads the votes itself into a spilled matrix (`Method.spilled`), and
turns a fitted `consolidation/` model into per-task records (`Results`, made one task at a time).
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace
from typing import Any, Callable, ClassVar, Iterator

import numpy as np
from sqlalchemy.orm import Session

import consolidation as cons
from annotation_tasks import get_kind
from app.models import Project
from app.services.consolidate import exclusion
from app.services.consolidate.votes import ListValued, Votes, _task_ranges, counted_votes, label_column
from app.services.errors import Invalid
from consolidation.dawid_skene import SpilledTaskVoteMatrix
from consolidation.online import binary_codes


def _label(kind: str) -> dict[str, Callable[[dict], Any]]:
    """The one column the yes/no methods read: the answer's label (`TaskKind.vote`)."""
    return {"label": label_column(kind)}


@dataclass(frozen=True, eq=False)
class Results:
    """A fit's per-task results, made one task at a time from the model's arrays (never one dict of
    them all): `tasks` are the task ids in the model's order, `record(i)` is the result of `tasks[i]`."""

    tasks: np.ndarray
    record: Callable[[int], dict]
    skills: dict = field(default_factory=dict)  # per-worker skills by worker name
    chosen: dict | None = None  # method auto: the model it chose and why (stored in the run's params)
    excluded: dict | None = None  # the workers left out and why (`exclusion.Exclusion.record`)
    reads_database: ClassVar[bool] = False  # made from the fitted model alone

    def __len__(self) -> int:
        return len(self.tasks)

    def items(self, *, by_task: bool = False) -> Iterator[tuple[int, dict]]:
        """`(task_id, record)` in the model's order, or in task-id order (`by_task`)."""
        order = np.argsort(self.tasks, kind="stable").tolist() if by_task else range(len(self.tasks))
        tasks = self.tasks
        for i in order:
            yield int(tasks[i]), self.record(i)

    def as_dict(self) -> dict[int, dict]:
        return dict(self.items())


NO_RESULTS = Results(np.empty(0, np.int64), lambda i: {})


class RangeResults:
    """The results of a per-task method (`Method.per_task`), fitted one range of tasks at a time
    (`_task_ranges`), so that a fit holds one range's votes, never the project's. Made once, in
    task-id order; `skills`, the per-answer means over every range, once they are made."""

    reads_database = True  # each range is read as its records are made
    chosen = None
    excluded: dict | None = None

    def __init__(self, fitted: Iterator[tuple[Results, dict]]):
        self._fitted = fitted
        self._totals: dict[str, list] = {}
        self._made = False

    def items(self, *, by_task: bool = True) -> Iterator[tuple[int, dict]]:
        """`(task_id, record)` in task-id order (the ranges are in task-id order, and so is each one)."""
        totals = self._totals
        for results, skill_totals in self._fitted:
            for name, (total, count) in skill_totals.items():
                acc = totals.setdefault(name, [0.0, 0])
                acc[0] += total
                acc[1] += count
            yield from results.items(by_task=True)
            del results
        self._made = True

    def as_dict(self) -> dict[int, dict]:
        return dict(self.items())

    @property
    def skills(self) -> dict[str, float | None]:
        if not self._made:
            raise RuntimeError("the skills of a per-task method are known once its results are made")
        return {name: (total / count if count else None) for name, (total, count) in sorted(self._totals.items())}


class SpilledResults:
    """The results of a yes/no model fitted on votes spilled a range of tasks at a time
    (`_spilled_label_model`): made from the spilled blocks (no database read), in task-id order,
    once. Records: label, confidence, prob, risk, and with `n_votes` (the online model's) n_votes."""

    reads_database = False
    chosen = None
    excluded: dict | None = None

    def __init__(self, model, matrix: SpilledTaskVoteMatrix, skills: dict, n_votes: bool):
        self._model, self._matrix, self.skills, self._n_votes = model, matrix, skills, n_votes

    def items(self, *, by_task: bool = True) -> Iterator[tuple[int, dict]]:
        try:
            for task_ids, proba, n_votes in self._model.posterior_blocks(self._matrix):
                labels = proba.argmax(axis=1)
                prob = proba[:, 1]
                risk = prob * (1 - labels) + (1 - prob) * labels
                for task_id, label, confidence, p, r, n in zip(task_ids.tolist(), labels.tolist(),
                                                                proba.max(axis=1).tolist(), prob.tolist(),
                                                                risk.tolist(), n_votes.tolist()):
                    # The fields of `_label_results` and `_binary_mv`, in the order they always had.
                    record = {"label": label, "confidence": confidence, "prob": p, "risk": r}
                    if self._n_votes:
                        record["n_votes"] = n
                    yield task_id, record
        finally:
            self._matrix.close()

    def as_dict(self) -> dict[int, dict]:
        return dict(self.items())



def _tasks_of(model) -> np.ndarray:
    return np.asarray(model.tasks_)


def _label_results(model) -> Results:
    proba = getattr(model, "proba_", None)

    def record(i: int) -> dict:
        label = model.labels_[i]
        label = label.item() if hasattr(label, "item") else label
        rec: dict[str, Any] = {"label": label}
        if proba is not None:
            row = np.asarray(proba[i], dtype=float)
            rec["confidence"] = float(row.max()) if row.ndim else float(max(row, 1 - row))
            if row.ndim and row.size == 2:
                rec["prob"] = float(row[1])
        return rec

    return Results(_tasks_of(model), record)


def _skills_or_totals(model, votes: Votes, per_task: bool) -> dict:
    return _skill_totals(model, votes) if per_task else _skills(model, votes)


def _skill_totals(model, votes: Votes) -> dict[str, tuple[float, int]]:
    """Per-worker `(sum, count)` of the scores behind a per-task model's skills, by worker name."""
    return {w: (s, c) for w, s, c in zip(votes.names_of(model.workers_), np.asarray(model.skill_sum_, float).tolist(),
                                           np.asarray(model.skill_count_).tolist())}


def _skills(model, votes: Votes) -> dict[str, Any]:
    """Per-worker skills keyed by worker name (the model was fitted on the worker codes)."""
    skills = getattr(model, "skills_", None)
    if skills is None:
        return {}
    return {w: (None if s is None or (isinstance(s, float) and np.isnan(s)) else float(s))
            for w, s in zip(votes.names_of(model.workers_), np.asarray(skills, dtype=float).tolist())}


def _spilled_label_model(factory, dtype, skills_of: Callable[[Any, int], Any], n_votes: bool = False):
    """A yes/no method fitted on the counted votes read a range of tasks at a time into a spilled
    vote matrix (`SpilledTaskVoteMatrix`, `fit_blocks`): the fit holds one range's votes and the
    per-worker records, never the project's votes. The labels are 0 and 1; workers are numbered
    by the first range they vote in (by name within it), and the skills (`skills_of(model, code)`)
    are listed by name."""

    def run(session: Session, project: Project, method: str, params: dict,
            excluded: frozenset[int] = frozenset()) -> SpilledResults | Results:
        try:
            model = factory(**params)
        except TypeError as exc:
            raise _bad_params(method, exc) from None
        columns = _label(project.kind)  # the label of each answer
        matrix = SpilledTaskVoteMatrix(2, dtype=dtype)
        code_of: dict[str, int] = {}
        try:
            for first, last in _task_ranges(session, project.id):
                votes = counted_votes(session, project.id, columns, tasks=(first, last), excluded=excluded)
                if not len(votes):
                    continue
                codes = np.array([code_of.setdefault(name, len(code_of)) for name in votes.worker_names], np.int32)
                task_ids, t = np.unique(votes.task_ids, return_inverse=True)
                matrix.add(task_ids, t.astype(np.int32), codes[votes.worker_codes], binary_codes(votes["label"]))
                del votes, codes, task_ids, t
            if matrix.n_votes == 0:
                matrix.close()
                return NO_RESULTS
            try:
                model.fit_blocks(matrix)
            except ValueError as exc:  # a parameter the model refuses (BayesianDawidSkene's strength, ...)
                raise _bad_params(method, exc) from None
        except BaseException:
            matrix.close()
            raise
        names = list(code_of)
        skills = {names[c]: skills_of(model, c) for c in sorted(range(len(names)), key=names.__getitem__)}
        return SpilledResults(model, matrix, skills, n_votes)

    return run


def _skill(model, code: int) -> float | None:
    skill = float(model.skills_[code])
    return None if np.isnan(skill) else skill


_binary_online = _spilled_label_model(cons.OnlineBinary, np.float64, n_votes=True, skills_of=lambda model, c: {
    "tpr": float(model.tpr_[c]), "tnr": float(model.tnr_[c])})


def _mv_per_task(params: dict) -> bool:
    return params.get("tie_break", "first") != "random"  # random ties are drawn in order over the whole fit


def _binary_mv(kind: str, votes: Votes, params: dict) -> tuple[Results, dict]:
    # Both labels always (a range, or a project, may have votes for one only): `prob` in every record.
    model = cons.MajorityVote(**params).fit(votes.task_ids, votes.worker_codes, binary_codes(votes["label"]),
                                            classes=[0, 1])
    labels = _label_results(model)

    def record(i: int) -> dict:
        rec = labels.record(i)
        lab = rec["label"]
        rec["risk"] = rec["prob"] * (1 - lab) + (1 - rec["prob"]) * lab
        return rec

    return Results(labels.tasks, record), _skills_or_totals(model, votes, _mv_per_task(params))


def _interactions_kofn(kind: str, votes: Votes, params: dict) -> tuple[Results, dict]:
    k = int(params.get("k", 3))
    objects = cons.SetKofN(k=k).fit(votes.task_ids, votes.worker_codes, votes["interactions"])
    flags = cons.KofN(k=k).fit(votes.task_ids, votes.worker_codes, votes["occluded"])

    def record(i: int) -> dict:
        return {
            "object_ids": [int(x) for x in objects.labels_[i]],
            "votes": {str(key): int(c) for key, c in sorted(objects.counts_[i].items())},
            "levels": {str(a): [int(x) for x in ids] for a, ids in objects.levels_[i].items()},
            "occluded": bool(flags.labels_[i]),
            "occluded_votes": int(flags.n_positive_[i]),
            "n_votes": int(objects.n_votes_[i]),
            "k": k,
        }

    return Results(_tasks_of(objects), record), _skill_totals(objects, votes)


def _actions_agreement(kind: str, votes: Votes, params: dict) -> tuple[Results, dict]:
    k = int(params.get("k", 2))
    actions = cons.MultiLabelAgreement(k=k).fit(votes.task_ids, votes.worker_codes, votes["visual_actions"])
    adverbs = cons.MultiLabelAgreement(k=k).fit(votes.task_ids, votes.worker_codes, votes["adverbs"])
    tasks = _tasks_of(actions)
    if np.array_equal(tasks, _tasks_of(adverbs)):
        adverb_of = None  # both fitted on the same task ids: the same task order, no index to hold
    else:
        adverb_index = {t: i for i, t in enumerate(np.asarray(adverbs.tasks_).tolist())}
        task_list = tasks.tolist()
        adverb_of = lambda i: adverb_index[task_list[i]]  # noqa: E731

    def record(i: int) -> dict:
        j = i if adverb_of is None else adverb_of(i)
        return {
            "n_votes": int(actions.n_votes_[i]),
            "action_votes": {str(key): int(c) for key, c in sorted(actions.counts_[i].items())},
            "adverb_votes": {str(key): int(c) for key, c in sorted(adverbs.counts_[j].items())},
            # The ids at the chosen agreement level k (default: 2 of 3); the export keeps every level.
            "visual_actions": [int(x) for x in actions.labels_[i]],
            "adverbs": [int(x) for x in adverbs.labels_[j]],
            "k": k,
        }

    return Results(tasks, record), _skill_totals(actions, votes)


def _circular_per_task(params: dict) -> bool:
    return not (params.get("estimate_bias") or params.get("estimate_spread"))  # those span the tasks


def _circular(kind: str, votes: Votes, params: dict) -> tuple[Results, dict]:
    model = cons.CircularMean(**params).fit(votes.task_ids, votes.worker_codes, votes["angle_deg"])
    return Results(_tasks_of(model), lambda i: {"angle_avg": float(model.labels_[i]),
                                                "angle_dev": float(model.std_[i]),
                                                "n_votes": int(model.n_votes_[i])}), \
        _skills_or_totals(model, votes, _circular_per_task(params))


def _ranking(factory):
    def run(kind: str, votes: Votes, params: dict) -> tuple[Results, dict]:
        model = factory(**params).fit(votes.task_ids, votes.worker_codes, votes["order"])
        return Results(_tasks_of(model), lambda i: {
            "consensus_order": [str(x) for x in model.labels_[i]],
            "position_agreement": [float(x) for x in model.position_agreement_[i]],
            "n_workers": int(model.n_workers_[i])}), _skill_totals(model, votes)
    return run


def _part_clicks(kind: str, votes: Votes, params: dict) -> tuple[Results, dict]:
    from consolidation.part_clicks import part_clicks_results

    answers = [{"keypoints": clicks} for clicks in votes["keypoints"]]
    results, model = part_clicks_results(votes.task_ids, votes.worker_codes, answers, **params)
    tasks = list(results)
    return Results(np.array([int(t) for t in tasks], dtype=np.int64), lambda i: results[tasks[i]]), \
        _skills(model, votes)


def _binary_label_model(factory):
    """A yes/no method fitted once on all the counted votes (labels 0 and 1): GLAD, MACE, Wawa,
    ZeroBasedSkill, KOS, auto. Records as the EM models' (label, confidence, prob, risk); `auto`'s
    also name the model it chose (`model`), and its choice and reason go to the run (`chosen`)."""

    def run(kind: str, votes: Votes, params: dict) -> tuple[Results, dict]:
        # A finished auto run's params hold its choice ("auto"): running them again chooses afresh.
        model = factory(**{k: v for k, v in params.items() if not (k == "auto" and factory is cons.AutoLabelModel)})
        try:
            model.fit(votes.task_ids, votes.worker_codes, binary_codes(votes["label"]))
        except ValueError as exc:  # a refused parameter, or auto with no answer it can hold out
            raise Invalid([{"loc": ["body", "params"], "msg": f"{exc}", "type": "value_error"}]) from None
        labels = _label_results(model)
        chosen = getattr(model, "chosen_", None)

        def record(i: int) -> dict:
            rec = labels.record(i)
            if "prob" in rec:
                lab = rec["label"]
                rec["risk"] = rec["prob"] * (1 - lab) + (1 - rec["prob"]) * lab
            if chosen is not None:
                rec["model"] = chosen
            return rec

        results = Results(labels.tasks, record)
        if chosen is not None:
            scores = {name: (None if np.isnan(v) else float(v)) for name, v in model.scores_.items()}
            results = replace(results, chosen={"model": chosen, "reason": model.reason_, "criterion": model.criterion_,
                                               "scores": scores})
        return results, _skills(model, votes)

    return run


def _bayesian_ds(**params):
    """`ds`: the Bayesian Dawid–Skene with a learned prior strength (bench/consolidate.py)."""
    return cons.BayesianDawidSkene(**{"pooling": False, **params})


def _always(params: dict) -> bool:
    return True


def _never(params: dict) -> bool:
    return False


@dataclass(frozen=True, eq=False)
class Method:
    """One consolidation method of an answer type.

    `fit(kind, votes, params) -> (Results, skills)` on the votes `reads(kind)` gives; with `per_task(params)`
    true for the fit's parameters, the record of a task depends on that task's votes alone and the skills
    are means of a score per answer: `fit` then returns the per-worker `(sum, count)` of the scores instead
    of the skills, and is called one range of tasks at a time. A `spilled` method's `fit(session, project,
    method, params, excluded)` reads the votes itself (without the workers `excluded`) and returns
    results that carry their `skills`."""

    fit: Callable[..., Any]
    reads: Callable[[str], dict[str, Callable[[dict], Any]]] = _label
    per_task: Callable[[dict], bool] = _never
    spilled: bool = False
    #: Whether the project's adaptive-redundancy policy (`min_risk`, `min_votes`, `max_votes`) is the fit's
    #: default: "finished" in its results must then mean what stopped the leasing.
    takes_stopping_policy: bool = False


def _spilled(factory, dtype, skills_of, n_votes: bool = False) -> Method:
    return Method(_spilled_label_model(factory, dtype, skills_of, n_votes), spilled=True)


def _reads_interactions(kind: str) -> dict:
    return {"interactions": ListValued(lambda a: a.get("interactions", [])),
            "occluded": lambda a: bool(a.get("occluded"))}


def _reads_actions(kind: str) -> dict:
    return {"visual_actions": ListValued(lambda a: a.get("visual_actions", [])),
            "adverbs": ListValued(lambda a: a.get("adverbs", []))}


def _reads_order(kind: str) -> dict:
    return {"order": ListValued(lambda a: a["order"])}


def _reads_angle(kind: str) -> dict:
    return {"angle_deg": lambda a: float(a["angle_deg"])}


def _reads_keypoints(kind: str) -> dict:
    return {"keypoints": lambda a: np.asarray(a["keypoints"], dtype=float)}


def _label_model(factory) -> Method:
    return Method(_binary_label_model(factory))


METHODS: dict[str, dict[str, Method]] = {
    # EM in float32 (`_vote_matrix._EM_DTYPE`) for Dawid–Skene, float64 for the online model.
    "binary": {"online": Method(_binary_online, spilled=True),
               "mv": Method(_binary_mv, per_task=_mv_per_task),
               "ds": _spilled(_bayesian_ds, np.float32, _skill),
               "bds": _spilled(cons.BayesianDawidSkene, np.float32, _skill),
               "ds_ml": _spilled(cons.DawidSkene, np.float32, _skill),
               "ds1": _spilled(cons.OneCoinDawidSkene, np.float32, _skill),
               "wawa": _label_model(cons.Wawa), "zbs": _label_model(cons.ZeroBasedSkill),
               "glad": _label_model(cons.GLAD), "mace": _label_model(cons.MACE),
               "kos": _label_model(cons.KOS), "auto": _label_model(cons.AutoLabelModel)},
    "set": {"kofn": Method(_interactions_kofn, _reads_interactions, _always)},
    "multilabel": {"agreement_levels": Method(_actions_agreement, _reads_actions, _always)},
    "angle": {"circular": Method(_circular, _reads_angle, _circular_per_task)},
    "ranking": {"kemeny": Method(_ranking(cons.KemenyRanking), _reads_order, _always),
                "borda": Method(_ranking(cons.BordaRanking), _reads_order, _always)},
    "keypoints": {"part_clicks": Method(_part_clicks, _reads_keypoints, takes_stopping_policy=True)},
}


def methods_for(kind_name: str) -> dict[str, Method]:
    return METHODS.get(get_kind(kind_name).answer_type, {})


def compute(session: Session, project: Project, method: str | None, params: dict | None) -> tuple[str, dict, dict]:
    """(method, per-task results `{task_id: record}` in the model's task order, per-worker skills) of
    a project's counted votes; no writes. Builds every record: runs store theirs with `fit_results`."""
    method, results = fit_results(session, project, method, params)
    return method, results.as_dict(), results.skills


def fit_results(session: Session, project: Project, method: str | None,
                params: dict | None) -> tuple[str, Results | RangeResults | SpilledResults]:
    """(method, per-task results made one at a time, with the per-worker `skills`): from the model
    fitted on all the counted votes; for a per-task fit (`Method.per_task`) from one fit a range of
    tasks, made as they are read (the first range is fitted here, so a bad parameter fails here); for
    the yes/no EM models (`Method.spilled`) from a fit on votes spilled a range of tasks at a time.

    The exclusion options (`exclude_suspicious`, `exclude_workers`: app/services/consolidate/exclusion.py)
    are resolved here, once, and never reach the method; what they left out is the results' `excluded`."""
    available = methods_for(project.kind)
    method = method or get_kind(project.kind).default_method
    if method not in available:
        raise Invalid([{"loc": ["body", "method"], "msg": f"method {method!r} does not apply to kind "
                        f"{project.kind!r}; choose one of {sorted(available)}", "type": "value_error"}])
    chosen = available[method]
    params, options = exclusion.split(params)
    left_out = exclusion.resolve(session, project.id, options)
    method, results = _fit(session, project, method, chosen, params, left_out.worker_ids)
    if left_out.record is None:
        return method, results
    if isinstance(results, Results):
        return method, replace(results, excluded=left_out.record)
    results.excluded = left_out.record
    return method, results


def _fit(session: Session, project: Project, method: str, chosen: Method, params: dict,
         excluded: frozenset[int]) -> tuple[str, Results | RangeResults | SpilledResults]:
    if chosen.spilled:
        return method, chosen.fit(session, project, method, params, excluded)
    if chosen.per_task(params):
        fitted = _fit_ranges(session, project, method, chosen, params, excluded)
        first = next(fitted, None)
        return method, NO_RESULTS if first is None else RangeResults(itertools.chain([first], fitted))
    try:  # the method's fields of each answer are read here: a TypeError in them is the method's, as before
        votes = counted_votes(session, project.id, chosen.reads(project.kind), excluded=excluded)
    except TypeError as exc:
        raise _bad_params(method, exc) from None
    if not len(votes):
        return method, NO_RESULTS
    if chosen.takes_stopping_policy and project.adaptive:
        for key in ("min_risk", "min_votes", "max_votes"):
            if key in project.adaptive:
                params.setdefault(key, project.adaptive[key])
    try:
        results, skills = chosen.fit(project.kind, votes, params)
    except TypeError as exc:
        raise _bad_params(method, exc) from None
    return method, replace(results, skills=skills)


def _fit_ranges(session: Session, project: Project, method: str, chosen: Method,
                params: dict, excluded: frozenset[int]) -> Iterator[tuple[Results, dict]]:
    """`(results, skill totals)` of a per-task method, one fit per range of tasks that has votes."""
    columns = chosen.reads(project.kind)
    for first, last in _task_ranges(session, project.id):
        try:
            votes = counted_votes(session, project.id, columns, tasks=(first, last), excluded=excluded)
        except TypeError as exc:
            raise _bad_params(method, exc) from None
        if not len(votes):
            continue
        try:
            fitted = chosen.fit(project.kind, votes, params)
        except TypeError as exc:
            raise _bad_params(method, exc) from None
        del votes
        yield fitted
        del fitted


def _bad_params(method: str, exc: TypeError) -> Invalid:
    return Invalid([{"loc": ["body", "params"], "msg": f"bad parameters for {method}: {exc}", "type": "value_error"}])
