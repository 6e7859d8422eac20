"""`movemes`: rotation-invariant latent factor model LFA-3D (Ronchi, Kim, Yue, ICDM 2016).

A 2D pose x_i is the orthographic view of a 3D pose turned by its pan angle theta_i about the
vertical axis:

    x_i ~ P Q(theta_i) (s_bar + U v_i)

with 3D bases U (the "movemes"), coefficients V and P keeping x and y; the loss and constraints are the
ICDM'16 code's (see `LFA3D`). The defaults are that paper's run (`PAPER_SETTINGS`): 10 bases, fitted on
the six LSP sports, angles starting at the crowd's, U and V random in [0, 1), V kept in [0, 1], poses with
mean bone lengths and the neck at the origin. Baselines: SVD of the 2D poses, and SVD per bucket of crowd
angles. Pan 0 faces the camera and grows as in CO_LSP's `angle_avg`. Activity accuracy is 5-fold
cross-validated multinomial logistic regression on each model's coefficients, overall and per class.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

from training.common import plt, progress, save_figure, write_metrics
from training.readers import CoLspDataset, ExportFormatError, load_co_lsp

NAME = "movemes"
HELP = "LFA-3D movemes from a co_lsp export (rotation-invariant sparse 3D bases), activity classification"
EXAMPLE_EXPORT = "var/exports/project-1/co_lsp-v1"  # the folder `crowdset export` prints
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


def normalise_bones(poses: np.ndarray, skeleton: list[tuple[int, int]], start: int,
                    mean_lengths: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Give every bone its mean length over the poses, walking the skeleton from `start` (the ICDM'16
    loaders' `normalize2D`/`normalize3D`: parents come before children in the skeleton's order).
    A zero-length bone stays zero. Returns (poses, mean bone lengths)."""
    seen = {start}
    for a, b in skeleton:
        if a not in seen or b in seen:
            raise ExportFormatError("bone-length normalisation needs a skeleton tree listed from the head down "
                                    f"(bone {a}-{b}); use --normalisation rms")
        seen.add(b)
    bones = np.asarray(skeleton, dtype=int)
    vec = poses[:, bones[:, 1]] - poses[:, bones[:, 0]]
    length = np.linalg.norm(vec, axis=-1)
    if mean_lengths is None:
        mean_lengths = length.mean(0)
    ratio = np.divide(mean_lengths[None], length, out=np.zeros_like(length), where=length > 0)
    out = np.zeros_like(poses)
    out[:, start] = poses[:, start]
    for k, (a, b) in enumerate(skeleton):
        out[:, b] = out[:, a] + vec[:, k] * ratio[:, k, None]
    return out, mean_lengths


def prepare_poses(poses: np.ndarray, names: list[str], skeleton: list[tuple[int, int]],
                  normalisation: str) -> np.ndarray:
    """'bones' (the paper's): mean bone lengths from the head down, then the neck at the origin;
    'rms': root (mid-hip) at the origin and vertical RMS 1."""
    if normalisation == "bones":
        if "head" not in names or "neck" not in names or not skeleton:
            raise ExportFormatError("bone-length normalisation needs 'head', 'neck' and a skeleton; "
                                    "use --normalisation rms")
        out, _ = normalise_bones(poses, skeleton, names.index("head"))
        return out - out[:, names.index("neck")][:, None]
    if normalisation == "rms":
        return normalise_poses(poses, root_of(names))[0]
    raise ValueError(f"normalisation must be 'bones' or 'rms', not {normalisation!r}")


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

    Minimises, as the ICDM'16 code does (`gradient_descent_3d.py`),

        sum_i ||x_i - P Q(theta_i)(s_bar + U v_i)||^2 + l2 (||U||^2 + ||V||^2) + l1 (|U|_1 + |V|_1)

    with V in [0, 1] when `nonnegative` (the code's `positive_V_flag`) and s_bar fixed (the mean of the
    3D poses turned to face the camera). Our optimiser differs from the code's one-sample SGD: full-batch
    proximal gradient steps (step 1/L of each block), alternating `epochs` times between (U, V) and theta,
    as the code alternates its three epochs.

    >>> model = LFA3D(n_bases=10).fit(poses_2d, canonical_3d=poses_3d, init_theta=crowd_radians)
    >>> model.coefficients_, model.theta_, model.bases_  # V, pan angles (radians), U (K, J, 3)
    """

    def __init__(self, n_bases: int = 10, *, l1: float = 0.002, l2: float = 2e-5, epochs: int = 3,
                 uv_steps: int = 300, angle_steps: int = 100, nonnegative: bool = True,
                 init_bases: str = "random", learn_mean: bool = False, seed: int = 0,
                 show_progress: bool = False):
        if init_bases not in ("random", "svd"):
            raise ValueError(f"init_bases must be 'random' or 'svd', not {init_bases!r}")
        self.n_bases, self.l1, self.l2 = n_bases, l1, l2
        self.epochs, self.uv_steps, self.angle_steps = epochs, uv_steps, angle_steps
        self.nonnegative, self.init_bases, self.learn_mean = nonnegative, init_bases, learn_mean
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
        if self.init_bases == "random":  # the code's init_type 'random': U and V uniform in [0, 1)
            self.bases_ = rng.random((self.n_bases, J, 3))
            return
        centred = flat - flat.mean(0)
        _, sv, vt = np.linalg.svd(centred, full_matrices=False)
        k = min(self.n_bases, len(sv))
        bases = vt[:k] * (sv[:k, None] / np.sqrt(len(flat)))
        if k < self.n_bases:
            bases = np.concatenate([bases, rng.normal(0, 1e-3, (self.n_bases - k, bases.shape[1]))])
        self.bases_ = bases.reshape(self.n_bases, J, 3)

    def _projected_bases(self, theta: np.ndarray) -> np.ndarray:
        """P Q(theta_i) U for every pose: (n, K, 2J)."""
        n = len(theta)
        U = rotate(np.repeat(self.bases_[None], n, 0).reshape(n * self.n_bases, -1, 3),
                   np.repeat(theta, self.n_bases))[..., :2]
        return U.reshape(n, self.n_bases, -1)

    def _solve_coefficients(self, poses_2d: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ridge least-squares coefficients for fixed angles, and the squared residual per pose."""
        n = len(poses_2d)
        U = self._projected_bases(theta)
        target = (poses_2d - rotate(np.repeat(self.mean_[None], n, 0), theta)[..., :2]).reshape(n, -1)
        gram = np.einsum("nkd,nld->nkl", U, U) + 1e-3 * np.eye(self.n_bases)
        v = np.linalg.solve(gram, np.einsum("nkd,nd->nk", U, target)[..., None])[..., 0]
        resid = ((np.einsum("nk,nkd->nd", v, U) - target) ** 2).sum(1)
        return v, resid

    def _init_angles(self, poses_2d: np.ndarray, guesses_deg=(0, 90, 180, 270)) -> np.ndarray:
        """The best of four quadrant guesses per pose (for exports without crowd angles)."""
        best_err = np.full(len(poses_2d), np.inf)
        theta = np.zeros(len(poses_2d))
        for g in guesses_deg:
            t = np.full(len(poses_2d), np.radians(g))
            _, err = self._solve_coefficients(poses_2d, t)
            better = err < best_err
            theta[better], best_err[better] = t[better], err[better]
        return theta

    def _prox_coefficients(self, v: np.ndarray, step) -> np.ndarray:
        v = soft_threshold(v, step * self.l1)
        return np.clip(v, 0.0, 1.0) if self.nonnegative else v

    # -- block steps
    def _residuals(self, x, v, theta):
        shape3d = self.mean_[None] + np.einsum("nk,kjd->njd", v, self.bases_)
        pred = rotate(shape3d, theta)
        return shape3d, pred[..., :2] - x

    def _grad_3d(self, r, theta):
        """d(sum of squares)/d(3D shape) for residuals r (n, J, 2): 2 Q(theta)^T P^T r."""
        c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
        return 2 * np.stack([c * r[..., 0], r[..., 1], s * r[..., 0]], axis=-1)

    def _step_coefficients(self, x, v, theta):
        A = self._projected_bases(theta)
        lip = 2 * (A ** 2).sum(axis=(1, 2)) + 2 * self.l2 + 1e-12  # Frobenius bound of each pose's Hessian
        _, r = self._residuals(x, v, theta)
        g = np.einsum("njd,kjd->nk", self._grad_3d(r, theta), self.bases_) + 2 * self.l2 * v
        step = (1.0 / lip)[:, None]
        return self._prox_coefficients(v - step * g, step)

    def _step_bases(self, x, v, theta):
        _, r = self._residuals(x, v, theta)
        g3 = self._grad_3d(r, theta)
        lip = 2 * np.linalg.norm(v, 2) ** 2 + 2 * self.l2 + 1e-12
        g = np.einsum("nk,njd->kjd", v, g3) + 2 * self.l2 * self.bases_
        self.bases_ = soft_threshold(self.bases_ - g / lip, self.l1 / lip)
        if self.learn_mean:
            self.mean_ = self.mean_ - g3.sum(0) / (2 * len(x))

    def _step_angles(self, x, v, theta):
        c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
        shape3d, r = self._residuals(x, v, theta)
        d_pred_x = -s * shape3d[..., 0] + c * shape3d[..., 2]
        g = 2 * (r[..., 0] * d_pred_x).sum(1)
        lip = 2 * (shape3d[..., 0] ** 2 + shape3d[..., 2] ** 2).sum(1) + 1e-12
        return theta - g / lip

    def objective(self, poses_2d, v=None, theta=None) -> float:
        v = self.coefficients_ if v is None else v
        theta = self.theta_ if theta is None else theta
        _, r = self._residuals(poses_2d, v, theta)
        return float((r ** 2).sum() + self.l2 * ((self.bases_ ** 2).sum() + (v ** 2).sum())
                     + self.l1 * (np.abs(self.bases_).sum() + np.abs(v).sum()))

    def fit(self, poses_2d: np.ndarray, *, canonical_3d: np.ndarray | None = None,
            init_theta: np.ndarray | None = None) -> LFA3D:
        rng = np.random.default_rng(self.seed)
        self._init_bases(poses_2d, canonical_3d, rng)
        theta = self._init_angles(poses_2d) if init_theta is None else np.asarray(init_theta, float).copy()
        if self.init_bases == "random":
            v = rng.random((len(poses_2d), self.n_bases))
        else:
            v = self._prox_coefficients(self._solve_coefficients(poses_2d, theta)[0], 1.0)
        self.loss_history_ = [self.objective(poses_2d, v, theta)]
        for _ in progress(range(self.epochs), enabled=self.show_progress, desc="LFA-3D epochs"):
            for _ in range(self.uv_steps):
                v = self._step_coefficients(poses_2d, v, theta)
                self._step_bases(poses_2d, v, theta)
            self.loss_history_.append(self.objective(poses_2d, v, theta))
            for _ in range(self.angle_steps):
                theta = self._step_angles(poses_2d, v, theta)
            self.loss_history_.append(self.objective(poses_2d, v, theta))
        self.coefficients_, self.theta_ = v, np.mod(theta, 2 * np.pi)
        return self

    def transform(self, poses_2d: np.ndarray, init_theta: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Coefficients and angles of new poses with the bases fixed (the same block steps)."""
        theta = self._init_angles(poses_2d) if init_theta is None else np.asarray(init_theta, float).copy()
        v = self._prox_coefficients(self._solve_coefficients(poses_2d, theta)[0], 1.0)
        for _ in range(self.epochs):
            for _ in range(self.uv_steps):
                v = self._step_coefficients(poses_2d, v, theta)
            for _ in range(self.angle_steps):
                theta = self._step_angles(poses_2d, v, theta)
        return v, np.mod(theta, 2 * np.pi)

    def reconstruct(self, v: np.ndarray, theta: np.ndarray) -> np.ndarray:
        return rotate(self.mean_[None] + np.einsum("nk,kjd->njd", v, self.bases_), theta)[..., :2]


# --------------------------------------------------------------------------------------- baselines

class SVDBaseline:
    """Linear 2D pose model: mean plus the top singular vectors of the training poses."""

    def __init__(self, n_bases: int = 8):
        self.n_bases = n_bases

    def fit(self, poses_2d: np.ndarray) -> SVDBaseline:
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
    """One SVD model per cluster of poses. `cluster_by='angle'` groups poses by their crowd angle (k-means
    on the unit circle: the ICDM'16 code's bucketed SVD, 8 buckets); 'pose' runs k-means on the 2D poses
    and a pose uses the cluster that reconstructs it best. A pose's features are its coefficients in its
    cluster's block of the feature vector."""

    def __init__(self, n_bases: int = 10, n_clusters: int = 8, seed: int = 0, cluster_by: str = "angle"):
        if cluster_by not in ("angle", "pose"):
            raise ValueError(f"cluster_by must be 'angle' or 'pose', not {cluster_by!r}")
        self.n_bases, self.n_clusters, self.seed, self.cluster_by = n_bases, n_clusters, seed, cluster_by

    @staticmethod
    def _circle(angles_deg: np.ndarray) -> np.ndarray:
        a = np.radians(np.asarray(angles_deg, float))
        return np.c_[np.cos(a), np.sin(a)]

    def fit(self, poses_2d: np.ndarray, angles_deg: np.ndarray | None = None) -> ClusteredSVDBaseline:
        X = self._circle(angles_deg) if self.cluster_by == "angle" else poses_2d.reshape(len(poses_2d), -1)
        k = min(self.n_clusters, len(np.unique(X, axis=0)))
        centres = kmeans(X, k, np.random.default_rng(self.seed))
        labels = ((X[:, None] - centres[None]) ** 2).sum(-1).argmin(1)
        kept = [j for j in range(k) if np.sum(labels == j) >= 2]
        if not kept:  # too few poses to split: one bucket of them all
            centres, labels, kept = X.mean(0, keepdims=True), np.zeros(len(X), int), [0]
        self.centres_ = centres[kept]
        self.models_ = [SVDBaseline(self.n_bases).fit(poses_2d[labels == j]) for j in kept]
        return self

    def assign(self, poses_2d: np.ndarray, angles_deg: np.ndarray | None = None) -> np.ndarray:
        if self.cluster_by == "angle":
            return ((self._circle(angles_deg)[:, None] - self.centres_[None]) ** 2).sum(-1).argmin(1)
        errors = [((m.reconstruct(m.transform(poses_2d)) - poses_2d) ** 2).sum(axis=(1, 2)) for m in self.models_]
        return np.argmin(np.stack(errors), axis=0)

    def transform(self, poses_2d: np.ndarray, angles_deg: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        cluster = self.assign(poses_2d, angles_deg)
        width = self.n_bases
        features = np.zeros((len(poses_2d), width * len(self.models_)))
        for j, m in enumerate(self.models_):
            sel = cluster == j
            if np.any(sel):
                c = m.transform(poses_2d[sel])
                features[sel, j * width:j * width + c.shape[1]] = c
        return features, cluster

    def reconstruct_poses(self, poses_2d: np.ndarray, angles_deg: np.ndarray | None = None) -> np.ndarray:
        cluster = self.assign(poses_2d, angles_deg)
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

    def fit(self, X: np.ndarray, y: np.ndarray) -> LogisticRegression:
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


def classifier_features(X: np.ndarray, kind: str) -> np.ndarray:
    """'coefficients': as they are (the paper); 'pairwise': with every product X_a X_b (a <= b) appended,
    which lets a linear classifier use how movemes combine."""
    if kind == "coefficients":
        return X
    if kind == "pairwise":
        a, b = np.triu_indices(X.shape[1])
        return np.c_[X, X[:, a] * X[:, b]]
    raise ValueError(f"features must be 'coefficients' or 'pairwise', not {kind!r}")


def stratified_folds(y: np.ndarray, n_folds: int, rng) -> np.ndarray:
    fold = np.empty(len(y), dtype=int)
    for cls in np.unique(y):
        idx = rng.permutation(np.flatnonzero(y == cls))
        fold[idx] = np.arange(len(idx)) % n_folds
    return fold


def cross_validated_accuracy(X: np.ndarray, y: np.ndarray, n_folds: int = 5, seed: int = 0, l2: float = 1.0) -> dict:
    """Stratified k-fold accuracy overall and per class (the share of each class's poses predicted right);
    overall = the per-class accuracies weighted by the class counts. Rows of `confusion` are the true
    classes, columns the predicted ones, both in the order of `class_order`."""
    rng = np.random.default_rng(seed)
    folds = stratified_folds(y, n_folds, rng)
    predicted = np.empty(len(y), dtype=object)
    predicted[:] = None
    for f in range(n_folds):
        test = folds == f
        if not test.any() or len(np.unique(y[~test])) < 2:
            continue
        predicted[test] = LogisticRegression(l2=l2).fit(X[~test], y[~test]).predict(X[test])
    correct = predicted == y
    classes = sorted(np.unique(y).tolist())
    per_class = {c: {"accuracy": float(correct[y == c].mean()), "n": int(np.sum(y == c))} for c in classes}
    confusion = [[int(np.sum((y == t) & (predicted == p))) for p in classes] for t in classes]
    per_fold = [float(correct[folds == f].mean()) for f in range(n_folds) if np.any(folds == f)]
    return {"accuracy": float(correct.mean()), "fold_std": float(np.std(per_fold)), "n": len(y),
            "per_class": per_class, "balanced_accuracy": float(np.mean([v["accuracy"] for v in per_class.values()])),
            "class_order": classes, "confusion": confusion}


# ------------------------------------------------------------------------------------- experiment

# The ICDM'16 run (matteorr/rotation_invariant_movemes: code/run.py, gradient_descent_3d.py,
# data_loading.py, bucketing.py): the hook's defaults.
PAPER_SETTINGS = {
    "n_bases": 10,                # run.py num_factors
    "init_angles": "crowd",       # run.py bucketing_metric 'gt': theta starts at the crowd's angle_avg
    "init_bases": "random",       # run.py init_type 'random': U, V uniform in [0, 1)
    "nonnegative": True,          # run.py positive_V_flag: V clamped to [0, 1]
    "l1": 0.002,                  # gradient_descent_3d.py lambda_l1 (on U and V)
    "l2": 2e-5,                   # gradient_descent_3d.py lambda_l2 (on U and V)
    "epochs": 3,                  # gradient_descent_3d.py num_epochs: (U, V) then theta, three times
    "normalisation": "bones",     # data_loading.py normalize2D/3D from the head, then neck at the origin
    "activities": LSP_SPORTS,     # run.py activities: the model is fitted on these poses only
    "fit_on": "activities",
    "n_clusters": 8,              # run.py num_buckets, the bucketed-SVD baseline
    "cluster_by": "angle",        # bucketing.py: k-means of the crowd angles on the unit circle
    "test_fraction": 0.0,         # the paper factorises every selected pose; no held-out reconstruction
}


def run_experiment(data: CoLspDataset, *, n_bases: int = 10, l1: float = 0.002, l2: float = 2e-5, epochs: int = 3,
                   uv_steps: int = 300, angle_steps: int = 100, nonnegative: bool = True,
                   init_bases: str = "random", normalisation: str = "bones", n_clusters: int = 8,
                   cluster_by: str = "angle", init_angles: str = "crowd", use_3d: bool = True,
                   activities: list[str] | None = None, fit_on: str = "activities", test_fraction: float = 0.0,
                   n_folds: int = 5, features: str = "coefficients", seed: int = 0,
                   show_progress: bool = False) -> dict:
    names = data.keypoint_names
    wanted = list(activities) if activities is not None else list(LSP_SPORTS)
    act_all = np.array(data.activity)
    warnings = []
    if fit_on == "activities":
        chosen = np.flatnonzero(np.isin(act_all, wanted))
        if len(chosen) < 10:  # e.g. an export whose source had no activity: fit what there is, say so
            warnings.append(f"only {len(chosen)} annotations have an activity in {wanted} (is `activity` empty "
                            "in the export?): fitted on every annotation, no classification")
            fit_on, chosen = "all", np.arange(len(act_all))
    elif fit_on == "all":
        chosen = np.arange(len(act_all))
    else:
        raise ValueError(f"fit_on must be 'activities' or 'all', not {fit_on!r}")
    kp2 = data.keypoints_2d[chosen]
    poses = prepare_poses(np.concatenate([kp2, np.zeros((*kp2.shape[:2], 1))], -1), names, data.skeleton,
                          normalisation)[..., :2]
    act = act_all[chosen]
    crowd_deg = data.angle_avg[chosen]
    n = len(poses)
    if n < 10:
        raise ExportFormatError(f"need at least 10 annotations, found {n}")
    rng = np.random.default_rng(seed)
    test = np.zeros(n, bool)
    if test_fraction > 0:
        test[rng.permutation(n)[:max(1, int(round(test_fraction * n)))]] = True
    train = ~test
    canonical = None
    if use_3d and data.keypoints_3d is not None:
        k3 = data.keypoints_3d[chosen]
        canonical = prepare_poses(rotate(k3, -np.radians(crowd_deg) if init_angles == "crowd"
                                         else -pan_from_3d(k3, names)), names, data.skeleton, normalisation)
        canonical = canonical[train]
    init = (lambda m: np.radians(crowd_deg[m])) if init_angles == "crowd" else (lambda m: None)
    model = LFA3D(n_bases, l1=l1, l2=l2, epochs=epochs, uv_steps=uv_steps, angle_steps=angle_steps,
                  nonnegative=nonnegative, init_bases=init_bases, seed=seed,
                  show_progress=show_progress).fit(poses[train], canonical_3d=canonical, init_theta=init(train))
    V = np.zeros((n, n_bases))
    theta = np.zeros(n)
    V[train], theta[train] = model.coefficients_, model.theta_
    if test.any():
        V[test], theta[test] = model.transform(poses[test], init(test))

    svd = SVDBaseline(n_bases).fit(poses[train])
    csvd = ClusteredSVDBaseline(n_bases, n_clusters, seed, cluster_by).fit(poses[train], crowd_deg[train])

    def rmse(reconstruct, m):
        """RMSE of the poses picked by mask m, None when there are none."""
        return float(np.sqrt(((reconstruct(m) - poses[m]) ** 2).sum(-1).mean())) if m.any() else None

    units = "pixels, bones at their mean length, neck at the origin" if normalisation == "bones" \
        else "root-centred poses with vertical RMS 1"
    metrics: dict = {
        "n_poses": n, "n_annotations": len(act_all), "n_train": int(train.sum()), "n_test": int(test.sum()),
        "settings": {"n_bases": n_bases, "l1": l1, "l2": l2, "epochs": epochs, "uv_steps": uv_steps,
                     "angle_steps": angle_steps, "nonnegative": nonnegative, "init_bases": init_bases,
                     "init_angles": init_angles, "normalisation": normalisation, "fit_on": fit_on,
                     "activities": wanted, "n_clusters": n_clusters, "cluster_by": cluster_by,
                     "test_fraction": test_fraction, "features": features,
                     "mean_pose": "svd_3d" if canonical is not None else "flat_2d"},
        "reconstruction_rmse": {
            "lfa3d_train": rmse(lambda m: model.reconstruct(V[m], theta[m]), train),
            "svd_train": rmse(lambda m: svd.reconstruct(svd.transform(poses[m])), train),
            "clustered_svd_train": rmse(lambda m: csvd.reconstruct_poses(poses[m], crowd_deg[m]), train),
            "lfa3d_test": rmse(lambda m: model.reconstruct(V[m], theta[m]), test),
            "svd_test": rmse(lambda m: svd.reconstruct(svd.transform(poses[m])), test),
            "clustered_svd_test": rmse(lambda m: csvd.reconstruct_poses(poses[m], crowd_deg[m]), test),
            "units": units,
        },
        "sparsity": float(np.mean(V == 0)),
        "angles": angle_recovery(np.degrees(theta), crowd_deg),
        "final_objective": model.loss_history_[-1],
        "warnings": warnings,
    }
    keep = np.isin(act, wanted)
    if len(np.unique(act[keep])) >= 2:
        y = act[keep]
        models = {"lfa3d": V[keep], "svd": svd.transform(poses)[keep],
                  "clustered_svd": csvd.transform(poses, crowd_deg)[0][keep]}
        metrics["classification"] = {
            name: cross_validated_accuracy(classifier_features(X, features), y, n_folds=n_folds, seed=seed)
            for name, X in models.items()}
        counts = {c: int(np.sum(y == c)) for c in np.unique(y)}
        metrics["classification"]["classes"] = counts
        metrics["classification"]["chance"] = 1.0 / len(counts)
        metrics["classification"]["majority"] = max(counts.values()) / len(y)
    else:
        metrics["classification"] = None
    metrics["_details"] = {"model": model, "theta": theta, "V": V, "names": names, "crowd_deg": crowd_deg}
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
    ax.scatter(d["crowd_deg"], np.degrees(d["theta"]), s=8, alpha=0.6)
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
    P = PAPER_SETTINGS
    parser.add_argument("--bases", type=int, default=P["n_bases"], help="number of movemes K (paper: 10)")
    parser.add_argument("--l1", type=float, default=P["l1"], help="L1 weight on U and V (paper: 0.002)")
    parser.add_argument("--l2", type=float, default=P["l2"], help="L2 weight on U and V (paper: 2e-5)")
    parser.add_argument("--epochs", type=int, default=P["epochs"],
                        help="alternations of the (U, V) and the angle blocks (paper: 3)")
    parser.add_argument("--uv-steps", type=int, default=300, help="proximal-gradient steps on (U, V) per epoch")
    parser.add_argument("--angle-steps", type=int, default=100, help="gradient steps on the angles per epoch")
    parser.add_argument("--signed", action="store_true",
                        help="let the coefficients take any sign (the paper clamps them to [0, 1])")
    parser.add_argument("--init-bases", choices=["random", "svd"], default=P["init_bases"],
                        help="U (and V) start uniform in [0, 1) (paper) or from an SVD of the 3D poses")
    parser.add_argument("--init-angles", choices=["crowd", "quadrant"], default=P["init_angles"],
                        help="start the pan angles from the crowd angles (paper) or quadrant guesses")
    parser.add_argument("--normalisation", choices=["bones", "rms"], default=P["normalisation"],
                        help="bones: mean bone lengths, neck at the origin (paper); rms: mid-hip root, vertical RMS 1")
    parser.add_argument("--clusters", type=int, default=P["n_clusters"],
                        help="k of the bucketed-SVD baseline (paper: 8)")
    parser.add_argument("--cluster-by", choices=["angle", "pose"], default=P["cluster_by"],
                        help="bucket the baseline's poses by crowd angle (paper) or by k-means on the poses")
    parser.add_argument("--no-3d", action="store_true", help="ignore 3d_keypoints (flat mean pose)")
    parser.add_argument("--activities", default=",".join(P["activities"]),
                        help="comma-separated activities to fit and classify (default: the six LSP sports)")
    parser.add_argument("--fit-on", choices=["activities", "all"], default=P["fit_on"],
                        help="fit the model on the poses of --activities (paper) or on every annotation")
    parser.add_argument("--features", choices=["coefficients", "pairwise"], default="coefficients",
                        help="classify on each model's coefficients (paper) or on them and their pairwise products")
    parser.add_argument("--test-fraction", type=float, default=P["test_fraction"],
                        help="share of poses held out for reconstruction (paper: 0, every pose is factorised)")


def run(args: argparse.Namespace) -> dict:
    data = load_co_lsp(args.export)
    metrics = run_experiment(data, n_bases=args.bases, l1=args.l1, l2=args.l2, epochs=args.epochs,
                             uv_steps=args.uv_steps, angle_steps=args.angle_steps, nonnegative=not args.signed,
                             init_bases=args.init_bases, normalisation=args.normalisation, n_clusters=args.clusters,
                             cluster_by=args.cluster_by, init_angles=args.init_angles, use_3d=not args.no_3d,
                             activities=[a for a in args.activities.split(",") if a], fit_on=args.fit_on,
                             test_fraction=args.test_fraction, features=args.features, seed=args.seed,
                             show_progress=not args.quiet)
    for warning in metrics["warnings"]:
        print(f"crowdset train {NAME}: warning: {warning}", file=sys.stderr)
    out = Path(args.out)
    metrics["plots"] = make_plots(data, metrics, out)
    metrics.pop("_details")
    metrics["hook"] = NAME
    metrics["seed"] = args.seed
    summary = {f"reconstruction_{k}": v for k, v in metrics["reconstruction_rmse"].items()
               if k != "units" and v is not None}
    summary.update({f"angle_{k}": metrics["angles"][k] for k in ("rmse_deg", "aligned_rmse_deg", "aligned_cosine")})
    if metrics["classification"]:
        summary.update({f"accuracy_{k}": metrics["classification"][k]["accuracy"]
                        for k in ("lfa3d", "svd", "clustered_svd")})
        summary["accuracy_chance"] = metrics["classification"]["chance"]
        summary.update({f"accuracy_lfa3d_{c}": v["accuracy"]
                        for c, v in metrics["classification"]["lfa3d"]["per_class"].items()})
    metrics["summary"] = summary
    write_metrics(out, metrics)
    return metrics
