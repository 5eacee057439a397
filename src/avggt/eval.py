"""Did the patch hurt the result? Agreement with the unpatched model, and metrics against
ground truth under the pi3 protocol (see :mod:`avggt.metrics` for the conventions)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable

import torch
from torch import nn

from . import metrics
from .adapters.registry import detect
from .bench import format_table, measure
from .config import AVGGTConfig
from .datasets import Scene, load_depth
from .inference import predict
from .images import load_images, resize_plan
from .patch import patch_model, unpatch_model
from .results import write_text

ConfigLike = AVGGTConfig | str | Path
THRESHOLDS = (5, 15, 30)


def _label(config: ConfigLike) -> str:
    return Path(config).stem if isinstance(config, (str, Path)) else f"sigma={config.sigma}"


def _spearman(a: torch.Tensor, b: torch.Tensor) -> float:
    ranks = [torch.argsort(torch.argsort(x.reshape(-1).double())).double() for x in (a, b)]
    return torch.corrcoef(torch.stack(ranks))[0, 1].item()


def _spread(points: torch.Tensor) -> float:
    """Mean distance of ``points [N, 3]`` from their centroid: a scene's scale."""
    points = points.reshape(-1, 3).double()
    return max((points - points.mean(0)).norm(dim=-1).mean().item(), 1e-12)


def agreement(output: dict[str, torch.Tensor], reference: dict[str, torch.Tensor]) -> dict[str, float]:
    """How far ``output`` is from the unpatched ``reference`` (both from
    :func:`avggt.inference.predict`): mean relative rotation / translation-direction error
    over frame pairs (degrees), ATE after Sim(3) alignment in units of the reference
    trajectory's extent, relative depth error (a depth map where the family has one, else local z), point error over
    the reference scene's scale, and the rank correlation of the confidence maps."""
    out: dict[str, float] = {}
    if "extrinsic" in reference and len(reference["extrinsic"]) > 1:
        rot, trans = metrics.relative_pose_errors(output["extrinsic"], reference["extrinsic"])
        extent = _spread(reference["camera_to_world"][:, :3, 3])
        out.update(rot_err=rot.mean().item(), trans_err=trans.mean().item(), auc30=metrics.pose_auc(rot, trans, 30),
                   ate=metrics.ate(output["camera_to_world"], reference["camera_to_world"]) / extent)
    depth_key = "depth" if "depth" in reference else "local_points" if "local_points" in reference else None
    if depth_key is not None:  # MapAnything stand-ins predict world points only
        depth, ref_depth = output[depth_key], reference[depth_key]
        if depth_key == "local_points":
            depth, ref_depth = depth[..., 2], ref_depth[..., 2]
        out["depth_rel"] = ((depth - ref_depth).abs() / ref_depth.abs().clamp_min(1e-8)).mean().item()
    error = (output["points"].double() - reference["points"].double()).norm(dim=-1).mean().item()
    out["points_rel"] = error / _spread(reference["points"])
    out["conf_spearman"] = _spearman(output["conf"], reference["conf"])
    return out


@torch.no_grad()
def compare(
    model: nn.Module,
    images: torch.Tensor,
    configs: Iterable[ConfigLike],
    dtype: str = "fp32",
    repeats: int = 1,
    json_path: str | Path | None = None,
) -> list[dict[str, Any]]:
    """Run the unpatched model once and each patched configuration on ``images [S, 3, H, W]``;
    one row per configuration with :func:`agreement`, time, FLOPs and speedup. The model is
    left unpatched. Also written as JSON to ``json_path`` when given."""
    family = detect(model).family_of()
    unpatch_model(model)
    device = images.device
    reference = measure(lambda: predict(model, family, images, dtype), repeats, device)
    rows = [{"config": "original", "seconds": reference.seconds, "GFLOPs": reference.flops / 1e9, "speedup": 1.0}]
    for config in configs:
        patch_model(model, config=config)
        m = measure(lambda: predict(model, family, images, dtype), repeats, device)
        rows.append({"config": _label(config), "seconds": m.seconds, "GFLOPs": m.flops / 1e9,
                     "speedup": reference.seconds / m.seconds, **agreement(m.output, reference.output)})
    unpatch_model(model)
    if json_path is not None:
        write_text(json_path, json.dumps(rows, indent=2))
    return rows


def pose_metrics(pred_c2w: torch.Tensor, gt_c2w: torch.Tensor, thresholds: Iterable[int] = THRESHOLDS) -> dict[str, float]:
    """RRA@t, RTA@t, AUC@t over all frame pairs, ATE and RPE (translation, rotation)."""
    pred_c2w, gt_c2w = pred_c2w.double().cpu(), gt_c2w.double().cpu()
    rot, trans = metrics.relative_pose_errors(torch.linalg.inv(pred_c2w), torch.linalg.inv(gt_c2w))
    out: dict[str, float] = {}
    for t in thresholds:
        out.update({f"RRA@{t}": metrics.rra(rot, t), f"RTA@{t}": metrics.rta(trans, t), f"AUC@{t}": metrics.pose_auc(rot, trans, t)})
    rpe_t, rpe_r = metrics.rpe(pred_c2w, gt_c2w)
    out.update({"ATE": metrics.ate(pred_c2w, gt_c2w), "RPE_t": rpe_t, "RPE_r": rpe_r})
    return out


def ground_truth_points(scene: Scene, width: int, patch: int = 14) -> tuple[torch.Tensor, torch.Tensor]:
    """World points ``[S, H, W, 3]`` and validity ``[S, H, W]`` from the scene's depth maps,
    mapped to the model's input pixels as :func:`avggt.images.load_images` maps the images
    (sides multiples of ``patch``: 16 for VGGT-Omega)."""
    points, valid = [], []
    for depth_file, K, c2w in zip(scene.depths, scene.intrinsics, scene.c2w):
        depth = load_depth(depth_file, scene.depth_scale)
        h0, w0 = depth.shape
        height, top, rows = resize_plan(w0, h0, width, patch)
        depth = torch.nn.functional.interpolate(depth[None, None], size=(height, width), mode="nearest")[0, 0]
        depth = depth[top : top + rows]
        fx, fy = K[0, 0] * width / w0, K[1, 1] * height / h0
        cx, cy = K[0, 2] * width / w0, K[1, 2] * height / h0 - top
        v, u = torch.meshgrid(torch.arange(rows, dtype=torch.float64), torch.arange(width, dtype=torch.float64), indexing="ij")
        cam = torch.stack([(u - cx) / fx * depth, (v - cy) / fy * depth, depth], dim=-1)
        points.append(cam @ c2w[:3, :3].T + c2w[:3, 3])
        valid.append(depth > 0)
    return torch.stack(points), torch.stack(valid)


def point_metrics(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, stride: int = 4,
                  icp_threshold: float | None = None) -> dict[str, float]:
    """Accuracy, completion and normal consistency of the predicted point maps after a Sim(3)
    alignment to the ground truth, on every ``stride``-th pixel of each axis. With
    ``icp_threshold`` (the clouds' units, pi3: 0.1 m) the alignment is then refined by rigid
    ICP on those pixels (:func:`avggt.metrics.icp`), as pi3's evaluation does; ``ICP_fitness``
    is the share of pixels it paired (0: none was close enough, the Sim(3) alignment stands)."""
    pred = pred.double().cpu()
    aligned = metrics.align_point_maps(pred, gt, valid)
    keep = valid[:, ::stride, ::stride]
    pick = lambda x: x[:, ::stride, ::stride][keep]  # noqa: E731
    out = {}
    if icp_threshold is not None:
        try:
            transform, fit = metrics.icp(pick(aligned), pick(gt), icp_threshold)
            aligned = aligned @ transform[:3, :3].T + transform[:3, 3]
            out["ICP_fitness"] = fit["fitness"]
        except metrics.ICPNoPairs:
            out["ICP_fitness"] = 0.0  # nothing close enough to refine on: the Sim(3) alignment stands
    normals_pred, normals_gt = metrics.normals_from_point_map(aligned), metrics.normals_from_point_map(gt)
    found = metrics.point_cloud_metrics(pick(aligned), pick(gt), pick(normals_pred), pick(normals_gt))
    return {"Acc": found["acc_mean"], "Comp": found["comp_mean"], "NC": found["nc_mean"],
            "Acc_med": found["acc_median"], "Comp_med": found["comp_median"], "NC_med": found["nc_median"], **out}


@torch.no_grad()
def evaluate(
    model: nn.Module,
    scenes: list[Scene],
    configs: Iterable[ConfigLike],
    width: int = 518,
    dtype: str = "fp32",
    device: str | torch.device = "cpu",
    repeats: int = 1,
    point_stride: int = 4,
    icp_threshold: float | None = None,
    patch: int = 14,
) -> list[dict[str, Any]]:
    """For each scene, the original model and each configuration: pose metrics against
    the ground-truth poses, point-map metrics where depth is given (:func:`point_metrics`
    with ``point_stride`` and ``icp_threshold``), time and FLOPs. Images are resized to
    ``width`` with sides multiples of ``patch`` (the model's patch size: 16 for VGGT-Omega)."""
    family = detect(model).family_of()
    configs = list(configs)
    if any(scene.depths for scene in scenes):
        metrics.NeighbourIndex(torch.zeros(1, 3))  # a missing scipy fails here, before any model runs
    rows = []
    for scene in scenes:
        images = load_images(scene.images, width=width, patch=patch).to(device)
        truth = ground_truth_points(scene, width, patch) if scene.depths and scene.intrinsics is not None else None
        for config in [None, *configs]:
            unpatch_model(model)
            if config is not None:
                patch_model(model, config=config)
            m = measure(lambda: predict(model, family, images, dtype), repeats, device)
            row = {"scene": scene.name, "config": "original" if config is None else _label(config),
                   "frames": len(scene), "seconds": m.seconds, "GFLOPs": m.flops / 1e9}
            if scene.c2w is not None and len(scene) > 1:
                row.update(pose_metrics(m.output["camera_to_world"], scene.c2w))
            if truth is not None:
                row.update(point_metrics(m.output["points"], *truth, point_stride, icp_threshold))
            rows.append(row)
    unpatch_model(model)
    return rows


def report(rows: list[dict[str, Any]], columns: list[str] | None = None) -> str:
    """The rows as a Markdown table (the union of their keys, in first-seen order)."""
    if columns is None:
        columns = list(dict.fromkeys(k for r in rows for k in r))
    return format_table(rows, columns)
