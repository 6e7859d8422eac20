"""Adaptive redundancy: votes saved by the online model's stopping rule (and a machine worker), against fixed k.

For each crowd the recorded answers are replayed in a random order (consolidation.replay): a
task takes votes until risk <= min_risk (at least 2 votes, no cap: the pool is the cap), then
the online model is fitted on the votes bought. Fixed k: each task's first k answers in the same
random order, consolidated by majority vote and by Dawid–Skene. Real crowds: d_sentiment
(binary, OnlineBinary), s4_dog (4 classes, OnlineMulticlass). Simulated: 2000 tasks with a pool
of 15 answers each from 200 workers of accuracy uniform in [0.5, 0.95], binary and 5 classes.
Figures are means over seeds.

Machine in the loop (issue 34): on the simulated crowds, and on depth pairs of synthetic poses
(training.synthetic's linear pose model, answered by the simulator's worker profiles: good,
sloppy, adversarial, spammer), the replay also runs with a machine worker whose votes enter the
online model as a worker with a learned record (consolidation.machine). The predictor is
SIMULATED, of stated planted accuracy (calibrated score = its chance of being right, around the
planted mean), and a useless one (random labels and scores). `min_votes` counts human votes. The
last column, for each online row, is the best fixed-k Dawid-Skene votes/task that reaches at
least that row's accuracy, divided by the row's votes/task (">" when no fixed k reaches it).
The real crowds have no predictor: they run the online model alone.

    python bench/adaptive.py            # full (a minute or two)
    python bench/adaptive.py --tiny     # a few seconds, a smoke test
    python bench/adaptive.py --policy risk_first   # the next vote to the riskiest task (slower)
"""
from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from consolidation import DawidSkene, MajorityVote, replay  # noqa: E402
from consolidation.machine import simulated_predictions  # noqa: E402
from consolidation.synthetic import make_crowd  # noqa: E402

CROWD = ROOT / ".." / "shared" / "data" / "crowd"


def load_real(name: str):
    with open(CROWD / name / "answers.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    with open(CROWD / name / "truth.csv", newline="") as f:
        truth = {int(r["task"]): int(r["true_label"]) for r in csv.DictReader(f)}
    return [int(r["task"]) for r in rows], [r["worker"] for r in rows], [int(r["label"]) for r in rows], truth


def simulated(n_tasks: int, n_classes: int, seed: int):
    t, w, y, truth, _ = make_crowd(n_tasks=n_tasks, n_workers=max(n_tasks // 10, 20), votes_per_task=15,
                                   n_classes=n_classes, accuracy=(0.5, 0.95), seed=seed)
    return t.tolist(), w.tolist(), y.tolist(), dict(enumerate(truth.tolist()))


def depth_pairs(n_tasks: int, seed: int, pool: int = 15):
    """Pairwise depth ("is kp1 closer?") on synthetic poses, answered by simulated worker profiles."""
    from scipy import stats

    from simulator.workers import DEFAULT_MIX, draw_profiles
    from training.synthetic import linear_pose_model, linear_poses_3d

    rng = np.random.default_rng(seed)
    n_images = max(n_tasks // 5, 1)
    poses = linear_poses_3d(rng.normal(size=(n_images, 4)), linear_pose_model(4, rng), rng.uniform(-90, 90, n_images))
    image = rng.integers(n_images, size=n_tasks)
    kp = np.array([rng.choice(poses.shape[1], 2, replace=False) for _ in range(n_tasks)])
    z0, z1 = poses[image, kp[:, 0], 2] * 100.0, poses[image, kp[:, 1], 2] * 100.0  # cm
    truth = (z1 < z0).astype(int)
    profiles = draw_profiles(max(n_tasks // 10, 20), DEFAULT_MIX, rng)
    tasks, workers, labels = [], [], []
    for j in range(n_tasks):
        for w in rng.choice(len(profiles), pool, replace=False).tolist():
            p = profiles[w]
            if p.spammer:
                says = 0
            else:
                seen = float(stats.norm.cdf((z0[j] - z1[j]) / p.depth_sigma_cm))
                prob = p.depth_lapse / 2 + (1 - p.depth_lapse) * seen
                says = int((rng.random() < prob) != p.adversarial)
            tasks.append(j)
            workers.append(w)
            labels.append(says)
    return tasks, workers, labels, dict(enumerate(truth.tolist()))


def predictions_for(truth: dict, n_classes: int, planted: float | None, seed: int) -> dict:
    keys = sorted(truth)
    labels, scores = simulated_predictions([truth[k] for k in keys], n_classes, planted, seed=seed)
    return {k: (int(label), float(score)) for k, label, score in zip(keys, labels.tolist(), scores.tolist())}


def accuracy(model, truth) -> float:
    pred = dict(zip(model.tasks_.tolist(), np.asarray(model.labels_).tolist()))
    return float(np.mean([pred[t] == v for t, v in truth.items() if t in pred]))


def fixed_k(tasks, workers, labels, truth, k: int, seed: int) -> tuple[float, float, float]:
    """(votes per task, MV accuracy, DS accuracy) with each task's first k answers in a random order."""
    t = np.asarray(tasks)
    order = np.random.default_rng(seed).permutation(len(t))
    _, codes = np.unique(t, return_inverse=True)
    rank = np.empty(len(t), np.intp)
    seen = np.zeros(codes.max() + 1, np.intp)
    for row in order.tolist():
        rank[row] = seen[codes[row]]
        seen[codes[row]] += 1
    keep = np.flatnonzero(rank < k)
    kt, kw, kl = [tasks[i] for i in keep], [workers[i] for i in keep], [labels[i] for i in keep]
    used = len(keep) / (codes.max() + 1)
    return used, accuracy(MajorityVote().fit(kt, kw, kl), truth), accuracy(DawidSkene().fit(kt, kw, kl), truth)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tiny", action="store_true", help="s4_dog and 300-task simulations, one seed")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--risks", default="0.005,0.02,0.05")
    parser.add_argument("--ks", default="1,3,5,7,9")
    parser.add_argument("--planted", type=float, default=0.85,
                        help="mean accuracy of the simulated predictor (calibrated scores around it)")
    parser.add_argument("--machine-min-votes", type=int, default=1, help="human votes a task takes at least")
    parser.add_argument("--policy", choices=("random", "risk_first"), default="random",
                        help="the order of the votes in the machine replays (and their baseline)")
    parser.add_argument("--tasks", type=int, default=2000, help="tasks of each simulated crowd")
    args = parser.parse_args(argv)
    seeds = range(1 if args.tiny else args.seeds)
    risks = [0.02] if args.tiny else [float(r) for r in args.risks.split(",")]
    ks = [1, 3] if args.tiny else [int(k) for k in args.ks.split(",")]
    n_sim = 300 if args.tiny else args.tasks
    crowds = [("s4_dog (4 classes)", 4, False, lambda s: load_real("s4_dog"))]
    if not args.tiny:
        crowds.insert(0, ("d_sentiment (binary)", 2, False, lambda s: load_real("d_sentiment")))
    crowds += [
        (f"simulated binary ({n_sim} tasks, pool 15)", 2, True, lambda s: simulated(n_sim, 2, 100 + s)),
        (f"simulated 5 classes ({n_sim} tasks, pool 15)", 5, True, lambda s: simulated(n_sim, 5, 200 + s)),
        (f"depth pairs, synthetic poses ({n_sim})", 2, True, lambda s: depth_pairs(n_sim, 300 + s)),
    ]
    print(f"machine: a SIMULATED predictor, planted accuracy {args.planted:g} (calibrated scores), and a random "
          f"one; machine rows: min_votes {args.machine_min_votes} human vote(s), policy {args.policy}")
    print(f"{'crowd':<44}{'rule':<48}{'votes/task':>11}{'accuracy':>10}{'saving':>9}")
    start = time.perf_counter()
    for name, n_classes, has_machine, loader in crowds:
        rows: dict[str, list[tuple[float, float]]] = {}
        for seed in seeds:
            tasks, workers, labels, truth = loader(seed)
            available = len(tasks) / len(set(tasks))
            rows.setdefault("all answers, Dawid-Skene", []).append(
                (available, accuracy(DawidSkene().fit(tasks, workers, labels), truth)))
            for k in ks:
                used, mv_acc, ds_acc = fixed_k(tasks, workers, labels, truth, k, seed)
                rows.setdefault(f"fixed {k}, majority vote", []).append((used, mv_acc))
                rows.setdefault(f"fixed {k}, Dawid-Skene", []).append((used, ds_acc))
            for risk in risks:
                r = replay(tasks, workers, labels, truth, min_risk=risk, seed=seed)
                rows.setdefault(f"online, min_risk {risk:g}", []).append((r.mean_votes, r.online_accuracy))
            if not has_machine:
                continue
            mv = args.machine_min_votes
            for risk in risks:  # the baseline of the machine rows: the same min_votes, no machine
                r = replay(tasks, workers, labels, truth, min_risk=risk, min_votes=mv, seed=seed, policy=args.policy)
                rows.setdefault(f"online, {risk:g}, min_votes {mv}, {args.policy}", []).append(
                    (r.mean_votes, r.online_accuracy))
            for label, planted in ((f"planted {args.planted:g}", args.planted), ("random", None)):
                predictions = predictions_for(truth, n_classes, planted, seed=1000 + seed)
                for risk in risks:
                    r = replay(tasks, workers, labels, truth, min_risk=risk, min_votes=mv, seed=seed,
                               predictions=predictions, policy=args.policy)
                    rows.setdefault(f"online + machine ({label}), {risk:g}, {args.policy}", []).append(
                        (r.mean_votes, r.online_accuracy))
        fixed_ds = [np.mean(rows[f"fixed {k}, Dawid-Skene"], axis=0) for k in ks]
        for rule, values in rows.items():
            votes, acc = np.mean(values, axis=0)
            saving = ""
            if rule.startswith("online"):
                reach = [v for v, a in fixed_ds if a >= acc]
                saving = f"{min(reach) / votes:.2f}x" if reach else f">{max(v for v, _ in fixed_ds) / votes:.2f}x"
            print(f"{name:<44}{rule:<48}{votes:>11.2f}{acc:>10.4f}{saving:>9}", flush=True)
    print(f"({len(seeds)} seed(s), {time.perf_counter() - start:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
