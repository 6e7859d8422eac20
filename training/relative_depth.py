"""`relative-depth`: 3D pose from 2D keypoints and crowd depth pairs (Ronchi, Mac Aodha, Eng, Perona, BMVC 2018).

A fully connected residual network (Martinez et al. 2017, one stage) lifts root-centred,
scale-normalised 2D keypoints to a 3D pose and a scale s = sigmoid(.) * scale_max. No 3D truth
is needed; the loss is

    L = L_root + alpha * L_rel + beta * L_proj + gamma * L_skel

- L_root: squared norm of the predicted root (mid-hip, or a joint named root/pelvis);
- L_rel:  log(1 + exp(-r * lambda * (z_kp0 - z_kp1) / m)) per crowd pair, r = +1 when kp1 is closer
  (label 1), -1 otherwise, m the batch's mean |z_kp0 - z_kp1|; (z_kp0 - z_kp1)^2 / m^2 for ties (r = 0);
- L_proj: scaled-orthographic reprojection error s * (x, y) vs the input, on visible keypoints;
- L_skel: squared error of the limb lengths, each divided by the mean limb length, against a
  reference skeleton's.

z grows away from the camera. Evaluation: the share of held-out crowd pairs ordered wrongly, and,
with `--truth-3d FILE`, MPJPE after a similarity Procrustes alignment (in the truth's units) of
the network's 3D output, of the input x, y with the predicted depth, and of the flat pose (z = 0).
`--truth-3d` takes JSON `{im_file: [[x, y, z], ...]}` (joints in `joint_names` order) or an .npz
with arrays `im_file` (names) and `joints_3d` (n, J, 3) (also read: `imgname` and `S`).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from training.common import plt, progress, save_figure, write_metrics
from training.readers import (
    ExportFormatError,
    RelativeDepthDataset,
    load_lsp_relative,
    load_truth_3d,
)

NAME = "relative-depth"
HELP = "lift 2D keypoints to 3D from crowd relative-depth pairs (Martinez network, ranking loss)"
EXAMPLE_EXPORT = "var/exports/project-1/lsp_relative-v1"  # the folder `crowdset export` prints

# Reference limb lengths in metres (only their ratios matter), by joint names.
REFERENCE_LIMBS: dict[tuple[str, str], float] = {
    ("nose", "neck"): 0.20, ("head", "neck"): 0.20,
    ("neck", "left_shoulder"): 0.18, ("neck", "right_shoulder"): 0.18,
    ("left_shoulder", "left_elbow"): 0.28, ("right_shoulder", "right_elbow"): 0.28,
    ("left_elbow", "left_wrist"): 0.25, ("right_elbow", "right_wrist"): 0.25,
    ("left_shoulder", "left_hip"): 0.50, ("right_shoulder", "right_hip"): 0.50,
    ("left_hip", "right_hip"): 0.20,
    ("left_hip", "left_knee"): 0.45, ("right_hip", "right_knee"): 0.45,
    ("left_knee", "left_ankle"): 0.42, ("right_knee", "right_ankle"): 0.42,
}
ROOT_NAMES = ("root", "pelvis", "root (pelvis)")


def root_weights(joint_names: list[str]) -> np.ndarray:
    """Weights over joints whose weighted sum is the root: a root joint, else mid-hip, else the mean."""
    names = [n.lower() for n in joint_names]
    w = np.zeros(len(names))
    for i, n in enumerate(names):
        if n in ROOT_NAMES:
            w[i] = 1.0
            return w
    if "left_hip" in names and "right_hip" in names:
        w[names.index("left_hip")] = w[names.index("right_hip")] = 0.5
        return w
    return np.full(len(names), 1.0 / len(names))


def normalise_2d(keypoints: np.ndarray, root_w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Root-centre and divide by the RMS distance to the root; returns (normalised, root, scale)."""
    root = np.einsum("j,njd->nd", root_w, keypoints)
    centred = keypoints - root[:, None, :]
    scale = np.sqrt((centred ** 2).sum(-1).mean(-1))
    scale[scale <= 0] = 1.0
    return centred / scale[:, None, None], root, scale


def skeleton_reference(joint_names: list[str], keypoints_norm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Limbs (B, 2) and their reference lengths (B,): built in by name, else the 95th percentile in 2D."""
    index = {n.lower(): i for i, n in enumerate(joint_names)}
    limbs, lengths = [], []
    for (a, b), length in REFERENCE_LIMBS.items():
        if a in index and b in index:
            limbs.append((index[a], index[b]))
            lengths.append(length)
    if len(limbs) < 2:  # an unknown skeleton: chain consecutive joints, lengths from the 2D data
        limbs = [(i, i + 1) for i in range(len(joint_names) - 1)]
        arr = np.asarray(limbs)
        lengths = np.percentile(np.linalg.norm(keypoints_norm[:, arr[:, 0]] - keypoints_norm[:, arr[:, 1]],
                                               axis=-1), 95, axis=0)
    return np.asarray(limbs, dtype=int), np.asarray(lengths, dtype=float)


def procrustes_mpjpe(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-pose mean joint error after the best similarity transform (no reflection) of pred onto truth."""
    errors = np.empty(len(pred))
    for i, (p, t) in enumerate(zip(pred, truth)):
        p0, t0 = p - p.mean(0), t - t.mean(0)
        u, s, vt = np.linalg.svd(p0.T @ t0)
        d = np.sign(np.linalg.det(u @ vt))
        fix = np.diag([1.0, 1.0, d])
        rot = u @ fix @ vt
        norm = (p0 ** 2).sum()
        scale = (s * np.diag(fix)).sum() / norm if norm > 0 else 0.0
        errors[i] = np.linalg.norm(scale * p0 @ rot - t0, axis=1).mean()
    return errors


def pair_order_error(depth: np.ndarray, image: np.ndarray, kp0: np.ndarray, kp1: np.ndarray,
                     label: np.ndarray) -> float:
    """Share of pairs ordered wrongly; a predicted tie counts as half wrong."""
    if len(label) == 0:
        return float("nan")
    diff = depth[image, kp0] - depth[image, kp1]  # > 0: kp0 farther, so kp1 closer (label 1)
    sign = np.sign(diff)
    wanted = np.where(label == 1, 1.0, -1.0)
    return float(np.mean(np.where(sign == 0, 0.5, (sign != wanted).astype(float))))


# --------------------------------------------------------------------------------------- network

def build_network(n_joints: int, hidden: int, n_blocks: int, dropout: float, scale_max: float,
                  output_multiplier: float | None = None):
    import torch
    from torch import nn

    class ResidualBlock(nn.Module):
        def __init__(self):
            super().__init__()
            self.body = nn.Sequential(nn.Linear(hidden, hidden), nn.BatchNorm1d(hidden), nn.ReLU(), nn.Dropout(dropout),
                                      nn.Linear(hidden, hidden), nn.BatchNorm1d(hidden), nn.ReLU(), nn.Dropout(dropout))

        def forward(self, x):
            return x + self.body(x)

    class LiftingNetwork(nn.Module):
        """Martinez et al.'s lifter with one extra output: the scaled-orthographic scale."""

        def __init__(self):
            super().__init__()
            self.stem = nn.Sequential(nn.Linear(2 * n_joints, hidden), nn.BatchNorm1d(hidden), nn.ReLU(),
                                      nn.Dropout(dropout))
            self.blocks = nn.Sequential(*[ResidualBlock() for _ in range(n_blocks)])
            self.head = nn.Linear(hidden, 3 * n_joints + 1)
            # the BMVC code's "unnorm_op": a learnt factor per output coordinate
            self.multiplier = (nn.Parameter(torch.full((3 * n_joints,), float(output_multiplier)))
                               if output_multiplier is not None else None)

        def forward(self, x):
            out = self.head(self.blocks(self.stem(x)))
            coords = out[:, :-1] if self.multiplier is None else out[:, :-1] * self.multiplier
            pose = coords.reshape(len(x), n_joints, 3)
            scale = torch.sigmoid(out[:, -1]) * scale_max
            return pose, scale

    return LiftingNetwork()


class RelativeDepthLifter:
    """Train the lifter on crowd depth pairs; see the module docstring for the loss."""

    def __init__(self, *, hidden: int = 1024, n_blocks: int = 1, dropout: float = 0.25, epochs: int = 30,
                 batch_size: int = 64, lr: float = 1e-3, alpha: float = 1.0, beta: float = 0.1, gamma: float = 1.0,
                 rank_lambda: float = 2.5, scale_max: float = 2.0, tie_margin: float = 0.0, seed: int = 0,
                 show_progress: bool = False):
        self.hidden, self.n_blocks, self.dropout = hidden, n_blocks, dropout
        self.epochs, self.batch_size, self.lr = epochs, batch_size, lr
        self.alpha, self.beta, self.gamma = alpha, beta, gamma
        self.rank_lambda, self.scale_max, self.tie_margin = rank_lambda, scale_max, tie_margin
        self.seed, self.show_progress = seed, show_progress

    def fit(self, x2d: np.ndarray, visible: np.ndarray, pairs: dict, root_w: np.ndarray, limbs: np.ndarray,
            limb_lengths: np.ndarray) -> RelativeDepthLifter:
        """x2d: (N, J, 2) normalised; pairs: arrays image, kp0, kp1, r (+1, -1, 0) over the N poses."""
        import torch

        torch.manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        n, n_joints, _ = x2d.shape
        self.network_ = build_network(n_joints, self.hidden, self.n_blocks, self.dropout, self.scale_max)
        opt = torch.optim.Adam(self.network_.parameters(), lr=self.lr)
        X = torch.as_tensor(x2d, dtype=torch.float32)
        vis = torch.as_tensor(visible, dtype=torch.float32)
        rw = torch.as_tensor(root_w, dtype=torch.float32)
        limbs_t = torch.as_tensor(limbs)
        ref = torch.as_tensor(limb_lengths / limb_lengths.mean(), dtype=torch.float32)
        p_img, p0, p1 = (np.asarray(pairs[k]) for k in ("image", "kp0", "kp1"))
        p_r = torch.as_tensor(np.asarray(pairs["r"]), dtype=torch.float32)
        by_image = [np.flatnonzero(p_img == i) for i in range(n)]
        self.loss_history_ = []
        for _ in progress(range(self.epochs), enabled=self.show_progress, desc="epochs"):
            self.network_.train()
            order = rng.permutation(n)
            sums = np.zeros(5)
            batches = 0
            for start in range(0, n, self.batch_size):
                batch = order[start:start + self.batch_size]
                if len(batch) < 2:  # batch norm needs two samples
                    continue
                local = np.full(n, -1)
                local[batch] = np.arange(len(batch))
                pidx = np.concatenate([by_image[i] for i in batch])
                pose, scale = self.network_(X[batch].reshape(len(batch), -1))
                loss_root = (torch.einsum("j,bjd->bd", rw, pose) ** 2).sum(-1).mean()
                if len(pidx):
                    z = pose[..., 2]
                    li = torch.as_tensor(local[p_img[pidx]])
                    diff = z[li, torch.as_tensor(p0[pidx])] - z[li, torch.as_tensor(p1[pidx])]
                    m = diff.abs().mean() + 1e-6
                    r = p_r[pidx]
                    rank = torch.nn.functional.softplus(-r * self.rank_lambda * diff / m)
                    loss_rel = torch.where(r == 0, (diff / m) ** 2, rank).mean()
                else:
                    loss_rel = pose.new_zeros(())
                v = vis[batch]
                reproj = ((scale[:, None, None] * pose[..., :2] - X[batch]) ** 2).sum(-1)
                loss_proj = (reproj * v).sum() / v.sum().clamp(min=1)
                bones = (pose[:, limbs_t[:, 0]] - pose[:, limbs_t[:, 1]]).norm(dim=-1)
                bones = bones / (bones.mean(dim=1, keepdim=True) + 1e-6)
                loss_skel = ((bones - ref) ** 2).mean()
                loss = loss_root + self.alpha * loss_rel + self.beta * loss_proj + self.gamma * loss_skel
                opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.network_.parameters(), 1.0)
                opt.step()
                sums += [loss.item(), loss_root.item(), loss_rel.item(), loss_proj.item(), loss_skel.item()]
                batches += 1
            self.loss_history_.append(dict(zip(("total", "root", "rel", "proj", "skel"), sums / max(batches, 1))))
        return self

    def predict(self, x2d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import torch

        self.network_.eval()
        with torch.no_grad():
            pose, scale = self.network_(torch.as_tensor(x2d, dtype=torch.float32).reshape(len(x2d), -1))
        return pose.numpy().astype(float), scale.numpy().astype(float)


# ------------------------------------------------------------------------------- the BMVC recipe

# matteorr/rel_3d_pose, src/data_formats/misc.py (lsp_14k): the root joint, the limbs of the proportion
# loss with the average person's lengths (Human3.6M, mm), the limb of unit length, and the limbs the
# loss ignores.
BMVC_ROOT = "neck"
BMVC_LIMB_LENGTHS: dict[tuple[str, str], float] = {
    ("right_knee", "right_hip"): 449.20465088, ("right_ankle", "right_knee"): 445.5809021,
    ("left_hip", "left_knee"): 449.20339966, ("left_knee", "left_ankle"): 445.5802002,
    ("right_hip", "left_hip"): 268.09924316, ("left_shoulder", "left_elbow"): 279.75796509,
    ("left_elbow", "left_wrist"): 249.522995, ("right_elbow", "right_shoulder"): 279.76083374,
    ("right_wrist", "right_elbow"): 249.52223206, ("left_shoulder", "neck"): 148.83453369,
    ("right_shoulder", "neck"): 148.83372498, ("left_hip", "left_shoulder"): 438.89956665,
    ("right_hip", "right_shoulder"): 423.5843811, ("neck", "head"): 174.09963989,
}
BMVC_UNIT_LIMB = ("right_ankle", "right_knee")
BMVC_IGNORED_LIMBS = {("left_hip", "left_shoulder"), ("right_hip", "right_shoulder")}  # the trunk


def bmvc_relative_loss(z0, z1, r, distance_multiplier: float = 2.5):
    """The BMVC code's ranking loss on a batch of pairs (`rel_losses.relative_loss`): d = (z0 - z1) /
    mean|z0 - z1| over the batch; log(1 + exp(min(85, -r * lambda * d))) for r = +-1, d^2 for r = 0;
    the mean over the batch. r = +1 asks z0 > z1 (kp1 closer)."""
    import torch

    d = (z0 - z1) / (z0 - z1).abs().mean()
    rank = torch.log1p(torch.exp(torch.clamp(-r * d * distance_multiplier, max=85.0)))
    mask = r.abs()
    return (mask * rank + (1 - mask) * d * d).mean()


def bmvc_reprojection_loss(pose, target, scale):
    """Scaled orthographic reprojection: the mean over joints of the distance (not squared) between
    scale * (x, y) and the root-centred input pixels, then over the batch."""
    import torch

    sq = ((scale[:, None, None] * pose[..., :2] - target) ** 2).sum(-1)
    return torch.sqrt(sq + 1e-8).mean(dim=1).mean()


def bmvc_root_loss(pose, root: int):
    import torch

    return torch.sqrt((pose[:, root] ** 2).sum(-1) + 1e-8).mean()


def bmvc_proportion_loss(pose, limbs, ref_lengths, unit: int, valid):
    """Limb lengths divided by the unit limb's, against the reference's divided the same; the mean absolute
    difference over the valid limbs, then over the batch."""
    import torch

    length = torch.sqrt(((pose[:, limbs[:, 0]] - pose[:, limbs[:, 1]]) ** 2).sum(-1) + 1e-8)
    ratio = length / length[:, unit:unit + 1]
    ref = ref_lengths / ref_lengths[unit]
    return torch.sqrt((ratio[:, valid] - ref[valid]) ** 2 + 1e-8).mean(1).mean()


def bmvc_skeleton(joint_names: list[str]) -> tuple[int, np.ndarray, np.ndarray, int, np.ndarray]:
    """(root index, limbs (B, 2), reference lengths (B,), unit limb index, valid mask) by joint name."""
    index = {n.lower(): i for i, n in enumerate(joint_names)}
    missing = sorted({j for limb in BMVC_LIMB_LENGTHS for j in limb} - set(index))
    if missing:
        raise ExportFormatError(f"the BMVC recipe needs the 14 LSP joints; missing {', '.join(missing)} "
                                "(use --recipe normalised for other skeletons)")
    limbs = np.array([(index[a], index[b]) for a, b in BMVC_LIMB_LENGTHS])
    lengths = np.array(list(BMVC_LIMB_LENGTHS.values()))
    unit = list(BMVC_LIMB_LENGTHS).index(BMVC_UNIT_LIMB)
    valid = np.array([limb not in BMVC_IGNORED_LIMBS for limb in BMVC_LIMB_LENGTHS])
    return index[BMVC_ROOT], limbs, lengths, unit, valid


class BMVCLifter:
    """The BMVC'18 code's LSP recipe (`main_lsp.py`, `opts/default_lsp.py`, `src/lsp/train_lsp.py`,
    `src/model.py`), re-implemented: one sample is one crowd pair; inputs are the 2D keypoints in pixels
    minus the neck, standardised per coordinate with the training images' mean and std; Martinez's
    network (1024 wide, one residual stage, dropout 0.5, Kaiming-normal weights) whose 3D output is
    multiplied by a learnt per-coordinate factor (starting at 100) and whose scale is sigmoid(.) * 1;
    loss = relative + 0.1 reprojection + root + proportion (each as in the code, see the bmvc_* losses);
    Adam at 1e-3, learning rate 1e-3 * 0.96^(step / 100000) set at step 1 and every 100000 steps,
    gradients clipped to norm 1, 100 epochs of batches of 64 pairs."""

    recipe = "bmvc"

    def __init__(self, *, hidden: int = 1024, n_blocks: int = 1, dropout: float = 0.5, epochs: int = 100,
                 batch_size: int = 64, lr: float = 1e-3, lr_decay_steps: int = 100000, lr_gamma: float = 0.96,
                 w_relative: float = 1.0, w_reproj: float = 0.1, w_root: float = 1.0, w_proportion: float = 1.0,
                 distance_multiplier: float = 2.5, output_multiplier: float = 100.0, scale_range: float = 1.0,
                 tie_margin: float = 0.0, seed: int = 0, show_progress: bool = False):
        self.hidden, self.n_blocks, self.dropout = hidden, n_blocks, dropout
        self.epochs, self.batch_size, self.lr = epochs, batch_size, lr
        self.lr_decay_steps, self.lr_gamma = lr_decay_steps, lr_gamma
        self.w_relative, self.w_reproj, self.w_root, self.w_proportion = w_relative, w_reproj, w_root, w_proportion
        self.distance_multiplier, self.output_multiplier, self.scale_range = (distance_multiplier,
                                                                               output_multiplier, scale_range)
        self.tie_margin, self.seed, self.show_progress = tie_margin, seed, show_progress

    def params(self) -> dict:
        return {k: getattr(self, k) for k in (
            "recipe", "hidden", "n_blocks", "dropout", "epochs", "batch_size", "lr", "lr_decay_steps", "lr_gamma",
            "w_relative", "w_reproj", "w_root", "w_proportion", "distance_multiplier", "output_multiplier",
            "scale_range")}

    def _inputs(self, centred_px: np.ndarray) -> np.ndarray:
        flat = centred_px.reshape(len(centred_px), -1)
        with np.errstate(invalid="ignore", divide="ignore"):
            z = (flat - self.input_mean_) / self.input_std_
        z[~np.isfinite(z)] = 0  # the root's coordinates are 0 with std 0, as the code sets them
        return z

    def fit(self, centred_px: np.ndarray, pairs: dict, skeleton) -> BMVCLifter:
        """centred_px: (N, J, 2) pixels minus the root; pairs: arrays image, kp0, kp1, r (+1, -1, 0)."""
        import torch
        from torch import nn

        torch.manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        n, n_joints, _ = centred_px.shape
        root, limbs, lengths, unit, valid = skeleton
        flat = centred_px.reshape(n, -1)
        self.input_mean_, self.input_std_ = flat.mean(0), flat.std(0)
        self.network_ = build_network(n_joints, self.hidden, self.n_blocks, self.dropout, self.scale_range,
                                      output_multiplier=self.output_multiplier)
        for m in self.network_.modules():
            if isinstance(m, nn.Linear):
                nn.init.kaiming_normal_(m.weight)
        opt = torch.optim.Adam(self.network_.parameters(), lr=self.lr)
        X = torch.as_tensor(self._inputs(centred_px), dtype=torch.float32)
        T = torch.as_tensor(centred_px, dtype=torch.float32)
        p_img, p0, p1 = (torch.as_tensor(np.asarray(pairs[k])) for k in ("image", "kp0", "kp1"))
        p_r = torch.as_tensor(np.asarray(pairs["r"]), dtype=torch.float32)
        limbs_t, ref, valid_t = torch.as_tensor(limbs), torch.as_tensor(lengths, dtype=torch.float32), \
            torch.as_tensor(valid)
        n_pairs = len(p_r)
        if n_pairs < 2:
            raise ExportFormatError("the BMVC recipe trains on pairs: need at least two training pairs")
        self.loss_history_, step, lr_now = [], 0, self.lr
        for _ in progress(range(self.epochs), enabled=self.show_progress, desc="epochs"):
            self.network_.train()
            order = torch.as_tensor(rng.permutation(n_pairs))
            sums, batches = np.zeros(5), 0
            for start in range(0, n_pairs, self.batch_size):
                b = order[start:start + self.batch_size]
                if len(b) < 2:  # batch norm needs two samples
                    continue
                step += 1
                if step == 1 or step % self.lr_decay_steps == 0:
                    lr_now = self.lr * self.lr_gamma ** (step / self.lr_decay_steps)
                    for group in opt.param_groups:
                        group["lr"] = lr_now
                img = p_img[b]
                pose, scale = self.network_(X[img])
                loss_rel = bmvc_relative_loss(pose[torch.arange(len(b)), p0[b], 2],
                                              pose[torch.arange(len(b)), p1[b], 2], p_r[b], self.distance_multiplier)
                loss_rep = bmvc_reprojection_loss(pose, T[img], scale)
                loss_root = bmvc_root_loss(pose, root)
                loss_prop = bmvc_proportion_loss(pose, limbs_t, ref, unit, valid_t)
                loss = (self.w_relative * loss_rel + self.w_reproj * loss_rep + self.w_root * loss_root
                        + self.w_proportion * loss_prop)
                opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.network_.parameters(), 1.0)
                opt.step()
                sums += [loss.item(), loss_root.item(), loss_rel.item(), loss_rep.item(), loss_prop.item()]
                batches += 1
            self.loss_history_.append(dict(zip(("total", "root", "rel", "proj", "skel"), sums / max(batches, 1))))
        self.final_lr_ = lr_now
        return self

    def predict(self, centred_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import torch

        self.network_.eval()
        with torch.no_grad():
            pose, scale = self.network_(torch.as_tensor(self._inputs(centred_px), dtype=torch.float32))
        return pose.numpy().astype(float), scale.numpy().astype(float)


def bmvc_pair_error(depth: np.ndarray, image: np.ndarray, kp0: np.ndarray, kp1: np.ndarray, label: np.ndarray,
                    batch_size: int = 64) -> float:
    """The BMVC test's figure: a pair is predicted +1 unless z_kp0 < z_kp1, compared with 2 * label - 1;
    the share wrong in each batch of `batch_size` pairs (file order), averaged over the batches."""
    if len(label) == 0:
        return float("nan")
    predicted = np.where(depth[image, kp0] < depth[image, kp1], -1, 1)
    wrong = predicted != 2 * np.asarray(label) - 1
    return float(np.mean([wrong[i:i + batch_size].mean() for i in range(0, len(wrong), batch_size)]))


# ------------------------------------------------------------------------------------ experiment

def collect_pairs(data: RelativeDepthDataset, indices: np.ndarray, tie_margin: float) -> dict:
    image, kp0, kp1, r, label = [], [], [], [], []
    for local, i in enumerate(indices):
        im = data.images[i]
        image.append(np.full(len(im.labels), local))
        kp0.append(im.pairs[:, 0])
        kp1.append(im.pairs[:, 1])
        tie = np.abs(im.probs - 0.5) < tie_margin
        r.append(np.where(tie, 0.0, np.where(im.labels == 1, 1.0, -1.0)))
        label.append(im.labels)

    def cat(xs, dt):
        return np.concatenate(xs).astype(dt) if xs else np.zeros(0, dt)

    return {"image": cat(image, int), "kp0": cat(kp0, int), "kp1": cat(kp1, int), "r": cat(r, float),
            "label": cat(label, int)}


def _match_truth(truth: dict[str, np.ndarray], im_file: str) -> np.ndarray | None:
    if im_file in truth:
        return truth[im_file]
    base = Path(im_file).name
    for key, value in truth.items():
        if Path(key).name == base:
            return value
    return None


def run_experiment(data: RelativeDepthDataset, model: RelativeDepthLifter | BMVCLifter, *, truth: dict | None = None,
                   test_fraction: float = 0.2, seed: int = 0) -> dict:
    if not data.images:
        raise ExportFormatError("the export has no images")
    n_joints = len(data.joint_names)
    kps = np.stack([im.keypoints for im in data.images])
    visible = np.stack([~im.occluded for im in data.images]).astype(float)
    root_w = root_weights(data.joint_names)
    x2d, _, _ = normalise_2d(kps, root_w)
    is_train = np.array([im.is_train for im in data.images])
    split = "export"
    if is_train.all() or not is_train.any():  # no usable split in the export: hold out a random share
        split = "random"
        rng = np.random.default_rng(seed)
        is_train = np.ones(len(data.images), bool)
        is_train[rng.permutation(len(data.images))[:max(1, int(round(test_fraction * len(data.images))))]] = False
    train_idx, test_idx = np.flatnonzero(is_train), np.flatnonzero(~is_train)
    if len(train_idx) < 2:
        raise ExportFormatError("need at least two training images")
    train_pairs = collect_pairs(data, train_idx, model.tie_margin)
    test_pairs = collect_pairs(data, test_idx, model.tie_margin)
    if isinstance(model, BMVCLifter):
        skeleton = bmvc_skeleton(data.joint_names)
        inputs = kps - kps[:, skeleton[0]][:, None]  # pixels minus the neck
        model.fit(inputs[train_idx], train_pairs, skeleton)
        limbs = skeleton[1]
        params = model.params()
    else:
        limbs, lengths = skeleton_reference(data.joint_names, x2d[train_idx])
        inputs = x2d
        model.fit(x2d[train_idx], visible[train_idx], train_pairs, root_w, limbs, lengths)
        params = {k: getattr(model, k) for k in ("hidden", "n_blocks", "dropout", "epochs", "batch_size", "lr",
                                                 "alpha", "beta", "gamma", "rank_lambda", "scale_max")}
        params["recipe"] = "normalised"
    pose_train, _ = model.predict(inputs[train_idx])
    pose_test, scale_test = model.predict(inputs[test_idx])
    majority = float(np.mean(test_pairs["label"] == 1)) if len(test_pairs["label"]) else float("nan")
    tp = test_pairs
    metrics: dict = {
        "n_images": len(data.images), "n_train_images": len(train_idx), "n_test_images": len(test_idx),
        "n_train_pairs": len(train_pairs["label"]), "n_test_pairs": len(test_pairs["label"]),
        "n_joints": n_joints, "split": split,
        "test_pair_error": pair_order_error(pose_test[..., 2], tp["image"], tp["kp0"], tp["kp1"], tp["label"]),
        "test_pair_error_bmvc": bmvc_pair_error(pose_test[..., 2], tp["image"], tp["kp0"], tp["kp1"], tp["label"]),
        "train_pair_error": pair_order_error(pose_train[..., 2], train_pairs["image"], train_pairs["kp0"],
                                             train_pairs["kp1"], train_pairs["label"]),
        "majority_label_error": min(majority, 1 - majority) if np.isfinite(majority) else majority,
        "final_loss": model.loss_history_[-1] if model.loss_history_ else {},
        "params": params,
    }
    details = {"pose_test": pose_test, "test_idx": test_idx, "x2d": x2d, "limbs": limbs,
               "loss_history": model.loss_history_}
    if truth is not None:
        rows = [(k, i, _match_truth(truth, data.images[i].im_file)) for k, i in enumerate(test_idx)]
        rows = [(k, i, t) for k, i, t in rows if t is not None and t.shape == (n_joints, 3)]
        if rows:
            k_idx = np.array([k for k, _, _ in rows])
            t = np.stack([t for _, _, t in rows])
            # the similarity Procrustes alignment removes the units of the prediction
            pred = pose_test[k_idx]
            flat = np.concatenate([x2d[test_idx[k_idx]], np.zeros((len(rows), n_joints, 1))], axis=-1)
            metrics["mpjpe_procrustes"] = float(procrustes_mpjpe(pred, t).mean())
            # the input's own x, y (at the predicted scale) with the predicted depth: what the crowd pairs teach
            model_inputs = kps - kps[:, bmvc_skeleton(data.joint_names)[0]][:, None] \
                if isinstance(model, BMVCLifter) else x2d
            xy = model_inputs[test_idx[k_idx]] / scale_test[k_idx, None, None]
            hybrid = np.concatenate([xy, pose_test[k_idx][..., 2:]], axis=-1)
            metrics["mpjpe_procrustes_input_xy"] = float(procrustes_mpjpe(hybrid, t).mean())
            metrics["mpjpe_procrustes_flat_baseline"] = float(procrustes_mpjpe(flat, t).mean())
            metrics["n_truth_images"] = len(rows)
        else:
            metrics["n_truth_images"] = 0
    metrics["_details"] = details
    return metrics


def make_plots(data: RelativeDepthDataset, metrics: dict, out: Path) -> list[str]:
    d = metrics["_details"]
    plots = []
    hist = d["loss_history"]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for key in ("total", "root", "rel", "proj", "skel"):
        ax.plot([h[key] for h in hist], label=key)
    ax.set(xlabel="epoch", ylabel="mean batch loss", yscale="log", title="training loss")
    ax.legend(fontsize=7)
    plots.append(save_figure(fig, out, "loss.png"))
    n_show = min(4, len(d["test_idx"]))
    if n_show:
        fig, axes = plt.subplots(2, n_show, figsize=(2.6 * n_show, 5), squeeze=False)
        for c in range(n_show):
            pose = d["pose_test"][c]
            for r, (a, b, label) in enumerate(((0, 1, "front (x, y)"), (2, 1, "side (z, y)"))):
                ax = axes[r, c]
                for j0, j1 in d["limbs"]:
                    ax.plot(pose[[j0, j1], a], pose[[j0, j1], b], "-o", ms=2)
                ax.invert_yaxis()
                ax.set_aspect("equal")
                ax.set_title(f"{Path(data.images[d['test_idx'][c]].im_file).name}\n{label}", fontsize=7)
                ax.tick_params(labelsize=6)
        plots.append(save_figure(fig, out, "poses_3d.png"))
    return plots


# recipe -> defaults of the options left unset (the BMVC ones are opts/default_lsp.py's)
RECIPE_DEFAULTS = {
    "bmvc": {"epochs": 100, "dropout": 0.5, "scale_max": 1.0},
    "normalised": {"epochs": 30, "dropout": 0.25, "scale_max": 2.0},
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--recipe", choices=sorted(RECIPE_DEFAULTS), default="bmvc",
                        help="bmvc: the BMVC'18 code's inputs, losses and schedule (pair errors comparable with "
                             "the paper's); normalised: RMS-normalised inputs, squared losses, batches of images")
    parser.add_argument("--epochs", type=int, default=None, help="default: 100 (bmvc), 30 (normalised)")
    parser.add_argument("--batch-size", type=int, default=64, help="pairs (bmvc) or images (normalised) per batch")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--hidden", type=int, default=1024, help="width of the residual network")
    parser.add_argument("--blocks", type=int, default=1, help="residual blocks (Martinez's stage)")
    parser.add_argument("--dropout", type=float, default=None, help="default: 0.5 (bmvc), 0.25 (normalised)")
    parser.add_argument("--alpha", type=float, default=1.0, help="weight of the relative-depth loss")
    parser.add_argument("--beta", type=float, default=0.1, help="weight of the reprojection loss")
    parser.add_argument("--gamma", type=float, default=1.0, help="weight of the limb-length (proportion) loss")
    parser.add_argument("--rank-lambda", type=float, default=2.5, help="lambda of the ranking loss")
    parser.add_argument("--scale-max", type=float, default=None,
                        help="r: the scale output is sigmoid * r; default 1 (bmvc), 2 (normalised)")
    parser.add_argument("--tie-margin", type=float, default=0.0,
                        help="pairs with |prob - 0.5| below this count as equal depth (r = 0)")
    parser.add_argument("--test-fraction", type=float, default=0.2,
                        help="share of images held out when the export marks none (is_train)")
    parser.add_argument("--truth-3d", default=None,
                        help="3D truth: JSON {im_file: [[x, y, z], ...]} or .npz (im_file, joints_3d)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")


def make_model(args: argparse.Namespace) -> RelativeDepthLifter | BMVCLifter:
    given = {k: getattr(args, k) for k in ("epochs", "dropout", "scale_max")}
    opt = {k: (v if v is not None else RECIPE_DEFAULTS[args.recipe][k]) for k, v in given.items()}
    common = dict(hidden=args.hidden, n_blocks=args.blocks, dropout=opt["dropout"], epochs=opt["epochs"],
                  batch_size=args.batch_size, lr=args.lr, tie_margin=args.tie_margin, seed=args.seed,
                  show_progress=not args.quiet)
    if args.recipe == "bmvc":
        return BMVCLifter(w_relative=args.alpha, w_reproj=args.beta, w_proportion=args.gamma,
                          distance_multiplier=args.rank_lambda, scale_range=opt["scale_max"], **common)
    return RelativeDepthLifter(alpha=args.alpha, beta=args.beta, gamma=args.gamma, rank_lambda=args.rank_lambda,
                               scale_max=opt["scale_max"], **common)


def run(args: argparse.Namespace) -> dict:
    import torch

    torch.set_num_threads(args.threads)
    data = load_lsp_relative(args.export)
    truth = load_truth_3d(args.truth_3d) if args.truth_3d else None
    model = make_model(args)
    warnings = []
    if isinstance(model, BMVCLifter):
        try:
            bmvc_skeleton(data.joint_names)
        except ExportFormatError as exc:  # not LSP's 14 joints: the BMVC recipe cannot apply
            warnings.append(f"{exc}; ran --recipe normalised instead")
            print(f"crowdset train {NAME}: warning: {warnings[-1]}", file=sys.stderr)
            args.recipe = "normalised"
            model = make_model(args)
    metrics = run_experiment(data, model, truth=truth, test_fraction=args.test_fraction, seed=args.seed)
    metrics["warnings"] = warnings
    out = Path(args.out)
    metrics["plots"] = make_plots(data, metrics, out)
    metrics.pop("_details")
    metrics["hook"] = NAME
    metrics["seed"] = args.seed
    metrics["summary"] = {k: metrics[k] for k in ("test_pair_error", "test_pair_error_bmvc", "train_pair_error",
                                                  "majority_label_error",
                                                  "mpjpe_procrustes", "mpjpe_procrustes_input_xy",
                                                  "mpjpe_procrustes_flat_baseline")
                          if k in metrics}
    write_metrics(out, metrics)
    return metrics
