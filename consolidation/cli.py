"""`crowdset aggregate` and `crowdset replay`: consolidation from CSV files on the command line.

The lead wires these into `app/cli.py` with `add_commands(subparsers)`; until then
`python -m consolidation.cli aggregate ...` runs them directly.
"""
from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np

from consolidation.auto import AutoLabelModel
from consolidation.dawid_skene import BayesianDawidSkene, DawidSkene, OneCoinDawidSkene
from consolidation.glad import GLAD
from consolidation.kos import KOS
from consolidation.mace import MACE
from consolidation.majority_vote import MajorityVote
from consolidation.numeric import NumericMean, NumericMedian, NumericRobustMean, WorkerBiasNoise
from consolidation.online import OnlineMulticlass
from consolidation.replay import replay
from consolidation.weighted_vote import Wawa, ZeroBasedSkill

METHODS: dict[str, Callable[[argparse.Namespace], Any]] = {
    "mv": lambda args: MajorityVote(tie_break="random" if args.seed is not None else "first", random_state=args.seed),
    # `ds` is the Bayesian Dawid-Skene with a learned prior strength (bench/consolidate.py: never below
    # the plain one or majority vote on the crowds measured); `ds_ml` the plain maximum-likelihood one.
    "ds": lambda args: BayesianDawidSkene(pooling=False, n_iter=args.n_iter),
    "bds": lambda args: BayesianDawidSkene(n_iter=args.n_iter),
    "ds_ml": lambda args: DawidSkene(n_iter=args.n_iter),
    "ds1": lambda args: OneCoinDawidSkene(n_iter=args.n_iter),
    "online": lambda args: OnlineMulticlass(n_iter=args.n_iter),
    "wawa": lambda args: Wawa(),
    "zbs": lambda args: ZeroBasedSkill(n_iter=args.n_iter),
    "glad": lambda args: GLAD(n_iter=args.n_iter),
    "mace": lambda args: MACE(),
    "kos": lambda args: KOS(),
    "auto": lambda args: AutoLabelModel(),
}
# Numeric answers: the labels must be numbers; the output is task,value,std_error.
NUMERIC_METHODS = {
    "mean": lambda args: NumericMean(),
    "median": lambda args: NumericMedian(),
    "robust_mean": lambda args: NumericRobustMean(),
    "bias_noise": lambda args: WorkerBiasNoise(n_iter=args.n_iter),
}


class InputError(Exception):
    """A malformed input file; the message names the file and the line."""


def read_columns(path: Path, columns: tuple[str, ...]) -> list[list[str]]:
    """Rows of a CSV file with the named columns (extra columns allowed), validated line by line."""
    try:
        handle = open(path, newline="", encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{path}: cannot open: {exc.strerror}") from None
    with handle:
        reader = csv.reader(handle)
        try:
            header = next(reader, None)
            if header is None:
                raise InputError(f"{path}: empty file, expected a header line {','.join(columns)}")
            header = [h.strip().lstrip("\ufeff") for h in header]
            missing = [c for c in columns if c not in header]
            if missing:
                raise InputError(
                    f"{path}:1: header must name columns {','.join(columns)}; missing {','.join(missing)} "
                    f"(found {','.join(header)})"
                )
            where = [header.index(c) for c in columns]
            rows = []
            for row in reader:
                line = reader.line_num
                if not row or all(not cell.strip() for cell in row):
                    continue
                if len(row) != len(header):
                    raise InputError(f"{path}:{line}: expected {len(header)} fields ({','.join(header)}), "
                                     f"got {len(row)}")
                values = [row[i].strip() for i in where]
                for name, value in zip(columns, values):
                    if not value:
                        raise InputError(f"{path}:{line}: empty {name}")
                rows.append(values)
        except csv.Error as exc:
            raise InputError(f"{path}:{reader.line_num}: malformed CSV: {exc}") from None
        except UnicodeDecodeError as exc:
            raise InputError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    if not rows:
        raise InputError(f"{path}: no data rows after the header")
    return rows


def as_labels(values: list[str]) -> list[Any]:
    """Integers when every label is a plain integer (so that 10 sorts after 9), else strings."""
    try:
        ints = [int(v) for v in values]
    except ValueError:
        return values
    return ints if all(str(i) == v for i, v in zip(ints, values)) else values


def read_answers(path: Path) -> tuple[list[str], list[str], list[Any]]:
    rows = read_columns(path, ("task", "worker", "label"))
    tasks, workers, labels = (list(col) for col in zip(*rows))
    return tasks, workers, as_labels(labels)


def read_truth(path: Path, label_type_like: list[Any]) -> dict[str, Any]:
    rows = read_columns(path, ("task", "true_label"))
    truth: dict[str, Any] = {}
    values = [r[1] for r in rows]
    converted = as_labels(values) if label_type_like and isinstance(label_type_like[0], int) else values
    for (task, _), label in zip(rows, converted):
        if task in truth and truth[task] != label:
            raise InputError(f"{path}: task {task!r} has two different true labels")
        truth[task] = label
    return truth


def read_predictions(path: Path, label_type_like: list[Any]) -> dict[str, tuple[Any, float | None]]:
    """A predictor's answers, CSV `task,label[,score]`: task -> (label, score or None)."""
    try:
        with open(path, newline="", encoding="utf-8") as handle:
            header = [h.strip().lstrip("\ufeff") for h in next(csv.reader(handle), [])]
    except OSError as exc:
        raise InputError(f"{path}: cannot open: {exc.strerror}") from None
    with_score = "score" in header
    rows = read_columns(path, ("task", "label", "score") if with_score else ("task", "label"))
    values = [r[1] for r in rows]
    labels = as_labels(values) if label_type_like and isinstance(label_type_like[0], int) else values
    out: dict[str, tuple[Any, float | None]] = {}
    for line, (row, label) in enumerate(zip(rows, labels), start=2):
        score = None
        if with_score and row[2].strip():
            try:
                score = float(row[2])
            except ValueError:
                raise InputError(f"{path}: score {row[2]!r} (data row {line - 1}) is not a number") from None
            if not 0.0 <= score <= 1.0:
                raise InputError(f"{path}: score {score} (data row {line - 1}) is not between 0 and 1")
        out[row[0]] = (label, score)
    return out


def accuracy(tasks, labels, truth: dict) -> tuple[float, int]:
    hits = [truth[t] == y for t, y in zip(tasks, labels) if t in truth]
    return (float(np.mean(hits)) if hits else float("nan")), len(hits)


def read_numeric_answers(path: Path) -> tuple[list[str], list[str], list[float]]:
    rows = read_columns(path, ("task", "worker", "label"))
    values = []
    for line, (_, _, label) in enumerate(rows, start=2):
        try:
            value = float(label)
        except ValueError:
            raise InputError(f"{path}: label {label!r} (data row {line - 1}) is not a number; "
                             f"methods {','.join(sorted(NUMERIC_METHODS))} need numeric labels") from None
        if not np.isfinite(value):
            raise InputError(f"{path}: label {label!r} (data row {line - 1}) is not a finite number")
        values.append(value)
    return [r[0] for r in rows], [r[1] for r in rows], values


def _write_in_input_order(out: Path, header: list[str], tasks, out_tasks: list, row) -> bool:
    """One CSV row per fitted task, in the order the tasks first appear in the input; False (and a
    one-line error) when the file cannot be written."""
    first_seen = {t: i for i, t in reversed(list(enumerate(tasks)))}
    try:
        with open(out, "w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow(header)
            for i in sorted(range(len(out_tasks)), key=lambda i: first_seen[out_tasks[i]]):
                writer.writerow(row(i))
    except OSError as exc:
        print(f"error: {out}: cannot write: {exc.strerror}", file=sys.stderr)
        return False
    return True


def cmd_aggregate_numeric(args: argparse.Namespace) -> int:
    try:
        tasks, workers, values = read_numeric_answers(Path(args.answers))
        truth = None
        if args.truth:
            rows = read_columns(Path(args.truth), ("task", "true_label"))
            try:
                truth = {task: float(v) for task, v in rows}
            except ValueError:
                raise InputError(f"{args.truth}: true_label values must be numbers") from None
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    model = NUMERIC_METHODS[args.method](args).fit(tasks, workers, values)
    out_tasks = model.tasks_.tolist()
    out = Path(args.out)

    def row(i: int) -> list:
        se = model.std_errors_[i]
        return [out_tasks[i], repr(float(model.estimates_[i])), "" if np.isnan(se) else f"{se:.6g}"]

    if not _write_in_input_order(out, ["task", "value", "std_error"], tasks, out_tasks, row):
        return 2
    print(f"{args.method}: {len(out_tasks)} tasks, {len(set(workers))} workers, {len(tasks)} answers -> {out}")
    if truth:
        err = np.array([model.estimates_[i] - truth[t] for i, t in enumerate(out_tasks) if t in truth])
        if len(err):
            print(f"on {len(err)} tasks with a true value: RMSE {np.sqrt(np.mean(err ** 2)):.4g}, "
                  f"median absolute error {np.median(np.abs(err)):.4g}")
    return 0


def cmd_aggregate(args: argparse.Namespace) -> int:
    if args.method in NUMERIC_METHODS:
        return cmd_aggregate_numeric(args)
    try:
        tasks, workers, labels = read_answers(Path(args.answers))
        truth = read_truth(Path(args.truth), labels) if args.truth else None
        gold = read_truth(Path(args.gold), labels) if args.gold else None
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if gold is not None and args.method != "auto":
        print("error: --gold is read by --method auto only", file=sys.stderr)
        return 2
    model = METHODS[args.method](args)
    try:
        model = model.fit(tasks, workers, labels, gold=gold) if gold is not None else model.fit(tasks, workers, labels)
    except ValueError as exc:  # e.g. KOS on more than two labels
        print(f"error: {args.method}: {exc}", file=sys.stderr)
        return 2
    out_tasks = model.tasks_.tolist()
    out_labels = model.labels_.tolist()
    confidence = model.proba_[np.arange(len(out_tasks)), model.label_index_]
    out = Path(args.out)
    if not _write_in_input_order(out, ["task", "label", "confidence"], tasks, out_tasks,
                                 lambda i: [out_tasks[i], out_labels[i], f"{confidence[i]:.6f}"]):
        return 2
    print(f"{args.method}: {len(out_tasks)} tasks, {len(set(workers))} workers, {len(tasks)} answers -> {out}")
    if args.method == "auto":
        print(f"auto chose {model.reason_}")
    if truth is not None:
        acc, n = accuracy(out_tasks, out_labels, truth)
        print(f"accuracy on {n} gold tasks: {acc:.4f}")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    try:
        tasks, workers, labels = read_answers(Path(args.answers))
        truth = read_truth(Path(args.truth), labels)
        predictions = read_predictions(Path(args.predictions), labels) if args.predictions else None
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    result = replay(
        tasks, workers, labels, truth,
        min_risk=args.min_risk, min_votes=args.min_votes, max_votes=args.max_votes, seed=args.seed,
        predictions=predictions, policy=args.policy,
    )
    used = result.votes_used
    print(f"replay of {len(tasks)} answers on {len(used)} tasks (seed {args.seed}, min_risk {args.min_risk}, "
          f"min_votes {args.min_votes}, max_votes {args.max_votes}, order {args.policy})")
    if predictions is not None:
        print(f"machine worker: {len(predictions)} predictions from {args.predictions}; its learned records "
              "(votes, accuracy, information in nats):")
        for worker, record in result.machine.items():
            print(f"  {worker}: {record['n_votes']} votes, accuracy {record['accuracy']:.3f}, "
                  f"information {record['information']:.3f}")
    print(f"votes used per task: mean {used.mean():.2f}, median {np.median(used):g}, max {used.max()}; "
          f"total {used.sum()} of {result.votes_available.sum()} available "
          f"({1 - used.sum() / result.votes_available.sum():.1%} saved)")
    hist = np.bincount(used)
    print("tasks by votes used: " + ", ".join(f"{k}: {c}" for k, c in enumerate(hist.tolist()) if c))
    print(f"{'method':<28}{'votes/task':>12}{'accuracy':>10}")
    online = "online + machine" if predictions is not None else "online (adaptive)"
    print(f"{online:<28}{used.mean():>12.2f}{result.online_accuracy:>10.4f}")
    print(f"{'majority vote, same budget':<28}{used.mean():>12.2f}{result.mv_accuracy:>10.4f}")
    print(f"{'Dawid-Skene, same budget':<28}{used.mean():>12.2f}{result.ds_accuracy:>10.4f}")
    print(f"(accuracy on {result.n_gold} gold tasks)")
    if args.per_task:
        with open(args.per_task, "w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow(["task", "votes_used", "votes_available"])
            for task, u, a in zip(result.tasks.tolist(), used.tolist(), result.votes_available.tolist()):
                writer.writerow([task, u, a])
    return 0


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def _probability(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be between 0 and 1, got {text}")
    return value


def add_commands(subparsers) -> None:
    """Add `aggregate` and `replay` to an argparse sub-parsers object."""
    agg = subparsers.add_parser("aggregate",
                                help="consolidate crowd answers (task,worker,label) into one label per task",
                                epilog="examples:\n"
                                       "  crowdset aggregate --answers answers.csv --method ds --out labels.csv\n"
                                       "  crowdset aggregate --answers angles.csv --method bias_noise --out values.csv")
    agg.add_argument("--answers", required=True, help="CSV with columns task,worker,label")
    agg.add_argument("--method", choices=sorted(METHODS) + sorted(NUMERIC_METHODS), default="ds",
                     help="mv: majority vote, ds: Bayesian Dawid-Skene (the default), bds: with its prior pooled "
                          "toward the crowd's confusion, ds_ml: plain Dawid-Skene, ds1: one-coin Dawid-Skene, "
                          "online: pooled-prior model, wawa, zbs (ZeroBasedSkill), glad, mace, kos (yes/no), "
                          "auto: chosen by held-out likelihood or --gold accuracy; numeric labels: mean, median, "
                          "robust_mean (Huber), bias_noise (per-worker bias and noise, EM)")
    agg.add_argument("--truth", help="CSV with columns task,true_label; prints accuracy (numeric: errors)")
    agg.add_argument("--gold", help="auto only: CSV task,true_label of known tasks, to choose the model by")
    agg.add_argument("--out", required=True, help="output CSV: task,label,confidence (numeric: task,value,std_error)")
    agg.add_argument("--n-iter", type=_positive_int, default=100, help="maximum EM iterations")
    agg.add_argument("--seed", type=int, default=None, help="mv only: break ties at random with this seed")
    agg.set_defaults(func=cmd_aggregate)

    rep = subparsers.add_parser("replay", help="replay answers through the online model with adaptive redundancy",
                                epilog="example:\n  crowdset replay --answers answers.csv --truth truth.csv "
                                       "--min-risk 0.02 --predictions model.csv")
    rep.add_argument("--answers", required=True, help="CSV with columns task,worker,label")
    rep.add_argument("--truth", required=True, help="CSV with columns task,true_label")
    rep.add_argument("--min-risk", type=_probability, default=0.02, help="stop a task when its risk is at most this")
    rep.add_argument("--min-votes", type=_positive_int, default=2, help="never stop before this many votes")
    rep.add_argument("--max-votes", type=_positive_int, default=None, help="never give a task more votes")
    rep.add_argument("--seed", type=int, default=0, help="seed of the random answer order")
    rep.add_argument("--per-task", help="also write task,votes_used,votes_available to this CSV")
    rep.add_argument("--predictions", help="CSV task,label[,score] of a predictor: a machine worker whose record "
                     "is learned from the crowd (min/max votes count people's votes only)")
    rep.add_argument("--policy", choices=("random", "risk_first"), default="random",
                     help="the order of the votes: the recorded answers at random, or the riskiest task first")
    rep.set_defaults(func=cmd_replay)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m consolidation.cli", description=__doc__.splitlines()[0])
    add_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
