"""Replay recorded answers through the online model: how many votes would adaptive redundancy use?"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from consolidation._encoding import encode_ids
from consolidation.dawid_skene import DawidSkene
from consolidation.machine import MachineWorker, machine_records, predictions_as_votes
from consolidation.majority_vote import MajorityVote
from consolidation.online import OnlineBinary, OnlineMulticlass
from consolidation.risk_first import next_task


@dataclass
class ReplayResult:
    tasks: np.ndarray
    votes_used: np.ndarray  # per task
    votes_available: np.ndarray
    online_accuracy: float
    mv_accuracy: float  # fixed budget: same total number of votes, spread evenly over tasks
    ds_accuracy: float
    n_gold: int
    params: dict = field(default_factory=dict)
    machine: dict = field(default_factory=dict)  # machine worker -> record (votes, accuracy, information)

    @property
    def mean_votes(self) -> float:
        return float(self.votes_used.mean())

    @property
    def total_votes(self) -> int:
        return int(self.votes_used.sum())


def _accuracy(task_ids, labels, truth: Mapping) -> tuple[float, int]:
    hits = [labels[i] == truth[t] for i, t in enumerate(task_ids.tolist()) if t in truth]
    return (float(np.mean(hits)) if hits else float("nan")), len(hits)


def replay(
    tasks: Sequence[Any],
    workers: Sequence[Any],
    labels: Sequence[Any],
    truth: Mapping[Any, Any],
    min_risk: float = 0.02,
    min_votes: int = 2,
    max_votes: int | None = None,
    seed: int = 0,
    binary: bool | None = None,
    refit_every: int | None = None,
    prior_strength: float = 2.0,
    predictions: Mapping[Any, tuple[Any, float | None]] | None = None,
    machine: MachineWorker | None = None,
    policy: str = "random",
    fairness_wait: int | None = None,
) -> ReplayResult:
    """Feed the answers in a random order; each task takes votes until the model says it is done.

    An answer for a finished task is not bought (skipped). After each vote the task's posterior
    comes from :meth:`task_posterior` with the current worker records; the records are updated by
    :meth:`partial_fit` every `refit_every` bought votes (default: a tenth of the tasks, at
    least 20), as the service would do in the background. At the end the model is fitted on
    the bought votes. Majority vote and Dawid–Skene get the same total budget, spread evenly
    over tasks (each task's first votes in the same random order).

    `predictions` (task -> (label, score or None)) add a machine worker (`machine`, default
    :class:`MachineWorker`): its vote is in every posterior and in the fits of the tasks that have
    a human vote, its record is learned like a person's, and `min_votes`/`max_votes` count human
    votes only. ``policy="risk_first"``: instead of the random order, the next vote goes to the
    unfinished task of highest risk (:func:`consolidation.risk_first.next_task`, fairness floor
    `fairness_wait` turns, default twice the number of tasks), the task's answers in their random order.
    """
    if policy not in ("random", "risk_first"):
        raise ValueError(f"policy must be 'random' or 'risk_first', got {policy!r}")
    tasks, workers, labels = list(tasks), list(workers), list(labels)
    task_ids, t = encode_ids(tasks, "tasks")
    n_tasks = len(task_ids)
    classes, _ = encode_ids(labels, "labels")
    if binary is None:
        binary = set(classes.tolist()) <= {0, 1}
    if predictions is not None and machine is None:
        machine = MachineWorker()
    params: dict[str, Any] = dict(min_risk=min_risk, min_votes=min_votes, max_votes=max_votes,
                                  prior_strength=prior_strength)
    machine_ids = machine.workers if predictions is not None and machine is not None else []

    def new_model():
        if binary:
            return OnlineBinary(machine_workers=machine_ids, **params)
        return OnlineMulticlass(classes=classes.tolist(), machine_workers=machine_ids, **params)

    model = new_model()
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(t))
    refit_every = refit_every or max(20, n_tasks // 10)
    fairness_wait = fairness_wait or 2 * n_tasks
    # The machine's vote of each task (worker, label), or None.
    machine_vote: list[tuple[str, Any] | None] = [None] * n_tasks
    if predictions is not None and machine is not None:
        mt, mw, ml = predictions_as_votes(predictions, machine, task_ids.tolist())
        code_of = {task: j for j, task in enumerate(task_ids.tolist())}
        for task, worker, label in zip(mt, mw, ml):
            machine_vote[code_of[task]] = (worker, label)
    machine_fitted = np.zeros(n_tasks, dtype=bool)

    used_rows: list[int] = []
    pending: list[int] = []
    task_workers: list[list] = [[] for _ in range(n_tasks)]
    task_votes: list[list] = [[] for _ in range(n_tasks)]
    finished = np.zeros(n_tasks, dtype=bool)

    def posterior_risk(j: int) -> float:
        extra = machine_vote[j]
        ws, vs = task_workers[j], task_votes[j]
        if extra is not None:
            ws, vs = ws + [extra[0]], vs + [extra[1]]
        return model.task_posterior(ws, vs)[1]

    def refit() -> None:
        nonlocal pending
        pt, pw, pl = [tasks[r] for r in pending], [workers[r] for r in pending], [labels[r] for r in pending]
        for r in pending:
            j = t[r]
            if machine_vote[j] is not None and not machine_fitted[j]:
                machine_fitted[j] = True
                pt.append(tasks[r])
                pw.append(machine_vote[j][0])
                pl.append(machine_vote[j][1])
        model.partial_fit(pt, pw, pl)
        pending = []

    def buy(row: int) -> int:
        j = t[row]
        used_rows.append(row)
        pending.append(row)
        task_workers[j].append(workers[row])
        task_votes[j].append(labels[row])
        finished[j] = model.is_finished(len(task_votes[j]), posterior_risk(j))
        return j

    if policy == "random":
        for row in order.tolist():
            if finished[t[row]]:
                continue
            buy(row)
            if len(pending) >= refit_every:
                refit()
    else:
        queues: list[list[int]] = [[] for _ in range(n_tasks)]
        for row in order.tolist():
            queues[t[row]].append(row)
        taken = np.zeros(n_tasks, dtype=np.intp)
        available_rows = np.array([len(q) for q in queues], dtype=np.intp)
        risk = np.array([posterior_risk(j) for j in range(n_tasks)])
        last_served = np.zeros(n_tasks, dtype=np.intp)
        step = 0
        while True:
            eligible = ~finished & (taken < available_rows)
            j = next_task(risk, taken, step - last_served, eligible, fairness_wait)
            if j is None:
                break
            buy(queues[j][taken[j]])
            taken[j] += 1
            risk[j] = posterior_risk(j)
            step += 1
            last_served[j] = step
            if len(pending) >= refit_every:
                refit()
                risk = np.array([posterior_risk(i) for i in range(n_tasks)])
    used = np.asarray(used_rows, dtype=np.intp)
    ft, fw, fl = [tasks[r] for r in used], [workers[r] for r in used], [labels[r] for r in used]
    for j in np.unique(t[used]).tolist():
        if machine_vote[j] is not None:
            ft.append(task_ids[j])
            fw.append(machine_vote[j][0])
            fl.append(machine_vote[j][1])
    final = new_model().fit(ft, fw, fl)
    records = machine_records(final, machine) if machine_ids and machine is not None else {}
    online_acc, n_gold = _accuracy(final.tasks_, list(final.labels_), truth)
    votes_used = np.bincount(t[used], minlength=n_tasks)
    available = np.bincount(t, minlength=n_tasks)

    # Same budget, spread evenly: every task its first `base` votes (in the same random order),
    # the remainder to randomly chosen tasks.
    budget = int(votes_used.sum())
    quota = np.minimum(np.full(n_tasks, budget // n_tasks), available)
    extra = budget - int(quota.sum())
    for j in rng.permutation(n_tasks).tolist():
        if extra <= 0:
            break
        if quota[j] < available[j]:
            quota[j] += 1
            extra -= 1
    rank_in_task = np.empty(len(t), dtype=np.intp)
    seen = np.zeros(n_tasks, dtype=np.intp)
    for row in order.tolist():
        rank_in_task[row] = seen[t[row]]
        seen[t[row]] += 1
    fixed = np.flatnonzero(rank_in_task < quota[t])
    ft, fw, fl = [tasks[r] for r in fixed], [workers[r] for r in fixed], [labels[r] for r in fixed]
    mv = MajorityVote().fit(ft, fw, fl)
    ds = DawidSkene().fit(ft, fw, fl)
    mv_acc, _ = _accuracy(mv.tasks_, list(mv.labels_), truth)
    ds_acc, _ = _accuracy(ds.tasks_, list(ds.labels_), truth)
    return ReplayResult(
        tasks=task_ids,
        votes_used=votes_used,
        votes_available=available,
        online_accuracy=online_acc,
        mv_accuracy=mv_acc,
        ds_accuracy=ds_acc,
        n_gold=n_gold,
        params=dict(params, seed=seed, binary=binary, refit_every=refit_every, policy=policy,
                    fairness_wait=fairness_wait, machine=bool(machine_ids)),
        machine=records,
    )
