"""`cmdp-distance`: camera distance from face landmarks (Burgos-Artizzu, Ronchi, Perona, ECCV 2014).

Perspective distorts a face as the camera comes closer (the nose grows, the ears recede), and the
distortion is what is left of the landmark shape once translation, scale and in-plane rotation are
removed. A ridge regression of the inverse distance on that shape then solves two tasks:

- re-ordering: a subject's 7 portraits, features = shape minus the subject's own mean shape;
  the portraits sorted by the prediction give each one a position (chance 1/7);
- regression: features = the shape's differences to the 7 per-distance mean shapes of the
  training subjects; predicted distance = 1 / predicted inverse distance.

Both are evaluated on held-out subjects, with a 70/30 split and leave-one-subject-out.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from training.cmdp_landmarks import LANDMARK_GROUPS
from training.common import plt, progress, save_figure, write_metrics
from training.readers import ExportFormatError, load_cmdp

NAME = "cmdp-distance"
HELP = "camera distance from CMDP face landmarks (ridge on Procrustes-normalised shapes)"
EXAMPLE_EXPORT = "var/exports/project-1/cmdp-v1"  # the folder `crowdset export` prints


# ------------------------------------------------------------------------------------------ shapes

def normalise_shapes(shapes: np.ndarray) -> np.ndarray:
    """Remove translation and scale: centred, unit Frobenius norm. shapes: (n, L, 2)."""
    centred = shapes - shapes.mean(axis=1, keepdims=True)
    norms = np.linalg.norm(centred.reshape(len(shapes), -1), axis=1)
    if np.any(norms <= 0):
        raise ValueError("a shape has all its landmarks at one point")
    return centred / norms[:, None, None]


def rotate_onto(shapes: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Best in-plane rotation (no reflection) of each normalised shape onto the reference."""
    # For 2D, the optimal angle is atan2(sum(x*ry - y*rx), sum(x*rx + y*ry)).
    x, y = shapes[..., 0], shapes[..., 1]
    rx, ry = reference[:, 0], reference[:, 1]
    angle = np.arctan2((x * ry - y * rx).sum(1), (x * rx + y * ry).sum(1))
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    return np.stack([c * x - s * y, s * x + c * y], axis=-1)


def procrustes_reference(shapes: np.ndarray, n_iter: int = 10) -> np.ndarray:
    """Generalised Procrustes mean of normalised shapes."""
    reference = shapes[0]
    for _ in range(n_iter):
        mean = rotate_onto(shapes, reference).mean(axis=0)
        mean = mean - mean.mean(axis=0)
        new = mean / np.linalg.norm(mean)
        if np.allclose(new, reference, atol=1e-12):
            break
        reference = new
    return reference


# ------------------------------------------------------------------------------------------- model

class RidgeRegression:
    """Ridge regression on standardised features; `alpha` is the L2 penalty in standardised units."""

    def __init__(self, alpha: float = 1.0):
        self.alpha = alpha

    def fit(self, X: np.ndarray, y: np.ndarray) -> "RidgeRegression":
        X = np.asarray(X, dtype=float)
        y = np.asarray(y, dtype=float)
        if X.ndim != 2 or len(X) != len(y) or len(X) < 2:
            raise ValueError(f"need X of shape (n>=2, p) and y of length n; got {X.shape} and {y.shape}")
        self.mean_ = X.mean(axis=0)
        self.scale_ = X.std(axis=0)
        self.scale_[self.scale_ < 1e-12] = 1.0
        Z = (X - self.mean_) / self.scale_
        self.intercept_ = y.mean()
        yc = y - self.intercept_
        n, p = Z.shape
        if p <= n:
            w = np.linalg.solve(Z.T @ Z + self.alpha * np.eye(p), Z.T @ yc)
        else:  # dual form, cheaper when features outnumber samples
            w = Z.T @ np.linalg.solve(Z @ Z.T + self.alpha * np.eye(n), yc)
        self.coef_ = w
        return self

    def predict(self, X: np.ndarray) -> np.ndarray:
        return ((np.asarray(X, dtype=float) - self.mean_) / self.scale_) @ self.coef_ + self.intercept_


# ------------------------------------------------------------------------------------------ metrics

def positions_from_scores(scores: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """Position (0 = nearest) of each item within its group, items sorted by decreasing score."""
    positions = np.empty(len(scores), dtype=int)
    for g in np.unique(groups):
        idx = np.flatnonzero(groups == g)
        order = idx[np.argsort(-scores[idx], kind="stable")]
        positions[order] = np.arange(len(idx))
    return positions


def position_accuracy(predicted_inverse: np.ndarray, true_distance: np.ndarray, groups: np.ndarray) -> float:
    """Share of images put at their true position when each subject's images are sorted by prediction."""
    predicted = positions_from_scores(np.asarray(predicted_inverse, float), groups)
    true = positions_from_scores(-np.asarray(true_distance, float), groups)
    return float(np.mean(predicted == true))


def per_subject_fit(predicted: np.ndarray, true: np.ndarray, groups: np.ndarray) -> dict:
    """Pearson r and R² of predicted vs true distance within each subject, averaged over subjects."""
    rs, r2s = [], []
    for g in np.unique(groups):
        m = groups == g
        p, t = predicted[m], true[m]
        if len(t) < 2 or np.std(t) == 0:
            continue
        rs.append(np.corrcoef(p, t)[0, 1] if np.std(p) > 0 else 0.0)
        r2s.append(1.0 - np.sum((t - p) ** 2) / np.sum((t - t.mean()) ** 2))
    pooled_r = float(np.corrcoef(predicted, true)[0, 1]) if np.std(predicted) > 0 else 0.0
    pooled_r2 = float(1.0 - np.sum((true - predicted) ** 2) / np.sum((true - true.mean()) ** 2))
    return {"pearson_r": float(np.mean(rs)) if rs else float("nan"),
            "r2": float(np.mean(r2s)) if r2s else float("nan"),
            "pooled_pearson_r": pooled_r, "pooled_r2": pooled_r2, "n_subjects": len(rs)}


# -------------------------------------------------------------------------------------- experiment

@dataclass
class PortraitTable:
    shapes: np.ndarray  # (n, L, 2) raw landmarks
    distance_cm: np.ndarray  # (n,)
    subject: np.ndarray  # (n,) int subject index
    subject_ids: list[str]
    subject_split: np.ndarray  # (n_subjects,) "train"/"test"
    distances_cm: np.ndarray  # the design's distances


def portrait_table(path: str | Path) -> PortraitTable:
    data = load_cmdp(path)
    shapes, dist, subj, ids, splits = [], [], [], [], []
    for subject in data.subjects:
        rows = [p for p in subject.portraits if p.landmarks is not None]
        if len(rows) < 2:
            continue  # a subject needs at least two portraits to be ordered
        for p in rows:
            shapes.append(p.landmarks)
            dist.append(p.distance_cm)
            subj.append(len(ids))
        ids.append(subject.subject_id)
        splits.append(subject.split)
    if len(ids) < 3:
        raise ExportFormatError(f"{path}: need landmarks for at least 3 subjects, found {len(ids)}")
    return PortraitTable(np.stack(shapes), np.asarray(dist, float), np.asarray(subj), ids,
                         np.asarray(splits), np.asarray(sorted(set(data.distances_cm)), float))


def _nearest_design_distance(distance_cm: np.ndarray, design: np.ndarray) -> np.ndarray:
    return np.abs(distance_cm[:, None] - design[None, :]).argmin(axis=1)


def fit_predict(table: PortraitTable, train: np.ndarray, test: np.ndarray, landmarks: np.ndarray,
                alpha: float) -> dict:
    """Fit both tasks on the train portraits and predict the test ones. Masks are over portraits."""
    shapes = normalise_shapes(table.shapes[:, landmarks])
    reference = procrustes_reference(shapes[train])
    aligned = rotate_onto(shapes, reference).reshape(len(shapes), -1)
    target = 100.0 / table.distance_cm  # inverse distance in 1/m

    # (a) re-ordering: subtract each subject's own mean shape
    subject_mean = np.zeros((table.subject.max() + 1, aligned.shape[1]))
    np.add.at(subject_mean, table.subject, aligned)
    subject_mean /= np.bincount(table.subject)[:, None]
    relative = aligned - subject_mean[table.subject]
    reorder = RidgeRegression(alpha).fit(relative[train], target[train])

    # (b) regression: differences to the per-distance mean shapes of the training subjects
    bins = _nearest_design_distance(table.distance_cm, table.distances_cm)
    means = [aligned[train & (bins == k)].mean(axis=0) for k in range(len(table.distances_cm))
             if np.any(train & (bins == k))]
    encoded = np.concatenate([aligned - m for m in means], axis=1)
    regress = RidgeRegression(alpha).fit(encoded[train], target[train])
    inverse = regress.predict(encoded[test])
    # 1/x explodes near 0: keep predicted distances within [half the nearest, twice the farthest] design distance
    low, high = 0.5 * table.distances_cm.min(), 2.0 * table.distances_cm.max()
    return {"reorder_score": reorder.predict(relative[test]),
            "regression_inverse": inverse,
            "regression_distance_cm": np.clip(100.0 / np.maximum(inverse, 100.0 / high), low, high)}


def evaluate_split(table: PortraitTable, test_subjects: np.ndarray, landmarks: np.ndarray, alpha: float) -> dict:
    test = np.isin(table.subject, test_subjects)
    pred = fit_predict(table, ~test, test, landmarks, alpha)
    groups = table.subject[test]
    truth = table.distance_cm[test]
    fit = per_subject_fit(pred["regression_distance_cm"], truth, groups)
    inverse_fit = per_subject_fit(pred["regression_inverse"], 100.0 / truth, groups)
    return {"regression_inverse_r2": inverse_fit["r2"], "regression_inverse_pearson_r": inverse_fit["pearson_r"],
            "reorder_position_accuracy": position_accuracy(pred["reorder_score"], truth, groups),
            "regression_position_accuracy": position_accuracy(pred["regression_inverse"], truth, groups),
            "regression_pearson_r": fit["pearson_r"], "regression_r2": fit["r2"],
            "regression_pooled_pearson_r": fit["pooled_pearson_r"], "regression_pooled_r2": fit["pooled_r2"],
            "n_test_subjects": int(len(np.unique(groups))), "_pred": pred, "_test": test}


def choose_test_subjects(table: PortraitTable, split: str, test_fraction: float, rng) -> np.ndarray:
    n = len(table.subject_ids)
    if split == "export":
        test = np.flatnonzero(table.subject_split == "test")
        if 0 < len(test) < n:
            return test
        raise ExportFormatError("--split export needs both train and test subjects in the export")
    n_test = min(n - 2, max(1, int(round(test_fraction * n))))
    return np.sort(rng.permutation(n)[:n_test])


def run_experiment(table: PortraitTable, *, alpha: float = 1.0, split: str = "auto", test_fraction: float = 0.3,
                   loso: bool = True, ablation: bool = True, seed: int = 0, show_progress: bool = False) -> dict:
    rng = np.random.default_rng(seed)
    if split == "auto":
        has_both = 0 < np.sum(table.subject_split == "test") < len(table.subject_ids)
        split = "export" if has_both else "random"
    all_landmarks = np.arange(table.shapes.shape[1])
    test_subjects = choose_test_subjects(table, split, test_fraction, rng)
    holdout = evaluate_split(table, test_subjects, all_landmarks, alpha)
    metrics: dict = {
        "chance_position_accuracy": float(np.mean(1.0 / np.bincount(table.subject)[table.subject])),
        "n_subjects": len(table.subject_ids), "n_portraits": int(len(table.subject)),
        "split": split, "ridge_alpha": alpha, "seed": seed,
        "holdout": {k: v for k, v in holdout.items() if not k.startswith("_")},
    }
    details = {"holdout": holdout}
    if loso:
        score = np.zeros(len(table.subject))
        inverse = np.zeros(len(table.subject))
        distance = np.zeros(len(table.subject))
        for s in progress(range(len(table.subject_ids)), enabled=show_progress, desc="leave-one-subject-out"):
            test = table.subject == s
            pred = fit_predict(table, ~test, test, all_landmarks, alpha)
            score[test] = pred["reorder_score"]
            inverse[test] = pred["regression_inverse"]
            distance[test] = pred["regression_distance_cm"]
        fit = per_subject_fit(distance, table.distance_cm, table.subject)
        inverse_fit = per_subject_fit(inverse, 100.0 / table.distance_cm, table.subject)
        metrics["loso"] = {
            "regression_inverse_r2": inverse_fit["r2"], "regression_inverse_pearson_r": inverse_fit["pearson_r"],
            "reorder_position_accuracy": position_accuracy(score, table.distance_cm, table.subject),
            "regression_position_accuracy": position_accuracy(inverse, table.distance_cm, table.subject),
            "regression_pearson_r": fit["pearson_r"], "regression_r2": fit["r2"],
            "regression_pooled_pearson_r": fit["pooled_pearson_r"], "regression_pooled_r2": fit["pooled_r2"],
            "n_test_subjects": len(table.subject_ids)}
        details["loso_distance"] = distance
    if ablation and table.shapes.shape[1] == sum(len(g) for g in LANDMARK_GROUPS.values()):
        rows = {}
        for name, group in progress(LANDMARK_GROUPS.items(), enabled=show_progress, desc="ablation"):
            only = np.asarray(group)
            without = np.setdiff1d(all_landmarks, only)
            r_only = evaluate_split(table, test_subjects, only, alpha)
            r_without = evaluate_split(table, test_subjects, without, alpha)
            rows[name] = {"only_reorder_position_accuracy": r_only["reorder_position_accuracy"],
                          "without_reorder_position_accuracy": r_without["reorder_position_accuracy"],
                          "only_regression_pearson_r": r_only["regression_pearson_r"],
                          "without_regression_pearson_r": r_without["regression_pearson_r"],
                          "n_landmarks": len(group)}
        metrics["ablation"] = rows
    metrics["_details"] = details
    return metrics


def make_plots(table: PortraitTable, metrics: dict, out: Path) -> list[str]:
    plots = []
    holdout = metrics["_details"]["holdout"]
    test = holdout["_test"]
    fig, ax = plt.subplots(figsize=(5, 4))
    truth = table.distance_cm[test]
    ax.scatter(truth, holdout["_pred"]["regression_distance_cm"], s=12, alpha=0.6)
    lim = [0, table.distances_cm.max() * 1.1]
    ax.plot(lim, lim, "k--", lw=1)
    ax.set(xlabel="true distance (cm)", ylabel="predicted distance (cm)",
           title=f"held-out subjects, r = {metrics['holdout']['regression_pearson_r']:.2f}")
    plots.append(save_figure(fig, out, "regression_scatter.png"))

    groups = table.subject[test]
    pred_pos = positions_from_scores(holdout["_pred"]["reorder_score"], groups)
    true_pos = positions_from_scores(-truth, groups)
    k = int(max(pred_pos.max(), true_pos.max())) + 1
    conf = np.zeros((k, k))
    np.add.at(conf, (true_pos, pred_pos), 1)
    fig, ax = plt.subplots(figsize=(4.5, 4))
    im = ax.imshow(conf / np.maximum(conf.sum(1, keepdims=True), 1), cmap="viridis", vmin=0, vmax=1)
    ax.set(xlabel="predicted position", ylabel="true position (0 = nearest)",
           title=f"re-ordering, acc = {metrics['holdout']['reorder_position_accuracy']:.2f}")
    fig.colorbar(im, ax=ax)
    plots.append(save_figure(fig, out, "reorder_confusion.png"))

    if "ablation" in metrics:
        names = list(metrics["ablation"])
        only = [metrics["ablation"][n]["only_reorder_position_accuracy"] for n in names]
        without = [metrics["ablation"][n]["without_reorder_position_accuracy"] for n in names]
        x = np.arange(len(names))
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.bar(x - 0.2, only, 0.4, label="group only")
        ax.bar(x + 0.2, without, 0.4, label="all but group")
        ax.axhline(metrics["holdout"]["reorder_position_accuracy"], color="k", lw=1, label="all landmarks")
        ax.axhline(metrics["chance_position_accuracy"], color="grey", ls=":", label="chance")
        ax.set_xticks(x, names, rotation=20)
        ax.set(ylabel="position accuracy", ylim=(0, 1), title="landmark-group ablation (re-ordering)")
        ax.legend(fontsize=7)
        plots.append(save_figure(fig, out, "ablation.png"))
    return plots


# -------------------------------------------------------------------------------------------- CLI

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--alpha", type=float, default=1.0, help="ridge penalty on standardised features")
    parser.add_argument("--split", choices=["auto", "export", "random"], default="auto",
                        help="held-out subjects: the export's train/test split, or a random one "
                             "(auto: the export's when it has both)")
    parser.add_argument("--test-fraction", type=float, default=0.3, help="share of subjects held out (random split)")
    parser.add_argument("--no-loso", action="store_true", help="skip leave-one-subject-out")
    parser.add_argument("--no-ablation", action="store_true", help="skip the landmark-group ablation")


def run(args: argparse.Namespace) -> dict:
    table = portrait_table(args.export)
    metrics = run_experiment(table, alpha=args.alpha, split=args.split, test_fraction=args.test_fraction,
                             loso=not args.no_loso, ablation=not args.no_ablation, seed=args.seed,
                             show_progress=not args.quiet)
    out = Path(args.out)
    metrics["plots"] = make_plots(table, metrics, out)
    metrics.pop("_details")
    metrics["summary"] = {f"{protocol}_{key}": metrics[protocol][key]
                          for protocol in ("holdout", "loso") if protocol in metrics
                          for key in ("reorder_position_accuracy", "regression_pearson_r", "regression_r2")}
    metrics["hook"] = NAME
    write_metrics(out, metrics)
    return metrics
