"""Camera conventions of the two families, converted to plain matrices."""

from __future__ import annotations

import torch


def quaternion_to_matrix(quat: torch.Tensor) -> torch.Tensor:
    """Unit rotation matrices ``[..., 3, 3]`` from quaternions ``[..., 4]`` in (x, y, z, w) order."""
    x, y, z, w = torch.nn.functional.normalize(quat, dim=-1).unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(*quat.shape[:-1], 3, 3)


def vggt_pose_to_cameras(pose_enc: torch.Tensor, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """VGGT's 9-number pose encoding (translation, xyzw quaternion, vertical and horizontal
    field of view) -> world-to-camera extrinsics ``[..., 3, 4]`` (OpenCV axes) and pixel
    intrinsics ``[..., 3, 3]`` with the principal point at the image centre."""
    rotation = quaternion_to_matrix(pose_enc[..., 3:7])
    extrinsic = torch.cat([rotation, pose_enc[..., :3, None]], dim=-1)
    intrinsic = torch.zeros(*pose_enc.shape[:-1], 3, 3, dtype=pose_enc.dtype, device=pose_enc.device)
    intrinsic[..., 0, 0] = (width / 2) / torch.tan(pose_enc[..., 8] / 2)
    intrinsic[..., 1, 1] = (height / 2) / torch.tan(pose_enc[..., 7] / 2)
    intrinsic[..., 0, 2], intrinsic[..., 1, 2], intrinsic[..., 2, 2] = width / 2, height / 2, 1
    return extrinsic, intrinsic


def extrinsic_to_c2w(extrinsic: torch.Tensor) -> torch.Tensor:
    """World-to-camera ``[..., 3, 4]`` -> camera-to-world ``[..., 4, 4]``."""
    rotation, translation = extrinsic[..., :3, :3], extrinsic[..., :3, 3:]
    c2w = torch.zeros(*extrinsic.shape[:-2], 4, 4, dtype=extrinsic.dtype, device=extrinsic.device)
    c2w[..., :3, :3] = rotation.transpose(-1, -2)
    c2w[..., :3, 3:] = -rotation.transpose(-1, -2) @ translation
    c2w[..., 3, 3] = 1
    return c2w


def intrinsics_from_local_points(local_points: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Pixel intrinsics ``[..., 3, 3]`` that best explain camera-frame points ``[..., H, W, 3]``
    (pi3's ``local_points``, which come with no camera): the principal point at the image
    centre, as VGGT assumes, and per frame the focal lengths that least-squares fit
    ``u - cx = fx x / z`` and ``v - cy = fy y / z`` over the ``valid`` pixels in front of the
    camera. Pixel ``(v, u)`` is at image coordinate ``(u, v)``, VGGT's convention."""
    points = torch.as_tensor(local_points).double()
    height, width = points.shape[-3:-1]
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64), indexing="ij")
    x, y, z = points.unbind(-1)
    use = (z > 0) & torch.isfinite(points).all(-1)
    if valid is not None:
        use &= torch.as_tensor(valid, dtype=torch.bool)
    a, b = torch.where(use, x / z, 0), torch.where(use, y / z, 0)
    fx = (a * (u - width / 2)).sum((-2, -1)) / (a * a).sum((-2, -1))
    fy = (b * (v - height / 2)).sum((-2, -1)) / (b * b).sum((-2, -1))
    K = torch.zeros(*points.shape[:-3], 3, 3, dtype=torch.float64)
    K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = fx, fy, width / 2, height / 2, 1
    return K
