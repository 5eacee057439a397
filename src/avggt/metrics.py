"""Pose and point-map metrics of the pi3 / VGGT evaluation protocol, in torch (any device).

Conventions: ``w2c`` are world-to-camera and ``c2w`` camera-to-world matrices, ``[N, 4, 4]``
(``[N, 3, 4]`` is accepted); angles are in degrees.

- Relative errors follow VGGT's evaluation (``evaluation/test_co3d.py`` of
  facebookresearch/vggt, ``se3_to_relative_pose_error``, which the pi3 and AVGGT papers
  use): over all frame pairs ``i < j`` of world-to-camera extrinsics ``E``, the relative
  pose ``E_i E_j^-1``; rotation error is the angle of ``R_rel_pred^T R_rel_gt``, translation
  error the angle between the relative translations folded as ``min(e, 180 - e)`` (a zero
  translation has no direction and scores 90 degrees). Both are invariant to the global
  frame and scale. ``pose_auc`` is that file's ``calculate_auc_np``. Rotation angles use
  ``atan2``, so identical rotations give 0 where VGGT's quaternion formula floors at ~4e-6.
- ``ate`` follows evo's APE (translation part) after a Sim(3) Umeyama alignment of the
  predicted camera positions to the ground truth (``evo_ape --align --correct_scale``).
- ``rpe`` follows evo's RPE with ``delta = 1`` frame after the same alignment.
- Point maps are compared after a Sim(3) Umeyama alignment of the predicted points to the
  ground-truth points at the same pixels, optionally refined by rigid point-to-point ICP
  (:func:`icp`), as pi3's multi-view reconstruction evaluation does.
- Nearest neighbours come from a KD-tree (``scipy.spatial.cKDTree``, the ``metrics``
  extra); ``backend="brute"`` is the exact quadratic reference.
"""

from __future__ import annotations

import numpy as np
import torch

_EPS = 1e-12
NEIGHBOUR_BACKENDS = ("auto", "kdtree", "brute")


def _as_4x4(pose: torch.Tensor) -> torch.Tensor:
    pose = torch.as_tensor(pose, dtype=torch.float64)
    if pose.shape[-2:] == (4, 4):
        return pose
    if pose.shape[-2:] != (3, 4):
        raise ValueError(f"poses must be [N, 4, 4] or [N, 3, 4]; got {tuple(pose.shape)}")
    bottom = torch.tensor([0, 0, 0, 1], dtype=pose.dtype).expand(*pose.shape[:-2], 1, 4)
    return torch.cat([pose, bottom], dim=-2)


def rotation_angle(rotation: torch.Tensor) -> torch.Tensor:
    """Angle in degrees of rotation matrices ``[..., 3, 3]``, as ``atan2(sin, cos)`` so that
    small angles stay accurate (an arccos of the trace alone loses them near 0)."""
    cos = (rotation.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    skew = rotation - rotation.transpose(-1, -2)
    sin = skew.flatten(-2).norm(dim=-1) / (2 * 2**0.5)
    return torch.rad2deg(torch.atan2(sin, cos))


def _rigid_inverse(pose: torch.Tensor) -> torch.Tensor:
    """``[R | t]^-1 = [R^T | -R^T t]`` in closed form, exact where a general inverse is not."""
    out = pose.clone()
    out[..., :3, :3] = pose[..., :3, :3].transpose(-1, -2)
    out[..., :3, 3:] = -out[..., :3, :3] @ pose[..., :3, 3:]
    return out


def _direction_angle(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    cos = (a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1)).clamp_min(_EPS)
    return torch.rad2deg(torch.arccos(cos.clamp(-1, 1)))


def relative_pose_errors(pred_w2c: torch.Tensor, gt_w2c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotation and translation-direction errors (degrees) of every frame pair ``i < j``
    (in the order ``(0, 1), (0, 2), ..., (1, 2), ...``), from the relative poses
    ``E_i E_j^-1`` of world-to-camera extrinsics, as VGGT's ``se3_to_relative_pose_error``."""
    pred, gt = _as_4x4(pred_w2c), _as_4x4(gt_w2c)
    if pred.shape != gt.shape or pred.shape[0] < 2:
        raise ValueError(f"need two pose sets of one shape [N>=2, 4, 4]; got {tuple(pred.shape)} and {tuple(gt.shape)}")
    i, j = torch.triu_indices(len(pred), len(pred), offset=1)
    rel_pred = pred[i] @ _rigid_inverse(pred[j])
    rel_gt = gt[i] @ _rigid_inverse(gt[j])
    rot_err = rotation_angle(rel_pred[:, :3, :3].transpose(-1, -2) @ rel_gt[:, :3, :3])
    trans_err = _direction_angle(rel_pred[:, :3, 3], rel_gt[:, :3, 3])
    return rot_err, torch.minimum(trans_err, 180 - trans_err)


def rra(rot_err: torch.Tensor, threshold: float) -> float:
    """Relative rotation accuracy: percent of pairs with rotation error below ``threshold``."""
    return 100.0 * (torch.as_tensor(rot_err) < threshold).double().mean().item()


def rta(trans_err: torch.Tensor, threshold: float) -> float:
    """Relative translation accuracy: percent of pairs with direction error below ``threshold``."""
    return 100.0 * (torch.as_tensor(trans_err) < threshold).double().mean().item()


def pose_auc(rot_err: torch.Tensor, trans_err: torch.Tensor, max_threshold: int) -> float:
    """Percent: the area under the accuracy curve of ``max(rot, trans)`` as VGGT computes it,
    a histogram with bins ``[0, 1), [1, 2), ..., [max - 1, max]`` (the last one closed),
    cumulated and averaged over the ``max_threshold`` bins; every pair counts in the
    denominator, so a pair above the threshold counts as a miss."""
    worst = torch.maximum(torch.as_tensor(rot_err), torch.as_tensor(trans_err)).double().reshape(-1)
    edges = torch.arange(1, int(max_threshold) + 1, dtype=torch.float64)
    under = worst[None, :] < edges[:, None]
    under[-1] |= worst == edges[-1]
    return 100.0 * under.double().mean().item()


def umeyama(source: torch.Tensor, target: torch.Tensor, with_scale: bool = True) -> tuple[float, torch.Tensor, torch.Tensor]:
    """``s, R, t`` minimising ``sum ||target - (s R source + t)||^2`` for points ``[N, 3]`` (Umeyama 1991)."""
    source, target = torch.as_tensor(source, dtype=torch.float64), torch.as_tensor(target, dtype=torch.float64)
    mu_s, mu_t = source.mean(0), target.mean(0)
    xs, xt = source - mu_s, target - mu_t
    cov = xt.T @ xs / len(source)
    U, S, Vh = torch.linalg.svd(cov)
    sign = torch.ones(3, dtype=torch.float64)
    if torch.linalg.det(U) * torch.linalg.det(Vh) < 0:
        sign[-1] = -1
    rotation = U @ torch.diag(sign) @ Vh
    variance = xs.pow(2).sum() / len(source)
    scale = float((S * sign).sum() / variance) if with_scale else 1.0
    return scale, rotation, mu_t - scale * rotation @ mu_s


def align_trajectory(pred_c2w: torch.Tensor, gt_c2w: torch.Tensor, with_scale: bool = True) -> torch.Tensor:
    """``pred_c2w`` moved by the Sim(3) that best maps its camera positions onto ``gt_c2w``'s."""
    pred, gt = _as_4x4(pred_c2w), _as_4x4(gt_c2w)
    s, R, t = umeyama(pred[:, :3, 3], gt[:, :3, 3], with_scale)
    aligned = pred.clone()
    aligned[:, :3, :3] = R @ pred[:, :3, :3]
    aligned[:, :3, 3] = s * pred[:, :3, 3] @ R.T + t
    return aligned


def ate(pred_c2w: torch.Tensor, gt_c2w: torch.Tensor) -> float:
    """Absolute trajectory error: RMSE of camera positions after Sim(3) alignment."""
    aligned, gt = align_trajectory(pred_c2w, gt_c2w), _as_4x4(gt_c2w)
    return (aligned[:, :3, 3] - gt[:, :3, 3]).pow(2).sum(-1).mean().sqrt().item()


def rpe(pred_c2w: torch.Tensor, gt_c2w: torch.Tensor) -> tuple[float, float]:
    """Relative pose error between consecutive frames after Sim(3) alignment:
    (translation RMSE, rotation RMSE in degrees)."""
    pred, gt = align_trajectory(pred_c2w, gt_c2w), _as_4x4(gt_c2w)
    rel_pred = torch.linalg.inv(pred[:-1]) @ pred[1:]
    rel_gt = torch.linalg.inv(gt[:-1]) @ gt[1:]
    error = torch.linalg.inv(rel_gt) @ rel_pred
    trans = error[:, :3, 3].norm(dim=-1)
    rot = rotation_angle(error[:, :3, :3])
    return trans.pow(2).mean().sqrt().item(), rot.pow(2).mean().sqrt().item()


def normals_from_point_map(points: torch.Tensor) -> torch.Tensor:
    """Unit normals ``[..., H, W, 3]`` of a point map from the cross product of its central
    differences along the image axes (one-sided at the borders)."""
    points = torch.as_tensor(points)
    du = torch.gradient(points, dim=-2)[0]
    dv = torch.gradient(points, dim=-3)[0]
    return torch.nn.functional.normalize(torch.cross(du, dv, dim=-1), dim=-1)


def _cloud(points: torch.Tensor, name: str) -> torch.Tensor:
    points = torch.as_tensor(points, dtype=torch.float64).reshape(-1, 3)
    if len(points) == 0:
        raise ValueError(f"{name} is an empty point cloud")
    if not torch.isfinite(points).all():
        bad = int((~torch.isfinite(points)).any(-1).sum())
        raise ValueError(f"{name} has {bad} points with non-finite coordinates; drop them first")
    return points


def _cKDTree():
    try:
        from scipy.spatial import cKDTree
    except ImportError:
        raise ImportError(
            "nearest neighbours use scipy's KD-tree: pip install 'avggt[metrics]' "
            "(backend='brute' needs nothing but is quadratic: minutes at 100k points a side)"
        ) from None
    return cKDTree


class NeighbourIndex:
    """Nearest-neighbour search in a fixed cloud ``points [M, 3]``: built once, queried
    many times (ICP queries the same target every round).

    ``backend``: ``"kdtree"`` (``scipy.spatial.cKDTree`` on the CPU, all cores),
    ``"brute"`` (every distance, in chunks on the tensors' device: the exact reference,
    quadratic) or ``"auto"`` (the KD-tree; no GPU timing has shown brute force faster).
    """

    def __init__(self, points: torch.Tensor, backend: str = "auto"):
        if backend not in NEIGHBOUR_BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(NEIGHBOUR_BACKENDS)}; got {backend!r}")
        self.backend = "kdtree" if backend == "auto" else backend
        self.points = _cloud(points, "points")
        if self.backend == "kdtree":
            self._tree = _cKDTree()(self.points.cpu().numpy())

    def query(self, query: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Distance to, and index of, the nearest indexed point for each of ``query [N, 3]``
        (float64 and int64, on the query's device)."""
        device = torch.as_tensor(query).device
        query = _cloud(query, "query")
        if self.backend == "kdtree":
            dist, index = self._tree.query(query.cpu().numpy(), workers=-1)
            return torch.from_numpy(dist).to(device), torch.from_numpy(index.astype(np.int64)).to(device)
        points = self.points.to(query.device)
        rows = max(1, 2**22 // len(points))  # bounds the [rows, M] block of squared distances
        dists, index = [], []
        for start in range(0, len(query), rows):
            q = query[start : start + rows]
            squared = (q[:, None, 0] - points[None, :, 0]).square_()
            squared += (q[:, None, 1] - points[None, :, 1]).square_()
            squared += (q[:, None, 2] - points[None, :, 2]).square_()
            d, i = squared.min(dim=1)
            dists.append(d.sqrt_())
            index.append(i)
        return torch.cat(dists).to(device), torch.cat(index).to(device)


def nearest_neighbours(query: torch.Tensor, points: torch.Tensor, backend: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
    """Distance to, and index of, the nearest of ``points [M, 3]`` for each of ``query [N, 3]``
    (see :class:`NeighbourIndex` for the backends)."""
    return NeighbourIndex(points, backend).query(query)


def point_cloud_metrics(
    pred_xyz: torch.Tensor,
    gt_xyz: torch.Tensor,
    pred_normals: torch.Tensor | None = None,
    gt_normals: torch.Tensor | None = None,
    backend: str = "auto",
) -> dict[str, float]:
    """Accuracy (pred -> gt nearest distance), completion (gt -> pred) and, given normals,
    normal consistency ``|n_pred . n_gt|`` of nearest pairs averaged over both directions;
    means and medians. Clouds are ``[N, 3]`` and ``[M, 3]`` (already aligned); nearest
    neighbours from ``backend`` (:class:`NeighbourIndex`)."""
    pred = _cloud(pred_xyz, "pred_xyz")
    gt = _cloud(gt_xyz, "gt_xyz").to(pred.device)
    acc, to_gt = nearest_neighbours(pred, gt, backend)
    comp, to_pred = nearest_neighbours(gt, pred, backend)
    out = {"acc_mean": acc.mean().item(), "acc_median": acc.median().item(),
           "comp_mean": comp.mean().item(), "comp_median": comp.median().item()}
    if pred_normals is not None and gt_normals is not None:
        n_pred = torch.as_tensor(pred_normals, dtype=torch.float64).reshape(-1, 3).to(pred.device)
        n_gt = torch.as_tensor(gt_normals, dtype=torch.float64).reshape(-1, 3).to(pred.device)
        nc_acc = (n_pred * n_gt[to_gt]).sum(-1).abs()
        nc_comp = (n_gt * n_pred[to_pred]).sum(-1).abs()
        out["nc_mean"] = ((nc_acc.mean() + nc_comp.mean()) / 2).item()
        out["nc_median"] = ((nc_acc.median() + nc_comp.median()) / 2).item()
    return out


def align_point_maps(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """``pred`` points moved by the Sim(3) that best maps them onto ``gt`` at the same pixels."""
    pred64, gt64 = torch.as_tensor(pred, dtype=torch.float64), torch.as_tensor(gt, dtype=torch.float64)
    mask = torch.ones(pred64.shape[:-1], dtype=torch.bool) if valid is None else torch.as_tensor(valid, dtype=torch.bool)
    s, R, t = umeyama(pred64[mask], gt64[mask])
    return s * pred64 @ R.T + t


class ICPNoPairs(ValueError):
    """ICP found no source point within ``max_distance`` of the target."""


def icp(
    source: torch.Tensor,
    target: torch.Tensor,
    max_distance: float,
    iterations: int = 30,
    tolerance: float = 1e-6,
    backend: str = "auto",
) -> tuple[torch.Tensor, dict[str, float]]:
    """Rigid point-to-point ICP (Besl & McKay 1992) from the identity: the ``[4, 4]``
    transform that moves ``source [N, 3]`` onto ``target [M, 3]``, and how well it fits.

    Each round pairs every moved source point with its nearest target point, keeps the
    pairs closer than ``max_distance`` (in the clouds' units: pi3 uses 0.1 m, 100 mm on
    DTU) and composes the rotation and translation that best map them (:func:`umeyama`
    without scale). It stops after ``iterations`` rounds, or when the inlier share
    (``fitness``) and the inlier RMSE both change by less than ``tolerance``: the criteria
    and defaults of Open3D's ``registration_icp``, which pi3's evaluation calls. Runs on the
    CPU in float64, like the KD-tree. Raises :class:`ICPNoPairs` when no pair is close enough.
    """
    if not max_distance > 0 or iterations < 1:
        raise ValueError(f"max_distance and iterations must be positive; got {max_distance}, {iterations}")
    source = _cloud(source, "source").cpu()
    index = NeighbourIndex(target, backend)
    target = index.points.cpu()
    transform, previous = torch.eye(4, dtype=torch.float64), None
    for round_ in range(iterations + 1):
        moved = source @ transform[:3, :3].T + transform[:3, 3]
        dist, nearest = index.query(moved)
        inlier = dist < max_distance
        if not inlier.any():
            raise ICPNoPairs(f"ICP found no source point within max_distance={max_distance} of the target; "
                             "are the clouds aligned and in the same units?")
        fit = {"fitness": inlier.double().mean().item(), "inlier_rmse": dist[inlier].square().mean().sqrt().item(),
               "iterations": round_}
        converged = previous is not None and (abs(fit["fitness"] - previous["fitness"]) < tolerance
                                              and abs(fit["inlier_rmse"] - previous["inlier_rmse"]) < tolerance)
        if converged or round_ == iterations:
            break
        _, R, t = umeyama(moved[inlier], target[nearest[inlier]], with_scale=False)
        step = torch.eye(4, dtype=torch.float64)
        step[:3, :3], step[:3, 3] = R, t
        transform, previous = step @ transform, fit
    return transform, fit


__all__ = [
    "ICPNoPairs", "NeighbourIndex", "align_point_maps", "align_trajectory", "ate", "icp", "nearest_neighbours",
    "normals_from_point_map", "point_cloud_metrics", "pose_auc", "relative_pose_errors", "rotation_angle",
    "rpe", "rra", "rta", "umeyama",
]
