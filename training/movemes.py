"""`movemes`: rotation-invariant latent factor model LFA-3D (Ronchi, Kim, Yue, ICDM 2016).

A 2D pose x_i (root-centred, vertical RMS 1) is the orthographic view of a 3D pose turned by
its pan angle theta_i about the vertical axis:

    x_i ~ P Q(theta_i) (s_bar + U v_i),   loss = 1/2 ||x_i - ...||^2 + lam ||v_i||_1 + mu/2 ||U||^2

with 3D bases U (the "movemes"), sparse coefficients V (soft-thresholding, the L1 proximal step)
and P keeping x and y. Alternating mini-batch SGD over (V, theta) and (U, s_bar). U starts from an
SVD of the 3D poses when the export has them (turned to face the camera first), theta from the best
of four quadrant guesses or from the crowd angles. Baselines: SVD of the 2D poses, and SVD per
k-means cluster. Pan 0 faces the camera and grows as in CO_LSP's `angle_avg`.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

from training.common import plt, progress, save_figure, write_metrics
from training.readers import CoLspDataset, ExportFormatError, load_co_lsp

NAME = "movemes"
HELP = "LFA-3D movemes from a co_lsp export (rotation-invariant sparse 3D bases), activity classification"
LSP_SPORTS = ["athletics", "badminton", "baseball", "soccer", "tennis", "volleyball"]


# ----------------------------------------------------------------------------------- pose algebra

def root_of(names: list[str]) -> np.ndarray:
    w = np.zeros(len(names))
    if "left_hip" in names and "right_hip" in names:
        w[names.index("left_hip")] = w[names.index("right_hip")] = 0.5
    else:
        w[:] = 1.0 / len(names)
    return w


def normalise_poses(poses: np.ndarray, root_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Root-centre; divide by the RMS of y, which a pan rotation leaves unchanged. Returns (poses, scale)."""
    centred = poses - np.einsum("j,njd->nd", root_w, poses)[:, None, :]
    scale = np.sqrt((centred[..., 1] ** 2).mean(-1))
    if np.any(scale <= 0):
        raise ExportFormatError("a pose has all its keypoints at one height")
    return centred / scale[:, None, None], scale


def rotate(poses: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Q(theta) about the vertical (y) axis, theta in radians, poses (n, J, 3)."""
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    x, y, z = poses[..., 0], poses[..., 1], poses[..., 2]
    return np.stack([c * x + s * z, y, -s * x + c * z], axis=-1)


def pan_from_3d(poses: np.ndarray, names: list[str]) -> np.ndarray:
    """Pan (radians) of camera-frame 3D poses from the left-minus-right shoulder and hip vectors."""
    idx = {n: i for i, n in enumerate(names)}
    v = np.zeros((len(poses), 3))
    for a, b in (("left_shoulder", "right_shoulder"), ("left_hip", "right_hip")):
        if a in idx and b in idx:
            v += poses[:, idx[a]] - poses[:, idx[b]]
    return -np.arctan2(v[:, 2], v[:, 0])


def soft_threshold(x: np.ndarray, t: float) -> np.ndarray:
    return np.sign(x) * np.maximum(np.abs(x) - t, 0.0)


def circular_difference_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (np.asarray(a) - np.asarray(b) + 180.0) % 360.0 - 180.0


def angle_recovery(estimate_deg: np.ndarray, crowd_deg: np.ndarray) -> dict:
    """RMSE and mean cosine of estimated vs crowd angles: raw, after the best global offset and
    direction, and up to the depth flip (theta vs -theta, the same under orthographic projection)."""
    raw = circular_difference_deg(estimate_deg, crowd_deg)
    best = None
    for sign in (1, -1):
        d = sign * estimate_deg - crowd_deg
        offset = np.degrees(np.angle(np.mean(np.exp(-1j * np.radians(d)))))
        res = circular_difference_deg(sign * estimate_deg + offset, crowd_deg)
        rmse = float(np.sqrt(np.mean(res ** 2)))
        if best is None or rmse < best[0]:
            best = (rmse, res, sign, offset)
    flip = np.minimum(np.abs(raw), np.abs(circular_difference_deg(-estimate_deg, crowd_deg)))
    return {"rmse_deg": float(np.sqrt(np.mean(raw ** 2))), "cosine": float(np.mean(np.cos(np.radians(raw)))),
            "aligned_rmse_deg": best[0], "aligned_cosine": float(np.mean(np.cos(np.radians(best[1])))),
            "aligned_direction": best[2], "aligned_offset_deg": float(best[3]),
            "flip_invariant_rmse_deg": float(np.sqrt(np.mean(flip ** 2)))}


# ------------------------------------------------------------------------------------------ model

class LFA3D:
    """Rotation-invariant latent factor model; see the module docstring.

    >>> model = LFA3D(n_bases=8).fit(poses_2d)          # (n, J, 2), normalised
    >>> model.coefficients_, model.theta_, model.bases_  # V, pan angles (radians), U (K, J, 3)
    """

    def __init__(self, n_bases: int = 8, *, l1: float = 0.01, l2: float = 1e-3, epochs: int = 60,
                 batch_size: int = 64, lr: float = 0.5, seed: int = 0, show_progress: bool = False):
        self.n_bases, self.l1, self.l2 = n_bases, l1, l2
        self.epochs, self.batch_size, self.lr = epochs, batch_size, lr
        self.seed, self.show_progress = seed, show_progress

    # -- initialisation
    def _init_bases(self, poses_2d: np.ndarray, canonical_3d: np.ndarray | None, rng) -> None:
        n, J, _ = poses_2d.shape
        if canonical_3d is not None:
            flat = canonical_3d.reshape(len(canonical_3d), -1)
            self.mean_ = canonical_3d.mean(0)
        else:  # no 3D: a flat mean pose and 2D bases with a little random depth
            self.mean_ = np.concatenate([poses_2d.mean(0), np.zeros((J, 1))], axis=1)
            flat = np.concatenate([poses_2d, rng.normal(0, 0.05, (n, J, 1))], axis=2).reshape(n, -1)
        centred = flat - flat.mean(0)
        _, sv, vt = np.linalg.svd(centred, full_matrices=False)
        k = min(self.n_bases, len(sv))
        bases = vt[:k] * (sv[:k, None] / np.sqrt(len(flat)))
        if k < self.n_bases:
            bases = np.concatenate([bases, rng.normal(0, 1e-3, (self.n_bases - k, bases.shape[1]))])
        self.bases_ = bases.reshape(self.n_bases, J, 3)

    def _solve_coefficients(self, poses_2d: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ridge least-squares coefficients for fixed angles, and the squared residual per pose."""
        n = len(poses_2d)
        U = rotate(np.repeat(self.bases_[None], n, 0).reshape(n * self.n_bases, -1, 3),
                   np.repeat(theta, self.n_bases))[..., :2].reshape(n, self.n_bases, -1)
        target = (poses_2d - rotate(np.repeat(self.mean_[None], n, 0), theta)[..., :2]).reshape(n, -1)
        gram = np.einsum("nkd,nld->nkl", U, U) + 1e-3 * np.eye(self.n_bases)
        v = np.linalg.solve(gram, np.einsum("nkd,nd->nk", U, target)[..., None])[..., 0]
        resid = ((np.einsum("nk,nkd->nd", v, U) - target) ** 2).sum(1)
        return v, resid

    def _init_angles(self, poses_2d: np.ndarray, guesses_deg=(0, 90, 180, 270)) -> tuple[np.ndarray, np.ndarray]:
        best_err = np.full(len(poses_2d), np.inf)
        theta = np.zeros(len(poses_2d))
        v = np.zeros((len(poses_2d), self.n_bases))
        for g in guesses_deg:
            t = np.full(len(poses_2d), np.radians(g))
            vg, err = self._solve_coefficients(poses_2d, t)
            better = err < best_err
            theta[better], v[better], best_err[better] = t[better], vg[better], err[better]
        return theta, v

    # -- one SGD step on a batch
    def _residuals(self, x, v, theta):
        shape3d = self.mean_[None] + np.einsum("nk,kjd->njd", v, self.bases_)
        pred = rotate(shape3d, theta)
        return shape3d, pred[..., :2] - x

    def _step(self, x, v, theta, update_bases: bool):
        c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
        shape3d, r = self._residuals(x, v, theta)
        rx, ry = r[..., 0], r[..., 1]
        grad3d = np.stack([c * rx, ry, s * rx], axis=-1)  # dL/dS, (n, J, 3)
        # coefficients: proximal gradient with a step from the bases' Lipschitz constant
        lip_v = np.linalg.norm(self.bases_.reshape(self.n_bases, -1), 2) ** 2 + 1e-8
        gv = np.einsum("njd,kjd->nk", grad3d, self.bases_)
        v_new = soft_threshold(v - self.lr * gv / lip_v, self.lr * self.l1 / lip_v)
        # angles: gradient step scaled by the pose's horizontal extent
        d_pred_x = -s * shape3d[..., 0] + c * shape3d[..., 2]
        g_theta = (rx * d_pred_x).sum(1)
        lip_t = (shape3d[..., 0] ** 2 + shape3d[..., 2] ** 2).sum(1) + 1e-8
        theta_new = theta - self.lr * g_theta / lip_t
        if update_bases:
            lip_u = (v ** 2).sum(0).max() / len(v) + self.l2 + 1e-8
            g_u = np.einsum("nk,njd->kjd", v, grad3d) / len(v) + self.l2 * self.bases_
            self.bases_ = self.bases_ - self.lr * g_u / lip_u
            self.mean_ = self.mean_ - self.lr * grad3d.mean(0)
        return v_new, theta_new

    def objective(self, poses_2d, v=None, theta=None) -> float:
        v = self.coefficients_ if v is None else v
        theta = self.theta_ if theta is None else theta
        _, r = self._residuals(poses_2d, v, theta)
        return float(0.5 * (r ** 2).sum(axis=(1, 2)).mean() + self.l1 * np.abs(v).sum(1).mean()
                     + 0.5 * self.l2 * (self.bases_ ** 2).sum())

    def fit(self, poses_2d: np.ndarray, *, canonical_3d: np.ndarray | None = None,
            init_theta: np.ndarray | None = None) -> "LFA3D":
        rng = np.random.default_rng(self.seed)
        self._init_bases(poses_2d, canonical_3d, rng)
        if init_theta is None:
            theta, v = self._init_angles(poses_2d)
        else:
            theta = np.asarray(init_theta, float).copy()
            v, _ = self._solve_coefficients(poses_2d, theta)
        v = soft_threshold(v, self.l1)
        self.loss_history_ = [self.objective(poses_2d, v, theta)]
        n = len(poses_2d)
        for _ in progress(range(self.epochs), enabled=self.show_progress, desc="LFA-3D epochs"):
            order = rng.permutation(n)
            for start in range(0, n, self.batch_size):
                b = order[start:start + self.batch_size]
                v[b], theta[b] = self._step(poses_2d[b], v[b], theta[b], update_bases=True)
            self.loss_history_.append(self.objective(poses_2d, v, theta))
        self.coefficients_, self.theta_ = v, np.mod(theta, 2 * np.pi)
        return self

    def transform(self, poses_2d: np.ndarray, n_iter: int = 100) -> tuple[np.ndarray, np.ndarray]:
        """Coefficients and angles of new poses with the bases fixed."""
        theta, v = self._init_angles(poses_2d)
        v = soft_threshold(v, self.l1)
        for _ in range(n_iter):
            v, theta = self._step(poses_2d, v, theta, update_bases=False)
        return v, np.mod(theta, 2 * np.pi)

    def reconstruct(self, v: np.ndarray, theta: np.ndarray) -> np.ndarray:
        return rotate(self.mean_[None] + np.einsum("nk,kjd->njd", v, self.bases_), theta)[..., :2]


# --------------------------------------------------------------------------------------- baselines

class SVDBaseline:
    """Linear 2D pose model: mean plus the top singular vectors of the training poses."""

    def __init__(self, n_bases: int = 8):
        self.n_bases = n_bases

    def fit(self, poses_2d: np.ndarray) -> "SVDBaseline":
        flat = poses_2d.reshape(len(poses_2d), -1)
        self.mean_ = flat.mean(0)
        _, _, vt = np.linalg.svd(flat - self.mean_, full_matrices=False)
        self.components_ = vt[:self.n_bases]
        return self

    def transform(self, poses_2d: np.ndarray) -> np.ndarray:
        return (poses_2d.reshape(len(poses_2d), -1) - self.mean_) @ self.components_.T

    def reconstruct(self, coefficients: np.ndarray) -> np.ndarray:
        return (coefficients @ self.components_ + self.mean_).reshape(len(coefficients), -1, 2)


def kmeans(X: np.ndarray, k: int, rng, n_iter: int = 50) -> np.ndarray:
    centres = X[rng.choice(len(X), k, replace=False)]
    for _ in range(n_iter):
        labels = ((X[:, None] - centres[None]) ** 2).sum(-1).argmin(1)
        new = np.array([X[labels == j].mean(0) if np.any(labels == j) else centres[j] for j in range(k)])
        if np.allclose(new, centres):
            break
        centres = new
    return centres


class ClusteredSVDBaseline:
    """k-means on the 2D poses (view clusters), then one SVD model per cluster; a pose uses the
    cluster that reconstructs it best, and its features are its coefficients in that cluster's block."""

    def __init__(self, n_bases: int = 8, n_clusters: int = 4, seed: int = 0):
        self.n_bases, self.n_clusters, self.seed = n_bases, n_clusters, seed

    def fit(self, poses_2d: np.ndarray) -> "ClusteredSVDBaseline":
        flat = poses_2d.reshape(len(poses_2d), -1)
        k = min(self.n_clusters, len(flat))
        centres = kmeans(flat, k, np.random.default_rng(self.seed))
        labels = ((flat[:, None] - centres[None]) ** 2).sum(-1).argmin(1)
        self.models_ = [SVDBaseline(self.n_bases).fit(poses_2d[labels == j]) for j in range(k)
                        if np.sum(labels == j) >= 2]
        return self

    def transform(self, poses_2d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        errors, coefs = [], []
        for m in self.models_:
            c = m.transform(poses_2d)
            coefs.append(c)
            errors.append(((m.reconstruct(c) - poses_2d) ** 2).sum(axis=(1, 2)))
        cluster = np.argmin(np.stack(errors), axis=0)
        width = self.n_bases
        features = np.zeros((len(poses_2d), width * len(self.models_)))
        for j, c in enumerate(coefs):
            m = cluster == j
            features[m, j * width:j * width + c.shape[1]] = c[m]
        return features, cluster

    def reconstruct_poses(self, poses_2d: np.ndarray) -> np.ndarray:
        _, cluster = self.transform(poses_2d)
        out = np.empty_like(poses_2d)
        for j, m in enumerate(self.models_):
            sel = cluster == j
            if np.any(sel):
                out[sel] = m.reconstruct(m.transform(poses_2d[sel]))
        return out


# ----------------------------------------------------------------------------------- classification

class LogisticRegression:
    """Multinomial logistic regression with an L2 penalty, fitted with L-BFGS on standardised features."""

    def __init__(self, l2: float = 1.0, max_iter: int = 500):
        self.l2, self.max_iter = l2, max_iter

    def fit(self, X: np.ndarray, y: np.ndarray) -> "LogisticRegression":
        self.classes_, yi = np.unique(y, return_inverse=True)
        self.mean_, self.scale_ = X.mean(0), X.std(0)
        self.scale_[self.scale_ < 1e-12] = 1.0
        Z = np.c_[(X - self.mean_) / self.scale_, np.ones(len(X))]
        n, p = Z.shape
        k = len(self.classes_)
        onehot = np.eye(k)[yi]

        def loss(w):
            W = w.reshape(p, k)
            logits = Z @ W
            logits -= logits.max(1, keepdims=True)
            logp = logits - np.log(np.exp(logits).sum(1, keepdims=True))
            reg = 0.5 * self.l2 * (W[:-1] ** 2).sum()
            grad = Z.T @ (np.exp(logp) - onehot) / n
            grad[:-1] += self.l2 * W[:-1] / n
            return -(onehot * logp).sum() / n + reg / n, grad.ravel()

        res = minimize(loss, np.zeros(p * k), jac=True, method="L-BFGS-B", options={"maxiter": self.max_iter})
        self.coef_ = res.x.reshape(p, k)
        return self

    def predict(self, X: np.ndarray) -> np.ndarray:
        Z = np.c_[(X - self.mean_) / self.scale_, np.ones(len(X))]
        return self.classes_[np.argmax(Z @ self.coef_, axis=1)]


def stratified_folds(y: np.ndarray, n_folds: int, rng) -> np.ndarray:
    fold = np.empty(len(y), dtype=int)
    for cls in np.unique(y):
        idx = rng.permutation(np.flatnonzero(y == cls))
        fold[idx] = np.arange(len(idx)) % n_folds
    return fold


def cross_validated_accuracy(X: np.ndarray, y: np.ndarray, n_folds: int = 5, seed: int = 0, l2: float = 1.0) -> dict:
    rng = np.random.default_rng(seed)
    folds = stratified_folds(y, n_folds, rng)
    correct = np.zeros(len(y), bool)
    for f in range(n_folds):
        test = folds == f
        if not test.any() or len(np.unique(y[~test])) < 2:
            continue
        clf = LogisticRegression(l2=l2).fit(X[~test], y[~test])
        correct[test] = clf.predict(X[test]) == y[test]
    per_fold = [float(correct[folds == f].mean()) for f in range(n_folds) if np.any(folds == f)]
    return {"accuracy": float(correct.mean()), "fold_std": float(np.std(per_fold)), "n": int(len(y))}


# ------------------------------------------------------------------------------------- experiment

def run_experiment(data: CoLspDataset, *, n_bases: int = 8, l1: float = 0.01, epochs: int = 60,
                   batch_size: int = 64, lr: float = 0.5, n_clusters: int = 4, init_angles: str = "quadrant",
                   use_3d: bool = True, activities: list[str] | None = None, test_fraction: float = 0.2,
                   n_folds: int = 5, seed: int = 0, show_progress: bool = False) -> dict:
    names = data.keypoint_names
    root_w = root_of(names)
    poses, _ = normalise_poses(np.concatenate([data.keypoints_2d, np.zeros((*data.keypoints_2d.shape[:2], 1))], -1),
                               root_w)
    poses = poses[..., :2]
    n = len(poses)
    if n < 10:
        raise ExportFormatError(f"need at least 10 annotations, found {n}")
    rng = np.random.default_rng(seed)
    test = np.zeros(n, bool)
    test[rng.permutation(n)[:max(1, int(round(test_fraction * n)))]] = True
    train = ~test
    canonical = None
    if use_3d and data.keypoints_3d is not None:
        canonical, _ = normalise_poses(rotate(data.keypoints_3d, -pan_from_3d(data.keypoints_3d, names)), root_w)
        canonical = canonical[train]
    crowd_deg = data.angle_avg
    init_theta = np.radians(crowd_deg[train]) if init_angles == "crowd" else None
    model = LFA3D(n_bases, l1=l1, epochs=epochs, batch_size=batch_size, lr=lr, seed=seed,
                  show_progress=show_progress).fit(poses[train], canonical_3d=canonical, init_theta=init_theta)
    v_test, theta_test = model.transform(poses[test])
    V = np.zeros((n, n_bases))
    theta = np.zeros(n)
    V[train], theta[train] = model.coefficients_, model.theta_
    V[test], theta[test] = v_test, theta_test

    svd = SVDBaseline(n_bases).fit(poses[train])
    csvd = ClusteredSVDBaseline(n_bases, n_clusters, seed).fit(poses[train])

    def rmse(a, b):
        return float(np.sqrt(((a - b) ** 2).sum(-1).mean()))

    metrics: dict = {
        "n_poses": n, "n_train": int(train.sum()), "n_test": int(test.sum()), "n_bases": n_bases, "l1": l1,
        "epochs": epochs, "init_angles": init_angles, "init_bases": "svd_3d" if canonical is not None else "svd_2d",
        "reconstruction_rmse": {
            "lfa3d_train": rmse(model.reconstruct(model.coefficients_, model.theta_), poses[train]),
            "lfa3d_test": rmse(model.reconstruct(v_test, theta_test), poses[test]),
            "svd_test": rmse(svd.reconstruct(svd.transform(poses[test])), poses[test]),
            "clustered_svd_test": rmse(csvd.reconstruct_poses(poses[test]), poses[test]),
            "units": "root-centred poses with vertical RMS 1",
        },
        "sparsity": float(np.mean(V == 0)),
        "angles": angle_recovery(np.degrees(theta), crowd_deg),
        "final_objective": model.loss_history_[-1],
    }
    wanted = activities if activities is not None else LSP_SPORTS
    act = np.array(data.activity)
    keep = np.isin(act, wanted)
    if len(np.unique(act[keep])) >= 2:
        y = act[keep]
        features = {"lfa3d": V[keep], "svd": svd.transform(poses)[keep],
                    "clustered_svd": csvd.transform(poses)[0][keep]}
        metrics["classification"] = {
            name: cross_validated_accuracy(X, y, n_folds=n_folds, seed=seed) for name, X in features.items()}
        counts = {c: int(np.sum(y == c)) for c in np.unique(y)}
        metrics["classification"]["classes"] = counts
        metrics["classification"]["chance"] = 1.0 / len(counts)
        metrics["classification"]["majority"] = max(counts.values()) / len(y)
    else:
        metrics["classification"] = None
    metrics["_details"] = {"model": model, "theta": theta, "V": V, "names": names}
    return metrics


def make_plots(data: CoLspDataset, metrics: dict, out: Path) -> list[str]:
    d = metrics["_details"]
    model = d["model"]
    plots = []
    skeleton = data.skeleton or [(i, i + 1) for i in range(len(d["names"]) - 1)]
    k = model.n_bases
    spread = np.maximum(np.abs(d["V"]).std(0), 1e-3)
    fig, axes = plt.subplots(2, k, figsize=(1.8 * k, 4), squeeze=False)
    for j in range(k):
        for row, (a, label) in enumerate(((0, "front"), (2, "side"))):
            ax = axes[row, j]
            for amount, colour in ((-2, "tab:blue"), (0, "0.6"), (2, "tab:red")):
                pose = model.mean_ + amount * spread[j] * model.bases_[j]
                for p, q in skeleton:
                    ax.plot(pose[[p, q], a], pose[[p, q], 1], color=colour, lw=1)
            ax.invert_yaxis()
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"moveme {j + 1} {label}", fontsize=7)
    fig.suptitle("mean pose -2σ (blue) / +2σ (red) along each basis", fontsize=8)
    plots.append(save_figure(fig, out, "movemes.png"))

    fig, ax = plt.subplots(figsize=(4, 4))
    ax.scatter(data.angle_avg, np.degrees(d["theta"]), s=8, alpha=0.6)
    ax.set(xlabel="crowd angle (deg)", ylabel="LFA-3D pan (deg)", xlim=(0, 360), ylim=(0, 360),
           title=f"aligned RMSE {metrics['angles']['aligned_rmse_deg']:.0f}°")
    plots.append(save_figure(fig, out, "angles.png"))

    fig, ax = plt.subplots(figsize=(4, 3))
    ax.plot(model.loss_history_)
    ax.set(xlabel="epoch", ylabel="objective", yscale="log", title="LFA-3D training")
    plots.append(save_figure(fig, out, "objective.png"))

    if metrics.get("classification"):
        c = metrics["classification"]
        names = ["lfa3d", "svd", "clustered_svd"]
        fig, ax = plt.subplots(figsize=(4, 3))
        ax.bar(names, [c[n]["accuracy"] for n in names], yerr=[c[n]["fold_std"] for n in names])
        ax.axhline(c["chance"], color="k", ls=":", label="chance")
        ax.set(ylabel=f"{len(c['classes'])}-way accuracy (5-fold CV)", ylim=(0, 1), title="activity from coefficients")
        ax.legend(fontsize=7)
        plots.append(save_figure(fig, out, "classification.png"))
    return plots


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bases", type=int, default=8, help="number of movemes K")
    parser.add_argument("--l1", type=float, default=0.01, help="L1 weight on the coefficients")
    parser.add_argument("--epochs", type=int, default=60)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--lr", type=float, default=0.5, help="step, as a share of each block's Lipschitz bound")
    parser.add_argument("--clusters", type=int, default=4, help="k of the clustered-SVD baseline")
    parser.add_argument("--init-angles", choices=["quadrant", "crowd"], default="quadrant",
                        help="start the pan angles from quadrant guesses or the crowd angles")
    parser.add_argument("--no-3d", action="store_true", help="ignore 3d_keypoints when initialising the bases")
    parser.add_argument("--activities", default=",".join(LSP_SPORTS),
                        help="comma-separated activities to classify (default: the six LSP sports)")
    parser.add_argument("--test-fraction", type=float, default=0.2, help="share of poses held out for reconstruction")


def run(args: argparse.Namespace) -> dict:
    data = load_co_lsp(args.export)
    metrics = run_experiment(data, n_bases=args.bases, l1=args.l1, epochs=args.epochs, batch_size=args.batch_size,
                             lr=args.lr, n_clusters=args.clusters, init_angles=args.init_angles,
                             use_3d=not args.no_3d, activities=[a for a in args.activities.split(",") if a],
                             test_fraction=args.test_fraction, seed=args.seed, show_progress=not args.quiet)
    out = Path(args.out)
    metrics["plots"] = make_plots(data, metrics, out)
    metrics.pop("_details")
    metrics["hook"] = NAME
    metrics["seed"] = args.seed
    summary = {f"reconstruction_{k}": v for k, v in metrics["reconstruction_rmse"].items() if k != "units"}
    summary.update({f"angle_{k}": metrics["angles"][k] for k in ("rmse_deg", "aligned_rmse_deg", "aligned_cosine")})
    if metrics["classification"]:
        summary.update({f"accuracy_{k}": metrics["classification"][k]["accuracy"]
                        for k in ("lfa3d", "svd", "clustered_svd")})
        summary["accuracy_chance"] = metrics["classification"]["chance"]
    metrics["summary"] = summary
    write_metrics(out, metrics)
    return metrics
